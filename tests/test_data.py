"""``cftool.data``: the Minari-layout writer and reader, crash recovery, Dreamer sequences, SB3 buffers."""

from __future__ import annotations

import errno
import hashlib
import json
import os
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest

from cftool.data import (
    Dataset,
    DatasetError,
    DatasetExistsError,
    DatasetIdError,
    DatasetWriter,
    SequenceReplay,
    data_dir,
    default_root,
    deserialize_space,
    fill_replay_buffer,
    make_replay_buffer,
    open_dataset,
    parse_dataset_id,
    sample_sequences,
    serialize_space,
)
from cftool.data import journal as journal_module
from cftool.data.journal import journal_path

OBS_DIM, ACT_DIM, N_MASKS = 24, 5, 3
OBS_SPACE = gym.spaces.Box(-1.0, 1.0, (OBS_DIM,), dtype=np.float32)
ACT_SPACE = gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), dtype=np.float32)


def make_episode(index: int, steps: int, terminated: bool, obs_dim: int = OBS_DIM) -> dict:
    """An episode whose values identify it: obs[t] = index·1000 + t, actions[t] = index + t/1000."""
    t = np.arange(steps + 1, dtype=np.float32)
    obs = (index * 1000 + t)[:, None] * np.ones(obs_dim, np.float32)
    actions = (index + np.arange(steps, dtype=np.float32) / 1000)[:, None] * np.ones(ACT_DIM, np.float32)
    rewards = -(index + np.arange(steps) / 100.0)
    terminations = np.zeros(steps, bool)
    truncations = np.zeros(steps, bool)
    (terminations if terminated else truncations)[-1] = True
    return {
        "observations": obs,
        "actions": actions,
        "rewards": rewards,
        "terminations": terminations,
        "truncations": truncations,
        "infos": {"success": terminations.copy(), "violation_db": np.full((steps, N_MASKS), float(index))},
    }


def create(path: Path, **kw) -> DatasetWriter:
    return DatasetWriter.create(
        path,
        dataset_id="test/unit-v0",
        observation_space=OBS_SPACE,
        action_space=ACT_SPACE,
        algorithm_name="unit",
        **kw,
    )


def write_dataset(path: Path, lengths=(3, 1, 7, 12), **kw) -> list[dict]:
    episodes = [make_episode(i, n, terminated=i % 2 == 0) for i, n in enumerate(lengths)]
    with create(path, **kw) as writer:
        for i, ep in enumerate(episodes):
            writer.append(**ep, seed=100 + i, attrs={"policy": "unit"})
    return episodes


def digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


# --- ids, paths, spaces ----------------------------------------------------------------------------
def test_dataset_ids():
    assert parse_dataset_id("cftool/6p2z-random-v0") == ("cftool", "6p2z-random", 0)
    assert parse_dataset_id("plain-v12") == (None, "plain", 12)
    assert parse_dataset_id("a/b/name-v3") == ("a/b", "name", 3)
    for bad in ("cftool/name", "name-vx", "/name-v0", "cftool//name-v0", "../x-v0", "a b-v0", ""):
        with pytest.raises(DatasetIdError):
            parse_dataset_id(bad)


def test_default_root_follows_minari(monkeypatch, tmp_path):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    assert default_root() == tmp_path
    assert data_dir("cftool/x-v0") == tmp_path / "cftool" / "x-v0" / "data"
    monkeypatch.delenv("MINARI_DATASETS_PATH")
    assert default_root() == Path.home() / ".minari" / "datasets"


def test_space_serialisation_matches_minari():
    from minari import serialization  # a hard dependency: missing, the suite fails here

    space = gym.spaces.Box(-1.0, 1.0, (808,), dtype=np.float32)
    assert serialize_space(space) == serialization.serialize_space(space)
    back = deserialize_space(serialize_space(space))
    assert back == space and back.dtype == np.float32


