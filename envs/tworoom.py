"""Two-Room: a point agent in a 224 px arena split by a wall with one door (pure numpy dynamics).

The dynamics reproduce the image benchmark step for step (float32, docs/scenes.md). A light MuJoCo scene
mirrors the agent as a mocap cylinder so that a range sensor has something to see; it never steps.
Actions are clipped to [-1, 1]; a start outside the arena or inside the wall is refused.
"""

from __future__ import annotations

import mujoco
import numpy as np

from envs.scene import Scene, oblique_mount

__all__ = ["TwoRoom"]

PX = 0.01  # metres per pixel in the mirror scene
ARENA = 224.0
SPEED = np.float32(5.0)
RADIUS = 7.0
WALL_X, WALL_HALF = 112.0, 5.0
DOOR_Y, DOOR_HALF, DOOR_MARGIN = 49.0, 14.0, 1.75
BORDER_LO, BORDER_HI = np.float32(14.0 + RADIUS), np.float32(210.0 - RADIUS)
FLOOR_LO, FLOOR_HI = 14.0, 210.0  # the border walls' inner faces: where an agent's centre can be
SUCCESS_PX = 16.0
WALL_HEIGHT, AGENT_HEIGHT = 0.20, 0.12


def px_to_world(p) -> np.ndarray:
    """Pixel coordinates (y down) to mirror-scene metres (y up, arena centred on the origin)."""
    p = np.asarray(p, dtype=np.float64)
    return np.stack([(p[..., 0] - ARENA / 2) * PX, (ARENA / 2 - p[..., 1]) * PX], -1)


def _box(name, x0, x1, y0, y1, h, rgba="0.55 0.55 0.6 1"):
    (cx, cy), = px_to_world([[(x0 + x1) / 2, (y0 + y1) / 2]])
    return (f'<geom name="{name}" type="box" pos="{cx} {cy} {h / 2}" '
            f'size="{(x1 - x0) / 2 * PX} {(y1 - y0) / 2 * PX} {h / 2}" rgba="{rgba}"/>')


def _mirror_xml() -> str:
    door0, door1 = DOOR_Y - DOOR_HALF, DOOR_Y + DOOR_HALF
    walls = [
        _box("wall_left", 0, 14, 0, ARENA, WALL_HEIGHT),
        _box("wall_right", 210, ARENA, 0, ARENA, WALL_HEIGHT),
        _box("wall_top", 14, 210, 0, 14, WALL_HEIGHT),
        _box("wall_bottom", 14, 210, 210, ARENA, WALL_HEIGHT),
        _box("wall_mid_a", WALL_X - WALL_HALF, WALL_X + WALL_HALF, 14, door0, WALL_HEIGHT),
        _box("wall_mid_b", WALL_X - WALL_HALF, WALL_X + WALL_HALF, door1, 210, WALL_HEIGHT),
    ]
    # The ground reaches half an arena beyond the walls (half-size = the arena's full width): the
    # oblique sensor then sees ~2000 misses and ~80 % ground per frame, the paper's Table 1.
    half = ARENA * PX
    return f"""
<mujoco model="tworoom_mirror">
  <option><flag contact="disable" gravity="disable"/></option>
  <worldbody>
    <geom name="ground" type="plane" size="{half} {half} 0.1" rgba="0.85 0.85 0.8 1"/>
    {' '.join(walls)}
    <body name="agent" mocap="true" pos="0 0 {AGENT_HEIGHT / 2}">
      <geom name="agent" type="cylinder" size="{RADIUS * PX} {AGENT_HEIGHT / 2}" rgba="0.9 0.2 0.2 1"/>
    </body>
  </worldbody>
</mujoco>"""


