"""Re-sensing HDF5 files written by stable-worldmodel 0.1.1's own ``World.collect``.

The files in tests/data were recorded by tests/data/record_swm.py (image columns dropped): Two-Room
(swm/TwoRoom-v1 with its noisy expert, and the legacy env), Push-T (its collection policy) and
Reacher (qpos_match), each with episodes cut by the step cap and one that reaches its goal.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from torchrl_pcjepa import make_env
from torchrl_pcjepa.data.dataset import DatasetError
from torchrl_pcjepa.data.resense import resense

DATA = Path(__file__).parent / "data"
# file, the file's columns that make our state, its goal column, each episode's recorded outcome
FILES = {
    "tworoom": ("swm_tworoom.h5", ("state",), "goal_state", [False, False, False, True]),
    "pusht": ("swm_pusht.h5", ("state",), "goal_state", [False, False, True]),
    "reacher": ("swm_reacher.h5", ("qpos", "qvel"), None, [False, False, True]),
}


def _columns(path) -> dict:
    with h5py.File(path, "r") as f:
        return {k: f[k][()] for k in f}


@pytest.fixture(scope="module", params=sorted(FILES))
def resensed(request, tmp_path_factory):
    name = request.param
    path = DATA / FILES[name][0]
    ds = resense(path, name, tmp_path_factory.mktemp(name) / "out", workers=1, progress=False)
    return name, _columns(path), ds


@pytest.mark.heavy
def test_rows_are_resensed_in_place(resensed):
    name, cols, ds = resensed
    _, state_keys, _, _ = FILES[name]
    state = np.concatenate([cols[k] for k in state_keys], 1).astype(np.float64)
    np.testing.assert_array_equal(ds.frames["state"].numpy(), state)
    np.testing.assert_array_equal(ds.frames["action"].numpy(), cols["action"].astype(np.float32))
    assert [(s, n) for s, n, _ in ds.meta.episodes] == list(zip(cols["ep_offset"].tolist(), cols["ep_len"].tolist()))
    np.testing.assert_array_equal(ds.frames["source", "step_idx"].numpy(), cols["step_idx"])
    env = make_env(name)
    for row in (0, len(ds) - 1):
        expected = env.sensor.cast(env.scene.pose(state[row])).dist.astype(np.float32)
        np.testing.assert_array_equal(ds.frames["ranges"][row].numpy(), expected)


def test_goals_are_carried_over(resensed):
    name, cols, ds = resensed
    goal_key = FILES[name][2]
    goal = ds.frames["goal_state"].numpy()
    if goal_key is None:  # Reacher's files record no goal state: unknown, not the origin
        assert np.isnan(goal).all()
    else:
        np.testing.assert_array_equal(goal, cols[goal_key].astype(np.float64))


def test_outcomes_are_carried_over(resensed):
    name, cols, ds = resensed
    assert [ok for _, _, ok in ds.meta.episodes] == FILES[name][3]
    np.testing.assert_array_equal(ds.frames["terminated"].numpy(), cols["terminated"])
    np.testing.assert_array_equal(ds.frames["truncated"].numpy(), cols["truncated"])
    # every episode ends either at its goal or at the step cap, on its last row
    last = ds.frames["is_last"]
    assert torch.equal(ds.frames["terminated"] | ds.frames["truncated"], last)


def test_legacy_tworoom_file_is_refused_with_its_reason(tmp_path):
    # The legacy env's pos_agent/pos_target are px of a 512 px arena with another wall and door.
    with pytest.raises(DatasetError, match=r"pos_agent.*outside the 224 px arena.*legacy 512 px"):
        resense(DATA / "swm_tworoom_legacy.h5", "tworoom", tmp_path / "out", workers=1, progress=False)
    assert not (tmp_path / "out").exists()


@pytest.mark.heavy
def test_file_without_outcome_columns(tmp_path):
    # A file that records no terminated/truncated: episodes end cut, with an unknown outcome.
    src = _columns(DATA / "swm_pusht.h5")
    with h5py.File(tmp_path / "bare.h5", "w") as f:
        for k, v in src.items():
            if k not in ("terminated", "truncated"):
                f[k] = v
    ds = resense(tmp_path / "bare.h5", "pusht", tmp_path / "out", workers=1, progress=False)
    assert [ok for _, _, ok in ds.meta.episodes] == [None, None, None]
    assert torch.equal(ds.frames["truncated"], ds.frames["is_last"]) and not ds.frames["terminated"].any()
    np.testing.assert_array_equal(ds.frames["goal_state"].numpy(), src["goal_state"])