# --- round trip --------------------------------------------------------------------------------------
@pytest.mark.parametrize("options", [{}, {"threaded": False}, {"compression_level": None}])
def test_round_trip(tmp_path, options):
    path = tmp_path / "data"
    episodes = write_dataset(path, **options)
    with Dataset(path) as ds:
        assert len(ds) == 4 and ds.total_steps == 23
        assert ds.observation_space == OBS_SPACE and ds.action_space == ACT_SPACE
        assert ds.seeds() == [100, 101, 102, 103]
        for i, (ep, stored) in enumerate(zip(episodes, ds)):
            assert stored.id == i and stored.seed == 100 + i and len(stored) == len(ep["rewards"])
            for key in ("observations", "actions", "rewards", "terminations", "truncations"):
                np.testing.assert_array_equal(getattr(stored, key), ep[key])
            assert stored.observations.dtype == np.float32 and stored.actions.dtype == np.float32
            assert stored.rewards.dtype == np.float64 and stored.terminations.dtype == bool
            np.testing.assert_array_equal(stored.infos["violation_db"], ep["infos"]["violation_db"])
            assert stored.attrs["policy"] == "unit" and stored.attrs["total_steps"] == len(ep["rewards"])
            assert stored.success == (i % 2 == 0)
        assert ds[-1].id == 3
    metadata = json.loads((path / "metadata.json").read_text())
    assert (
        metadata["total_episodes"] == 4 and metadata["total_steps"] == 23 and metadata["dataset_id"] == "test/unit-v0"
    )
    assert metadata["algorithm_name"] == "unit" and metadata["data_format"] == "hdf5"
    assert not journal_path(path / "main_data.hdf5").exists()  # a clean close leaves no journal


@pytest.mark.parametrize("level", [0, 1, 2, 3])
def test_every_compression_level_compresses_and_reads_back(tmp_path, level):
    # smooth, low-entropy observations: whatever the level, the chunks must come out smaller
    obs = np.repeat(np.linspace(-1, 1, 6, dtype=np.float32)[:, None], OBS_SPACE.shape[0], axis=1)
    ep = make_episode(0, 5, True)
    path = tmp_path / "data"
    with DatasetWriter.create(
        path, dataset_id="t/lvl-v0", observation_space=OBS_SPACE, action_space=ACT_SPACE, compression_level=level
    ) as w:
        w.append(obs, ep["actions"], ep["rewards"], ep["terminations"], ep["truncations"], seed=1)
    with h5py.File(path / "main_data.hdf5", "r") as f:
        dset = f["episode_0/observations"]
        assert dset.compression == "gzip" and dset.shuffle
        np.testing.assert_array_equal(dset[()], obs)  # HDF5's own deflate filter decodes the chunks
        if level > 0:
            assert dset.id.get_storage_size() < dset.dtype.itemsize * np.prod(dset.chunks)


def test_unknown_compression_level_is_refused(tmp_path):
    with pytest.raises(ValueError, match="compression_level"):
        DatasetWriter.create(
            tmp_path / "data",
            dataset_id="t/lvl-v0",
            observation_space=OBS_SPACE,
            action_space=ACT_SPACE,
            compression_level=9,
        )
    assert not (tmp_path / "data").exists()  # refused before anything was written


def test_large_episode_spans_several_compressed_chunks(tmp_path):
    obs_dim = 4096  # 16 KiB rows: 64 rows per 1 MiB chunk, so 150 steps make 3 chunks (the last one partial)
    space = gym.spaces.Box(-1.0, 1.0, (obs_dim,), dtype=np.float32)
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (151, obs_dim)).astype(np.float32)
    path = tmp_path / "data"
    with DatasetWriter.create(path, dataset_id="t/big-v0", observation_space=space, action_space=ACT_SPACE) as writer:
        ep = make_episode(0, 150, True)
        writer.append(obs, ep["actions"], ep["rewards"], ep["terminations"], ep["truncations"], seed=1)
    with h5py.File(path / "main_data.hdf5", "r") as f:
        dset = f["episode_0/observations"]
        assert (
            dset.compression == "gzip"
            and dset.shuffle
            and dset.chunks == (64, obs_dim)
            and dset.maxshape == (None, obs_dim)
        )
        np.testing.assert_array_equal(dset[()], obs)
        assert f["episode_0/terminations"].compression == "gzip"


def test_append_rejects_inconsistent_shapes(tmp_path):
    with create(tmp_path / "data") as writer:
        ep = make_episode(0, 4, True)
        with pytest.raises(ValueError, match="actions"):
            writer.append(**{**ep, "actions": ep["actions"][:-1]})
        with pytest.raises(ValueError, match="observations"):
            writer.append(**{**ep, "observations": ep["observations"][:, :-1]})
        with pytest.raises(ValueError, match="infos/success"):
            writer.append(**{**ep, "infos": {"success": np.zeros(2, bool)}})
        writer.append(**ep)
    assert len(Dataset(tmp_path / "data")) == 1


