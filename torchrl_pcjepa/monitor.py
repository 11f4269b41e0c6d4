"""Signals that predict planning, measured on validation episodes while a world model trains.

A model is judged by planning success, and its losses do not rank checkpoints by it (validation
prediction loss can rise while planning improves). :class:`PlanningMonitor` fixes, once per run,
start–goal pairs from the validation episodes (the protocol's: same episode, 25 env steps apart) and
reports for a model:

- ``open_loop_error``: the squared distance between the latent predicted after the dataset's own 5
  action blocks and the encoded goal frame, relative to the start's squared distance to it (0: the
  predictor follows the real dynamics; 1: no better than not moving);
- ``data_cost`` and ``plan_cost``: the terminal cost of the dataset's actions and of the CEM plan
  (medians over the pairs); a plan far cheaper than the actions that really reach the goal means
  the planner exploits the predictor's errors;
- ``action_spread``: the interquartile range of the predicted terminal costs of draws from CEM's
  first sampling distribution, relative to the start's cost (median over the pairs). Near 0 the
  predictor leaves the actions no say and CEM has nothing to choose between, however low the
  losses read: a Reacher Point-Delta-JEPA whose latents shrank read 0.005 where the shipped
  Two-Room and Reacher models read 0.82–4.2. It needs no simulator;
- ``success``: the protocol's episode (CEM, 50 env steps) in the simulator on the first pairs.

Examples:
    >>> mon = PlanningMonitor(open_dataset("data/tworoom"), val_episodes, pairs=16)  # doctest: +SKIP
    >>> mon(model, action_mean, action_std)["success"]                             # doctest: +SKIP
    0.5
"""

from __future__ import annotations

import numpy as np
import torch

from torchrl_pcjepa.data.dataset import Dataset, ranges_to_cloud

__all__ = ["PlanningMonitor", "ProbeMonitor"]


