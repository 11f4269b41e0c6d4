"""Plan on the OGBench Cube scene with the world model this project ships, and show the result.

    python examples/plan_cube.py [--ckpt checkpoints/cube-point-lewm-cpu.json] [--episodes 3]

Each episode follows the paper's protocol without needing a dataset: ogbench's scripted oracle (the
data policy) runs an episode, and a frame of it and the frame 25 env steps later are the start and
the goal, taken where the cube moves in between; the goal reaches the planner as its scan. The latent MPC (our CEM on the world model's
LatentEnv, through TorchRL's MultiAction) then runs from the start for the protocol's budget of 50
env steps. The first episode is drawn as a PNG: the start and goal scans, the scan after every
block of 5 actions (moving entities in red, the cube ringed, its goal a star) and the cube's
distance to its goal against the 4 cm success radius.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from envs.policies import make_policy

from torchrl_pcjepa import make_env
from torchrl_pcjepa.models import load_world_model
from torchrl_pcjepa.planning import CEMConfig, LatentEnv, LatentMPC, make_planner, mpc_env
from torchrl_pcjepa.render import save_episode_png

HERE = Path(__file__).resolve().parent


def protocol_task(scene, oracle, rng, offset: int = 25) -> tuple[np.ndarray, np.ndarray]:
    """A frame of an oracle episode and the frame ``offset`` env steps later, chosen where the cube
    moves more than the 4 cm success radius in between (elsewhere the task is already solved)."""
    while True:
        start, target = scene.sample_task(rng)
        scene.reset_to(start, target)
        oracle.reset(scene, rng)
        states = [scene.get_state()]
        for _ in range(200):
            scene.step(oracle.act(scene, rng))
            states.append(scene.get_state())
        moves = [t for t in range(len(states) - offset)
                 if np.linalg.norm(states[t + offset][14:17] - states[t][14:17]) > 0.04]
        if moves:
            t = moves[int(rng.integers(len(moves)))]
            return states[t], states[t + offset]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", default=str(HERE.parent / "checkpoints" / "cube-point-lewm-cpu.json"))
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=30, help="CEM iterations (paper: 30)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="plan_cube.png")
    args = ap.parse_args()

    env = make_env("cube", seed=args.seed)
    wm = load_world_model(args.ckpt, env=env)
    latent = LatentEnv(wm.model, wm.action_mean, wm.action_std)
    planner = make_planner("ours", latent, CEMConfig(iterations=args.iterations), seed=args.seed)
    policy = LatentMPC(planner)
    menv = mpc_env(env, policy)
    blocks = 50 // policy.frameskip  # the protocol's budget of 50 env steps
    oracle, rng = make_policy("cube"), np.random.default_rng(args.seed)
    successes, first = [], None
    for ep in range(args.episodes):
        start, goal = protocol_task(env.scene, oracle, rng)
        td = menv.reset(TensorDict({"state": torch.from_numpy(start), "goal_state": torch.from_numpy(goal)},
                                   []), set_state=True)
        rollout = menv.rollout(blocks, policy, tensordict=td, auto_reset=False)  # stops at success
        ok = bool(rollout["next", "terminated"].any())
        states = [start, *rollout["next", "state"].numpy()]
        cubes = [env.scene.target_world(s)[0] for s in states]
        goal_cube = env.scene.target_world(goal)[0]
        dist = [float(np.linalg.norm(c - goal_cube)) for c in cubes]
        successes.append(ok)
        print(f"episode {ep}: {'success' if ok else 'no success'}; cube {dist[0]:.3f} m → {dist[-1]:.3f} m "
              f"from its goal after {5 * (len(states) - 1)} env steps")
        if first is None:
            first = (td["point_cloud"].numpy(), td["goal_point_cloud"].numpy(),
                     [c.numpy() for c in rollout["next", "point_cloud"]], goal_cube,
                     [cubes[0], goal_cube, *cubes[1:]], dist, ok)
    print(f"success {sum(successes)}/{len(successes)}; CEM solve time median "
          f"{np.median(policy.solve_times):.2f} s over {len(policy.solve_times)} solves")
    start_scan, goal_scan, executed, goal_cube, entities, dist, ok = first
    save_episode_png(args.out, start_scan, goal_scan, executed, env.sensor, env.scene.ground_geoms, dist,
                     radius=0.04, distance_every=policy.frameskip, goal_points=goal_cube, entity_points=entities,
                     title=f"OGBench Cube, episode 0 ({'success' if ok else 'no success'}): latent CEM with "
                           f"{Path(args.ckpt).name}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    torch.set_num_threads(max(1, torch.get_num_threads()))
    main()
