"""``PointCloudEnv``: a benchmark scene observed by the range sensor, as a TorchRL ``EnvBase``."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from envs import SCENES, Scene, make_scene
from torchrl_pcjepa.sensor import RangeSensor

__all__ = ["PointCloudEnv", "make_env", "ENV_NAMES"]

ENV_NAMES = tuple(sorted(SCENES))


class PointCloudEnv(EnvBase):
    """A scene whose observation is a raycast point cloud.

    Keys: ``point_cloud`` (N, 3) float32 in the sensor frame (misses at -1), the privileged ``state``
    (float64, docs/scenes.md layout), the scene's 3-D ``target`` (sensor frame), the episode goal as
    ``goal_state``, ``goal_target`` and ``goal_point_cloud`` (the scan of the goal configuration), and
    ``reward`` (1 on success), ``done``, ``terminated`` (= success), ``truncated`` (step cap).

    Start from a recorded configuration with ``env.reset(td, set_state=True)`` where ``td`` holds
    ``state`` and ``goal_state`` (TorchRL's set-state convention).

    Input rules, the same for every scene: an action outside the spec's [-1, 1] is clipped to it
    before it reaches the dynamics, so in-range actions step exactly as the benchmark does and an
    out-of-range one acts as the nearest in-range action. A start ``state`` the scene cannot be in
    (Two-Room: outside the arena or inside the wall; Cube: a non-unit cube quaternion or a cube
    below the floor; Reacher and Cube: a value MuJoCo cannot integrate) is refused by ``reset`` with
    a ``ValueError`` naming the reason, and a step during which MuJoCo's simulation diverges raises
    ``ValueError`` rather than going on from the state MuJoCo resets to. Goal states are checked for
    shape and finite values only.

    Args:
        scene: the simulator.
        sensor: the range sensor; by default the scene's mount at 100×100.
        max_episode_steps: truncation cap; the scene's default if None.
        ranges: also emit ``ranges`` (N,) float32, the per-ray range (-1 for misses), from which
            ``direction × range`` rebuilds the cloud exactly (what datasets store).

    Examples:
        >>> env = make_env("tworoom")
        >>> td = env.reset(TensorDict({"state": torch.tensor([50.0, 60.0], dtype=torch.float64),
        ...                            "goal_state": torch.tensor([70.0, 60.0], dtype=torch.float64)}),
        ...                set_state=True)
        >>> td["point_cloud"].shape
        torch.Size([10000, 3])
        >>> env.rand_step(td)["next", "state"].shape
        torch.Size([2])
    """

    _supports_set_state = True

    def __init__(self, scene: Scene, sensor: RangeSensor | None = None,
                 max_episode_steps: int | None = None, seed: int | None = None,
                 ranges: bool = False) -> None:
        super().__init__(device="cpu", batch_size=torch.Size([]))
        self.scene = scene
        self.sensor = sensor if sensor is not None else RangeSensor(scene.model, scene.mount)
        self.max_episode_steps = int(max_episode_steps or scene.max_episode_steps)
        if self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {self.max_episode_steps}")
        n, s, t = self.sensor.num_rays, scene.state_dim, scene.target_dim
        cloud = Unbounded(shape=(n, 3), dtype=torch.float32)
        self.observation_spec = Composite(
            point_cloud=cloud, goal_point_cloud=cloud.clone(),
            state=Unbounded(shape=(s,), dtype=torch.float64),
            goal_state=Unbounded(shape=(s,), dtype=torch.float64),
            target=Unbounded(shape=(t,), dtype=torch.float32),
            goal_target=Unbounded(shape=(t,), dtype=torch.float32),
        )
        # The start and goal states are also inputs (TorchRL's set-state convention): transforms
        # forward state-spec keys to the base env's reset.
        self.state_spec = Composite(state=self.observation_spec["state"].clone(),
                                    goal_state=self.observation_spec["goal_state"].clone())
        self.action_spec = Bounded(-1.0, 1.0, shape=(scene.action_dim,), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32)
        self.done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool),
        )
        self.emit_ranges = ranges
        if ranges:
            self.observation_spec["ranges"] = Unbounded(shape=(n,), dtype=torch.float32)
        self._rng = np.random.default_rng(seed)
        self._steps = 0
        self._goal_cloud = torch.empty(0)
        self._goal_target = torch.empty(0)

    # -- observation ------------------------------------------------------------------------------
    def target_of(self, state: np.ndarray) -> np.ndarray:
        """The scene's 3-D target of ``state`` in the sensor frame (docs/goals.md)."""
        points, directions = self.scene.target_world(state)
        parts = [self.sensor.world_to_sensor(points).reshape(-1),
                 (np.asarray(directions) @ self.sensor.rotation).reshape(-1)]
        return np.concatenate(parts).astype(np.float32)

    def cloud_of(self, state: np.ndarray) -> torch.Tensor:
        """The scan of a state, cast without stepping physics."""
        return torch.from_numpy(self.sensor.scan(self.scene.pose(state)))

    def _observe(self) -> dict:
        state = self.scene.get_state()
        dist = self.sensor.cast(self.scene.pose(state)).dist
        extra = {"ranges": torch.from_numpy(dist.astype(np.float32))} if self.emit_ranges else {}
        return {
            **extra,
            "point_cloud": torch.from_numpy(self.sensor.to_points(dist)),
            "state": torch.from_numpy(state),
            "target": torch.from_numpy(self.target_of(state)),
            "goal_state": torch.from_numpy(self.scene.goal_state.copy()),
            "goal_target": self._goal_target,
            "goal_point_cloud": self._goal_cloud,
        }

    # -- EnvBase ----------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, set_state: bool = False, **kwargs):
        if set_state:
            missing = [k for k in ("state", "goal_state")
                       if tensordict is None or k not in tensordict.keys()]
            if missing:
                raise KeyError(f"reset(set_state=True) needs {missing} in the input tensordict")
            start = tensordict["state"].detach().cpu().numpy().astype(np.float64)
            goal = tensordict["goal_state"].detach().cpu().numpy().astype(np.float64)
        else:
            start, goal = self.scene.sample_task(self._rng)
        self.scene.reset_to(start, goal)
        self._steps = 0
        self._goal_cloud = self.cloud_of(self.scene.goal_state)
        self._goal_target = torch.from_numpy(self.target_of(self.scene.goal_state))
        false = torch.zeros(1, dtype=torch.bool)
        return TensorDict({**self._observe(), "done": false, "terminated": false.clone(),
                           "truncated": false.clone()}, batch_size=[])

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict["action"]
        if action.shape != self.action_spec.shape:
            raise ValueError(f"{self.scene.name}: action must have shape "
                             f"{tuple(self.action_spec.shape)}, got {tuple(action.shape)}")
        if not torch.isfinite(action).all():
            raise ValueError(f"{self.scene.name}: action contains NaN or inf: {action.tolist()}")
        # The action reaches the scene in the spec's float32, as the benchmark's World hands its envs
        # their actions: Push-T's PD arithmetic runs in the action's precision.
        success = self.scene.step(action.detach().cpu().numpy())
        self._steps += 1
        terminated = torch.tensor([success])
        truncated = torch.tensor([self._steps >= self.max_episode_steps])
        return TensorDict({**self._observe(), "reward": terminated.float(), "terminated": terminated,
                           "truncated": truncated, "done": terminated | truncated}, batch_size=[])

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)


def make_env(name: str, *, width: int = 100, height: int = 100, max_episode_steps: int | None = None,
             seed: int | None = None, ranges: bool = False, scene_kwargs: dict | None = None,
             **sensor_kwargs) -> PointCloudEnv:
    """Build a point-cloud env by name: ``tworoom``, ``pusht``, ``reacher`` or ``cube``.

    ``width``/``height`` set the ray grid, ``sensor_kwargs`` go to :class:`RangeSensor` (``mount``,
    ``geomgroup``, ``min_alpha``) for users with other sensors.

    Examples:
        >>> env = make_env("reacher", width=32, height=24)
        >>> env.reset()["point_cloud"].shape
        torch.Size([768, 3])
    """
    if name not in SCENES:
        raise ValueError(f"unknown env {name!r}; valid names: {', '.join(ENV_NAMES)}")
    scene = make_scene(name, **(scene_kwargs or {}))
    mount = sensor_kwargs.pop("mount", scene.mount)
    sensor = RangeSensor(scene.model, mount, width=width, height=height, **sensor_kwargs)
    return PointCloudEnv(scene, sensor, max_episode_steps=max_episode_steps, seed=seed, ranges=ranges)