class PlanningMonitor:
    """Planning signals of a model on fixed validation pairs.

    Args:
        dataset: the training dataset folder, opened.
        episodes: ids of the validation episodes the pairs come from.
        pairs: how many start–goal pairs (costs and open-loop error).
        sim_episodes: how many of them also run as protocol episodes in the simulator (0: none).
        offset: env steps from start to goal (the protocol's 25).
        iterations: CEM iterations per solve (the protocol's 30).
        draws: action sequences per pair that measure ``action_spread``.
        seed: draws the pairs and seeds the planner.
    """

    def __init__(self, dataset: Dataset, episodes, pairs: int = 16, sim_episodes: int = 8,
                 offset: int = 25, iterations: int = 30, draws: int = 32, seed: int = 0) -> None:
        bounds = dataset.episode_bounds[torch.as_tensor(episodes, dtype=torch.int64)]
        starts = [int(s) + t for s, n in bounds.tolist() for t in range(int(n) - offset)]
        if not starts:
            raise ValueError(f"no validation episode is longer than the goal offset of {offset} steps")
        rng = np.random.default_rng(seed)
        self.rows = np.asarray(starts)[rng.choice(len(starts), pairs, replace=len(starts) < pairs)]
        self.offset, self.iterations, self.draws, self.seed = offset, iterations, draws, seed
        self.sim_episodes = min(sim_episodes, pairs)
        frames = dataset.frames
        directions = dataset.directions()
        rows = torch.as_tensor(self.rows)
        self.start_cloud = ranges_to_cloud(frames["ranges"][rows], directions)
        self.goal_cloud = ranges_to_cloud(frames["ranges"][rows + offset], directions)
        self.raw_actions = frames["action"][rows[:, None] + torch.arange(offset)]  # (P, offset, A)
        self.start_state = frames["state"][rows].numpy()
        self.goal_state = frames["state"][rows + offset].numpy()
        self.scene = dataset.scene
        self._env = None

    def __call__(self, model, action_mean: torch.Tensor, action_std: torch.Tensor) -> dict:
        from torchrl_pcjepa.planning import CEMConfig, LatentCEM, LatentEnv

        model = model.eval()
        fs = model.cfg.predictor.frameskip
        p = len(self.rows)
        mean, std = action_mean.float().repeat(fs), action_std.float().repeat(fs)
        with torch.no_grad():
            z0, zg = model.encode(self.start_cloud), model.encode(self.goal_cloud)
            blocks = (self.raw_actions.reshape(p, self.offset // fs, -1) - mean) / std
            pred = model.rollout(z0[:, None], blocks[:, :0], blocks)[:, -1]
        data_cost = (pred - zg).square().sum(-1)
        start_cost = (z0 - zg).square().sum(-1).clamp_min(1e-12)
        latent = LatentEnv(model, action_mean, action_std)
        cfg = CEMConfig(iterations=self.iterations, horizon=self.offset // fs)
        planner = LatentCEM(latent, cfg, seed=self.seed)
        td = latent.initial_state(z0, zg)
        plan = planner(td)["plan"]
        plan_cost = planner.terminal_cost(td, plan[:, None]).squeeze(1)
        # The same draws at every evaluation, so that epochs differ by the model alone.
        gen = torch.Generator().manual_seed(self.seed)
        draws = torch.randn(p, self.draws, *blocks.shape[1:], generator=gen).to(plan.device)
        costs = planner.terminal_cost(td, draws)
        q1, q3 = torch.quantile(costs, torch.tensor([0.25, 0.75], device=costs.device), dim=1)
        out = {"open_loop_error": float((data_cost / start_cost).median()),
               "data_cost": float(data_cost.median()), "plan_cost": float(plan_cost.median()),
               "plan_below_data": float((plan_cost < data_cost).float().mean()),
               "action_spread": float(((q3 - q1) / start_cost).median())}
        if self.sim_episodes:
            out["success"] = self._success(model, action_mean, action_std)
        return out

    def _success(self, model, action_mean, action_std) -> float:
        from torchrl_pcjepa.evaluate import EvalConfig, mpc_policy, play_episode
        from torchrl_pcjepa.env import make_env

        cfg = EvalConfig(goal_offset=self.offset)
        if self._env is None:
            self._env = make_env(self.scene, max_episode_steps=10 * cfg.budget)
        env, policy = mpc_policy(self._env, model, action_mean, action_std, cfg)
        wins = [play_episode(env, policy, cfg, self.start_state[i], self.goal_state[i], self.seed + i)[0]
                for i in range(self.sim_episodes)]
        return float(np.mean(wins))


class ProbeMonitor:
    """What a model's latent holds of the scene's privileged state, read while it trains.

    Fixes, once per run, every ``every``-th frame of each episode (at most ``frames`` of them,
    spread over the episodes) and an episode-disjoint train/validation/test split of them, as
    ``pcjepa probe`` splits (:func:`~torchrl_pcjepa.analysis.probe.episode_splits`). A call encodes
    those frames with the model as planning encodes them and reports, per property of the scene,
    the test R² of a ridge probe (λ chosen on validation) under ``probe_<property>``. Ridge alone:
    it is closed form, so a probe every epoch costs the encoding and no training; ``pcjepa probe``
    adds the MLP probe on the final checkpoint. A run that watches these numbers tells a latent
    that never learnt a property from one that learnt and then discarded it.

    Examples:
        >>> mon = ProbeMonitor(open_dataset("data/pusht"), every=40)   # doctest: +SKIP
        >>> mon(model)["probe_block angle (heading)"]                  # doctest: +SKIP
        0.12
    """

    def __init__(self, dataset: Dataset, every: int = 40, frames: int = 4000, seed: int = 0,
                 batch_size: int = 64) -> None:
        from torchrl_pcjepa.analysis.probe import episode_splits, probe_rows, property_values

        rows = probe_rows(dataset, every)
        if len(rows) > frames:
            rows = rows[np.linspace(0, len(rows) - 1, frames).round().astype(np.int64)]
        picked = dataset.frames.select("state", "target", "episode")[torch.as_tensor(rows)]
        self.values = property_values(dataset.scene, picked["state"].numpy(), picked["target"].numpy())
        self.splits = episode_splits(picked["episode"].numpy(), seed)
        self.rows, self.batch_size = rows, batch_size
        self.dataset = dataset  # scans are read a batch at a time at each call, not held

    def __call__(self, model) -> dict:
        from torchrl_pcjepa.analysis.probe import fit_ridge, r2_score

        model = model.eval()
        directions = self.dataset.directions()
        ranges = self.dataset.frames["ranges"]
        device = next(model.parameters()).device
        with torch.no_grad():
            z = torch.cat([model.encode(ranges_to_cloud(ranges[torch.as_tensor(b)], directions).to(device)).cpu()
                           for b in np.array_split(self.rows, max(1, -(-len(self.rows) // self.batch_size)))])
        x = z.double().numpy()
        tr, va, te = (self.splits[k] for k in ("train", "val", "test"))
        out = {}
        for name, y in self.values.items():
            ridge = fit_ridge(x[tr], y[tr], x[va], y[va])
            out[f"probe_{name}"] = r2_score(y[te], ridge.predict(x[te]))
        return out
