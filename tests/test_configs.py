"""Configuration as data: cftool/configs/{dreamer,sac}.yaml and the one resolver (cftool.configs.resolve).

Pinned: a default 6p2z config equals the one before the config files, key by key; no setting is chosen by a
filter's name; every ``--help`` default of both training commands is the resolved config's; presets resolve
and are logged; the experimental knobs each change training when switched on.
"""

from __future__ import annotations

import ast
import json
import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from cftool import configs
from cftool.agents.dreamer.config import DreamerConfig, default_config, tiny_config
from cftool.agents.sac.config import SACConfig
from cftool.config import flatten_config
from cftool.spec import SPEC_DIR, load_spec

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = json.loads((Path(__file__).with_name("golden") / "configs.json").read_text())
#: The 6p2z recipe every filter gets now (8p4z had the reward head at ratio 102.4, the actor's mode, float32).
RECIPE = {
    "train_every": "1",
    "plan_candidates": "16",
    "model.reward_source": "margins",
    "model.mask_margin_db": "1.0",
    "model.compute_dtype": "bfloat16",
}
runner = CliRunner()


#: Params added since the golden record (0558fa5), with their default: checkpoint retention (issue 37) and
#: Dreamer's backend switch (issue 35); every other param must equal the record.
NEW_PARAMS = {"keep_checkpoints": "40", "model.backend": "fused"}


def _params(config) -> dict[str, str]:
    params = flatten_config(config)
    assert params.pop("presets") == json.dumps(list(config.presets))  # the config files' own new param
    for key, value in NEW_PARAMS.items():
        if key in params:
            assert params.pop(key) == value, key
    return params


def test_default_configs_equal_those_before_the_config_files_key_by_key():
    assert _params(default_config("6p2z")) == GOLDEN["dreamer-6p2z"]
    assert _params(tiny_config("6p2z")) == GOLDEN["dreamer-tiny"]
    for name in ("6p2z", "8p4z"):
        assert _params(configs.resolve(SACConfig, name)) == GOLDEN[f"sac-{name}"]
    eight = _params(default_config("8p4z"))
    changed = {key for key in eight if eight[key] != GOLDEN["dreamer-8p4z"][key]}
    assert changed == set(RECIPE) and all(eight[key] == value for key, value in RECIPE.items())


def _renamed(tmp_path: Path, source: Path, name: str) -> Path:
    data = yaml.safe_load(source.read_text())
    data["name"] = name
    path = tmp_path / source.stem / f"{name}.yaml"
    path.parent.mkdir()
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize("cls", [DreamerConfig, SACConfig])
def test_no_setting_is_chosen_by_a_filters_name(tmp_path, cls):
    """A spec file renamed to 6p2z resolves as under its own name, a copy of 6p2z under another name as
    6p2z: only the ``filter`` field (the name itself) differs."""
    custom = ROOT / "examples" / "custom_filter.yaml"
    pairs = [
        (custom, _renamed(tmp_path, custom, "6p2z")),
        (SPEC_DIR / "6p2z.yaml", _renamed(tmp_path, SPEC_DIR / "6p2z.yaml", "another-filter")),
        (SPEC_DIR / "8p4z.yaml", _renamed(tmp_path, SPEC_DIR / "8p4z.yaml", "6p2z")),
    ]
    for original, renamed in pairs:
        a, b = flatten_config(configs.resolve(cls, original)), flatten_config(configs.resolve(cls, renamed))
        assert a.pop("filter") != b.pop("filter") and a == b, (original, renamed)
    modules = ("configs/__init__.py", "agents/dreamer/config.py", "agents/sac/config.py", "training/", "cli.py")
    for module in modules:  # no comparison with, and no table keyed by, a built-in filter's name
        for path in [ROOT / "cftool" / module] if module.endswith(".py") else (ROOT / "cftool" / module).glob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                named = [*(node.comparators + [node.left] if isinstance(node, ast.Compare) else [])]
                named += node.keys if isinstance(node, ast.Dict) else []
                named += [node.slice] if isinstance(node, ast.Subscript) else []
                for part in named:
                    assert not (isinstance(part, ast.Constant) and part.value in ("6p2z", "8p4z")), (path, node.lineno)
    for name in ("dreamer", "sac"):  # the files name no filter in their values (comments may)
        data = configs.config_data(name)
        assert not re.search(r"6p2z|8p4z", json.dumps(data)), name


