"""Reacher3D: the dm_control reacher arm as a standalone MuJoCo scene (docs/scenes.md).

The physics is dm_control's reacher exactly: the same inertia capsules, joint damping 0.01, motor
gear 0.05, Euler at 0.02 s, contacts off, wrist limited to ±160°; one env step repeats the action for
two physics steps. What the range sensor sees is separate, massless geometry: a post, two link boxes
and a finger box (``envs/assets/reacher3d.xml``). There is no target geom, so the goal never appears in
a scan. A second ``MjData`` holds the geometry pose, so ``pose`` never disturbs the physics.
Actions are clipped to [-1, 1]; a state MuJoCo cannot simulate is refused instead of being reset.
"""

from __future__ import annotations

from importlib import resources

import mujoco
import numpy as np

from envs.scene import Scene, check_simulable, oblique_mount, refuse_resets, render_rgb

__all__ = ["Reacher3D"]

ASSET = "reacher3d.xml"
N_SUBSTEPS = 2  # action repeat: one env step = 2 x 0.02 s
SUCCESS_RAD = 0.05
WRIST_LIMIT = float(np.radians(160.0))
LINK_TOP = 0.08  # links are 0.06 m tall boxes centred at z = 0.05
RENDER_SIZE = 240


def _load_model() -> mujoco.MjModel:
    xml = resources.files("envs").joinpath("assets", ASSET).read_text()
    return mujoco.MjModel.from_xml_string(xml)


class Reacher3D(Scene):
    """Reacher with dm_control's dynamics; ``state`` = (qpos shoulder, wrist, qvel shoulder, wrist).

    Success ("qpos_match") is every joint within 0.05 rad of the goal angles, checked after each of
    the two physics substeps. The target is the wrist and fingertip positions (6).

    ``step`` clips the action to [-1, 1], as dm_control's ctrl range does. ``set_state`` refuses a
    state that MuJoCo would reset on its first step (a qpos or qvel beyond 1e10, or an acceleration
    beyond it), and ``step`` raises ``ValueError`` if the simulation diverges and MuJoCo resets it.

    Examples:
        >>> scene = Reacher3D()
        >>> scene.reset_to(np.zeros(4), np.array([0.03, 0.0, 0.0, 0.0]))
        >>> scene.step(np.array([1.0, 0.0]))
        True
        >>> bool(scene.get_state()[0] > 0)
        True
        >>> points, directions = scene.target_world(np.zeros(4))
        >>> points.round(3).tolist(), directions.shape
        ([[0.12, 0.0, 0.05], [0.24, 0.0, 0.05]], (0, 3))
    """

    name = "reacher"
    action_dim = 2
    state_dim = 4
    target_dim = 6
    max_episode_steps = 200
    mount = oblique_mount(float(np.hypot(0.75 * np.tan(np.pi / 8), LINK_TOP)), max_range=4.0)

    def __init__(self) -> None:
        super().__init__()
        self._model = _load_model()
        self._data = mujoco.MjData(self._model)  # physics only
        self._geom = mujoco.MjData(self._model)  # geometry only (kinematics)
        self._probe = mujoco.MjData(self._model)  # scratch for checking a state before it is set
        self._hand = mujoco.mj_name2id(self._model, mujoco.mjtObj.mjOBJ_BODY, "hand")
        self._finger = mujoco.mj_name2id(self._model, mujoco.mjtObj.mjOBJ_BODY, "finger")
        mujoco.mj_forward(self._model, self._data)
        mujoco.mj_kinematics(self._model, self._geom)

    # -- geometry --------------------------------------------------------------------------------
    @property
    def model(self) -> mujoco.MjModel:
        return self._model

    def pose(self, state) -> mujoco.MjData:
        self._geom.qpos[:] = self.check_state(state)[:2]
        mujoco.mj_kinematics(self._model, self._geom)
        return self._geom

    @property
    def ground_geoms(self) -> tuple[int, ...]:
        return (mujoco.mj_name2id(self._model, mujoco.mjtObj.mjOBJ_GEOM, "ground"),)

    # -- dynamics --------------------------------------------------------------------------------
    def sample_task(self, rng):
        """dm_control's initialisation: unlimited hinge uniform in [-π, π], limited one in its range."""
        start = np.array([rng.uniform(-np.pi, np.pi), rng.uniform(-WRIST_LIMIT, WRIST_LIMIT), 0.0, 0.0])
        goal = np.array([rng.uniform(-np.pi, np.pi), rng.uniform(-WRIST_LIMIT, WRIST_LIMIT), 0.0, 0.0])
        return start, goal

    def check_physical(self, state) -> None:
        check_simulable(self.name, self._model, self._probe, state[:2], state[2:])

    def set_state(self, state) -> None:
        s = self.check_state(state)
        self.check_physical(s)
        # A reset first, so the future depends on the state alone (no solver warm start, no old ctrl).
        mujoco.mj_resetData(self._model, self._data)
        self._data.qpos[:] = s[:2]
        self._data.qvel[:] = s[2:]
        mujoco.mj_forward(self._model, self._data)

    def get_state(self) -> np.ndarray:
        return np.concatenate([self._data.qpos, self._data.qvel]).astype(np.float64)

    def step(self, action) -> bool:
        self._data.ctrl[:] = self.clip_action(action)
        # The benchmark leaves its action repeat as soon as a substep reaches the goal, so the terminal
        # state is the one of that substep, not of the full repeat.
        with refuse_resets(self.name, self._data):
            for _ in range(N_SUBSTEPS):
                mujoco.mj_step(self._model, self._data)
                if self.goal_state is not None and self.success(self.get_state(), self.goal_state):
                    return True
        return False

    def success(self, state, goal_state) -> bool:
        s = self.check_state(state)
        g = self.check_state(goal_state, "goal_state")
        return bool(np.all(np.abs(s[:2] - g[:2]) < SUCCESS_RAD))

    def success_margin(self, state, goal_state) -> float:
        s = self.check_state(state)
        g = self.check_state(goal_state, "goal_state")
        return float(np.abs(s[:2] - g[:2]).max() / SUCCESS_RAD)

    def target_world(self, state):
        data = self.pose(state)
        points = np.stack([data.xpos[self._hand], data.xpos[self._finger]]).astype(np.float64)
        return points, np.zeros((0, 3))

    def render(self, state) -> np.ndarray | None:
        """An oblique RGB view (240x240) of the arm at ``state``, or None without OpenGL."""
        data = self.pose(state)
        mujoco.mj_camlight(self._model, data)  # light poses; kinematics alone leaves them unset
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = (0.0, 0.0, 0.03)
        cam.distance, cam.azimuth, cam.elevation = 0.75, -135.0, -45.0  # the sensor's bearing
        return render_rgb(self._model, data, cam, RENDER_SIZE)
