"""Record the trajectories tests/test_drift.py replays (run by hand, not by pytest):

    python tests/data/record_drift.py

For Cube (whose step is ogbench's own, on MuJoCo) and Push-T (ours, on pymunk): a few episodes of
the scene's data policy from tasks drawn as ``pcjepa collect`` draws them, recorded in float64 as
``start`` (E, S), ``action`` (E, T, A) and ``state`` (E, T, S) (the state after each action), and
the range scan of each start (``ranges`` (E, rays), metres, -1 for a miss), which follows the
scene's geometry through MuJoCo's ray casting. ``versions`` records the packages they were made
under. Re-record only after checking that a dependency upgrade leaves the shipped results as they
were (re-run their evaluations), and commit the new files with that evidence.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from envs import make_scene
from envs.policies import make_policy
from torchrl_pcjepa import make_env
from torchrl_pcjepa.versions import package_versions

HERE = Path(__file__).resolve().parent / "drift"
EPISODES, STEPS = 3, 60


def record(name: str) -> dict:
    env = make_env(name)
    scene, policy = make_scene(name), make_policy(name)
    out = {"start": [], "action": [], "state": [], "ranges": []}
    for e in range(EPISODES):
        rng = np.random.default_rng(1000 + e)
        start, goal = scene.sample_task(rng)
        scene.reset_to(start, goal)
        policy.reset(scene, rng)
        actions, states = [], []
        for _ in range(STEPS):
            a = np.asarray(policy.act(scene, rng), np.float64)
            scene.step(a)
            actions.append(a)
            states.append(scene.get_state())
        out["start"].append(start)
        out["action"].append(actions)
        out["state"].append(states)
        out["ranges"].append(env.sensor.cast(env.scene.pose(start)).dist)
    return {k: np.asarray(v, np.float64) for k, v in out.items()}


if __name__ == "__main__":
    HERE.mkdir(exist_ok=True)
    for name in ("cube", "pusht"):
        arrays = record(name)
        np.savez_compressed(HERE / f"{name}.npz", versions=json.dumps(package_versions()), **arrays)
        print(f"{name}: {', '.join(f'{k} {v.shape}' for k, v in arrays.items())}")