def test_spec_rules_follow_the_screw_count():
    six, eight = load_spec(SPEC_DIR / "6p2z.yaml"), load_spec(SPEC_DIR / "8p4z.yaml")
    assert configs.spec_quantities(six)["screws"] == 13 and configs.spec_quantities(eight)["screws"] == 19
    d6, d8 = configs.resolve(DreamerConfig, six), configs.resolve(DreamerConfig, eight)
    assert (d6.total_steps, d6.eval_every, d6.milestone_every) == (32_000, 4_000, 16_000)
    assert (d8.total_steps, d8.eval_every, d8.milestone_every) == (100_000, 10_000, 50_000)
    s6, s8 = configs.resolve(SACConfig, six), configs.resolve(SACConfig, eight)
    assert (s6.total_steps, s6.eval_every, s8.total_steps, s8.eval_every) == (100_000, 5_000, 1_000_000, 25_000)


@pytest.mark.parametrize("cls", [DreamerConfig, SACConfig])
def test_the_files_defaults_name_every_field_and_experimental_knobs_are_off(cls):
    data = configs.config_data(cls.config_file)
    defaults, experimental = configs.flat(data["defaults"]), configs.flat(data.get("experimental") or {})
    assert not set(defaults) & set(experimental)
    fields = set(flatten_config(configs.resolve(cls, "6p2z"))) - {"filter"}
    assert set(defaults) | set(experimental) == fields  # nothing is taken from the dataclass silently
    legacy = flatten_config(cls(filter="x", total_steps=1, eval_every=1))
    for key, value in experimental.items():
        assert flatten_config({"v": value})["v"] == legacy[key], key  # off: the value old runs had


def test_every_experimental_knob_has_a_test():
    """Each knob of the experimental block is switched on by some test (the two that had none: below)."""
    here = Path(__file__)
    others = "".join(path.read_text() for path in here.parent.glob("test_*.py") if path != here)
    mine = here.read_text().split("# --- the two experimental knobs", 1)[1]
    for key in configs.flat(configs.config_data("dreamer")["experimental"]):
        leaf = key.rsplit(".", 1)[-1]
        assert re.search(rf"\b{leaf}\b", others + mine), key


def test_presets_resolve_in_order_and_options_and_sets_come_after():
    paper = configs.resolve(DreamerConfig, "6p2z", presets=["paper"])
    m = paper.model
    assert (m.reward_source, m.mask_margin_db, m.success_terminates, m.decoder_std) == ("head", 0.0, False, "learned")
    assert paper.plan_candidates == 1 and paper.train_every == 1 and m.compute_dtype == "bfloat16"  # the one default's
    assert paper.variant == "learned-paper" and paper.presets == ("paper",)
    assert configs.resolve(DreamerConfig, "6p2z", presets=["sigma1"]).variant == "fixed1"
    assert configs.resolve(DreamerConfig, "6p2z", presets=["sigma001"]).model.decoder_std == 0.01
    both = configs.resolve(DreamerConfig, "6p2z", presets=["paper", "sigma1"], options={"model.decoder_std": 0.5})
    assert both.model.decoder_std == 0.5 and both.presets == ("paper", "sigma1")
    last = configs.resolve(DreamerConfig, "6p2z", ["sigma1"], {"model.decoder_std": 0.5}, ["model.decoder_std=2.0"])
    assert last.model.decoder_std == 2.0
    assert configs.resolve(SACConfig, "6p2z", presets=["bf16"]).compute_dtype == "bfloat16"
    with pytest.raises(ValueError, match="no such dreamer preset.*paper, reward-head, sigma1, sigma001, tiny"):
        configs.resolve(DreamerConfig, "6p2z", presets=["papper"])


def test_validation_is_declarative_and_one_line():
    with pytest.raises(ValueError, match=r"^model\.kl_balance must be in \[0, 1\]$"):
        tiny_config(kl_balance=2.0).validate()
    with pytest.raises(ValueError, match=r"^batch_size must be at least 1; model\.horizon: input should be"):
        config = tiny_config(batch_size=0)
        config.model.horizon = "long"
        config.validate()
    with pytest.raises(ValueError, match="need 0 < decoder_min_std < decoder_max_std"):
        tiny_config(decoder_min_std=2.0).validate()
    with pytest.raises(ValueError, match="total_steps must be at least 1"):
        configs.resolve(SACConfig, "6p2z", options={"total_steps": 0})
    from cftool.config import set_field

    with pytest.raises(ValueError, match="--preset tiny: model.units=big: expected int"):
        set_field(tiny_config(), "model.units", "big", where="--preset tiny:")  # the one setter of every layer


def _help_options(command: str) -> dict[str, str]:
    """Each option's help text of ``cftool COMMAND --help``."""
    from typer.main import get_command

    from cftool.cli import app

    group = get_command(app)
    cmd = group.get_command(None, command)
    return {name: " ".join((param.help or "").split()) for param in cmd.params for name in param.opts}


