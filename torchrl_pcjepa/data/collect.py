"""Offline data collection: scripted data policies driving the point-cloud envs on all cores.

Each episode runs in a worker process on a TorchRL :class:`~torchrl_pcjepa.env.PointCloudEnv`: reset
to a task drawn from the episode's own seed, then stepped with the scene's data policy. Scripted
oracles (ogbench's pick-and-place among them) read simulator internals that are not observations,
so they run beside the simulator in the worker rather than as a tensordict policy in a collector.
Episode ``i`` depends only on ``(seed, i)``, so a resumed collection writes exactly what an
uninterrupted one would have; episodes are written whole and in order.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_pcjepa.data.dataset import DatasetWriter, row_template
from torchrl_pcjepa.workers import process_pool
from torchrl_pcjepa.progress import progress_bar

__all__ = ["EpisodeProtocol", "PROTOCOLS", "collect", "run_episode"]


@dataclass(frozen=True)
class EpisodeProtocol:
    """How the benchmark's datasets were recorded for a scene (docs/datasets.md)."""

    max_steps: int
    stop_on_success: bool


PROTOCOLS = {
    "tworoom": EpisodeProtocol(max_steps=100, stop_on_success=True),
    "pusht": EpisodeProtocol(max_steps=300, stop_on_success=True),
    "reacher": EpisodeProtocol(max_steps=200, stop_on_success=False),
    "cube": EpisodeProtocol(max_steps=200, stop_on_success=False),
}

_WORKER: dict = {}


def _worker_env(name: str, policy_kwargs: tuple):
    if (name, policy_kwargs) not in _WORKER:
        from envs.policies import make_policy
        from torchrl_pcjepa.env import make_env

        _WORKER[name, policy_kwargs] = (make_env(name, ranges=True), make_policy(name, **dict(policy_kwargs)))
    return _WORKER[name, policy_kwargs]


def run_episode(name: str, seed: int, episode: int, max_steps: int | None = None,
                policy_kwargs: tuple = ()) -> tuple[dict, bool]:
    """Record one episode: ``(columns as numpy arrays, reached the goal)``.

    ``policy_kwargs`` are the data policy's constructor arguments as ``(name, value)`` pairs.
    """
    env, policy = _worker_env(name, tuple(policy_kwargs))
    protocol = PROTOCOLS[name]
    max_steps = max_steps or protocol.max_steps
    rng = np.random.default_rng([seed, episode])
    start, goal = env.scene.sample_task(rng)
    td = env.reset(TensorDict({"state": torch.from_numpy(start), "goal_state": torch.from_numpy(goal)},
                              []), set_state=True)
    policy.reset(env.scene, rng)
    frames, actions, success = [td], [], False
    for _ in range(max_steps):
        action = torch.as_tensor(policy.act(env.scene, rng), dtype=torch.float32)
        td = env.step(td.set("action", action))["next"]
        frames.append(td)
        actions.append(action)
        success = success or bool(td["terminated"])
        if protocol.stop_on_success and success:
            break
    n = len(frames)
    cols = {k: torch.stack([f[k] for f in frames]).numpy()
            for k in ("state", "goal_state", "ranges", "target")}
    cols["action"] = torch.stack(actions + [torch.zeros_like(actions[0])]).numpy()
    cols["terminated"] = np.array([False] + [bool(f["terminated"]) for f in frames[1:]])
    cols["truncated"] = np.zeros(n, bool)
    cols["truncated"][-1] = not (protocol.stop_on_success and success)
    return cols, success


def _episode_td(cols: dict, episode: int, dims: tuple) -> TensorDict:
    n = cols["state"].shape[0]
    td = row_template(*dims, rows=n)
    for k, v in cols.items():
        td[k] = torch.from_numpy(v)
    td["episode"] = torch.full((n,), episode, dtype=torch.int64)
    td["step"] = torch.arange(n)
    td["is_first"][0] = True
    td["is_last"][-1] = True
    return td


def collect(name: str, episodes: int, out, seed: int = 0, workers: int = 2,
            max_steps: int | None = None, progress: bool = True, policy_kwargs: dict | None = None):
    """Collect ``episodes`` episodes of scene ``name`` into the dataset folder ``out`` (resumable).

    ``policy_kwargs`` go to the scene's data policy (:func:`envs.policies.make_policy`), e.g.
    ``{"noise_max": 0.6}`` for Push-T episodes of mixed noise; they are part of the dataset's
    origin, so resuming a collection with other ones is refused.

    Returns the finished :class:`~torchrl_pcjepa.data.dataset.Dataset`.
    """
    from envs.policies import make_policy
    from torchrl_pcjepa.env import ENV_NAMES, make_env

    if name not in PROTOCOLS:
        raise ValueError(f"unknown env {name!r}; valid names: {', '.join(ENV_NAMES)}")
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    kwargs = tuple(sorted((policy_kwargs or {}).items()))
    make_policy(name, **dict(kwargs))  # a bad argument fails here, not in every worker
    steps = max_steps or PROTOCOLS[name].max_steps
    env = make_env(name)
    # The default policy adds nothing, so datasets collected before policy arguments existed resume.
    origin = f"collect:{name}:seed={seed}:max_steps={steps}" + "".join(f":{k}={v!r}" for k, v in kwargs)
    writer = DatasetWriter.create(Path(out), env, episodes, episodes * (steps + 1), origin=origin,
                                  extra={"seed": seed, "max_steps": steps, "policy": dict(kwargs)})
    dims = (env.scene.state_dim, env.scene.action_dim, env.scene.target_dim, env.sensor.num_rays)
    todo = list(range(writer.episodes_done, episodes))
    bar = progress_bar(total=episodes, initial=writer.episodes_done, desc=f"collecting {name}",
               disable=not progress, unit="ep")
    if todo:
        with process_pool(workers) as pool:
            # map keeps submission order, so episodes land in the file in id order
            results = pool.map(run_episode, [name] * len(todo), [seed] * len(todo), todo,
                               [steps] * len(todo), [kwargs] * len(todo))
            for ep, (cols, success) in zip(todo, results):
                writer.append(_episode_td(cols, ep, dims), success)
                bar.update(1)
                bar.set_postfix(success=f"{np.mean([e[2] for e in writer.meta.episodes]):.2f}")
    bar.close()
    return writer.finalize()
