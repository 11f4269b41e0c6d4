import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from envs import make_scene
from torchrl_pcjepa import make_env
from torchrl_pcjepa.data.collect import collect
from torchrl_pcjepa.data.dataset import DatasetError, open_dataset, ranges_to_cloud
from torchrl_pcjepa.data.resense import replay_mismatch, resense
from torchrl_pcjepa.data.windows import TrainingWindows, WindowSampler, split_episodes


@pytest.fixture(scope="module")
def tworoom_ds(tmp_path_factory):
    return collect("tworoom", 6, tmp_path_factory.mktemp("d") / "tworoom", seed=0, workers=2,
                   progress=False)


@pytest.mark.heavy
def test_collected_rows_reproduce_the_env(tworoom_ds):
    ds = tworoom_ds
    assert len(ds) == sum(n for _, n, _ in ds.meta.episodes)
    env = make_env("tworoom")
    dirs = ds.directions()
    for row in (0, 5, len(ds) - 1):
        state = ds.frames["state"][row].numpy()
        cloud = ranges_to_cloud(ds.frames["ranges"][row], dirs)
        assert torch.equal(cloud, env.cloud_of(state))  # lossless: bit for bit
        np.testing.assert_array_equal(ds.frames["target"][row].numpy(), env.target_of(state))
    first, last = ds.frames["is_first"], ds.frames["is_last"]
    assert first.sum() == last.sum() == len(ds.meta.episodes)
    assert (ds.frames["action"][last] == 0).all()
    assert replay_mismatch(ds) == 0.0


def test_action_statistics_and_replay_buffer(tworoom_ds):
    acts = tworoom_ds.frames["action"][~tworoom_ds.frames["is_last"]].double()
    np.testing.assert_allclose(tworoom_ds.meta.action_mean, acts.mean(0), rtol=1e-6)
    rb = tworoom_ds.replay_buffer(batch_size=16)
    assert rb.sample()["ranges"].shape == (16, 10000)


def test_windows_stay_in_one_episode_at_frameskip_5(tworoom_ds):
    w = TrainingWindows(tworoom_ds, steps=4, split="train", batch_size=32, val_fraction=0.2, seed=1)
    batch = w.sample()
    assert batch["point_cloud"].shape == (32, 4, 10000, 3) and batch["action"].shape == (32, 4, 10)
    assert (batch["episode"] == batch["episode"][:, :1]).all()
    val = TrainingWindows(tworoom_ds, steps=4, split="val", batch_size=8, val_fraction=0.2, seed=1)
    assert set(batch["episode"].unique().tolist()).isdisjoint(val.sample()["episode"].unique().tolist())
    # frames 5 steps apart, and the action block is the 5 raw actions after each frame, z-scored
    starts = w.sampler.window_starts(1)
    rows = starts[:, None] + 5 * torch.arange(4)
    raw = torch.stack([tworoom_ds.frames["action"][r:r + 5].reshape(-1) for r in rows[0]])
    blocks = w._blocks(rows)[0]
    assert torch.equal(blocks, raw)
    assert (tworoom_ds.frames["step"][rows[0]].diff() == 5).all()


def test_clips_hold_consecutive_windows_of_one_episode(tworoom_ds):
    w = TrainingWindows(tworoom_ds, steps=4, split="train", batch_size=8, val_fraction=0.2, seed=1,
                        windows_per_clip=4)
    batch = w.sample()
    # 8 windows as 2 clips of 7 model steps, each one episode's frames 5 raw steps apart
    assert batch["point_cloud"].shape == (2, 7, 10000, 3) and batch["action"].shape == (2, 7, 10)
    assert (batch["episode"] == batch["episode"][:, :1]).all()
    assert (batch["state"].diff(dim=1).abs().sum(-1) > 0).any()
    with pytest.raises(ValueError, match="multiple of windows_per_clip"):
        TrainingWindows(tworoom_ds, steps=4, batch_size=6, windows_per_clip=4)


def test_split_is_episode_disjoint_and_seeded():
    a, b = split_episodes(50, 0.1, seed=0)
    assert len(b) == 5 and set(a.tolist()).isdisjoint(b.tolist()) and len(a) + len(b) == 50
    assert torch.equal(split_episodes(50, 0.1, seed=0)[1], b)
    assert not torch.equal(split_episodes(50, 0.1, seed=1)[1], b)


def test_episodes_shorter_than_a_window_are_refused():
    bounds = torch.tensor([[0, 10], [10, 12]])
    with pytest.raises(DatasetError, match="long enough"):
        WindowSampler(bounds, torch.tensor([0, 1]), steps=4)


