"""Push-T: a kinematic pusher shoves a T-shaped block on a 512 px table (pymunk dynamics).

The dynamics reproduce the image benchmark substep for substep (docs/scenes.md): a fresh pymunk space is
built on every ``set_state`` so that no contact or solver cache of an earlier trajectory leaks into
the next one, and stepped once after the state is written, as the benchmark restores a state. A
light MuJoCo scene mirrors the table, its walls, the T and the pusher as geometry (mocap bodies,
never stepped) so that a range sensor has something to see. Actions are clipped to [-1, 1].
"""

from __future__ import annotations

import atexit
import gc
import weakref

import mujoco
import numpy as np
import pymunk

from envs.scene import Scene, oblique_mount

__all__ = ["PushT", "px_to_world"]

PX = 0.005  # metres per pixel in the mirror scene
CANVAS = 512.0
CENTRE = 256.0
TWO_PI = 2.0 * np.pi

# Dynamics (the benchmark's constants).
DT = 0.01
N_SUBSTEPS = 10
K_P, K_V = 100.0, 20.0
ACTION_SCALE = 100.0
AGENT_RADIUS = 15.0
WALL_RADIUS = 2.0
WALLS = (((5, 506), (5, 5)), ((5, 5), (506, 5)), ((506, 5), (506, 506)), ((5, 506), (506, 506)))
BLOCK_MASS, BLOCK_MOMENT = 1.0, 3000.0  # 2 x moment_for_poly(1, bar) about the body origin
BLOCK_COG = (0.0, 45.0)  # mean of the bar's and the stem's centroids, body coordinates
SCALE, LENGTH = 30.0, 4.0
BAR = [(-LENGTH * SCALE / 2, SCALE), (LENGTH * SCALE / 2, SCALE), (LENGTH * SCALE / 2, 0.0),
       (-LENGTH * SCALE / 2, 0.0)]
STEM = [(-SCALE / 2, SCALE), (-SCALE / 2, LENGTH * SCALE), (SCALE / 2, LENGTH * SCALE),
        (SCALE / 2, SCALE)]
# The two parts as axis-aligned rectangles in body coordinates: (u0, u1, v0, v1), px.
BAR_RECT = (-60.0, 60.0, 0.0, 30.0)
STEM_RECT = (-15.0, 15.0, 30.0, 120.0)
# Where the benchmark's _setup() creates the bodies before a state is written into them.
SETUP_AGENT, SETUP_BLOCK = (256.0, 400.0), (256.0, 300.0)

# Task distribution and success rule.
AGENT_RANGE, BLOCK_RANGE = (50.0, 450.0), (100.0, 400.0)
SUCCESS_PX = 20.0
SUCCESS_ANGLE = np.pi / 9

# Mirror geometry.
BLOCK_HEIGHT = AGENT_HEIGHT = 0.15
# The ground reaches half a canvas beyond the walls (half-size = the canvas's width, 2.56 m), as in
# Two-Room: the oblique sensor then sees ~2000 misses and ~98 % ground per frame (paper Table 1).
# A ground cut at the canvas edge (1.28 m) would leave ~6800 of the 10k rays without a return.
GROUND_HALF = CANVAS * PX
TARGET_Z = 0.075

# Render colours (the benchmark's named pygame colours).
BACKGROUND = (255, 255, 255)
WALL_RGB = (211, 211, 211)  # LightGray
BLOCK_RGB = (119, 136, 153)  # LightSlateGray
AGENT_RGB = (65, 105, 225)  # RoyalBlue
GOAL_RGB = (144, 238, 144)  # LightGreen


def px_to_world(p) -> np.ndarray:
    """Canvas pixels (y down) to mirror-scene metres (y up, canvas centred on the origin).

    Examples:
        >>> px_to_world([256.0, 56.0])
        array([0., 1.])
    """
    p = np.asarray(p, dtype=np.float64)
    return np.stack([(p[..., 0] - CENTRE) * PX, (CENTRE - p[..., 1]) * PX], -1)


def wrap_angle(a):
    """An angle difference wrapped to [-π, π)."""
    return (np.asarray(a, dtype=np.float64) + np.pi) % TWO_PI - np.pi


