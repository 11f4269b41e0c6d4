"""Does the predictor rank candidate plans as the world does? For start–goal pairs of the protocol
(same episode, 25 env steps apart), candidate action sequences are scored by the model and then
played in the simulator from the start state:

    python scripts/plan_check.py checkpoints/tworoom-point-lewm-cpu.json --data data/tworoom

The candidates are the dataset's own actions, CEM's plan (the protocol's settings) and draws from
CEM's first sampling distribution. Printed, as medians over the pairs: the rank correlation over
the candidates of the predicted cost with the cost of the real final scan's latent and with the
real final target's distance to the goal's (the scene's 3-D target, docs/goals.md); for the data's
actions and the plan their predicted cost, real latent cost and target distance; the random
candidates' real target distance and latent cost; the start's target distance and latent cost (the
scale a predictor's error must stay under for the cost to tell the goal from the start); and the
action sensitivity, the spread (interquartile range) of the predicted costs of the random candidates over
that of their real latent costs. Both costs are squared distances in the same latent space, so a
sensitivity far below 1 says the predictor moves the latent much less with the actions than the
world does (it predicts from the frames and leaves the actions little say), far above 1 that it
moves it more. A planner can only succeed where the predicted cost ranks candidates as the real
outcome does.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from scipy.stats import spearmanr

from torchrl_pcjepa import make_env
from torchrl_pcjepa.data.dataset import open_dataset
from torchrl_pcjepa.data.windows import split_episodes
from torchrl_pcjepa.models import load_world_model
from torchrl_pcjepa.monitor import PlanningMonitor
from torchrl_pcjepa.planning import CEMConfig, LatentCEM, LatentEnv


OFFSET = 25  # the protocol's start-goal distance in env steps


def load_pairs(ckpt, data, n_pairs: int, seed: int):
    """A card's world model, an env of its scene and ``n_pairs`` protocol pairs (``OFFSET`` env steps
    apart) from the validation episodes of the card's training split, as the training monitor
    draws them."""
    wm = load_world_model(ckpt)
    ds = open_dataset(data)
    ds.check_scene(wm.scene)
    wm.model.eval()
    train_cfg = wm.card["config"]["train"]
    val = split_episodes(len(ds.meta.episodes), train_cfg["val_fraction"], train_cfg["seed"])[1]
    pairs = PlanningMonitor(ds, val, pairs=n_pairs, sim_episodes=0, offset=OFFSET, seed=seed)
    return wm, make_env(wm.scene, seed=0), pairs


def play(env, start: np.ndarray, goal: np.ndarray, actions: np.ndarray,
         sense: bool = True) -> tuple[torch.Tensor | None, np.ndarray, bool]:
    """The final scan (``None`` without ``sense``: a cost on the target needs no raycast) and target
    after ``actions (T, A)`` from ``start``, and whether the goal was reached on the way (where a
    protocol episode would have ended)."""
    env.scene.reset_to(start, goal)
    reached = False
    for a in actions:
        reached |= env.scene.step(a.astype(np.float32))
    final = env.scene.get_state()
    return (env.cloud_of(final) if sense else None), env.target_of(final), reached


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpt")
    ap.add_argument("--data", required=True, help="dataset folder of the model's scene")
    ap.add_argument("--pairs", type=int, default=16, help="start-goal pairs from validation episodes")
    ap.add_argument("--candidates", type=int, default=30, help="random candidates per pair")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    wm, env, pairs = load_pairs(args.ckpt, args.data, args.pairs, args.seed)
    model = wm.model
    offset, fs = OFFSET, model.cfg.predictor.frameskip
    horizon = offset // fs
    mean = torch.as_tensor(wm.action_mean).float().repeat(fs)
    std = torch.as_tensor(wm.action_std).float().repeat(fs)
    latent = LatentEnv(model, wm.action_mean, wm.action_std)
    planner = LatentCEM(latent, CEMConfig(horizon=horizon), seed=args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    rho_latent, rho_target, rows_out, sensitivity = [], [], [], []
    for i, row in enumerate(pairs.rows):
        start, goal = pairs.start_state[i], pairs.goal_state[i]
        clouds = torch.stack([pairs.start_cloud[i], pairs.goal_cloud[i]])
        goal_target = env.target_of(goal)
        with torch.no_grad():
            z0, zg = model.encode(clouds)
        start_cost = float((z0 - zg).square().sum())
        start_dist = float(np.linalg.norm(env.target_of(start) - goal_target))
        td = latent.initial_state(z0[None], zg[None])
        data = (pairs.raw_actions[i].reshape(horizon, -1) - mean) / std
        plan = planner(td)["plan"][0]
        rand = torch.randn(args.candidates, horizon, data.shape[-1], generator=gen)
        plans = torch.cat([data[None], plan[None], rand])  # z-scored blocks (S, H, 5A)
        predicted = planner.terminal_cost(td, plans[None])[0].numpy()
        raw = latent.raw_actions(plans).reshape(len(plans), offset, -1).numpy()  # as the env gets them
        finals = [play(env, start, goal, a) for a in raw]
        with torch.no_grad():
            z = model.encode(torch.stack([c for c, _, _ in finals]))
        real = (z - zg).square().sum(-1).numpy()
        dist = np.array([np.linalg.norm(t - goal_target) for _, t, _ in finals])
        rho_latent.append(spearmanr(predicted, real)[0])
        rho_target.append(spearmanr(predicted, dist)[0])
        iqr = lambda x: np.subtract(*np.percentile(x[2:], [75, 25]))  # noqa: E731
        sensitivity.append(iqr(predicted) / max(iqr(real), 1e-12))
        # Per pair: the data's actions and the plan (first two candidates), then scalars.
        rows_out.append({"predicted": predicted[:2], "real": real[:2], "dist": dist[:2],
                         "random_dist": np.median(dist[2:]), "random_real": np.median(real[2:]),
                         "start_real": start_cost, "start_dist": start_dist})
        print(f"row {row}: rho(predicted, real latent cost) {rho_latent[-1]:.2f}, rho(predicted, target "
              f"distance) {rho_target[-1]:.2f}; data / plan: predicted {predicted[0]:.2f} / {predicted[1]:.2f}, "
              f"real {real[0]:.2f} / {real[1]:.2f}, target distance {dist[0]:.3f} / {dist[1]:.3f} "
              f"(random candidates {np.median(dist[2:]):.3f})")

    def med(key: str, which: int | None = None) -> float:
        return float(np.median([r[key] if which is None else r[key][which] for r in rows_out]))

    print(f"\n{wm.scene}, {args.pairs} pairs x {args.candidates + 2} candidates (medians):")
    print(f"  rank correlation over candidates, predicted cost vs real latent cost {np.median(rho_latent):.2f}, "
          f"vs real target distance {np.median(rho_target):.2f}")
    print(f"  data's actions: predicted {med('predicted', 0):.2f}, real latent cost {med('real', 0):.3g}, "
          f"target distance {med('dist', 0):.3f}")
    print(f"  CEM plan:       predicted {med('predicted', 1):.2f}, real latent cost {med('real', 1):.3g}, "
          f"target distance {med('dist', 1):.3f}")
    print(f"  random candidates' target distance {med('random_dist'):.3f}, "
          f"real latent cost {med('random_real'):.3g}")
    # The scale a predictor's error must stay under: how far the goal's latent is from the start's.
    print(f"  start's latent cost {med('start_real'):.3g}, "
          f"target distance {med('start_dist'):.3f}")
    print(f"  action sensitivity (predicted over real cost spread of the random candidates) "
          f"{np.median(sensitivity):.2f}")


if __name__ == "__main__":
    main()