def test_create_refuses_an_existing_dataset(tmp_path):
    path = tmp_path / "data"
    write_dataset(path)
    before = digest(path)
    with pytest.raises(DatasetExistsError):
        create(path)
    assert digest(path) == before


def test_open_dataset_by_id(tmp_path):
    write_dataset(data_dir("test/unit-v0", tmp_path))
    with open_dataset("test/unit-v0", root=tmp_path) as ds:
        assert ds.dataset_id == "test/unit-v0" and len(ds) == 4
    with pytest.raises(DatasetError, match="not found"):
        open_dataset("test/missing-v0", root=tmp_path)


# --- corrupt and foreign files ---------------------------------------------------------------------
@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda p: (p / "metadata.json").write_text("{not json"), "not valid JSON"),
        (lambda p: (p / "metadata.json").write_text(json.dumps({"hello": 1})), "not a Minari metadata file"),
        (
            lambda p: (p / "metadata.json").write_text(
                json.dumps({**json.loads((p / "metadata.json").read_text()), "data_format": "arrow"})
            ),
            "arrow",
        ),
        (lambda p: (p / "main_data.hdf5").write_bytes(b"this is not an HDF5 file" * 100), "not a readable HDF5 file"),
        (
            lambda p: (p / "metadata.json").write_text(
                json.dumps({**json.loads((p / "metadata.json").read_text()), "total_episodes": 9})
            ),
            "episode_4 is missing",
        ),
    ],
    ids=["bad-json", "foreign-json", "arrow", "not-hdf5", "missing-episode"],
)
def test_corrupt_or_foreign_dataset_is_refused_unchanged(tmp_path, damage, message):
    path = tmp_path / "data"
    write_dataset(path)
    damage(path)
    before = digest(path)
    with pytest.raises(DatasetError, match=message):
        Dataset(path)
    with pytest.raises(DatasetError, match=message):
        DatasetWriter.resume(path)
    assert digest(path) == before


# --- crash safety ------------------------------------------------------------------------------------
def _die_mid_write(path: Path) -> dict:
    """In a child process: resume ``path``, commit a third episode (returned), start a fourth, wreck the
    HDF5 file's superblock and root group through the journaled file, and die without closing."""
    third = make_episode(2, 4, True)
    pid = os.fork()
    if pid == 0:
        try:
            writer = DatasetWriter.resume(path, threaded=False)
            writer.append(**third, seed=102)
            group = writer._file.create_group("episode_3")
            group.create_dataset("observations", data=np.ones((50, OBS_DIM), np.float32))
            writer._file.flush()
            writer._journal.seek(0)
            writer._journal.write(b"\xff" * 4096)  # over the superblock and the root group
            writer._journal.truncate(5000)
        finally:
            os._exit(0)
    os.waitpid(pid, 0)
    return third


def test_interrupted_write_is_undone(tmp_path):
    """HDF5 structures clobbered mid-write (as by a kill during a flush) come back as they were committed."""
    path = tmp_path / "data"
    episodes = write_dataset(path, lengths=(5, 6))
    _die_mid_write(path)
    with pytest.raises(Exception):
        with h5py.File(path / "main_data.hdf5", "r") as f:
            f["episode_0/observations"][()]
    with Dataset(path) as ds:
        assert ds.recovered and len(ds) == 3 and ds.seeds() == [100, 101, 102]
        np.testing.assert_array_equal(ds[1].observations, episodes[1]["observations"])
        assert len(ds[2]) == 4
    assert not journal_path(path / "main_data.hdf5").exists()
    with h5py.File(path / "main_data.hdf5", "r") as f:
        assert sorted(f.keys()) == ["episode_0", "episode_1", "episode_2"]


