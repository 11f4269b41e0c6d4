"""Plan on the OGBench Cube scene with the world model this project ships, beside Random on the same pairs.

    python examples/plan_cube.py [--pairs 24] [--workers 2] [--out plan_cube.png]

The start-goal pairs are drawn as the paper's protocol draws them, without needing a dataset:
ogbench's scripted data policy runs an episode, and a frame of it and the frame 25 env steps later
are the start and the goal. Pairs the start already solves (the cube within 4 cm of its goal, 38 %
of the protocol's Cube pairs) are skipped, since every policy "succeeds" on them. On each pair the
latent MPC (our CEM on the shipped Point-LeWM's LatentEnv, through TorchRL's MultiAction) and
uniform random actions each get the protocol's budget of 50 env steps, with the same episode seed.
Prints every pair's outcome, both success rates and their paired comparison; saves a PNG of every
episode's cube-to-goal distance and of the scans of one success.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from envs.policies import make_policy
from torchrl_pcjepa import make_env
from torchrl_pcjepa.workers import process_pool

ROOT = Path(__file__).resolve().parent.parent
BUDGET, OFFSET, RADIUS = 50, 25, 0.04  # the protocol's env steps, goal offset, and Cube's success radius
_WORKER: dict = {}


def protocol_pairs(env, n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` (start, goal) states: a frame of a data-policy episode and the frame 25 env steps
    later, where the start does not already solve the goal."""
    scene, oracle, rng = env.scene, make_policy("cube"), np.random.default_rng(seed)
    pairs = []
    while len(pairs) < n:
        start, target = scene.sample_task(rng)
        scene.reset_to(start, target)
        oracle.reset(scene, rng)
        states = [scene.get_state()]
        for _ in range(200):
            scene.step(oracle.act(scene, rng))
            states.append(scene.get_state())
        unsolved = [t for t in range(len(states) - OFFSET) if not scene.success(states[t], states[t + OFFSET])]
        if unsolved:
            t = unsolved[int(rng.integers(len(unsolved)))]
            pairs.append((states[t], states[t + OFFSET]))
    return pairs


def _setup(ckpt: str | None):
    """The worker's env (and planner), built once per process."""
    if ckpt not in _WORKER:
        from torchrl_pcjepa.models import load_world_model
        from torchrl_pcjepa.planning import CEMConfig, LatentEnv, LatentMPC, make_planner, mpc_env

        torch.set_num_threads(1)  # one episode per core
        env = make_env("cube", max_episode_steps=10 * BUDGET)
        if ckpt is None:
            _WORKER[ckpt] = (env, None, env.scene)
        else:
            wm = load_world_model(ckpt, env=env)
            policy = LatentMPC(make_planner("ours", LatentEnv(wm.model, wm.action_mean, wm.action_std),
                                            CEMConfig()))
            _WORKER[ckpt] = (mpc_env(env, policy), policy, env.scene)
    return _WORKER[ckpt]


def play(ckpt: str | None, start: np.ndarray, goal: np.ndarray, seed: int, scans: bool) -> dict:
    """One protocol episode (latent MPC with ``ckpt``, or uniform random actions with None): its
    success, the cube's distance to its goal at every env step it records, and its CEM solve times."""
    env, policy, scene = _setup(ckpt)
    torch.manual_seed(seed)
    td = env.reset(TensorDict({"state": torch.from_numpy(start), "goal_state": torch.from_numpy(goal)}, []),
                   set_state=True)
    goal_cube = scene.target_world(goal)[0][0]
    first = td.select("point_cloud", "goal_point_cloud").clone()
    if policy is None:
        rng = np.random.default_rng(seed)
        states, clouds, success = [start], [], False
        for _ in range(BUDGET):
            action = torch.from_numpy(rng.uniform(-1, 1, scene.action_dim).astype(np.float32))
            td = env.step(td.set("action", action))["next"]
            states.append(td["state"].numpy())
            if success := td["terminated"].item():
                break
        steps, solve = np.arange(len(states)), []
    else:
        policy.set_seed(seed)
        policy.solve_times = []
        rollout = env.rollout(BUDGET // policy.frameskip, policy, tensordict=td, auto_reset=False)
        states = [start, *rollout["next", "state"].numpy()]
        clouds = [c.numpy() for c in rollout["next", "point_cloud"]]
        steps, solve = policy.frameskip * np.arange(len(states)), list(policy.solve_times)
        success = bool(rollout["next", "terminated"].any())  # the env's own success rule, as the protocol's
    dist = np.array([np.linalg.norm(scene.target_world(s)[0][0] - goal_cube) for s in states])
    out = {"success": bool(success), "steps": steps, "dist": dist, "solve": solve}
    if scans:
        out["scans"] = [first["point_cloud"].numpy(), first["goal_point_cloud"].numpy(), *clouds]
        out["states"] = [start, goal, *states[1:]]
    return out


def sign_test(a_only: int, b_only: int) -> float:
    """Two-sided exact p of McNemar's test: under no difference each discordant pair is a coin flip."""
    n = a_only + b_only
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(a_only, b_only) + 1)) / 2**n
    return min(1.0, 2 * tail)