def _run_collect(out, episodes):
    return subprocess.Popen([sys.executable, "-m", "torchrl_pcjepa.cli", "collect", "reacher",
                             "--episodes", str(episodes), "--out", str(out), "--max-steps", "30",
                             "--workers", "1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _children(pid: int) -> list[int]:
    """The live child processes of ``pid`` (Linux /proc), zombies excepted."""
    kids = [int(c) for t in Path(f"/proc/{pid}/task").iterdir()
            for c in (t / "children").read_text().split()]
    return [k for k in kids if Path(f"/proc/{k}/stat").read_text().split()[2] != "Z"]


@pytest.mark.heavy
def test_a_killed_collection_resumes_with_no_episode_lost_or_duplicated(tmp_path):
    out = tmp_path / "killed"
    proc = _run_collect(out, 12)
    deadline = time.time() + 120
    while time.time() < deadline:
        meta = out / "meta.json"
        if meta.exists() and len(json.loads(meta.read_text())["episodes"]) >= 3:
            break
        time.sleep(0.05)
    workers = _children(proc.pid)
    assert workers
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 10
    while any(Path(f"/proc/{w}").exists() for w in workers) and time.time() < deadline:
        time.sleep(0.05)
    assert not [w for w in workers if Path(f"/proc/{w}").exists()], "workers outlived the killed collect"
    done = len(json.loads((out / "meta.json").read_text())["episodes"])
    assert 3 <= done < 12
    with pytest.raises(DatasetError, match="unfinished"):
        open_dataset(out)
    assert _run_collect(out, 12).wait() == 0
    whole = collect("reacher", 12, tmp_path / "whole", workers=1, max_steps=30, progress=False)
    resumed = open_dataset(out)
    assert resumed.meta.episodes == whole.meta.episodes
    assert (resumed.frames == whole.frames).all()
    assert resumed.frames["episode"].unique().tolist() == list(range(12))


@pytest.mark.heavy
def test_policy_arguments_reach_the_workers_and_fix_the_dataset(tmp_path):
    """collect's policy arguments change the episodes, are recorded, and a resume with others is refused."""
    plain = collect("pusht", 2, tmp_path / "plain", seed=0, workers=1, max_steps=20, progress=False)
    noisy = collect("pusht", 2, tmp_path / "noisy", seed=0, workers=2, max_steps=20, progress=False,
                    policy_kwargs={"noise": 0.5})
    assert noisy.meta.extra["policy"] == {"noise": 0.5} and plain.meta.extra["policy"] == {}
    d_plain = plain.frames["action"][~plain.frames["is_last"]].std()
    d_noisy = noisy.frames["action"][~noisy.frames["is_last"]].std()
    assert d_noisy > d_plain + 0.1
    with pytest.raises(DatasetError, match="different dataset.*origin"):
        collect("pusht", 2, tmp_path / "noisy", seed=0, workers=1, max_steps=20, progress=False,
                policy_kwargs={"noise": 0.3})
    with pytest.raises(ValueError, match="takes no argument 'nois'"):
        collect("pusht", 2, tmp_path / "bad", seed=0, max_steps=20, progress=False, policy_kwargs={"nois": 1})
    assert not (tmp_path / "bad").exists()


def test_bad_folders_are_named(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        open_dataset(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no meta.json"):
        open_dataset(tmp_path / "empty")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "meta.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(DatasetError, match="foreign"):
        open_dataset(foreign)
    (foreign / "meta.json").write_text('{"format": "torchrl-pcj')
    with pytest.raises(DatasetError, match="truncated"):
        open_dataset(foreign)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match="not empty"):
        collect("tworoom", 1, tmp_path / "other", progress=False)


def test_truncated_frames_are_named(tworoom_ds, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(tworoom_ds.folder, copy)
    victim = copy / "frames" / "ranges.memmap"
    with open(victim, "r+b") as f:
        f.truncate(victim.stat().st_size // 2)
    with pytest.raises(DatasetError, match="truncated"):
        open_dataset(copy)


def test_dataset_of_another_scene_is_refused(tworoom_ds, tmp_path):
    with pytest.raises(DatasetError, match="recorded on scene 'tworoom', not 'reacher'"):
        resense(tworoom_ds.folder, "reacher", tmp_path / "x", progress=False)


def _write_hdf5(path, name, rng, episodes=(7, 5)):
    scene = make_scene(name)
    cols = {k: [] for k in ("state", "goal", "action")}
    for n in episodes:
        start, goal = scene.sample_task(rng)
        scene.reset_to(start, goal)
        for _ in range(n):
            a = rng.uniform(-1, 1, scene.action_dim)
            cols["state"].append(scene.get_state())
            cols["goal"].append(goal)
            cols["action"].append(a)
            scene.step(a)
    state = np.array(cols["state"])
    with h5py.File(path, "w") as f:
        f["ep_len"] = np.array(episodes)
        f["ep_offset"] = np.cumsum([0, *episodes[:-1]])
        f["action"] = np.array(cols["action"], np.float32)
        f["pixels"] = np.zeros((len(state), 4, 4, 3), np.uint8)  # a source column to carry over
        if name == "tworoom":
            f["pos_agent"], f["pos_target"] = state, np.array(cols["goal"])
        elif name == "pusht":
            f["state"] = state
        else:
            nq = {"reacher": 2, "cube": 21}[name]
            f["qpos"], f["qvel"] = state[:, :nq], state[:, nq:]
    return state


@pytest.mark.heavy
@pytest.mark.parametrize("name", ["tworoom", "pusht", "reacher"])
def test_resense_an_hdf5_file_row_aligned(name, tmp_path, rng):
    state = _write_hdf5(tmp_path / "in.h5", name, rng)
    ds = resense(tmp_path / "in.h5", name, tmp_path / "out", workers=1, progress=False)
    assert len(ds) == len(state) and [n for _, n, _ in ds.meta.episodes] == [7, 5]
    np.testing.assert_array_equal(ds.frames["state"].numpy(), state)
    assert ds.frames["source", "pixels"].shape == (12, 4, 4, 3)
    env = make_env(name)
    for row in (0, 9):
        expected = env.sensor.cast(env.scene.pose(state[row])).dist.astype(np.float32)
        np.testing.assert_array_equal(ds.frames["ranges"][row].numpy(), expected)


@pytest.mark.heavy
def test_resense_our_own_dataset_reproduces_it(tworoom_ds, tmp_path):
    again = resense(tworoom_ds.folder, "tworoom", tmp_path / "again", progress=False)
    assert torch.equal(again.frames["ranges"], tworoom_ds.frames["ranges"])
    assert torch.equal(again.frames["action"], tworoom_ds.frames["action"])


def test_hdf5_missing_a_column_is_named(tmp_path):
    with h5py.File(tmp_path / "bad.h5", "w") as f:
        f["ep_len"], f["ep_offset"], f["action"] = [3], [0], np.zeros((3, 2))
    with pytest.raises(DatasetError, match=r"lacks the column\(s\) \['qpos', 'qvel'\]"):
        resense(tmp_path / "bad.h5", "reacher", tmp_path / "o", progress=False)


def _reacher_h5(path, lengths, offsets, rows=12, action_width=2, qvel_rows=None):
    with h5py.File(path, "w") as f:
        f["ep_len"], f["ep_offset"] = np.asarray(lengths, np.int64), np.asarray(offsets, np.int64)
        f["action"] = np.zeros((rows, action_width), np.float32)
        f["qpos"] = np.zeros((rows, 2))
        f["qvel"] = np.zeros((rows if qvel_rows is None else qvel_rows, 2))
    return path


@pytest.mark.parametrize("kwargs, message", [
    (dict(lengths=[6, 6], offsets=[0, 3]), "episode 1 starts at row 3, inside episode 0"),
    (dict(lengths=[6, 0], offsets=[0, 6]), "episode 1 has ep_len 0"),
    (dict(lengths=[6, -2], offsets=[0, 6]), "episode 1 has ep_len -2"),
    (dict(lengths=[6, 7], offsets=[0, 6]), "episode 1 spans rows 6..12, outside the file's 12 rows"),
    (dict(lengths=[6, 6], offsets=[0, 6], action_width=3), "actions have 3 values, scene 'reacher' takes 2"),
    (dict(lengths=[6, 6], offsets=[0, 6], qvel_rows=10), "column\\(s\\) {'qvel': 10} do not have the 12 rows"),
    (dict(lengths=[], offsets=[], rows=0), "holds no episodes"),
])
def test_bad_hdf5_episode_indexes_are_refused_before_anything_is_written(tmp_path, kwargs, message):
    src = _reacher_h5(tmp_path / "bad.h5", **kwargs)
    with pytest.raises(DatasetError, match=message):
        resense(src, "reacher", tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


@pytest.mark.heavy
def test_a_collection_killed_before_its_first_meta_leaves_nothing_to_refuse(tmp_path, monkeypatch):
    from torchrl_pcjepa.data import dataset

    real = dataset.Meta.write

    def killed(self, folder):
        raise KeyboardInterrupt

    monkeypatch.setattr(dataset.Meta, "write", killed)
    with pytest.raises(KeyboardInterrupt):
        collect("reacher", 1, tmp_path / "r", max_steps=10, progress=False)
    assert not (tmp_path / "r").exists()
    monkeypatch.setattr(dataset.Meta, "write", real)
    ds = collect("reacher", 1, tmp_path / "r", max_steps=10, progress=False)
    assert len(ds) == 11 and [p.name for p in tmp_path.iterdir()] == ["r"]


@pytest.mark.heavy
def test_a_large_collection_lays_out_its_files_without_holding_them_in_memory(tmp_path):
    # 150,000 planned rows of 100x100 scans are 6 GB of frames: laying them out must not build
    # them in memory first (a 2000-episode Push-T collection was killed for memory that way).
    script = (
        "import resource, sys; from torchrl_pcjepa import make_env;"
        "from torchrl_pcjepa.data.dataset import DatasetWriter;"
        "w = DatasetWriter.create(sys.argv[1], make_env('reacher'), 1, 150_000, origin='test');"
        "print(sum(w.meta.files.values()), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
    out = subprocess.run([sys.executable, "-c", script, str(tmp_path / "big")], check=True,
                         capture_output=True, text=True).stdout.split()
    frame_bytes, peak_kib = int(out[0]), int(out[1])
    assert frame_bytes > 150_000 * 100 * 100 * 4  # the ranges alone
    assert peak_kib < 1.5 * 2**20  # under 1.5 GiB
