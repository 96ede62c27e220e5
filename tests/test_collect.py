"""``cftool collect``: Minari reads what it writes; interrupted (SIGKILL, full disk) runs resume."""

from __future__ import annotations

import hashlib
import json
import os
import re
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cftool.cli import app
from cftool.data import Dataset, open_dataset
from cftool.envs.single import make_spaces
from cftool.evaluation import training_seeds
from cftool.spec import resolve_spec

runner = CliRunner()
SPEC = resolve_spec("6p2z")
CFTOOL = [sys.executable, "-m", "cftool"]


def collect(*args: str):
    return runner.invoke(app, ["collect", *args])


def data_path(root: Path, dataset_id: str) -> Path:
    return root / dataset_id / "data"


def digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


def listed(path: Path) -> int:
    try:
        return json.loads((path / "metadata.json").read_text())["total_episodes"]
    except (FileNotFoundError, json.JSONDecodeError):
        return 0


def check_complete(ds: Dataset, horizon: int) -> None:
    """Every listed episode: consistent lengths, one end (termination or truncation) at its last step."""
    obs_dim, m = SPEC.obs_dim, SPEC.n_screws
    for ep in ds:
        steps = len(ep)
        assert 1 <= steps <= horizon
        assert ep.observations.shape == (steps + 1, obs_dim) and ep.actions.shape == (steps, m)
        assert ep.infos["violation_db"].shape == (steps, len(SPEC.masks)) and ep.infos["success"].shape == (steps,)
        done = ep.terminations | ep.truncations
        assert done[-1] and not done[:-1].any()
        assert ep.attrs["filter"] == "6p2z" and ep.attrs["total_steps"] == steps


def test_minari_loads_what_collect_wrote(tmp_path, monkeypatch):
    import minari  # a hard dependency: missing, the suite fails here

    result = collect(
        "--filter",
        "6p2z",
        "--policy",
        "random",
        "--episodes",
        "12",
        "--num-envs",
        "5",
        "--dataset-id",
        "cftool/mini-v0",
        "--root",
        str(tmp_path),
    )
    assert result.exit_code == 0, result.output
    assert "Wrote 12 episodes" in result.stdout
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    dataset = minari.load_dataset("cftool/mini-v0")
    obs_space, act_space = make_spaces(SPEC)
    assert dataset.total_episodes == 12 and len(dataset) == 12
    assert dataset.observation_space == obs_space and dataset.action_space == act_space
    assert dataset.id == "cftool/mini-v0" and dataset.spec.minari_version in minari.supported_dataset_versions
    total = 0
    for episode in dataset.iterate_episodes():
        steps = len(episode)
        total += steps
        assert episode.observations.shape == (steps + 1, SPEC.obs_dim) and episode.observations.dtype == np.float32
        assert episode.actions.shape == (steps, SPEC.n_screws) and episode.actions.dtype == np.float32
        assert episode.rewards.shape == (steps,) and episode.rewards.dtype == np.float64
        assert episode.terminations.dtype == bool and episode.truncations.dtype == bool
        assert set(episode.infos) == {"success", "violation_db"}
    assert total == dataset.total_steps
    seeds = {m["seed"] for m in dataset.storage.get_episode_metadata(range(12))}
    assert seeds == set(int(s) for s in training_seeds(0, 12))
    env = dataset.recover_environment()  # the env_spec Minari stores brings back the same environment
    assert env.observation_space == obs_space
    env.close()


