"""How much of its target can Point-Delta-JEPA's action decoder recover, at best? The decoder sees
one latent difference Δ = z_{t+25} − z_t and reconstructs the 25 z-scored actions between the two
frames (docs/models.md). No encoder can put more into Δ than the scene's state holds, so a regressor fitted
on the true states bounds what the action term can pay for keeping latents apart:

    python scripts/action_info.py data/reacher data/tworoom

For every dataset it fits, on episode-disjoint 80/20 splits of all 25-step windows, a ridge
regression and an MLP from three views of the state (the displacement of the scene's positions, the
positions at both ends, the whole state at both ends, velocities included where the scene has them)
to the 50 action values, and prints the held-out mean squared error of the z-scored actions, the
number the training log reports as the action loss (about 1.0: nothing beyond the actions' mean is
recovered). A view a latent difference can hold, the first, that stays near 1.0 says the action
term has nothing to pull the latents apart with on that data.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from torchrl_pcjepa.data.dataset import open_dataset
from torchrl_pcjepa.data.windows import split_episodes

SPAN = 25  # env steps between the two frames the decoder compares (5 blocks of frameskip 5)
# The state's leading entries that are positions (the rest, where present, are velocities): Push-T's
# agent and block xy and block angle, Cube's qpos (docs/scenes.md).
POSITIONS = {"tworoom": 2, "reacher": 2, "pusht": 5, "cube": 21}


def windows(folder: str, stride: int) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, str]:
    """Views of the state at both ends of every window, its 25 z-scored actions, its episode."""
    ds = open_dataset(folder)
    state = ds.frames["state"].numpy().astype(np.float64)
    action = ds.frames["action"].numpy().astype(np.float64)
    mean, std = np.asarray(ds.meta.action_mean), np.asarray(ds.meta.action_std)
    starts, episodes = [], []
    for e, (s, n) in enumerate(ds.episode_bounds.tolist()):
        t = np.arange(s, s + n - SPAN, stride)
        starts.append(t)
        episodes.append(np.full(len(t), e))
    t, ep = np.concatenate(starts), np.concatenate(episodes)
    if len(t) == 0:
        raise SystemExit(f"{folder}: no episode is longer than {SPAN} steps")
    p = POSITIONS[ds.scene]
    a, b = state[t], state[t + SPAN]
    views = {"position change": b[:, :p] - a[:, :p],
             "positions, both ends": np.concatenate([a[:, :p], b[:, :p]], 1),
             "whole state, both ends": np.concatenate([a, b], 1)}
    acts = (action[t[:, None] + np.arange(SPAN)] - mean) / std
    return views, acts.reshape(len(t), -1), ep, ds.scene


def standardise(train: np.ndarray, test: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mu, sd = train.mean(0), train.std(0) + 1e-8
    return (train - mu) / sd, (test - mu) / sd


def ridge_error(x, y, xt, yt, lam: float = 1e-3) -> float:
    x1, xt1 = np.c_[x, np.ones(len(x))], np.c_[xt, np.ones(len(xt))]
    w = np.linalg.solve(x1.T @ x1 + lam * len(x) * np.eye(x1.shape[1]), x1.T @ y)
    return float(((xt1 @ w - yt) ** 2).mean())


def mlp_error(x, y, xt, yt, steps: int, seed: int) -> float:
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 256), torch.nn.GELU(),
                              torch.nn.Linear(256, 256), torch.nn.GELU(), torch.nn.Linear(256, y.shape[1]))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-4)
    x, y = torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(y, dtype=torch.float32)
    for _ in range(steps):
        i = torch.randint(len(x), (256,))
        loss = ((net(x[i]) - y[i]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pred = net(torch.as_tensor(xt, dtype=torch.float32)).numpy()
    return float(((pred - yt) ** 2).mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="+", help="dataset folders (pcjepa collect)")
    ap.add_argument("--stride", type=int, default=5, help="env steps between window starts")
    ap.add_argument("--mlp-steps", type=int, default=3000, help="MLP training steps of 256 windows")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print(f"{'scene':<9} {'view of the state':<24} {'ridge':>6} {'MLP':>6}   windows")
    for folder in args.data:
        views, y, ep, scene = windows(folder, args.stride)
        train_ep, test_ep = split_episodes(int(ep.max()) + 1, val_fraction=0.2, seed=args.seed)
        tr, te = np.isin(ep, train_ep.numpy()), np.isin(ep, test_ep.numpy())
        for name, x in views.items():
            xs, xts = standardise(x[tr], x[te])
            r = ridge_error(xs, y[tr], xts, y[te])
            m = mlp_error(xs, y[tr], xts, y[te], args.mlp_steps, args.seed)
            print(f"{scene:<9} {name:<24} {r:6.3f} {m:6.3f}   {tr.sum()} / {te.sum()}")


if __name__ == "__main__":
    main()