class TwoRoom(Scene):
    """Two-Room with the benchmark's dynamics; ``state`` = agent xy (px), goal = target xy (px).

    ``step`` clips the action to [-1, 1], as the benchmark does. ``set_state`` refuses an agent
    whose centre lies outside the arena (beyond the border walls' inner faces at 14 and 210 px) or
    that overlaps the central wall outside the door; goals are not held to this, since the
    benchmark draws them anywhere in [14, 209]², the wall included.

    Examples:
        >>> scene = TwoRoom()
        >>> scene.reset_to(np.array([50.0, 100.0]), np.array([60.0, 100.0]))
        >>> scene.step(np.array([1.0, 0.0]))
        True
        >>> scene.get_state()
        array([ 55., 100.])
    """

    name = "tworoom"
    action_dim = 2
    state_dim = 2
    target_dim = 3
    max_episode_steps = 100
    mount = oblique_mount(float(np.hypot(1.12 * np.sqrt(2), WALL_HEIGHT)), max_range=8.0)

    def __init__(self) -> None:
        super().__init__()
        self._model = mujoco.MjModel.from_xml_string(_mirror_xml())
        self._data = mujoco.MjData(self._model)
        self._pos = np.zeros(2, np.float32)

    @property
    def model(self) -> mujoco.MjModel:
        return self._model

    def pose(self, state) -> mujoco.MjData:
        xy = px_to_world(self.check_state(state))
        self._data.mocap_pos[0] = (xy[0], xy[1], AGENT_HEIGHT / 2)
        mujoco.mj_kinematics(self._model, self._data)
        return self._data

    @property
    def ground_geoms(self) -> tuple[int, ...]:
        return (mujoco.mj_name2id(self._model, mujoco.mjtObj.mjOBJ_GEOM, "ground"),)

    @staticmethod
    def in_wall(xy) -> bool:
        """Whether an agent centred at ``xy`` (px) overlaps the wall outside the door band."""
        band = DOOR_Y - DOOR_HALF - DOOR_MARGIN <= xy[1] <= DOOR_Y + DOOR_HALF + DOOR_MARGIN
        return abs(float(xy[0]) - WALL_X) < WALL_HALF + RADIUS and not band

    def sample_task(self, rng):
        while True:
            start = rng.uniform(14.0, 209.0, size=2).astype(np.float32)
            if not self.in_wall(start):
                break
        goal = rng.uniform(14.0, 209.0, size=2).astype(np.float32)
        return start.astype(np.float64), goal.astype(np.float64)

    def check_physical(self, state) -> None:
        """Refuse an agent outside the arena or inside the central wall.

        Neither can occur: the benchmark draws starts in [14, 209]² clear of the wall, and a step
        never leaves [21, 203]² nor ends inside the wall (a blocked move snaps back out of it).
        """
        xy = np.asarray(state, np.float64).astype(np.float32)  # the precision the dynamics hold it in
        if np.any((xy < FLOOR_LO) | (xy > FLOOR_HI)):
            raise ValueError(f"tworoom: state {np.asarray(state).tolist()} is outside the arena: the "
                             f"agent's centre must lie in [{FLOOR_LO:g}, {FLOOR_HI:g}] px on both axes")
        if self.in_wall(xy):
            band = (DOOR_Y - DOOR_HALF - DOOR_MARGIN, DOOR_Y + DOOR_HALF + DOOR_MARGIN)
            raise ValueError(f"tworoom: state {np.asarray(state).tolist()} puts the agent (radius "
                             f"{RADIUS:g} px) inside the central wall at x = {WALL_X:g} ± {WALL_HALF:g} px, "
                             f"outside the door (y in [{band[0]:g}, {band[1]:g}] px)")

    def set_state(self, state) -> None:
        s = self.check_state(state)
        self.check_physical(s)
        self._pos = s.astype(np.float32)

    def get_state(self) -> np.ndarray:
        return self._pos.astype(np.float64)

    def step(self, action) -> bool:
        a = self.clip_action(action).astype(np.float32)
        new = self._pos + a * SPEED
        if self.in_wall(new):
            # A blocked move snaps to the side the agent came from and keeps the proposed y.
            edge = WALL_X - WALL_HALF - RADIUS - 0.5 if self._pos[0] < WALL_X else WALL_X + WALL_HALF + RADIUS + 0.5
            new[0] = np.float32(edge)
        self._pos = np.clip(new, BORDER_LO, BORDER_HI).astype(np.float32)
        return self.success(self.get_state(), self.goal_state)

    def success(self, state, goal_state) -> bool:
        return bool(np.linalg.norm(np.asarray(state) - np.asarray(goal_state)) < SUCCESS_PX)

    def success_margin(self, state, goal_state) -> float:
        return float(np.linalg.norm(np.asarray(state) - np.asarray(goal_state)) / SUCCESS_PX)

    def target_world(self, state):
        xy = px_to_world(self.check_state(state))
        return np.array([[xy[0], xy[1], 0.06]]), np.zeros((0, 3))

    def render(self, state) -> np.ndarray:
        """The benchmark's top-down view, drawn at 1 px per arena pixel."""
        img = np.full((224, 224, 3), 235, np.uint8)
        yy, xx = np.mgrid[0:224, 0:224] + 0.5
        img[(xx < 14) | (xx > 210) | (yy < 14) | (yy > 210)] = (120, 120, 140)
        door = (yy >= DOOR_Y - DOOR_HALF) & (yy <= DOOR_Y + DOOR_HALF)
        img[(abs(xx - WALL_X) <= WALL_HALF) & ~door] = (120, 120, 140)
        if self.goal_state is not None:
            g = self.goal_state
            img[(xx - g[0]) ** 2 + (yy - g[1]) ** 2 <= RADIUS ** 2] = (60, 170, 60)
        s = np.asarray(state)
        img[(xx - s[0]) ** 2 + (yy - s[1]) ** 2 <= RADIUS ** 2] = (220, 50, 50)
        return img