def test_minari_reads_a_resumed_dataset_with_the_values_played(tmp_path, monkeypatch):
    """4 episodes, then --resume to 9 with another --num-envs: Minari loads all 9, and each is what the
    environment gives for its seed and stored actions (observations, rewards, ends, mask violations)."""
    import minari

    from cftool.envs.single import CavityFilterEnv

    base = ["--filter", "6p2z", "--policy", "random", "--dataset-id", "cftool/resumed-v0", "--root", str(tmp_path)]
    assert collect(*base, "--episodes", "4", "--num-envs", "3").exit_code == 0
    resumed = collect(*base, "--episodes", "9", "--num-envs", "2", "--resume")
    assert resumed.exit_code == 0 and "Wrote 5 episodes" in resumed.stdout, resumed.output
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    dataset = minari.load_dataset("cftool/resumed-v0")
    assert dataset.total_episodes == 9
    seeds = [m["seed"] for m in dataset.storage.get_episode_metadata(range(9))]
    assert sorted(seeds) == [int(s) for s in training_seeds(0, 9)]
    env = CavityFilterEnv(spec=SPEC)
    total = 0
    for episode, seed in zip(dataset.iterate_episodes(), seeds):
        obs, _ = env.reset(seed=seed)
        np.testing.assert_array_equal(episode.observations[0], obs)
        for t, action in enumerate(episode.actions):
            obs, reward, terminated, truncated, info = env.step(action)
            np.testing.assert_allclose(episode.observations[t + 1], obs, rtol=0, atol=1e-6)
            assert episode.rewards[t] == pytest.approx(reward, rel=1e-6, abs=1e-9)
            assert (episode.terminations[t], episode.truncations[t]) == (terminated, truncated)
            assert episode.infos["success"][t] == info["is_success"]
            np.testing.assert_allclose(episode.infos["violation_db"][t], info["violation_db"], rtol=1e-6, atol=1e-9)
        assert terminated or truncated
        total += len(episode)
    assert total == dataset.total_steps


