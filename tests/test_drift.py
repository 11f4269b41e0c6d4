"""A dependency upgrade that changes a scene's dynamics or its scans fails here.

The shipped datasets, models and results were made under the versions in constraints.txt; the
trajectories in tests/data/drift were recorded under them (tests/data/record_drift.py). Replayed
from the same start with the same actions, the scene must land on the same states and scan the
same ranges up to float noise: the Cube scene steps through ogbench's env on MuJoCo, Push-T
through our pymunk env, and both scan through MuJoCo's ray casting.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from envs import make_scene
from torchrl_pcjepa import make_env
from torchrl_pcjepa.versions import package_versions

DRIFT = Path(__file__).parent / "data" / "drift"
# Replays under the recording's versions agree to the last bit; other MuJoCo releases have moved
# the Cube's qpos by 1e-5 to 1.5e-3 on the first step.
STATE_ATOL, RANGE_ATOL = 1e-9, 1e-6


def _recording(name):
    rec = np.load(DRIFT / f"{name}.npz")
    return {k: rec[k] for k in rec.files if k != "versions"}, json.loads(str(rec["versions"]))


def _where(recorded: dict) -> str:
    now = package_versions()
    changed = {k: (v, now.get(k)) for k, v in recorded.items() if now.get(k) != v}
    return (f"recorded under {recorded}; now differing: {changed}" if changed else
            "under the recording's own versions")


@pytest.mark.parametrize("name", ["cube", "pusht"])
def test_replayed_trajectories_land_on_the_recorded_states(name):
    rec, versions = _recording(name)
    scene = make_scene(name)
    for e, (start, actions, states) in enumerate(zip(rec["start"], rec["action"], rec["state"])):
        scene.set_state(start)
        for t, (a, want) in enumerate(zip(actions, states)):
            scene.step(a)
            err = float(np.abs(scene.get_state() - want).max())
            assert err <= STATE_ATOL, (f"{name} episode {e} drifts from its recording by {err:.3g} at step "
                                       f"{t + 1} ({_where(versions)}): the scene's dynamics changed")


@pytest.mark.parametrize("name", ["cube", "pusht"])
def test_scans_of_the_recorded_starts_are_unchanged(name):
    rec, versions = _recording(name)
    env = make_env(name)
    for e, (start, want) in enumerate(zip(rec["start"], rec["ranges"])):
        got = env.sensor.cast(env.scene.pose(start)).dist
        assert np.array_equal(got < 0, want < 0), (f"{name} episode {e}: {int(((got < 0) != (want < 0)).sum())} "
                                                   f"rays changed between hit and miss ({_where(versions)})")
        err = float(np.abs(got - want).max())
        assert err <= RANGE_ATOL, f"{name} episode {e}: ranges moved by up to {err:.3g} m ({_where(versions)})"