def _box_geom(name, rect, rgba):
    # Body coordinates (u, v) px map to mocap-frame metres (u, -v) * PX (the y flip).
    u0, u1, v0, v1 = rect
    cx, cy = (u0 + u1) / 2 * PX, -(v0 + v1) / 2 * PX
    return (f'<geom name="{name}" type="box" pos="{cx} {cy} {BLOCK_HEIGHT / 2}" '
            f'size="{(u1 - u0) / 2 * PX} {(v1 - v0) / 2 * PX} {BLOCK_HEIGHT / 2}" rgba="{rgba}"/>')


def _mirror_xml() -> str:
    walls = []
    for i, (a, b) in enumerate(WALLS):
        (ax, ay), (bx, by) = px_to_world([a, b])
        walls.append(f'<geom name="wall_{i}" type="capsule" size="{WALL_RADIUS * PX}" '
                     f'fromto="{ax} {ay} {WALL_RADIUS * PX} {bx} {by} {WALL_RADIUS * PX}" '
                     f'rgba="0.83 0.83 0.83 1"/>')
    half = GROUND_HALF
    block_rgba = "0.47 0.53 0.6 1"
    return f"""
<mujoco model="pusht_mirror">
  <option><flag contact="disable" gravity="disable"/></option>
  <worldbody>
    <geom name="ground" type="plane" size="{half} {half} 0.1" rgba="0.95 0.95 0.95 1"/>
    {' '.join(walls)}
    <body name="block" mocap="true" pos="0 0 0">
      {_box_geom("block_bar", BAR_RECT, block_rgba)}
      {_box_geom("block_stem", STEM_RECT, block_rgba)}
    </body>
    <body name="agent" mocap="true" pos="0 0 0">
      <geom name="agent" type="cylinder" pos="0 0 {AGENT_HEIGHT / 2}"
            size="{AGENT_RADIUS * PX} {AGENT_HEIGHT / 2}" rgba="0.25 0.41 0.88 1"/>
    </body>
  </worldbody>
</mujoco>"""


def _in_tee(xx, yy, pose) -> np.ndarray:
    """Mask of canvas points (px) inside the T at ``pose`` = (x, y, angle)."""
    x, y, ang = (float(v) for v in pose)
    c, s = np.cos(ang), np.sin(ang)
    dx, dy = xx - x, yy - y
    u, v = c * dx + s * dy, -s * dx + c * dy  # world -> body: R(angle)^T
    mask = np.zeros(np.shape(xx), bool)
    for u0, u1, v0, v1 in (BAR_RECT, STEM_RECT):
        mask |= (u >= u0) & (u <= u1) & (v >= v0) & (v <= v1)
    return mask


# Scenes whose pymunk space is still alive. pymunk frees a space in a finaliser that needs its module
# globals, which interpreter teardown clears first: a scene alive at exit printed a traceback.
_LIVE: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _free_spaces() -> None:
    for scene in list(_LIVE):
        scene._space = scene._agent = scene._block = None
    gc.collect()