def cube_mask(env, state: np.ndarray) -> np.ndarray:
    """Per ray of the scan taken at ``state``, whether it returns from the cube (by geom id)."""
    import mujoco

    scene = env.scene
    body = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_BODY, "object_0")
    cube_geoms = np.flatnonzero(scene.model.geom_bodyid == body)
    return np.isin(env.sensor.cast(scene.pose(state)).geom, cube_geoms)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", default=str(ROOT / "checkpoints" / "cube-point-lewm-cpu.json"))
    ap.add_argument("--pairs", type=int, default=24, help="start-goal pairs, each played by both policies")
    ap.add_argument("--workers", type=int, default=2, help="processes (MuJoCo ray casting holds the GIL)")
    ap.add_argument("--seed", type=int, default=0, help="draws the pairs and seeds the episodes")
    ap.add_argument("--out", default="plan_cube.png")
    args = ap.parse_args()
    if args.pairs < 1 or args.workers < 1:
        ap.error("--pairs and --workers must be at least 1")

    t0 = time.time()
    env = make_env("cube")
    pairs = protocol_pairs(env, args.pairs, args.seed)
    seeds = [1000 * args.seed + i for i in range(args.pairs)]
    jobs = [(ckpt, s, g, seed, ckpt is not None) for ckpt in (args.ckpt, None)
            for (s, g), seed in zip(pairs, seeds)]
    with process_pool(args.workers) as pool:
        done = list(pool.map(play, *zip(*jobs)))
    model, rand = done[:args.pairs], done[args.pairs:]
    for i, (m, r) in enumerate(zip(model, rand)):
        print(f"pair {i:2d}: cube {m['dist'][0]:.3f} m from its goal | model {m['dist'][-1]:.3f} m, "
              f"{'success' if m['success'] else 'no success':10s} | random {r['dist'][-1]:.3f} m, "
              f"{'success' if r['success'] else 'no success'}")
    wins_m, wins_r = sum(m["success"] for m in model), sum(r["success"] for r in rand)
    only_m = sum(m["success"] and not r["success"] for m, r in zip(model, rand))
    only_r = sum(r["success"] and not m["success"] for m, r in zip(model, rand))
    solves = [t for m in model for t in m["solve"]]
    print(f"latent MPC ({Path(args.ckpt).name}): {wins_m}/{args.pairs} = {100 * wins_m / args.pairs:.0f} %; "
          f"random actions: {wins_r}/{args.pairs} = {100 * wins_r / args.pairs:.0f} % on the same pairs")
    print(f"pairs only the model solves: {only_m}, only random: {only_r}; exact McNemar p = "
          f"{sign_test(only_m, only_r):.3f}; CEM solve median {np.median(solves):.2f} s over {len(solves)} solves; "
          f"{time.time() - t0:.0f} s in all")

    from torchrl_pcjepa.render import save_plan_png

    shown = next((i for i, m in enumerate(model) if m["success"]), 0)
    ep = model[shown]
    names = ["start", "goal"] + [f"step {s}" for s in ep["steps"][1:]]
    # start, goal and four executed scans evenly spread to the last
    keep = [0, 1, *np.unique(np.linspace(2, len(names) - 1, 4).round().astype(int))]
    scans = [(names[k], ep["scans"][k], cube_mask(env, ep["states"][k])) for k in keep]
    save_plan_png(args.out, {"latent MPC": [(m["steps"], m["dist"], m["success"]) for m in model],
                             "random actions": [(r["steps"], r["dist"], r["success"]) for r in rand]},
                  RADIUS, scans, env.sensor, env.scene.ground_geoms, target_label="cube",
                  goal_points=env.scene.target_world(ep["states"][1])[0],
                  title=f"OGBench Cube, {args.pairs} protocol start-goal pairs: the shipped Point-LeWM "
                        f"({Path(args.ckpt).name}) beside random actions; scans of pair {shown} "
                        f"({'success' if ep['success'] else 'no success'})")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
