"""Cube: OGBench's cube-single scene (UR5e + Robotiq 2F-85 and one 4 cm cube), stepped by ogbench itself.

The dynamics are ogbench's own ``CubeEnv.step`` (relative end-effector control: xyz ±0.05 m, yaw
±0.3 rad, gripper; 25 physics substeps of 0.002 s per 0.05 s control step, docs/scenes.md). The
sensor casts into the same compiled ``MjModel`` through a second ``MjData``, so posing a goal or a
recorded state never touches the physics. The translucent goal marker (alpha 0.2) and arena walls
(alpha 0.1) are invisible to the sensor. Actions are clipped to [-1, 1]; a state the scene cannot be
in, or one MuJoCo cannot simulate, is refused.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import mujoco
import numpy as np

from envs.scene import Mount, Scene, check_simulable, refuse_resets, render_rgb

with warnings.catch_warnings():
    # ogbench imports mujoco.viewer, whose glfw may warn on a headless machine (no DISPLAY).
    warnings.simplefilter("ignore")
    from ogbench.manipspace import mjcf_utils
    from ogbench.manipspace.envs.cube_env import CubeEnv

__all__ = ["Cube"]

NQ, NV = 21, 20
CUBE_POS, CUBE_QUAT = slice(14, 17), slice(17, 21)
SUCCESS_M = 0.04
# A quaternion off unit norm by more than this is not an orientation; float32 storage of a unit one
# is off by about 1e-7.
QUAT_NORM_TOL = 1e-3
MARKER_BODY = "object_target_0"
EFFECTOR_SITE = "ur5e/robotiq/pinch"
RENDER_SIZE = 200  # the compiled model's offscreen framebuffer (ogbench's default width and height)


class Cube(Scene):
    """OGBench cube-single with ogbench's dynamics; ``state`` = qpos (21) then qvel (20).

    ``step`` clips the action to [-1, 1] before ogbench scales it (ogbench itself would take a larger
    action as a larger relative move, up to its workspace bounds). ``set_state`` refuses a cube
    orientation that is not a unit quaternion (MuJoCo would silently renormalise it, a zero one to
    the identity), a cube whose centre is below the floor, and a state MuJoCo would reset on its
    first step (a qpos or qvel beyond 1e10, or an acceleration beyond it); ``step`` raises
    ``ValueError`` if the simulation diverges and MuJoCo resets it.

    Examples:
        >>> scene = Cube()
        >>> start, goal = scene.sample_task(np.random.default_rng(0))
        >>> scene.reset_to(start, goal)
        >>> scene.step(np.zeros(5)), scene.get_state().shape
        (False, (41,))
        >>> bool(scene.success(start, start)), scene.target_world(start)[0].shape
        (True, (1, 3))
    """

    name = "cube"
    action_dim = 5
    state_dim = NQ + NV
    target_dim = 3
    max_episode_steps = 200
    mount = Mount(camera="front_pixels", fovy_deg=45.0, max_range=20.0)

    def __init__(self) -> None:
        super().__init__()
        # The registered id 'cube-single-v0' is CubeEnv(env_type='single') with ogbench's defaults; the
        # data-collection mode only changes how resets draw the scene (random arm, cube and target), not
        # the dynamics, and is the mode ogbench's own datasets were collected in.
        self._env = CubeEnv(env_type="single", mode="data_collection")
        self._env.reset(seed=0)  # compiles the model; every later draw uses the caller's rng
        m = self._env.model
        if (m.nq, m.nv) != (NQ, NV):
            raise RuntimeError(f"cube: ogbench scene has nq={m.nq}, nv={m.nv}, expected {NQ}, {NV}")
        self._marker = int(m.body(MARKER_BODY).mocapid[0])
        self._floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        self._geom_data = mujoco.MjData(m)
        self._probe = mujoco.MjData(m)  # scratch for checking a state before it is set
        self.set_state(self.get_state())

    # -- ogbench access --------------------------------------------------------------------------
    @property
    def env(self) -> CubeEnv:
        """The unwrapped ogbench env (its oracles take it, e.g. ``CubeMarkovOracle(env=scene.env)``)."""
        return self._env

    def info(self) -> dict:
        """ogbench's observation info for the physics state (effector pose, cube pose, target)."""
        return self._env.compute_ob_info()

    # -- geometry --------------------------------------------------------------------------------
    @property
    def model(self) -> mujoco.MjModel:
        return self._env.model

    def pose(self, state) -> mujoco.MjData:
        s = self.check_state(state)
        d = self._geom_data
        d.qpos[:] = s[:NQ]
        d.qvel[:] = s[NQ:]
        self._place_marker(d)
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_comPos(self.model, d)
        mujoco.mj_camlight(self.model, d)  # camera poses (the sensor mount) are not part of mj_kinematics
        return d

    @property
    def ground_geoms(self) -> tuple[int, ...]:
        return (self._floor,)

    def _place_marker(self, data: mujoco.MjData) -> None:
        """Put the goal marker mocap at the goal's cube pose, if a goal is known."""
        if self.goal_state is not None:
            data.mocap_pos[self._marker] = self.goal_state[CUBE_POS]
            data.mocap_quat[self._marker] = self.goal_state[CUBE_QUAT]

    # -- dynamics --------------------------------------------------------------------------------
    def sample_task(self, rng):
        """Draw (start, goal) as ogbench's data-collection reset does, from ``rng`` only.

        The start is the arm at a random effector pose (ogbench's ``initialize_arm``: position in the arm
        sampling box, random yaw, solved by its IK) and the cube uniform in the object sampling region with a
        random yaw, at rest. The goal is the same state with the cube at ogbench's random target
        (``set_new_target``: uniform in the target region, random yaw). The simulator is left at the start.
        """
        env = self._env
        saved = env._np_random
        env._np_random = rng  # ogbench draws everything from env.np_random; feed it ours
        try:
            env.reset()  # seed=None: the rng is not reseeded
        finally:
            env._np_random = saved
        d = env.data
        start = np.concatenate([d.qpos, d.qvel]).astype(np.float64)
        goal = start.copy()
        goal[CUBE_POS] = d.mocap_pos[self._marker]
        goal[CUBE_QUAT] = d.mocap_quat[self._marker]
        goal[NQ:] = 0.0
        self.set_state(start)
        return start, goal

    def new_target(self, rng) -> np.ndarray:
        """Draw a new goal as ogbench's data generator does between tasks; return the new ``goal_state``.

        ogbench's ``set_new_target`` draws the cube's target uniformly in its target region with a
        random yaw, from ``rng`` only. The goal is the current state with the cube at that pose, at
        rest, and the marker moves there; the physics state is untouched.
        """
        env = self._env
        saved = env._np_random
        env._np_random = rng
        try:
            env.set_new_target(return_info=False)
        finally:
            env._np_random = saved
        goal = self.get_state()
        goal[CUBE_POS] = env.data.mocap_pos[self._marker]
        goal[CUBE_QUAT] = env.data.mocap_quat[self._marker]
        goal[NQ:] = 0.0
        self.goal_state = goal
        return goal.copy()

    def check_physical(self, state) -> None:
        norm = float(np.linalg.norm(state[CUBE_QUAT]))
        if abs(norm - 1.0) > QUAT_NORM_TOL:
            raise ValueError(f"cube: the cube's orientation qpos[17:21] = {state[CUBE_QUAT].tolist()} has "
                             f"norm {norm:g}; it must be a unit quaternion (w, x, y, z)")
        if state[CUBE_POS][2] < 0.0:
            raise ValueError(f"cube: the cube's centre qpos[14:17] = {state[CUBE_POS].tolist()} is below "
                             "the floor (z < 0), more than half the cube inside it")
        check_simulable(self.name, self.model, self._probe, state[:NQ], state[NQ:])

    def set_state(self, state) -> None:
        s = self.check_state(state)
        self.check_physical(s)
        env, m, d = self._env, self._env.model, self._env.data
        d.qpos[:] = s[:NQ]
        d.qvel[:] = s[NQ:]
        # The solver's warm start is the one piece of data beyond qpos/qvel that a step reads: clear it so
        # that a set state and an action sequence give the same trajectory whatever ran before.
        d.qacc_warmstart[:] = 0.0
        self._place_marker(d)
        mujoco.mj_forward(m, d)
        env._prev_qpos = d.qpos.copy()
        env._prev_qvel = d.qvel.copy()
        env._prev_ob_info = env.compute_ob_info()
        env.post_step()  # ogbench's success flag and marker alpha follow the new state

    def get_state(self) -> np.ndarray:
        d = self._env.data
        return np.concatenate([d.qpos, d.qvel]).astype(np.float64)

    def reset_to(self, state, goal_state) -> None:
        super().reset_to(state, goal_state)
        d = self._env.data
        self._place_marker(d)
        mujoco.mj_forward(self.model, d)
        self._env.post_step()

    def step(self, action) -> bool:
        with refuse_resets(self.name, self._env.data):
            self._env.step(self.clip_action(action))
        if self.goal_state is None:
            return False
        return self.success(self.get_state(), self.goal_state)

    def success(self, state, goal_state) -> bool:
        s, g = np.asarray(state, np.float64), np.asarray(goal_state, np.float64)
        return bool(np.linalg.norm(s[CUBE_POS] - g[CUBE_POS]) <= SUCCESS_M)

    def success_margin(self, state, goal_state) -> float:
        s, g = np.asarray(state, np.float64), np.asarray(goal_state, np.float64)
        return float(np.linalg.norm(s[CUBE_POS] - g[CUBE_POS]) / SUCCESS_M)

    def target_world(self, state):
        s = self.check_state(state)
        return s[CUBE_POS].reshape(1, 3).copy(), np.zeros((0, 3))

    def effector_pos(self) -> np.ndarray:
        """World position of ogbench's effector site (the gripper pinch point) in the physics state."""
        return self._env.data.site(EFFECTOR_SITE).xpos.copy()

    # -- views and export ------------------------------------------------------------------------
    def render(self, state) -> np.ndarray | None:
        """An RGB view from the ``front_pixels`` camera of the geometry posed at ``state`` (None without GL)."""
        return render_rgb(self.model, self.pose(state), self.mount.camera, RENDER_SIZE)

    def export_mjcf(self, path) -> Path:
        """Write the compiled scene as a plain MJCF file with its mesh files beside it; return the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        root = self._env.mjcf_model
        xml, assets = mjcf_utils.to_string(root), mjcf_utils.get_assets(root)
        # mj_saveLastXML writes the last XML parsed, updated from our model (ogbench's PD gains and
        # timestep are set after compilation), so parse ours right before saving.
        mujoco.MjModel.from_xml_string(xml, assets)
        mujoco.mj_saveLastXML(str(path), self.model)
        for fname, payload in assets.items():
            (path.parent / fname).write_bytes(payload)
        return path