class PushT(Scene):
    """Push-T with the benchmark's pymunk dynamics.

    ``state`` = agent xy, block xy (the T body's origin, centre of the bar's top edge), block angle
    mod 2π, agent velocity (px, rad, px/s); goal states have the same layout. ``set_state`` takes the
    block's angle unreduced (a recording's raw angle restores it bit for bit) and ``get_state`` then
    returns the state as written, angle mod 2π. Actions are relative: the PD target of one env step
    is ``agent_xy + 100 a``, computed in the action's precision as the benchmark does (float32
    actions, as its ``World`` passes them, round the PD arithmetic to float32). The benchmark does
    not clip; this scene clips ``a`` to [-1, 1] like every other scene, which leaves in-range actions
    bit for bit as they are and keeps an action of 1000 from throwing the pusher 30,000 px.

    Every finite state is accepted: none is impossible. The pusher is kinematic and passes through
    the walls, it can push the T through them too, and the benchmark's own starts overlap the T
    with a wall (about 5 % of them) or with the pusher.

    Examples:
        >>> scene = PushT()
        >>> start = np.array([100.0, 100.0, 256.0, 256.0, 0.0, 0.0, 0.0])
        >>> scene.reset_to(start, start)
        >>> scene.step(np.array([0.0, 0.0]))
        True
        >>> scene.get_state()
        array([100., 100., 256., 256.,   0.,   0.,   0.])
        >>> scene.step(np.array([1.0, 0.0]))
        False
        >>> np.round(scene.get_state()[[0, 5]], 3)
        array([129.567, 374.148])
    """

    name = "pusht"
    action_dim = 2
    state_dim = 7
    target_dim = 9
    max_episode_steps = 300
    mount = oblique_mount(float(np.hypot(1.28 * np.sqrt(2), BLOCK_HEIGHT)), max_range=12.0)

    def __init__(self) -> None:
        super().__init__()
        self._model = mujoco.MjModel.from_xml_string(_mirror_xml())
        self._data = mujoco.MjData(self._model)
        bid = lambda n: mujoco.mj_name2id(self._model, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
        self._block_mocap = int(self._model.body_mocapid[bid("block")])
        self._agent_mocap = int(self._model.body_mocapid[bid("agent")])
        self._space: pymunk.Space | None = None
        self._agent: pymunk.Body | None = None
        self._block: pymunk.Body | None = None
        self._exact: np.ndarray | None = None  # the state last written, until the next step
        _LIVE.add(self)
        self.set_state(np.array([*SETUP_AGENT, *SETUP_BLOCK, 0.0, 0.0, 0.0]))

    # -- geometry --------------------------------------------------------------------------------
    @property
    def model(self) -> mujoco.MjModel:
        return self._model

    def pose(self, state) -> mujoco.MjData:
        s = self.check_state(state)
        (ax, ay), (bx, by) = px_to_world([s[0:2], s[2:4]])
        half = -0.5 * float(s[4])  # world heading is -angle (y flip)
        self._data.mocap_pos[self._agent_mocap] = (ax, ay, 0.0)
        self._data.mocap_pos[self._block_mocap] = (bx, by, 0.0)
        self._data.mocap_quat[self._block_mocap] = (np.cos(half), 0.0, 0.0, np.sin(half))
        mujoco.mj_kinematics(self._model, self._data)
        return self._data

    @property
    def ground_geoms(self) -> tuple[int, ...]:
        return (mujoco.mj_name2id(self._model, mujoco.mjtObj.mjOBJ_GEOM, "ground"),)

    # -- dynamics --------------------------------------------------------------------------------
    def _build_space(self) -> None:
        """A fresh space built in the benchmark's order: walls, agent, block."""
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.damping = 0.0
        walls = []
        for a, b in WALLS:
            seg = pymunk.Segment(space.static_body, a, b, WALL_RADIUS)
            seg.friction, seg.elasticity = 0.0, 0.0
            walls.append(seg)
        space.add(*walls)

        agent = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        agent.position = SETUP_AGENT
        circle = pymunk.Circle(agent, AGENT_RADIUS)
        circle.friction, circle.elasticity = 0.0, 0.0
        space.add(agent, circle)

        block = pymunk.Body(BLOCK_MASS, BLOCK_MOMENT)
        parts = [pymunk.Poly(block, BAR), pymunk.Poly(block, STEM)]
        for p in parts:
            p.friction, p.elasticity = 0.0, 0.0
        block.center_of_gravity = BLOCK_COG
        block.position = SETUP_BLOCK
        block.angle = 0.0
        space.add(block, *parts)
        self._space, self._agent, self._block = space, agent, block

    def sample_task(self, rng):
        def draw() -> np.ndarray:
            agent = rng.uniform(*AGENT_RANGE, size=2)
            block = rng.uniform(*BLOCK_RANGE, size=2)
            angle = float(rng.uniform(-np.pi, np.pi)) % TWO_PI
            return np.array([agent[0], agent[1], block[0], block[1], angle, 0.0, 0.0])

        start = draw()
        return start, draw()

    def set_state(self, state) -> None:
        s = self.check_state(state).copy()
        raw_angle = float(s[4])
        s[4] = raw_angle % TWO_PI
        if s[4] >= TWO_PI:  # a tiny negative angle rounds up to 2π
            s[4] = 0.0
        self._build_space()
        self._agent.velocity = (float(s[5]), float(s[6]))
        self._agent.position = (float(s[0]), float(s[1]))
        # Angle first: setting the angle turns the body about its centre of gravity. The angle is
        # written as given, not reduced: cos and sin of θ and of θ mod 2π differ in the last bit,
        # which a contact amplifies, so only the raw angle of a recording restores it exactly.
        self._block.angle = raw_angle
        self._block.position = (float(s[2]), float(s[3]))
        self._block.velocity = (0.0, 0.0)
        self._block.angular_velocity = 0.0
        # As the benchmark's _set_state: one step after writing indexes the shapes at their new
        # poses and records the resting contacts, which fixes the order in which contact pairs reach
        # the solver on the next steps; without it a replay leaves the recording once the T touches
        # a wall.
        self._space.step(DT)
        # The state reads back as written: the step has moved the agent by velocity·dt, and pymunk
        # keeps the centre of gravity, so reading the origin back can differ in the last bit.
        self._exact = s

    def get_state(self) -> np.ndarray:
        if self._exact is not None:
            return self._exact.copy()
        a, b = self._agent, self._block
        return np.array([a.position.x, a.position.y, b.position.x, b.position.y,
                         b.angle % TWO_PI, a.velocity.x, a.velocity.y], dtype=np.float64)

    def step(self, action) -> bool:
        a = self.clip_action(action)
        if np.asarray(action).dtype == np.float32:
            a = a.astype(np.float32)
        # Python floats meet numpy scalars of the action's dtype here exactly as in the benchmark's
        # Vec2d arithmetic, so a float32 action gets its float32 rounding (numpy >= 2 keeps the PD
        # target, acceleration and velocity increment in float32) and a float64 one none.
        scaled = a * ACTION_SCALE
        pos = self._agent.position
        tx, ty = pos.x + scaled[0], pos.y + scaled[1]
        self._exact = None
        for _ in range(N_SUBSTEPS):
            p, v = self._agent.position, self._agent.velocity
            ax = K_P * (tx - p.x) - K_V * v.x
            ay = K_P * (ty - p.y) - K_V * v.y
            self._agent.velocity = (v.x + ax * DT, v.y + ay * DT)
            self._space.step(DT)
        if self.goal_state is None:
            return False
        return self.success(self.get_state(), self.goal_state)

    def success(self, state, goal_state) -> bool:
        s = self.check_state(state)
        g = self.check_state(goal_state, "goal_state")
        close = np.linalg.norm(g[:4] - s[:4]) < SUCCESS_PX
        return bool(close and abs(float(wrap_angle(g[4] - s[4]))) < SUCCESS_ANGLE)

    def success_margin(self, state, goal_state) -> float:
        s = self.check_state(state)
        g = self.check_state(goal_state, "goal_state")
        return max(float(np.linalg.norm(g[:4] - s[:4])) / SUCCESS_PX,
                   abs(float(wrap_angle(g[4] - s[4]))) / SUCCESS_ANGLE)

    def target_world(self, state):
        s = self.check_state(state)
        (ax, ay), (bx, by) = px_to_world([s[0:2], s[2:4]])
        heading = -float(s[4])
        points = np.array([[ax, ay, TARGET_Z], [bx, by, TARGET_Z]])
        return points, np.array([[np.cos(heading), np.sin(heading), 0.0]])

    def render(self, state, size: int = 256) -> np.ndarray:
        """The benchmark's top-down view (goal T, walls, pusher, T), ``size`` x ``size`` RGB."""
        s = self.check_state(state)
        img = np.empty((size, size, 3), np.uint8)
        img[:] = BACKGROUND
        yy, xx = (np.mgrid[0:size, 0:size] + 0.5) * (CANVAS / size)
        if self.goal_state is not None:
            g = self.goal_state
            img[_in_tee(xx, yy, (g[2], g[3], g[4]))] = GOAL_RGB
        walls = np.zeros((size, size), bool)
        for (x0, y0), (x1, y1) in WALLS:
            px0, px1 = np.clip(xx, min(x0, x1), max(x0, x1)), np.clip(yy, min(y0, y1), max(y0, y1))
            walls |= (xx - px0) ** 2 + (yy - px1) ** 2 <= WALL_RADIUS ** 2 + 1.0
        img[walls] = WALL_RGB
        img[(xx - s[0]) ** 2 + (yy - s[1]) ** 2 <= AGENT_RADIUS ** 2] = AGENT_RGB
        img[_in_tee(xx, yy, s[2:5])] = BLOCK_RGB
        return img
