"""The contract every benchmark scene fulfils.

A scene owns two things that never mix: the *dynamics* of the benchmark (numpy, pymunk, MuJoCo or
ogbench, exactly as the image benchmark steps them) and a MuJoCo *geometry* model that a range
sensor casts rays into. ``pose(state)`` writes a state into the geometry only, so sensing a goal or
re-sensing a recorded dataset never disturbs the physics.

Every scene treats input the same way. Actions are clipped to the action space [-1, 1] before they
reach the dynamics, so in-range actions step exactly as the benchmark does and an action of 1000
acts as 1. A start state that the scene cannot be in (outside the arena, inside a wall, a value
MuJoCo cannot integrate, ...) is refused with a ``ValueError`` naming the reason, and so is a step
during which MuJoCo gives up on the simulation, rather than carrying on from the state MuJoCo
silently resets to.
"""

from __future__ import annotations

import abc
import contextlib
import warnings
from dataclasses import dataclass

import mujoco
import numpy as np

__all__ = ["Mount", "Scene", "check_simulable", "oblique_mount", "render_rgb", "refuse_resets"]


@dataclass(frozen=True)
class Mount:
    """Where the range sensor sits: an eye, the world point it looks at and a vertical field of view.

    ``camera`` names a camera of the geometry model instead; its pose and fovy then win.
    """

    eye: tuple[float, float, float] = (0.0, 0.0, 1.0)
    lookat: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fovy_deg: float = 45.0
    max_range: float = 10.0
    camera: str | None = None


def oblique_mount(radius: float, max_range: float) -> Mount:
    """The derived oblique pose: eye at 2.5 R on the 45° azimuth / 45° elevation bearing.

    The field of view ``2 asin(R / d)`` just holds the scene's bounding sphere, so no pose is tuned by
    hand (paper, Appendix C).

    Examples:
        >>> m = oblique_mount(np.hypot(1.12 * np.sqrt(2), 0.20), 8.0)
        >>> [round(v, 4) for v in m.eye], round(m.fovy_deg, 3)
        ([1.9956, 1.9956, 2.8222], 47.156)
    """
    d = 2.5 * radius
    el = az = np.pi / 4
    eye = (d * np.cos(el) * np.cos(az), d * np.cos(el) * np.sin(az), d * np.sin(el))
    return Mount(eye=tuple(float(v) for v in eye), lookat=(0.0, 0.0, 0.0),
                 fovy_deg=float(np.degrees(2 * np.arcsin(radius / d))), max_range=max_range)


def render_rgb(model: mujoco.MjModel, data: mujoco.MjData, camera, size: int) -> np.ndarray | None:
    """One RGB picture of posed geometry, or None where this machine has no OpenGL.

    The renderer is made and closed per picture: pictures are rare, and two live EGL contexts of
    different models crash some drivers.
    """
    try:
        with warnings.catch_warnings():  # glfw warns before failing on a machine without a display
            warnings.simplefilter("ignore")
            renderer = mujoco.Renderer(model, size, size)
    except Exception:  # no usable OpenGL platform
        return None
    try:
        renderer.update_scene(data, camera=camera)
        return renderer.render().copy()
    finally:
        renderer.close()


# MuJoCo's test for a value it cannot integrate (mju_isBad: NaN, inf or beyond mjMAXVAL). Meeting one
# in qpos, qvel or qacc, mj_step warns, resets the data to the model's initial state and carries on.
_RESET_WARNINGS = (("qpos", mujoco.mjtWarning.mjWARN_BADQPOS), ("qvel", mujoco.mjtWarning.mjWARN_BADQVEL),
                   ("qacc", mujoco.mjtWarning.mjWARN_BADQACC))


def _first_bad(values) -> int | None:
    bad = np.flatnonzero(~np.isfinite(values) | (np.abs(values) > mujoco.mjMAXVAL))
    return int(bad[0]) if bad.size else None


def check_simulable(name: str, model: mujoco.MjModel, probe: mujoco.MjData, qpos, qvel) -> None:
    """Refuse a state that MuJoCo would reset on its next step.

    That is a qpos or qvel beyond MuJoCo's limit of 1e10, or one whose forward dynamics give such an
    acceleration. ``probe`` is scratch data: the forward pass runs there, so a refusal leaves the
    scene's physics as it was.
    """
    qpos, qvel = np.asarray(qpos, np.float64), np.asarray(qvel, np.float64)
    for field, values in (("qpos", qpos), ("qvel", qvel)):
        i = _first_bad(values)
        if i is not None:
            raise ValueError(f"{name}: state {field}[{i}] = {values[i]:g} is beyond MuJoCo's limit of "
                             f"{mujoco.mjMAXVAL:g}; MuJoCo would reset the simulation on its first step")
    probe.qpos[:], probe.qvel[:] = qpos, qvel
    probe.qacc_warmstart[:] = 0.0
    mujoco.mj_forward(model, probe)
    i = _first_bad(probe.qacc)
    if i is not None:
        raise ValueError(f"{name}: the state's forward dynamics give qacc[{i}] = {probe.qacc[i]:g}, beyond "
                         f"MuJoCo's limit of {mujoco.mjMAXVAL:g}; MuJoCo would reset the simulation on "
                         "its first step")


