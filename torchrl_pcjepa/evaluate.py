"""The paper's evaluation protocol (SPEC §8): success on fixed start–goal pairs drawn from a dataset.

Per seed, start rows are drawn once from the dataset among frames whose episode continues 25 env
steps further; the goal is that later frame (its state for the success rule, its cloud encoded as the
goal latent). Every model, planner and the Random baseline see the same lists for the same seeds.
An episode starts from the start state, runs for a budget of 50 env steps (blocks of 5 raw actions,
replanning every 5 blocks) and succeeds when the env reports ``terminated`` at any step.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import json
import multiprocessing as mp
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from torchrl_pcjepa.data.dataset import open_dataset

__all__ = ["EvalConfig", "start_goal_pairs", "evaluate", "run_episode"]


@dataclass
class EvalConfig:
    """SPEC §8 defaults."""

    seeds: int = 10
    episodes: int = 50
    goal_offset: int = 25
    budget: int = 50
    planner: str = "ours"
    policy: str = "mpc"  # or "random"
    receding: int = 5


def start_goal_pairs(ds, seed: int, episodes: int, offset: int = 25) -> np.ndarray:
    """``(episodes, 2)`` start and goal rows of one seed (same episode, ``offset`` steps apart)."""
    starts = [s + t for s, n, _ in ds.meta.episodes for t in range(n - offset)]
    if not starts:
        raise ValueError(f"{ds.folder}: no episode is longer than the goal offset of {offset} steps")
    rng = np.random.default_rng(seed)
    rows = np.asarray(starts)[rng.choice(len(starts), episodes, replace=len(starts) < episodes)]
    return np.stack([rows, rows + offset], 1)


_WORKER: dict = {}


def _setup(ckpt, scene: str, cfg: EvalConfig):
    key = (ckpt, scene, cfg.planner, cfg.policy)
    if key not in _WORKER:
        from torchrl_pcjepa.env import make_env

        env = make_env(scene, max_episode_steps=10 * cfg.budget)
        if cfg.policy == "random":
            _WORKER[key] = (env, None)
        else:
            from torchrl_pcjepa.models import load_world_model
            from torchrl_pcjepa.planning.latent_env import LatentEnv
            from torchrl_pcjepa.planning.mpc import LatentMPC, make_planner, mpc_env

            wm = load_world_model(ckpt, env=env)
            latent = LatentEnv(wm.model, wm.action_mean, wm.action_std)
            policy = LatentMPC(make_planner(cfg.planner, latent), wm.action_mean, wm.action_std,
                               cfg.receding)
            _WORKER[key] = (mpc_env(env, wm.model), policy)
    return _WORKER[key]


def run_episode(ckpt, scene: str, cfg: EvalConfig, start: np.ndarray, goal: np.ndarray,
                seed: int) -> tuple[bool, list[float]]:
    """One evaluation episode: ``(success, CEM solve times in seconds)``."""
    env, policy = _setup(ckpt, scene, cfg)
    td = TensorDict({"state": torch.from_numpy(start), "goal_state": torch.from_numpy(goal)}, [])
    torch.manual_seed(seed)
    if policy is None:
        td = env.reset(td, set_state=True)
        rng = np.random.default_rng(seed)
        for _ in range(cfg.budget):
            td = env.step(td.set("action", torch.from_numpy(rng.uniform(-1, 1, env.scene.action_dim)
                                                           .astype(np.float32))))["next"]
            if td["terminated"].item():
                return True, []
        return False, []
    policy.reset()
    policy.solve_times = []
    td = env.reset(td, set_state=True)
    for _ in range(cfg.budget // 5):
        td = env.step(policy(td))["next"]
        if td["terminated"].any().item():
            return True, policy.solve_times
    return False, policy.solve_times


def evaluate(data, cfg: EvalConfig, ckpt=None, out=None, workers: int = 1, progress: bool = True) -> dict:
    """Run the protocol; write ``results.json``, ``results.csv`` and ``success.png`` into ``out``."""
    ds = open_dataset(data)
    if cfg.policy == "mpc" and ckpt is None:
        raise ValueError("--policy mpc needs --ckpt")
    if cfg.budget % 5:
        raise ValueError(f"the budget of {cfg.budget} env steps is not a whole number of 5-step blocks")
    from torchrl_pcjepa.planning import CEMConfig

    if 5 * CEMConfig().horizon > cfg.budget:
        raise ValueError(f"the planning horizon of {5 * CEMConfig().horizon} env steps is longer than "
                         f"the budget of {cfg.budget}")
    if cfg.policy == "mpc":
        from torchrl_pcjepa.models import load_world_model

        card = load_world_model(ckpt).card
        if card["scene"] != ds.scene:
            raise ValueError(f"checkpoint was trained on scene {card['scene']!r}, the dataset is {ds.scene!r}")
    tasks = []
    for seed in range(cfg.seeds):
        for e, (s, g) in enumerate(start_goal_pairs(ds, seed, cfg.episodes, cfg.goal_offset)):
            tasks.append((seed, ds.frames["state"][s].numpy(), ds.frames["state"][g].numpy(), 1000 * seed + e))
    results = {seed: [] for seed in range(cfg.seeds)}
    times: list[float] = []
    bar = tqdm(total=len(tasks), desc=f"evaluating {cfg.policy if cfg.policy == 'random' else cfg.planner}",
               disable=not progress)
    ckpt = None if ckpt is None else str(ckpt)
    args = [[ckpt] * len(tasks), [ds.scene] * len(tasks), [cfg] * len(tasks), [t[1] for t in tasks],
            [t[2] for t in tasks], [t[3] for t in tasks]]
    if workers > 1:
        pool = cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"))
        outcomes = pool.map(run_episode, *args)
    else:
        pool, outcomes = None, map(run_episode, *args)
    for (seed, *_), (ok, ts) in zip(tasks, outcomes):
        results[seed].append(bool(ok))
        times += ts
        bar.update(1)
        bar.set_postfix(success=f"{np.mean([x for r in results.values() for x in r]):.2f}")
    if pool is not None:
        pool.shutdown()
    bar.close()
    rates = [100 * float(np.mean(results[s])) for s in range(cfg.seeds)]
    summary = {"scene": ds.scene, "checkpoint": ckpt, "config": asdict(cfg), "per_seed": rates,
               "mean": float(np.mean(rates)), "sd": float(np.std(rates, ddof=1)) if len(rates) > 1 else 0.0,
               "episodes": len(tasks), "solve_seconds_mean": float(np.mean(times)) if times else None}
    if out is not None:
        _write(Path(out), summary)
    return summary


def _write(out: Path, summary: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(summary, indent=1))
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["seed", "success_percent"])
        w.writerows(enumerate(summary["per_seed"]))
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.bar(range(len(summary["per_seed"])), summary["per_seed"], color="steelblue")
    ax.axhline(summary["mean"], color="k", ls="--", label=f"mean {summary['mean']:.1f} ± {summary['sd']:.1f}")
    ax.set_xlabel("seed")
    ax.set_ylabel("success %")
    ax.set_ylim(0, 100)
    c = summary["config"]
    ax.set_title(f"{summary['scene']}: {c['policy'] if c['policy'] == 'random' else c['planner']}, "
                 f"{c['episodes']} episodes per seed", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "success.png", dpi=110)
    plt.close(fig)