def _expected_text(value) -> str | None:
    if value is None:
        return None
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


@pytest.mark.parametrize("command,cls", [("train-dreamer", DreamerConfig), ("train-sac", SACConfig)])
def test_help_defaults_are_the_resolved_config(command, cls):
    """Every option of a training command that sets a config field shows, for 6p2z (13 screws) and 8p4z
    (19 screws), the value the resolver gives; the help reads them from the config file."""
    from cftool import cli

    keys = cli.DREAMER_OPTION_KEYS if cls is DreamerConfig else cli.SAC_OPTION_KEYS
    helps = _help_options(command)
    for option, text in helps.items():  # every option that states a default is a config field or names none
        if "default" in text and option.startswith("--") and option not in keys:
            assert option in ("--parallel", "--ray-address", "--tracking-uri", "--torch-threads", "--progress"), option
    for spec_name in ("6p2z", "8p4z"):
        spec = load_spec(SPEC_DIR / f"{spec_name}.yaml")
        resolved = {
            key: _expected_text(value) for key, value in configs.flat(_nested(configs.resolve(cls, spec))).items()
        }
        for option, key in keys.items():
            match = re.search(r"\(default: (.*?)\)(?:[.;,:]|$)", helps[option])
            assert match, (option, helps[option])
            base, *rules = match.group(1).split("; ")
            shown = base
            for rule in rules:
                value, _, condition = rule.partition(" for ")
                at_least = re.fullmatch(r"(\d+) or more screws", condition)
                assert at_least, rule
                if spec.n_screws >= int(at_least.group(1)):
                    shown = value
            want = resolved[key]
            if want is None:  # a phrase for null, never a number
                assert not shown[0].isdigit(), (command, option, shown)
            else:
                assert shown == want, (command, spec_name, option, shown, want)


def _nested(config):
    from cftool.config import config_to_dict

    return config_to_dict(config)