@contextlib.contextmanager
def refuse_resets(name: str, data: mujoco.MjData):
    """Raise ``ValueError`` if MuJoCo reset ``data`` for a bad qpos, qvel or qacc inside the block.

    MuJoCo's own reaction is a warning and a reset to the model's initial state; carrying on from
    there would hand back a trajectory that the state and the actions never produced.
    """
    # The counters are cleared rather than compared: the reset itself zeroes them before counting
    # the warning, so a second divergence would leave the count unchanged. They are diagnostics
    # only; no step reads them.
    for _, w in _RESET_WARNINGS:
        data.warning[w].number = 0
    yield
    for field, w in _RESET_WARNINGS:
        if data.warning[w].number:
            raise ValueError(f"{name}: the simulation diverged during the step (NaN, inf or a value "
                             f"beyond {mujoco.mjMAXVAL:g} in {field}) and MuJoCo reset it to the "
                             "model's initial state; reset the episode from a state that can be "
                             "simulated")


class Scene(abc.ABC):
    """One benchmark scene: dynamics, success rule, 3-D target and sensor geometry.

    Subclasses set the class attributes and implement the abstract methods. States are float64
    vectors of length ``state_dim`` in the layouts of docs/scenes.md; ``goal_state`` has the same layout.

    Input rules, the same in every scene: ``step`` clips the action to [-1, 1] (``clip_action``), so
    the benchmark's dynamics hold for in-range actions bit for bit and an out-of-range action acts
    as the nearest in-range one; ``set_state`` refuses a state the scene cannot be in with a
    ``ValueError`` naming why (``check_physical``); a MuJoCo scene's ``step`` raises ``ValueError``
    where MuJoCo would reset a diverged simulation. Goal states are only checked for shape and
    finite values: a goal is compared and posed, never simulated, and the benchmark itself draws
    goals a start could not take (Two-Room goals inside the wall).
    """

    name: str
    action_dim: int
    state_dim: int
    target_dim: int
    max_episode_steps: int
    mount: Mount

    def __init__(self) -> None:
        self.goal_state: np.ndarray | None = None

    # -- geometry --------------------------------------------------------------------------------
    @property
    @abc.abstractmethod
    def model(self) -> mujoco.MjModel:
        """The MuJoCo model the sensor casts into (goal markers absent or invisible)."""

    @abc.abstractmethod
    def pose(self, state: np.ndarray) -> mujoco.MjData:
        """Return the geometry data posed at ``state`` (kinematics only, physics untouched)."""

    @property
    def ground_geoms(self) -> tuple[int, ...]:
        """Geom ids that count as ground in scan statistics."""
        return (mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "ground"),)

    # -- dynamics --------------------------------------------------------------------------------
    @abc.abstractmethod
    def sample_task(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Draw a start state and a goal state as the benchmark does."""

    @abc.abstractmethod
    def set_state(self, state: np.ndarray) -> None:
        """Put the simulator into ``state`` exactly (``get_state`` then returns it bit for bit).

        Raises ``ValueError`` where ``check_physical`` refuses the state; the simulator then keeps
        the state it had.
        """

    @abc.abstractmethod
    def get_state(self) -> np.ndarray:
        """The current full physical state, float64."""

    @abc.abstractmethod
    def step(self, action: np.ndarray) -> bool:
        """Advance one env step with the action clipped to [-1, 1]; return whether the goal was reached."""

    @abc.abstractmethod
    def success(self, state: np.ndarray, goal_state: np.ndarray) -> bool:
        """The scene's success rule comparing a state with a goal state."""

    @abc.abstractmethod
    def success_margin(self, state: np.ndarray, goal_state: np.ndarray) -> float:
        """How far ``state`` is from meeting the success rule, in units of its tolerances: the largest
        ratio of an error to its tolerance, so the rule holds below 1 (Cube: at 1 too). A graded
        form of :meth:`success` that a search can descend (``scripts/oracle_plan.py --costs margin``)."""

    @abc.abstractmethod
    def target_world(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The 3-D target of ``state`` in the world frame: ``(points (k, 3), directions (m, 3))``.

        Points are transformed into the sensor frame with translation, directions (headings) by the
        rotation only; concatenated they make the ``target_dim``-vector of docs/goals.md.
        """

    # -- helpers shared by all scenes ------------------------------------------------------------
    def check_state(self, state, what: str = "state") -> np.ndarray:
        """Validate a state vector and return it as float64."""
        arr = np.asarray(state, dtype=np.float64)
        if arr.shape != (self.state_dim,):
            raise ValueError(
                f"{self.name}: {what} must have shape ({self.state_dim},), got {tuple(arr.shape)}"
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{self.name}: {what} contains NaN or inf: {arr}")
        return arr

    def check_physical(self, state: np.ndarray) -> None:
        """Raise ``ValueError`` naming why the scene cannot be in ``state`` (a checked state vector).

        The base scene accepts every finite state; scenes with states that cannot exist override it.
        """

    def clip_action(self, action) -> np.ndarray:
        """Validate an action vector and return it clipped to the action space [-1, 1], as float64.

        Clipping leaves an in-range action bit for bit as given, so the benchmark's dynamics are
        untouched there; beyond the range every scene acts on the nearest in-range action, which is
        also what a planner that clamps its raw actions expects.
        """
        arr = np.asarray(action, dtype=np.float64)
        if arr.shape != (self.action_dim,):
            raise ValueError(
                f"{self.name}: action must have shape ({self.action_dim},), got {tuple(arr.shape)}"
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{self.name}: action contains NaN or inf: {arr}")
        return np.clip(arr, -1.0, 1.0)

    def reset_to(self, state: np.ndarray, goal_state: np.ndarray) -> None:
        """Start an episode from a given state toward a given goal."""
        goal = self.check_state(goal_state, "goal_state")
        self.set_state(self.check_state(state))
        self.goal_state = goal.copy()

    def render(self, state: np.ndarray) -> np.ndarray | None:
        """An RGB picture of the simulator at ``state`` (H, W, 3) uint8, or None if it has no view."""
        return None
