"""Record the stable-worldmodel 0.1.1 files the tests replay and re-sense (run by hand, not by pytest).

stable-worldmodel is not a dependency of this package; run this in an environment that has it
(``pip install stable-worldmodel==0.1.1`` with its env extras pymunk, pygame, shapely, dm_control):

    python tests/data/record_swm.py

It writes, beside itself:

- ``swm_pusht_walls.npz``: scripted pusher episodes stepped by the benchmark's own Push-T env that
  press the T into walls and corners: ``state`` (episodes, T+1, 7) as the env reports it, the block's
  raw angle ``raw_angle`` (episodes, T+1) from ``info["block_pose"]``, and the actions given to the
  env, float32 (as ``World`` feeds its policies' actions) in ``action32`` episodes and float64 in
  ``action64`` episodes (with ``state64`` and ``raw_angle64``); and the env restoring moving states of
  those episodes with the T against a wall, one action later (``restore_state``, ``restore_action``,
  ``restore_next``).
- ``swm_tworoom.h5``, ``swm_tworoom_legacy.h5``, ``swm_pusht.h5``, ``swm_reacher.h5``: a few
  episodes each written by ``World(...).collect(path, format="hdf5")``; image columns are dropped
  afterwards (every other column keeps its name, dtype and values).
"""

from __future__ import annotations

import tempfile
import warnings
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import stable_worldmodel as swm

HERE = Path(__file__).resolve().parent
IMAGE_COLUMNS = ("pixels", "goal", "target")
WALL_LO, WALL_HI = 5.0, 506.0
T_VERTICES = np.array([(-60, 30), (60, 30), (60, 0), (-60, 0), (-15, 30), (-15, 120), (15, 120), (15, 30)],
                      dtype=np.float64)


def wall_gap(state) -> float:
    """How far (px) the T's nearest corner is from the surface of the nearest wall (radius 2)."""
    c, s = np.cos(state[4]), np.sin(state[4])
    corners = state[2:4] + T_VERTICES @ np.array([[c, s], [-s, c]])
    return float(np.minimum(corners - WALL_LO, WALL_HI - corners).min()) - 2.0


def pusher_action(rng, env, aim) -> np.ndarray:
    """Drive the T's centroid toward ``aim`` (a wall or a corner): walk round behind it, then push."""
    body = env.block
    centroid = np.array(body.local_to_world(body.center_of_gravity))
    d = aim - centroid
    d /= np.linalg.norm(d) + 1e-9
    agent = np.array(env.agent.position)
    behind = centroid - 60.0 * d
    if np.linalg.norm(behind - agent) > 25.0 and np.dot(agent - centroid, d) > -30.0:
        want = behind + 70.0 * np.array([-d[1], d[0]])  # sidestep round the T
    else:
        want = centroid + 40.0 * d
    return np.clip((want - agent) / 100.0 + rng.normal(0.0, 0.15, 2), -1.0, 1.0)


def record_pusht_walls(episodes: int = 32, steps: int = 120) -> None:
    """Write ``swm_pusht_walls.npz``: a quarter of the episodes with float64 actions, the rest float32."""
    env = gym.make("swm/PushT-v1").unwrapped
    aims = np.array([[0, 0], [511, 0], [0, 511], [511, 511], [256, 0], [0, 256], [511, 256], [256, 511]],
                    dtype=np.float64)
    out = {32: [], 64: []}
    seed = 0
    while len(out[32]) + len(out[64]) < episodes:
        seed += 1
        rng = np.random.default_rng(seed)
        aim = aims[rng.integers(len(aims))] + rng.normal(0.0, 15.0, 2)
        start = np.array([*rng.uniform(60, 450, 2), *rng.uniform(150, 360, 2), rng.uniform(-2 * np.pi, 2 * np.pi),
                          0.0, 0.0])
        goal = np.array([*rng.uniform(60, 450, 2), *rng.uniform(150, 360, 2), rng.uniform(0, 2 * np.pi), 0.0, 0.0])
        obs, info = env.reset(seed=seed, options={"state": start, "goal_state": goal})
        # A pusher that starts inside the T (or inside the goal T) is pushed out during reset and
        # leaves the block a velocity the 7-d state does not hold: such a start is not a state.
        if not np.array_equal(obs["state"][:4], start[:4]) or tuple(env.block.velocity) != (0.0, 0.0):
            continue
        dtype = np.float32 if len(out[32]) < episodes * 3 // 4 else np.float64
        states, raws, actions = [obs["state"]], [info["block_pose"][2]], []
        for _ in range(steps):
            a = pusher_action(rng, env, aim).astype(dtype)
            obs, _, _, _, info = env.step(a)
            states.append(obs["state"])
            raws.append(info["block_pose"][2])
            actions.append(a)
        states = np.array(states)
        if min(wall_gap(x) for x in states) > 0.5:
            continue
        out[32 if dtype == np.float32 else 64].append((states, np.array(raws), np.array(actions)))
    arrays = {}
    for bits, key in ((32, ""), (64, "64")):
        s, r, a = zip(*out[bits])
        arrays.update({f"state{key}": np.array(s), f"raw_angle{key}": np.array(r), f"action{bits}": np.array(a)})
    arrays.update(record_restores(env, out[32]))
    np.savez_compressed(HERE / "swm_pusht_walls.npz", **arrays)
    print("swm_pusht_walls.npz:", {k: v.shape for k, v in arrays.items()})


