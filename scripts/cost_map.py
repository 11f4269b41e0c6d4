"""The planning cost's landscape over the agent's position: with everything else held at a goal
frame's state, the agent (Two-Room) or pusher (Push-T) is moved over a grid, each scan encoded, and
the latent cost to the goal frame's latent (the planner's cost, without the predictor) drawn as a map.

    python scripts/cost_map.py checkpoints/tworoom-point-lewm-cpu.json --data data/tworoom --out map.png

CEM can only steer the agent toward its goal position if this cost falls toward that position.
Printed per goal: the rank correlation of the cost with the agent's distance to its goal position
over the grid, how far (px) the grid's cheapest cell lies from that position, and the median cost
(an eval-mode encoder is deterministic, so the map's roughness is the encoder's, not noise).
"""

from __future__ import annotations

import argparse

import matplotlib.pyplot as plt
import numpy as np
import torch
from scipy.stats import spearmanr

from torchrl_pcjepa import make_env
from torchrl_pcjepa.data.dataset import open_dataset, ranges_to_cloud
from torchrl_pcjepa.models import load_world_model

# The region the agent may stand in (arena px), inside the walls.
# Distance bins (px from the agent's goal position) of the printed profile.
BINS = (0.0, 25.0, 50.0, 100.0, 200.0, np.inf)
BOUNDS = {"tworoom": (20.0, 204.0), "pusht": (25.0, 487.0)}


def cost_map(wm, env, ds, row: int, grid: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cost ``(grid, grid)`` over agent positions ``xs`` (both axes) for the goal frame ``row``, and
    the goal's agent position."""
    lo, hi = BOUNDS[wm.scene]
    xs = np.linspace(lo, hi, grid)
    goal_state = ds.frames["state"][row].numpy().astype(np.float64)
    states = np.repeat(goal_state[None], grid * grid, 0)
    gy, gx = np.meshgrid(xs, xs, indexing="ij")
    states[:, 0], states[:, 1] = gx.ravel(), gy.ravel()
    goal_cloud = ranges_to_cloud(ds.frames["ranges"][row:row + 1], ds.directions())
    with torch.no_grad():
        z_goal = wm.model.encode(goal_cloud)
        z = torch.cat([wm.model.encode(torch.stack([env.cloud_of(s) for s in states[i:i + 64]]))
                       for i in range(0, len(states), 64)])
    cost = ((z - z_goal) ** 2).sum(-1).reshape(grid, grid).numpy()
    return cost, xs, goal_state[:2]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpt")
    ap.add_argument("--data", required=True, help="dataset folder of the model's scene (goal frames)")
    ap.add_argument("--goals", type=int, default=6, help="goal frames, drawn at random from the dataset")
    ap.add_argument("--grid", type=int, default=20, help="agent positions per axis")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="cost_map.png")
    args = ap.parse_args()
    wm = load_world_model(args.ckpt)
    if wm.scene not in BOUNDS:
        raise SystemExit(f"{args.ckpt} is a {wm.scene} model; the map moves Two-Room's agent or "
                         "Push-T's pusher")
    ds = open_dataset(args.data)
    ds.check_scene(wm.scene)
    env = make_env(wm.scene, seed=0)
    agent = "pusher" if wm.scene == "pusht" else "agent"
    rows = np.random.default_rng(args.seed).choice(len(ds), args.goals, replace=False)
    fig, axes = plt.subplots(1, args.goals, figsize=(3.2 * args.goals, 3.6), squeeze=False)
    rhos, misses, spreads, profiles = [], [], [], []
    for ax, row in zip(axes[0], rows):
        cost, xs, goal = cost_map(wm, env, ds, int(row), args.grid)
        gy, gx = np.meshgrid(xs, xs, indexing="ij")
        dist = np.hypot(gx - goal[0], gy - goal[1])
        rho = spearmanr(cost.ravel(), dist.ravel())[0]
        k = np.unravel_index(np.argmin(cost), cost.shape)
        miss = float(np.hypot(xs[k[1]] - goal[0], xs[k[0]] - goal[1]))
        rhos.append(rho)
        misses.append(miss)
        spreads.append(float(np.median(cost)))
        which = np.digitize(dist.ravel(), BINS[1:-1])
        profiles.append([np.median(cost.ravel()[which == b]) / np.median(cost) if np.any(which == b)
                         else np.nan for b in range(len(BINS) - 1)])
        print(f"goal row {row}: agent at ({goal[0]:.0f}, {goal[1]:.0f}) px; rank correlation of cost "
              f"with distance {rho:.2f}; cheapest cell {miss:.0f} px away; median cost {np.median(cost):.2f}")
        step = xs[1] - xs[0]
        extent = (xs[0] - step / 2, xs[-1] + step / 2, xs[-1] + step / 2, xs[0] - step / 2)
        im = ax.imshow(np.log10(cost + 1e-3), extent=extent, cmap="viridis")
        ax.plot(*goal, marker="*", color="red", markersize=14, markeredgecolor="white")
        ax.set_title(f"row {row}: ρ {rho:.2f}, min {miss:.0f} px off", fontsize=9)
        ax.set_xlabel(f"{agent} x (px)")
        fig.colorbar(im, ax=ax, fraction=0.046, label="log10 latent cost")
    axes[0][0].set_ylabel(f"{agent} y (px)")
    fig.suptitle(f"{wm.scene}: latent cost to a goal frame as the {agent} moves, all else at the goal "
                 f"(red star: the {agent}'s goal position)\nmedian over goals: ρ(cost, distance to the star) "
                 f"{np.median(rhos):.2f}; cheapest cell {np.median(misses):.0f} px from the star", fontsize=10)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    names = [f"{lo:.0f}-{hi:.0f}" if np.isfinite(hi) else f">{lo:.0f}" for lo, hi in zip(BINS, BINS[1:])]
    profile = np.nanmedian(np.array(profiles), axis=0)
    print("cost by distance from the goal position (px), over the map's median cost: "
          + ", ".join(f"{n} {v:.2f}" for n, v in zip(names, profile)))
    print(f"median over {args.goals} goals: rank correlation {np.median(rhos):.2f}, cheapest cell "
          f"{np.median(misses):.0f} px from the goal position, median cost {np.median(spreads):.2f}; "
          f"wrote {args.out}")


if __name__ == "__main__":
    main()