@pytest.fixture
def uri(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    return f"sqlite:///{tmp_path / 'mlflow.db'}"


def test_preset_paper_trains_the_papers_dreamer_and_is_logged(uri, tmp_path):
    from cftool import tracking
    from cftool.cli import app

    args = ["train-dreamer", "-f", "6p2z", "--preset", "tiny", "--preset", "paper", "--steps", "30"]
    result = runner.invoke(app, [*args, "--no-progress", "--tracking-uri", uri])
    assert result.exit_code == 0, result.output
    run = tracking.find_run("dreamer-learned-paper-seed0", "6p2z", uri)
    params = run.params
    assert params["presets"] == '["tiny", "paper"]' and run.tags["presets"] == "tiny,paper"
    assert (params["model.reward_source"], params["plan_candidates"], params["model.mask_margin_db"]) == (
        "head",
        "1",
        "0.0",
    )
    assert params["model.decoder_std"] == "learned" and params["model.success_terminates"] == "false"
    assert json.loads(run.fetch("config.json").read_text())["presets"] == ["tiny", "paper"]
    # --resume resolves the run's own config with the same resolver: another preset is refused in one line.
    out = runner.invoke(app, ["train-dreamer", "--resume", run.run_id, "--preset", "sigma1", "--tracking-uri", uri])
    assert out.exit_code == 2 and '--preset ["tiny", "paper"]' in out.output and "keeps its settings" in out.output


def test_an_unknown_preset_fails_in_one_line_before_anything_exists(uri, tmp_path):
    from cftool.cli import app

    for command in ("train-dreamer", "train-sac"):
        out = runner.invoke(app, [command, "-f", "6p2z", "--preset", "fast", "--tracking-uri", uri])
        assert out.exit_code == 2 and "Traceback" not in out.output, out.output
        assert "--preset 'fast': no such" in out.output and len(out.output.strip().splitlines()) == 1
    assert not (tmp_path / "mlflow.db").exists()


# --- the two experimental knobs that had no test -----------------------------------------------------------


def test_symlog_obs_changes_the_encoders_input():
    import torch

    from cftool.agents.dreamer.agent import DreamerAgent

    obs = torch.as_tensor(np.random.default_rng(0).uniform(-1, 1, (4, 24)), dtype=torch.float32)
    plain = DreamerAgent(tiny_config(), 24, 3, seed=0)
    logged = DreamerAgent(tiny_config(symlog_obs=True), 24, 3, seed=0)
    logged.wm.load_state_dict(plain.wm.state_dict())  # the same weights: only the input transform differs
    with torch.no_grad():
        a, b = plain.wm.encoder(obs), logged.wm.encoder(obs)
        expected = plain.wm.encoder.net(torch.sign(obs) * torch.log1p(obs.abs()))
    assert not torch.allclose(a, b) and torch.allclose(b, expected)


def test_expl_noise_perturbs_the_collected_actions(uri, monkeypatch):
    from cftool.agents.dreamer.agent import DreamerAgent
    from cftool.training.dreamer import train_dreamer

    obs = np.random.default_rng(0).uniform(-1, 1, (3, 24)).astype(np.float32)
    agent = DreamerAgent(tiny_config(), 24, 3, seed=0)
    quiet, _ = agent.predict(obs, deterministic=True)
    noisy, _ = agent.predict(obs, deterministic=True, noise=0.5)
    assert not np.allclose(quiet, noisy) and np.abs(noisy).max() <= 1.0
    noises, real = [], DreamerAgent.predict

    def spy(self, observation, state=None, episode_start=None, deterministic=True, noise=0.0):
        noises.append((deterministic, noise))
        return real(self, observation, state, episode_start, deterministic, noise)

    monkeypatch.setattr(DreamerAgent, "predict", spy)
    train_dreamer(
        tiny_config(expl_noise=0.3, total_steps=30, eval_every=30),
        SPEC_DIR / "6p2z.yaml",
        tracking_uri=uri,
        progress=False,
    )
    collected = [noise for deterministic, noise in noises if deterministic is False]
    assert collected and set(collected) == {0.3}  # collection adds the noise; evaluation (deterministic) does not
    assert {noise for deterministic, noise in noises if deterministic is True} == {0.0}


def test_preset_reward_head_is_the_former_8p4z_default_behind_its_results():
    """The 8p4z results (docs/results-8p4z.md) were measured with the former 8p4z default: the preset
    ``reward-head`` gives exactly that config (under a variant of its own), so the table stays reproducible."""
    params = _params(configs.resolve(DreamerConfig, "8p4z", presets=["reward-head"]))
    assert params.pop("variant_suffix") == "reward-head"
    golden = dict(GOLDEN["dreamer-8p4z"])
    golden.pop("variant_suffix")
    assert params == golden


def test_actor_entropy_is_the_fixed_bonus_without_the_automatic_coefficient():
    """``model.actor_entropy`` (experimental: DreamerV2's fixed entropy bonus η·H) enters the actor's loss
    only with ``actor_target_entropy = None``, as ``−mean(weights · η · H)``."""
    import torch

    from cftool.agents.dreamer.agent import DreamerAgent

    def loss(eta):
        agent = DreamerAgent(tiny_config(actor_target_entropy=None, actor_entropy=eta), 24, 3, seed=0)
        n = agent.config.model.imag_starts
        g = torch.Generator().manual_seed(1)
        start = {"deter": torch.randn(n, agent.wm.rssm.deter_dim, generator=g)}
        start["stoch"] = torch.randn(n, agent.wm.rssm.stoch_dim, generator=g)
        torch.manual_seed(5)
        value, returns = agent.ac.actor_loss(agent.wm, start)
        return float(value), returns

    without, returns = loss(0.0)
    with_bonus, _ = loss(0.5)
    entropies = returns.rollout[2]
    bonus = float((returns.weights * 0.5 * entropies).mean())
    assert bonus != 0.0
    assert with_bonus == pytest.approx(without - bonus, rel=1e-5, abs=1e-6)


@pytest.mark.parametrize("frac", [1.0, 0.25])
def test_slow_target_fraction_mixes_the_critic_into_its_slow_copy(frac):
    """``model.slow_target_fraction`` (experimental): every ``slow_target_every`` updates the slow critic
    becomes ``frac · critic + (1 − frac) · slow`` (1: a copy, DreamerV2's hard update)."""
    import torch

    from cftool.agents.dreamer.agent import DreamerAgent

    agent = DreamerAgent(tiny_config(slow_target_every=1, slow_target_fraction=frac), 24, 3, seed=0)
    ac = agent.ac
    with torch.no_grad():
        for p in ac.slow_critic.parameters():
            p.add_(1.0)  # the slow copy apart from the critic before the update
    slow_before = [p.detach().clone() for p in ac.slow_critic.parameters()]
    n = agent.config.model.imag_starts
    g = torch.Generator().manual_seed(1)
    start = {"deter": torch.randn(n, agent.wm.rssm.deter_dim, generator=g)}
    start["stoch"] = torch.randn(n, agent.wm.rssm.stoch_dim, generator=g)
    ac.update(agent.wm, start)
    for before, slow, critic in zip(slow_before, ac.slow_critic.parameters(), ac.critic.parameters()):
        torch.testing.assert_close(slow, frac * critic + (1 - frac) * before, rtol=1e-6, atol=1e-6)