def record_restores(env, episodes) -> dict:
    """The benchmark restoring moving states of the T against a wall, then stepping one action.

    From each episode the first state with the T touching a wall or pressed up to 3 px into it
    while the pusher moves is written by the env's reset, with the raw angle, toward a goal far
    from both; ``restore_next`` is the state one recorded action later.
    """
    goal = np.array([100.0, 100.0, 300.0, 300.0, 1.0, 0.0, 0.0])
    cases = {"restore_state": [], "restore_action": [], "restore_next": []}
    for states, raws, actions in episodes:
        t = next((i for i in range(len(actions))
                  if -3.0 < wall_gap(states[i]) < 0.5 and (np.abs(states[i, 5:]) > 1.0).all()), None)
        if t is None:  # the T went from clear of the walls to deeper than 3 px in one step
            continue
        start = states[t].copy()
        start[4] = raws[t]
        env.reset(seed=0, options={"state": start, "goal_state": goal})
        obs, *_ = env.step(actions[t])
        cases["restore_state"].append(start)
        cases["restore_action"].append(actions[t])
        cases["restore_next"].append(obs["state"])
    return {k: np.array(v) for k, v in cases.items()}


def strip_images(src: Path, dst: Path) -> None:
    """Copy an HDF5 file without its image columns, every other dataset as it is."""
    with h5py.File(src, "r") as f, h5py.File(dst, "w") as g:
        for key in f:
            if key not in IMAGE_COLUMNS:
                g.create_dataset(key, data=f[key][()])
        print(dst.name, {k: (g[k].shape, str(g[k].dtype)) for k in g})


def collect(env_name, policy_fn, path, episodes, seed, options=None, max_steps=30, **make_kwargs) -> None:
    """Append ``episodes`` to the HDF5 file ``path`` with a fresh World and policy (deterministic)."""
    # Reacher renders through OpenGL, which a headless machine may not have; its pixels are dropped.
    pixels = {"add_pixels": False} if "Reacher" in env_name else {"image_shape": (8, 8)}
    world = swm.World(env_name, num_envs=1, max_episode_steps=max_steps, **pixels, **make_kwargs)
    world.set_policy(policy_fn())
    world.collect(path, episodes=episodes, seed=seed, options=options, format="hdf5", progress=False)
    world.close()


def main() -> None:
    warnings.filterwarnings("ignore")
    record_pusht_walls()

    from stable_worldmodel.envs.pusht.expert_policy import WeakPolicy
    from stable_worldmodel.envs.two_room import ExpertPolicy
    from stable_worldmodel.policy import RandomPolicy

    gym.register("swm/TwoRoomLegacy-v0", entry_point="stable_worldmodel.envs.two_room.legacy_env:TwoRoomEnv")
    with tempfile.TemporaryDirectory() as tmp:
        raw = {name: Path(tmp) / f"{name}.h5" for name in
               ("swm_tworoom", "swm_tworoom_legacy", "swm_pusht", "swm_reacher", "reacher_probe")}
        # Two-Room, the registered env with its noisy expert: a step cap short enough that some
        # episodes end at the target and some are cut.
        collect("swm/TwoRoom-v1", lambda: ExpertPolicy(action_noise=2.0, action_repeat_prob=0.05, seed=0),
                raw["swm_tworoom"], episodes=4, seed=3, max_steps=60)
        # The legacy Two-Room (unregistered; a 512 px pymunk arena) writes pos_agent/pos_target.
        collect("swm/TwoRoomLegacy-v0", lambda: RandomPolicy(seed=0), raw["swm_tworoom_legacy"],
                episodes=2, seed=0, max_steps=10)
        # Push-T with the benchmark's collection policy: two cut episodes, then one whose goal is its
        # start with the pusher 30 px away, which the random pusher reaches on its 11th step.
        collect("swm/PushT-v1", lambda: WeakPolicy(seed=0), raw["swm_pusht"], episodes=2, seed=0)
        start = np.array([200.0, 300.0, 300.0, 250.0, 0.5, 0.0, 0.0])
        goal = start + np.array([30.0, 0, 0, 0, 0, 0, 0])
        collect("swm/PushT-v1", lambda: WeakPolicy(seed=3), raw["swm_pusht"], episodes=1, seed=3,
                options={"state": start, "goal_state": goal})
        # Reacher's qpos_match task: two episodes toward a pose the random arm never meets, then the
        # same run toward the pose it passes on its 13th step, recorded from a probe run.
        far = {"target_qpos": np.array([3.0, 2.5])}
        collect("swm/ReacherDMControl-v0", lambda: RandomPolicy(seed=0), raw["swm_reacher"], episodes=2, seed=0,
                options=far, max_steps=25, task="qpos_match")
        collect("swm/ReacherDMControl-v0", lambda: RandomPolicy(seed=1), raw["reacher_probe"], episodes=1, seed=1,
                options=far, max_steps=25, task="qpos_match")
        with h5py.File(raw["reacher_probe"], "r") as f:
            met = {"target_qpos": f["qpos"][12]}
        collect("swm/ReacherDMControl-v0", lambda: RandomPolicy(seed=1), raw["swm_reacher"], episodes=1, seed=1,
                options=met, max_steps=25, task="qpos_match")
        for name in ("swm_tworoom", "swm_tworoom_legacy", "swm_pusht", "swm_reacher"):
            strip_images(raw[name], HERE / f"{name}.h5")


if __name__ == "__main__":
    main()