def test_default_root_is_minaris(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    result = collect("--filter", "6p2z", "--policy", "zero", "--episodes", "3", "--dataset-id", "cftool/env-root-v0")
    assert result.exit_code == 0, result.output
    with open_dataset("cftool/env-root-v0") as ds:
        assert len(ds) == 3 and ds.cftool["policy"] == "zero" and ds.metadata["algorithm_name"] == "zero"
        assert ds.cftool["spec"]["name"] == "6p2z"


def test_errors_are_one_line_and_keep_the_data(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    args = ["--filter", "6p2z", "--policy", "zero", "--episodes", "2", "--root", str(tmp_path)]
    assert collect(*args, "--dataset-id", "cftool/keep-v0").exit_code == 0
    path = data_path(tmp_path, "cftool/keep-v0")
    before = digest(path)

    exists = collect(*args, "--dataset-id", "cftool/keep-v0")
    assert exists.exit_code == 1 and "already exists" in exists.output and "--resume" in exists.output
    assert len(exists.output.strip().splitlines()) == 1

    bad_id = collect(*args, "--dataset-id", "cftool/no-version")
    assert bad_id.exit_code == 2 and "malformed dataset id" in bad_id.output

    policy = collect(*args[:2], "--policy", "nonsense", *args[4:], "--dataset-id", "cftool/other-v0")
    assert policy.exit_code == 2 and "unknown policy" in policy.output
    assert not (tmp_path / "mlflow.db").exists()  # looking for a run named "nonsense" creates no store
    assert not (tmp_path / "cftool" / "other-v0" / "data" / "metadata.json").exists()

    other_policy = collect(*args[:2], "--policy", "random", *args[4:], "--dataset-id", "cftool/keep-v0", "--resume")
    assert other_policy.exit_code == 2 and "--policy zero" in other_policy.output

    assert digest(path) == before  # none of the refused commands touched the dataset

    (path / "metadata.json").write_text("{broken")
    broken = digest(path)
    corrupt = collect(*args, "--dataset-id", "cftool/keep-v0", "--resume")
    assert corrupt.exit_code == 1 and "not valid JSON" in corrupt.output
    assert len(corrupt.output.strip().splitlines()) == 1
    assert digest(path) == broken


def _one_usage_error(result, *needles: str) -> None:
    """Exit 2 with the reason on stderr, naming each of ``needles``; nothing on stdout, no traceback.
    (Click's own range checks print their line in a box, which rich may wrap: compared without it.)"""
    assert result.exit_code == 2, result.output
    assert result.stdout == "" and "Traceback" not in result.output
    text = " ".join(re.sub("[│╭╮╰╯─]", " ", result.stderr).split())
    for needle in needles:
        assert needle in text, result.stderr


@pytest.mark.parametrize("option, value", [("--episodes", "0"), ("--num-envs", "0"), ("--episodes", "-3")])
def test_counts_below_one_are_usage_errors_and_create_nothing(tmp_path, monkeypatch, option, value):
    monkeypatch.chdir(tmp_path)
    args = {
        "--filter": "6p2z",
        "--policy": "zero",
        "--episodes": "2",
        "--num-envs": "2",
        "--dataset-id": "cftool/none-v0",
        "--root": str(tmp_path / "root"),
    }
    args[option] = value
    result = collect(*[x for pair in args.items() for x in pair])
    _one_usage_error(result, option, "greater than or equal to 1")
    assert not (tmp_path / "root").exists() and list(tmp_path.iterdir()) == []
    # The library refuses them too (a caller that bypasses the CLI).
    from cftool.collect import CollectError, collect as run_collect

    counts = {"episodes": 2, "num_envs": 2}
    counts[option.lstrip("-").replace("-", "_")] = int(value)
    with pytest.raises(CollectError, match=f"{option} must be at least 1") as info:
        run_collect(
            SPEC, "zero", counts["episodes"], "cftool/none-v0", root=tmp_path / "root", num_envs=counts["num_envs"]
        )
    assert info.value.usage and not (tmp_path / "root").exists()


def test_resume_with_another_seed_is_refused_unchanged(tmp_path):
    args = [
        "--filter",
        "6p2z",
        "--policy",
        "zero",
        "--episodes",
        "2",
        "--num-envs",
        "2",
        "--dataset-id",
        "cftool/seeded-v0",
        "--root",
        str(tmp_path),
    ]
    assert collect(*args, "--seed", "3").exit_code == 0
    path = data_path(tmp_path, "cftool/seeded-v0")
    before = digest(path)
    result = collect(*args[:5], "4", *args[6:], "--seed", "4", "--resume")
    _one_usage_error(result, "collected with --seed 3, not 4")
    assert len(result.stderr.strip().splitlines()) == 1
    assert digest(path) == before
    same = collect(*args[:5], "4", *args[6:], "--resume")  # without --seed: the stored one
    assert same.exit_code == 0, same.output
    with Dataset(path) as ds:
        assert sorted(ds.seeds()) == [int(s) for s in training_seeds(3, 4)]


def test_foreign_dataset_is_refused_unchanged(tmp_path):
    """A Minari-layout dataset that cftool collect did not write (no 'cftool' block) is neither
    overwritten nor resumed."""
    from cftool.data import DatasetWriter

    path = data_path(tmp_path, "cftool/foreign-v0")
    obs_space, act_space = make_spaces(SPEC)
    with DatasetWriter.create(
        path,
        dataset_id="cftool/foreign-v0",
        observation_space=obs_space,
        action_space=act_space,
        algorithm_name="other",
    ) as w:
        w.append(
            np.zeros((3, SPEC.obs_dim), np.float32),
            np.zeros((2, SPEC.n_screws), np.float32),
            np.zeros(2),
            np.array([False, True]),
            np.zeros(2, bool),
            seed=1,
        )
    before = digest(path)
    args = [
        "--filter",
        "6p2z",
        "--policy",
        "zero",
        "--episodes",
        "3",
        "--dataset-id",
        "cftool/foreign-v0",
        "--root",
        str(tmp_path),
    ]
    exists = collect(*args)
    assert exists.exit_code == 1 and "already exists" in exists.stderr, exists.output
    assert "Traceback" not in exists.output
    resumed = collect(*args, "--resume")
    assert resumed.exit_code == 1 and "Traceback" not in resumed.output, resumed.output
    lines = resumed.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error:") and "not written by cftool collect" in lines[0]
    assert digest(path) == before


def test_resume_equals_an_uninterrupted_run(tmp_path):
    """A deterministic policy: 4 episodes, then --resume to 10, store the same episodes as 10 at once."""
    base = ["--filter", "6p2z", "--policy", "zero", "--root", str(tmp_path), "--num-envs", "3"]
    assert collect(*base, "--episodes", "10", "--dataset-id", "cftool/whole-v0").exit_code == 0
    assert collect(*base, "--episodes", "4", "--dataset-id", "cftool/parts-v0").exit_code == 0
    resumed = collect(
        "--episodes", "10", "--dataset-id", "cftool/parts-v0", "--root", str(tmp_path), "--resume", "--num-envs", "7"
    )
    assert resumed.exit_code == 0, resumed.output
    assert "Wrote 6 episodes" in resumed.stdout
    again = collect("--episodes", "10", "--dataset-id", "cftool/parts-v0", "--root", str(tmp_path), "--resume")
    assert again.exit_code == 0 and "nothing to collect" in again.stdout
    with open_dataset("cftool/whole-v0", tmp_path) as whole, open_dataset("cftool/parts-v0", tmp_path) as parts:
        by_seed = {ep.seed: ep for ep in whole}
        assert sorted(by_seed) == [int(s) for s in training_seeds(0, 10)]
        assert sorted(ep.seed for ep in parts) == sorted(by_seed)
        for ep in parts:
            ref = by_seed[ep.seed]
            np.testing.assert_array_equal(ep.observations, ref.observations)
            np.testing.assert_array_equal(ep.rewards, ref.rewards)
        assert [s["episodes_before"] for s in parts.cftool["sessions"]] == [0, 4, 10]


def _wait_for(predicate, timeout: float, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"collect exited early ({proc.returncode}): {proc.stderr.read().decode()[-2000:]}")
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        time.sleep(0.05)


def test_sigkill_mid_run_then_resume(tmp_path):
    dataset_id = "cftool/killed-v0"
    path = data_path(tmp_path, dataset_id)
    args = [
        "collect",
        "--filter",
        "6p2z",
        "--policy",
        "random",
        "--episodes",
        "400",
        "--dataset-id",
        dataset_id,
        "--root",
        str(tmp_path),
    ]
    proc = subprocess.Popen([*CFTOOL, *args, "--num-envs", "8"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        _wait_for(lambda: listed(path) >= 12, timeout=240, proc=proc)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    with Dataset(path) as ds:
        n = len(ds)
        assert n >= 12
        check_complete(ds, SPEC.episode.horizon)
        seeds = ds.seeds()
        assert len(set(seeds)) == n and set(seeds) <= set(int(s) for s in training_seeds(0, 400))
    resumed = runner.invoke(app, [*args, "--num-envs", "256", "--resume"])
    assert resumed.exit_code == 0, resumed.output
    with Dataset(path) as ds:
        assert len(ds) == 400 and ds.total_steps == sum(len(ep) for ep in ds)
        assert sorted(ds.seeds()) == [int(s) for s in training_seeds(0, 400)]
        check_complete(ds, SPEC.episode.horizon)


def test_full_disk_stops_with_one_line_and_resumes(tmp_path):
    """A file-size limit makes the disk refuse data mid-run (EFBIG, handled like ENOSPC)."""
    dataset_id = "cftool/full-v0"
    path = data_path(tmp_path, dataset_id)
    args = [
        "collect",
        "--filter",
        "6p2z",
        "--policy",
        "random",
        "--episodes",
        "30",
        "--num-envs",
        "4",
        "--dataset-id",
        dataset_id,
        "--root",
        str(tmp_path),
    ]

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (1_500_000, 1_500_000))

    full = subprocess.run([*CFTOOL, *args], capture_output=True, text=True, timeout=300, preexec_fn=limit)
    assert full.returncode == 1, full.stderr
    errors = [line for line in full.stderr.splitlines() if line.startswith("Error:")]
    assert len(errors) == 1 and "File too large" in errors[0] and "--resume" in errors[0], full.stderr
    assert "Traceback" not in full.stderr
    with Dataset(path) as ds:
        kept = len(ds)
        assert 1 <= kept < 30
        check_complete(ds, SPEC.episode.horizon)
    resumed = runner.invoke(app, [*args, "--resume"])
    assert resumed.exit_code == 0, resumed.output
    with Dataset(path) as ds:
        assert len(ds) == 30 and sorted(ds.seeds()) == [int(s) for s in training_seeds(0, 30)]


def test_collect_library_progress(tmp_path):
    from cftool.collect import collect as run_collect

    states = []
    result = run_collect(
        SPEC,
        "zero",
        5,
        "cftool/lib-v0",
        root=tmp_path,
        num_envs=2,
        seed=3,
        progress=lambda s: states.append((s.done, s.total, s.steps)),
    )
    assert result.new_episodes == 5 and result.total_episodes == 5 and result.new_steps == result.total_steps
    assert [s[0] for s in states] == [0, 1, 2, 3, 4, 5] and states[-1][1] == 5 and states[-1][2] == result.new_steps
    with open_dataset("cftool/lib-v0", tmp_path) as ds:
        assert sorted(ds.seeds()) == [int(s) for s in training_seeds(3, 5)] and ds.cftool["seed"] == 3


def test_no_space_left_and_ctrl_c_are_one_line(tmp_path, monkeypatch):
    import errno

    import cftool.evaluation
    from cftool.data import journal

    base = ["--filter", "6p2z", "--policy", "random", "--episodes", "20", "--num-envs", "2", "--root", str(tmp_path)]
    original = journal.JournaledFile.write

    def write(self, data):
        if self._pos + len(data) > 1_200_000:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return original(self, data)

    monkeypatch.setattr(journal.JournaledFile, "write", write)
    full = collect(*base, "--dataset-id", "cftool/nospace-v0")
    monkeypatch.setattr(journal.JournaledFile, "write", original)
    assert full.exit_code == 1
    assert full.stderr.strip().splitlines()[-1].startswith("Error: cannot write dataset cftool/nospace-v0")
    assert "No space left on device" in full.stderr and "--resume" in full.stderr
    with Dataset(data_path(tmp_path, "cftool/nospace-v0")) as ds:
        assert 1 <= len(ds) < 20
        check_complete(ds, SPEC.episode.horizon)

    real = cftool.evaluation.run_episodes

    def interrupted(*args, on_episode=None, **kwargs):
        count = [0]

        def stop_after_three(record):
            on_episode(record)
            count[0] += 1
            if count[0] == 3:
                raise KeyboardInterrupt

        return real(*args, on_episode=stop_after_three, **kwargs)

    monkeypatch.setattr(cftool.evaluation, "run_episodes", interrupted)
    stopped = collect(*base, "--dataset-id", "cftool/ctrl-c-v0")
    assert stopped.exit_code == 130 and "interrupted" in stopped.stderr and "--resume" in stopped.stderr
    monkeypatch.setattr(cftool.evaluation, "run_episodes", real)
    with Dataset(data_path(tmp_path, "cftool/ctrl-c-v0")) as ds:
        assert 1 <= len(ds) <= 3
    resumed = collect("--episodes", "20", "--dataset-id", "cftool/ctrl-c-v0", "--root", str(tmp_path), "--resume")
    assert resumed.exit_code == 0, resumed.output
    assert len(Dataset(data_path(tmp_path, "cftool/ctrl-c-v0"))) == 20


def _overwrite_a_chunk(h5: Path) -> None:
    """Scribble over the middle of episode_2's compressed observations (as a bad sector or a copy gone wrong)."""
    import h5py

    with h5py.File(h5, "r") as f:
        info = f["episode_2/observations"].id.get_chunk_info(0)
    with open(h5, "r+b") as fh:
        fh.seek(info.byte_offset + info.size // 2)
        fh.write(b"\xa5" * 64)


def _replace_a_dataset(h5: Path) -> None:
    """Give episode_2 a ``rewards`` array one step short (h5py: delete the dataset, write another)."""
    import h5py

    with h5py.File(h5, "r+") as f:
        rewards = f["episode_2/rewards"][()]
        del f["episode_2/rewards"]
        f["episode_2"].create_dataset("rewards", data=rewards[:-1])


@pytest.mark.parametrize(
    "damage, reason",
    [(_overwrite_a_chunk, "episode_2 unreadable"), (_replace_a_dataset, "episode_2 is incomplete")],
    ids=["overwritten-chunk", "replaced-dataset"],
)
def test_resume_refuses_a_dataset_with_a_damaged_middle(tmp_path, damage, reason):
    """It appended after the damage, and reading the dataset later failed at that episode."""
    base = ["--filter", "6p2z", "--policy", "zero", "--num-envs", "3", "--dataset-id", "cftool/mid-v0"]
    base += ["--root", str(tmp_path)]
    assert collect(*base, "--episodes", "5").exit_code == 0
    path = data_path(tmp_path, "cftool/mid-v0")
    damage(path / "main_data.hdf5")
    with pytest.raises(Exception, match=reason):  # the reader finds it at that episode ...
        with Dataset(path) as ds:
            list(ds)
    before = digest(path)
    resumed = collect(*base, "--episodes", "8", "--resume")  # ... and resume finds it before appending
    assert resumed.exit_code == 1, resumed.output
    lines = resumed.stderr.strip().splitlines()
    assert len(lines) == 1 and reason in lines[0] and "nothing was appended" in lines[0], resumed.stderr
    assert "Wrote" not in resumed.output and "Traceback" not in resumed.output
    assert digest(path) == before and listed(path) == 5  # nothing appended, nothing lost