def test_minari_reads_a_journal_recovered_dataset(tmp_path, monkeypatch):
    """After cftool's reader has undone a killed writer's unfinished episode, Minari itself loads the
    dataset: the committed episodes, with the values that were written (not only their shapes)."""
    import minari

    dataset_id = "test/unit-v0"
    path = data_dir(dataset_id, tmp_path)
    episodes = write_dataset(path, lengths=(5, 6))
    episodes.append(_die_mid_write(path))
    with Dataset(path) as ds:
        assert ds.recovered and len(ds) == 3
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    dataset = minari.load_dataset(dataset_id)
    assert dataset.total_episodes == 3 and dataset.total_steps == 5 + 6 + 4
    assert dataset.observation_space == OBS_SPACE and dataset.action_space == ACT_SPACE
    stored = list(dataset.iterate_episodes())
    assert [ep.id for ep in stored] == [0, 1, 2]
    for ep, written in zip(stored, episodes):
        for key in ("observations", "actions", "rewards", "terminations", "truncations"):
            np.testing.assert_array_equal(getattr(ep, key), written[key], err_msg=key)
        np.testing.assert_array_equal(ep.infos["violation_db"], written["infos"]["violation_db"])
        np.testing.assert_array_equal(ep.infos["success"], written["infos"]["success"])
    assert [m["seed"] for m in dataset.storage.get_episode_metadata(range(3))] == [100, 101, 102]


def test_stale_journal_is_dropped_without_undo(tmp_path):
    path = tmp_path / "data"
    write_dataset(path)
    # a journal of an earlier commit (2 episodes) next to metadata listing 4: the commit went through
    jpath = journal_path(path / "main_data.hdf5")
    jpath.write_bytes(
        journal_module._HEADER.pack(journal_module.MAGIC, 2, 10) + journal_module._RECORD.pack(0, 4) + b"junk"
    )
    with Dataset(path) as ds:
        assert not ds.recovered and len(ds) == 4
    assert not jpath.exists()


def test_resume_drops_leftover_groups_and_continues(tmp_path):
    path = tmp_path / "data"
    write_dataset(path, lengths=(3, 4))
    with h5py.File(path / "main_data.hdf5", "a") as f:  # a half-written episode outside the journal
        f.create_group("episode_2").create_dataset("observations", data=np.zeros((2, OBS_DIM), np.float32))
    with DatasetWriter.resume(path) as writer:
        assert writer.discarded == 1 and writer.total_episodes == 2 and writer.seeds == [100, 101]
        writer.append(**make_episode(7, 5, False), seed=107)
    with Dataset(path) as ds:
        assert len(ds) == 3 and ds.seeds() == [100, 101, 107]
        np.testing.assert_array_equal(ds[2].observations, make_episode(7, 5, False)["observations"])


