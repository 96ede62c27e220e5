"""Record the training golden values (tests/golden/training.json) from the code on PYTHONPATH.

The values pin behaviour across refactors of the training layer: a 300-step SAC run and a tiny
Dreamer run, both seeded, one torch thread. Regenerate only on purpose (a change that is meant to
alter the numbers), and say so in the CHANGELOG:

    python tests/golden/record_training.py            # writes tests/golden/training.json
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

#: Dreamer behaviour settings of the recorded run (the defaults when it was recorded; they changed since),
#: written into training.json beside the values, where the golden test reads them.
GOLDEN_DREAMER_SETTINGS = {"actor_lr": 8e-5, "critic_lr": 8e-5, "reward_source": "head"}

SAC_KEYS = (
    "train/actor_loss",
    "train/critic_loss",
    "train/ent_coef",
    "rollout/ep_rew_mean",
    "eval/mean_return",
    "eval/success_rate",
    "eval/mean_steps",
)
DREAMER_KEYS = (
    "train/recon_nll",
    "train/reward_loss",
    "train/kl",
    "train/actor_loss",
    "train/critic_loss",
    "train/decoder_std_mean",
    "train/imag_return",
    "eval/mean_return",
    "eval/success_rate",
)
OUT = Path(__file__).with_name("training.json")


def histories(run, keys) -> dict[str, list[list[float]]]:
    return {k: [[int(s), float(v)] for s, v in run.metric_history(k)] for k in keys}


def sac_run(uri: str):
    from cftool import tracking
    from cftool.agents import sac
    from cftool.training import sac as sac_training
    from cftool.spec import SPEC_DIR

    config = sac.config_from_options(
        "6p2z", steps=300, seed=0, eval_every=100, eval_n=8, net_arch="32,32", buffer_size=5000
    )
    result = sac_training.train_sac(config, SPEC_DIR / "6p2z.yaml", tracking_uri=uri, progress=False, torch_threads=1)
    return tracking.find_run(result.run_id, tracking_uri=uri)


def dreamer_run(uri: str):
    from cftool import tracking
    from cftool.agents.dreamer.config import tiny_config
    from cftool.training.dreamer import train_dreamer
    from cftool.spec import SPEC_DIR

    result = train_dreamer(
        tiny_config("6p2z", **GOLDEN_DREAMER_SETTINGS), SPEC_DIR / "6p2z.yaml", tracking_uri=uri, progress=False
    )
    return tracking.find_run(result.run_id, tracking_uri=uri)


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        os.chdir(tmp)
        uri = f"sqlite:///{tmp}/mlflow.db"
        golden = {
            "sac": histories(sac_run(uri), SAC_KEYS),
            "dreamer": histories(dreamer_run(uri), DREAMER_KEYS),
            "dreamer_settings": GOLDEN_DREAMER_SETTINGS,
        }
    OUT.write_text(json.dumps(golden, indent=1) + "\n")
    print(f"wrote {OUT}", file=sys.stderr)


if __name__ == "__main__":
    main()