def test_full_disk_keeps_listed_episodes(tmp_path, monkeypatch):
    path = tmp_path / "data"
    writer = create(path, threaded=False, commit_interval=0.0)  # list every episode at once
    writer.append(**make_episode(0, 5, True), seed=0)
    writer.append(**make_episode(1, 5, True), seed=1)
    original = journal_module.JournaledFile.write

    def full(self, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(journal_module.JournaledFile, "write", full)
    with pytest.raises(OSError) as info:
        writer.append(**make_episode(2, 5, True), seed=2)
    assert info.value.errno == errno.ENOSPC
    with pytest.raises(DatasetError, match="earlier write failed"):
        writer.append(**make_episode(3, 5, True), seed=3)
    writer.abort()
    monkeypatch.setattr(journal_module.JournaledFile, "write", original)
    with Dataset(path) as ds:
        assert len(ds) == 2 and ds.seeds() == [0, 1]
    with DatasetWriter.resume(path) as writer:
        writer.append(**make_episode(2, 5, True), seed=2)
    assert Dataset(path).seeds() == [0, 1, 2]


def test_failure_on_the_writer_thread_surfaces_later(tmp_path, monkeypatch):
    """With the writer thread, append only queues: a refused write is raised by the next flush (or
    append), then every append says the writer is broken; the listed episodes stay intact."""
    path = tmp_path / "data"
    writer = create(path, commit_interval=3600.0)  # appends return at once, episodes listed on flush
    writer.append(**make_episode(0, 5, True), seed=0)
    writer.append(**make_episode(1, 5, True), seed=1)
    writer.flush()
    assert writer.total_episodes == 2

    def full(self, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(journal_module.JournaledFile, "write", full)
    writer.append(**make_episode(2, 5, True), seed=2)  # queued: the write fails on the thread
    with pytest.raises(OSError) as info:
        writer.flush()
    assert info.value.errno == errno.ENOSPC
    with pytest.raises(DatasetError, match="earlier write failed"):
        writer.append(**make_episode(3, 5, True), seed=3)
    writer.abort()
    monkeypatch.undo()
    with Dataset(path) as ds:
        assert len(ds) == 2 and ds.seeds() == [0, 1]


def test_group_commit(tmp_path):
    """Episodes arriving faster than the commit interval are listed together, at the latest on flush."""
    path = tmp_path / "data"
    with create(path, commit_interval=3600.0) as writer:
        writer.append(**make_episode(0, 3, True), seed=0)  # after a quiet spell: listed at once
        assert writer.total_episodes == 1 and json.loads((path / "metadata.json").read_text())["total_episodes"] == 1
        for i in range(1, 5):
            writer.append(**make_episode(i, 3, True), seed=i)
        assert writer.total_episodes == 1  # written (or compressing), not listed yet
        writer.flush()
        assert writer.total_episodes == 5 and writer.seeds == [0, 1, 2, 3, 4]
        assert json.loads((path / "metadata.json").read_text())["total_episodes"] == 5


def test_reader_refuses_a_dataset_being_written(tmp_path):
    path = tmp_path / "data"
    with create(path) as writer:
        writer.append(**make_episode(0, 3, True))
        writer.flush()
        with pytest.raises(DatasetError, match="open for writing"):
            Dataset(path)
        with pytest.raises(DatasetError, match="open for writing"):
            DatasetWriter.resume(path)


# --- Dreamer sequences ---------------------------------------------------------------------------
def test_sequence_convention(tmp_path):
    path = tmp_path / "data"
    episodes = write_dataset(path, lengths=(3, 1, 7, 12))
    with Dataset(path) as ds:
        replay = SequenceReplay.from_dataset(ds)
    assert replay.rows == 23 + 4 and replay.episodes == 4
    batch = replay.sample(64, 6, rng=0)
    assert batch["obs"].shape == (64, 6, OBS_DIM) and batch["obs"].dtype == np.float32
    assert batch["action"].shape == (64, 6, ACT_DIM) and batch["action"].dtype == np.float32
    for key in ("reward", "is_first", "is_last", "is_terminal"):
        assert batch[key].shape == (64, 6)
    assert batch["reward"].dtype == np.float32 and batch["is_first"].dtype == bool
    for b in range(64):
        for t in range(6):
            value = batch["obs"][b, t, 0]
            index, step = int(value // 1000), int(value % 1000)  # which episode and step this row is
            ep = episodes[index]
            steps = len(ep["rewards"])
            assert batch["is_first"][b, t] == (step == 0)
            assert batch["is_last"][b, t] == (step == steps)
            assert batch["is_terminal"][b, t] == (step == steps and bool(ep["terminations"][-1]))
            if step == 0:
                assert not batch["action"][b, t].any() and batch["reward"][b, t] == 0
            else:  # row t holds the action that led to o_t and the reward for it
                np.testing.assert_array_equal(batch["action"][b, t], ep["actions"][step - 1])
                assert batch["reward"][b, t] == np.float32(ep["rewards"][step - 1])
            if t > 0 and not batch["is_first"][b, t]:
                assert batch["obs"][b, t, 0] == batch["obs"][b, t - 1, 0] + 1  # consecutive rows of one episode
    assert batch["is_first"][:, 1:].any()  # windows may run into the next episode


def test_sequences_within_episodes(tmp_path):
    path = tmp_path / "data"
    write_dataset(path, lengths=(3, 1, 7, 12))
    with Dataset(path) as ds:
        batch = sample_sequences(ds, 32, 8, seed=1, cross_episodes=False)
        assert not batch["is_first"][:, 1:].any()
        episode_of_row = batch["obs"][..., 0] // 1000
        assert (episode_of_row == episode_of_row[:, :1]).all() and set(np.unique(episode_of_row)) <= {2, 3}
        with pytest.raises(ValueError, match="no sequence of 14 rows"):
            sample_sequences(ds, 4, 14, cross_episodes=False)
        replay = SequenceReplay.from_dataset(ds)
    replay.add_episode(**{k: v for k, v in make_episode(9, 20, True).items() if k != "infos"})  # online growth
    assert replay.episodes == 5 and replay.rows == 27 + 21
    assert (replay.sample(16, 14, rng=2, cross_episodes=False)["obs"][..., 0] // 1000 == 9).all()


def test_played_episodes_are_the_stored_type_and_round_trip(tmp_path):
    """``run_episodes`` records the same :class:`Episode` the reader returns; ``append_episode``
    stores it with its infos, seed and the success/return summary, and reads back equal."""
    from cftool.agents.base import make_policy
    from cftool.data import Episode
    from cftool.envs.single import make_spaces
    from cftool.evaluation import evaluation_seeds, run_episodes
    from cftool.spec import resolve_spec

    spec = resolve_spec("6p2z")
    played: list[Episode] = []
    run_episodes(
        make_policy("random", spec), spec, evaluation_seeds(0, 3), num_envs=2, record=True, on_episode=played.append
    )
    assert all(type(ep) is Episode and ep.id is None for ep in played)
    obs_space, act_space = make_spaces(spec)
    path = tmp_path / "data"
    with DatasetWriter.create(
        path, dataset_id="test/played-v0", observation_space=obs_space, action_space=act_space, algorithm_name="unit"
    ) as writer:
        for ep in played:
            writer.append_episode(ep, {"policy": "random"})
    with Dataset(path) as ds:
        stored = list(ds)
    for i, (ep, back) in enumerate(zip(played, stored)):
        assert back.id == i and back.seed == ep.seed and back.success == ep.success and len(back) == len(ep)
        for name in ("observations", "actions", "rewards", "terminations", "truncations"):
            np.testing.assert_array_equal(getattr(back, name), getattr(ep, name))
        assert set(back.infos) == {"success", "violation_db"}
        np.testing.assert_array_equal(back.violation_db, ep.violation_db)
        np.testing.assert_array_equal(back.infos["success"], ep.infos["success"])
        assert back.attrs["policy"] == "random" and back.attrs["success"] == ep.success
        assert back.attrs["return"] == pytest.approx(float(ep.rewards.sum()))


def test_replay_streams_sample_windows_inside_one_stream_with_one_draw():
    """Online streams and stored episodes in one replay: a window never spans two streams, and a
    batch costs exactly one ``rng.integers(0, valid starts, B)`` draw (Dreamer's golden runs rely on it)."""
    replay = SequenceReplay(OBS_DIM, ACT_DIM, num_envs=2)
    replay.add_first(np.full((2, OBS_DIM), 7000.0) + np.c_[[0.0, 100.0]])  # stream 1: rows 7100, 7101, ...
    for t in range(5):  # stream 0 and 1: rows 7000.. of a running episode, none done
        replay.add_step(
            np.full((2, OBS_DIM), 7001.0 + t) + np.c_[[0.0, 100.0]],
            np.zeros((2, ACT_DIM)),
            np.zeros(2),
            np.zeros(2, bool),
            np.zeros(2, bool),
        )
    for index, steps in ((2, 4), (3, 9)):
        replay.add_episode(**{k: v for k, v in make_episode(index, steps, True).items() if k != "infos"})
    assert replay.sizes() == [6, 6, 5 + 10] and replay.episodes == 4 and replay.rows == 27
    rng = np.random.default_rng(5)
    batch = replay.sample(200, 6, rng)
    reference = np.random.default_rng(5)
    reference.integers(0, 1 + 1 + 10, size=200)
    assert rng.bit_generator.state == reference.bit_generator.state
    first = batch["obs"][:, 0, 0]
    assert set(np.unique(first // 1000)) == {2, 3, 7}
    steps = np.diff(batch["obs"][..., 0], axis=1)
    assert ((steps == 1) | batch["is_first"][:, 1:]).all()  # consecutive rows, or a new episode of the stream
    inside = replay.sample(50, 6, np.random.default_rng(1), cross_episodes=False)
    assert not inside["is_first"][:, 1:].any()
    with pytest.raises(ValueError, match="no sequence of 11 rows in one episode"):
        replay.sample(4, 11, 0, cross_episodes=False)


# --- stable-baselines3 ---------------------------------------------------------------------------
def _sequential_buffer(episodes, size, n_envs, handle_timeout_termination=True, optimize=False):
    """What SB3's own add() stores for the same steps (the reference)."""
    from stable_baselines3.common.buffers import ReplayBuffer

    buffer = ReplayBuffer(
        size,
        OBS_SPACE,
        ACT_SPACE,
        device="cpu",
        n_envs=n_envs,
        handle_timeout_termination=handle_timeout_termination,
        optimize_memory_usage=optimize,
    )
    rows = []
    for ep in episodes:
        for t in range(len(ep["rewards"])):
            done = bool(ep["terminations"][t] or ep["truncations"][t])
            trunc = bool(ep["truncations"][t] and not ep["terminations"][t])
            rows.append(
                (ep["observations"][t], ep["observations"][t + 1], ep["actions"][t], ep["rewards"][t], done, trunc)
            )
    for start in range(0, len(rows) - len(rows) % n_envs, n_envs):
        chunk = rows[start : start + n_envs]
        buffer.add(
            np.stack([r[0] for r in chunk]),
            np.stack([r[1] for r in chunk]),
            np.stack([r[2] for r in chunk]),
            np.array([r[3] for r in chunk]),
            np.array([r[4] for r in chunk]),
            [{"TimeLimit.truncated": r[5]} for r in chunk],
        )
    return buffer


@pytest.mark.parametrize("size, n_envs", [(100, 1), (10, 1), (40, 2), (9, 3)])
def test_replay_buffer_fill_equals_sb3_add(tmp_path, size, n_envs):
    from stable_baselines3.common.buffers import ReplayBuffer

    path = tmp_path / "data"
    episodes = write_dataset(path, lengths=(3, 1, 7, 12))
    reference = _sequential_buffer(episodes, size, n_envs)
    buffer = ReplayBuffer(size, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=n_envs)
    with Dataset(path) as ds:
        added = fill_replay_buffer(buffer, ds)
    assert added == 23 - 23 % n_envs
    assert (buffer.pos, buffer.full) == (reference.pos, reference.full)
    for key in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
        np.testing.assert_array_equal(getattr(buffer, key), getattr(reference, key), err_msg=key)


def test_replay_buffer_timeouts(tmp_path):
    path = tmp_path / "data"
    write_dataset(path, lengths=(3, 4))  # episode 0 terminates, episode 1 is truncated
    with Dataset(path) as ds:
        buffer = make_replay_buffer(ds)
        assert buffer.size() == 7
        np.testing.assert_array_equal(buffer.dones[:7, 0], [0, 0, 1, 0, 0, 0, 1])
        np.testing.assert_array_equal(buffer.timeouts[:7, 0], [0, 0, 0, 0, 0, 0, 1])
        np.testing.assert_array_equal(buffer.next_observations[2, 0], ds[0].observations[3])
        # SB3 bootstraps through truncations, not through terminations: the done it samples (and multiplies
        # the next state's value by 1 − done) is 1 for episode 0's terminal step, 0 for episode 1's truncated
        # step and for every other step. Observations identify the step: obs = episode·1000 + t.
        expected_done = {2.0: 1.0, 1003.0: 0.0}  # the last steps of episodes 0 and 1

        def sampled_dones(buf) -> dict[float, set[float]]:
            np.random.seed(0)  # SB3 samples with numpy's global generator
            samples = buf.sample(256)
            assert samples.observations.shape == (256, OBS_DIM) and samples.dones.shape == (256, 1)
            out: dict[float, set[float]] = {}
            for obs, done in zip(samples.observations[:, 0].numpy(), samples.dones[:, 0].numpy()):
                out.setdefault(float(obs), set()).add(float(done))
            return out

        seen = sampled_dones(buffer)
        assert set(seen) == {0.0, 1.0, 2.0, 1000.0, 1001.0, 1002.0, 1003.0}  # all 7 stored steps were drawn
        assert seen == {obs: {expected_done.get(obs, 0.0)} for obs in seen}
        # Without timeout handling the truncation is taken for a termination: no bootstrap there either.
        plain = make_replay_buffer(ds, handle_timeout_termination=False)
        np.testing.assert_array_equal(plain.timeouts[:7, 0], 0)
        seen = sampled_dones(plain)
        assert seen[2.0] == seen[1003.0] == {1.0} and all(seen[o] == {0.0} for o in (0.0, 1.0, 1000.0, 1001.0, 1002.0))


def test_replay_buffer_optimize_memory_usage(tmp_path):
    from stable_baselines3.common.buffers import ReplayBuffer

    path = tmp_path / "data"
    episodes = write_dataset(path)
    reference = _sequential_buffer(episodes, 50, 1, handle_timeout_termination=False, optimize=True)
    buffer = ReplayBuffer(
        50, OBS_SPACE, ACT_SPACE, device="cpu", optimize_memory_usage=True, handle_timeout_termination=False
    )
    with Dataset(path) as ds:
        fill_replay_buffer(buffer, ds)
    np.testing.assert_array_equal(buffer.observations, reference.observations)
    assert buffer.pos == reference.pos
