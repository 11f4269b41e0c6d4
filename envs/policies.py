"""Data-collection policies, one per scene (docs/datasets.md), numpy only.

Every policy has the same two-call interface: ``reset(scene, rng)`` right after
``scene.reset_to(start, goal)``, then ``act(scene, rng)`` once per env step for the scene's current state.
Actions are float64 vectors of shape ``(scene.action_dim,)`` inside [-1, 1]. All randomness is drawn from
the ``rng`` argument, so an episode is a function of the task and the seed alone.

- ``tworoom``: the benchmark's noisy goal-seeking expert (door centre first when the goal is in the other
  room), action noise 2.0, action-repeat probability 0.05.
- ``pusht``: a scripted quasi-static pushing expert: it scores contact points on the T's outline by how
  well a frictionless push there moves the T toward the goal pose, walks around the T to the best one and
  pushes; Gaussian action noise.
- ``reacher``: uniform random actions.
- ``cube``: ogbench's own scripted pick-and-place oracle (``CubePlanOracle`` with the noise of ogbench's
  "play" datasets, or ``CubeMarkovOracle`` with the Gaussian noise of its "noisy" datasets) fed with
  ``scene.info()``; ogbench's global ``np.random`` draws are seeded from ``rng``.
"""

from __future__ import annotations

import contextlib
import inspect

import numpy as np

__all__ = ["DataPolicy", "TwoRoomExpert", "PushTExpert", "ReacherRandom", "CubeOracle", "POLICIES",
           "make_policy"]


class DataPolicy:
    """A data-collection policy for one scene.

    Call ``reset`` once after ``scene.reset_to(start, goal)``, then ``act`` before every ``scene.step``.

    Examples:
        >>> from envs.tworoom import TwoRoom
        >>> scene, policy, rng = TwoRoom(), make_policy("tworoom"), np.random.default_rng(0)
        >>> scene.reset_to(*scene.sample_task(rng))
        >>> policy.reset(scene, rng)
        >>> actions = []
        >>> for _ in range(5):
        ...     actions.append(policy.act(scene, rng))
        ...     _ = scene.step(actions[-1])
        >>> a = np.stack(actions)
        >>> a.shape, a.dtype, bool(np.all(np.abs(a) <= 1.0))
        ((5, 2), dtype('float64'), True)
    """

    name: str = "base"

    def reset(self, scene, rng: np.random.Generator) -> None:
        """Start an episode; ``scene`` already holds the start state and ``scene.goal_state``."""

    def act(self, scene, rng: np.random.Generator) -> np.ndarray:
        """The action for the scene's current state: shape ``(scene.action_dim,)``, float64, in [-1, 1]."""
        raise NotImplementedError

    @staticmethod
    def _out(action, dim: int) -> np.ndarray:
        return np.clip(np.asarray(action, dtype=np.float64).reshape(dim), -1.0, 1.0)


# ------------------------------------------------------------------------------------------------------
# Two-Room
# ------------------------------------------------------------------------------------------------------
class TwoRoomExpert(DataPolicy):
    """The image benchmark's Two-Room expert: door centre first if the goal is in the other room.

    The unit direction toward the waypoint gets Gaussian noise of std ``action_noise``; with probability
    ``repeat_prob`` the previous action is emitted again instead; the result is clipped to [-1, 1]. The
    waypoint is the door centre (112, 49) while the agent is on the other side of the wall from the goal
    and farther than ``door_tol`` px from the door centre, the goal otherwise (the image benchmark's
    expert, whose own action repeat never fires because it does not keep its last action; here the
    repeat works as docs/datasets.md states).
    """

    name = "tworoom"

    def __init__(self, action_noise: float = 2.0, repeat_prob: float = 0.05, door_tol: float = 10.5):
        from envs.tworoom import DOOR_Y, WALL_X
        self.action_noise = float(action_noise)
        self.repeat_prob = float(repeat_prob)
        self.door_tol = float(door_tol)
        self.wall_x = float(WALL_X)
        self.door = np.array([WALL_X, DOOR_Y], dtype=np.float64)
        self._last: np.ndarray | None = None

    def reset(self, scene, rng) -> None:
        self._last = None

    def waypoint(self, agent: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Where the noise-free expert heads from ``agent`` toward ``goal`` (px)."""
        other_room = (agent[0] > self.wall_x) != (goal[0] > self.wall_x)
        if other_room and np.linalg.norm(self.door - agent) > self.door_tol:
            return self.door
        return goal

    def act(self, scene, rng) -> np.ndarray:
        agent = scene.get_state()
        goal = np.asarray(scene.goal_state, dtype=np.float64)
        d = self.waypoint(agent, goal) - agent
        n = float(np.linalg.norm(d))
        action = d / n if n > 1e-8 else np.zeros(2)
        if self.action_noise > 0:
            action = action + rng.normal(0.0, self.action_noise, size=2)
        if self._last is not None and self.repeat_prob > 0 and rng.uniform() < self.repeat_prob:
            action = self._last
        self._last = self._out(action, 2)
        return self._last.copy()


# ------------------------------------------------------------------------------------------------------
# Push-T
# ------------------------------------------------------------------------------------------------------
def _rot(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _segments_hit_rects(p0: np.ndarray, p1: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """Which segments ``p0[...]-p1[...]`` meet any of the axis-aligned rectangles ``rects`` (R, 4).

    Rectangles are (u0, u1, v0, v1); the test is Liang-Barsky clipping, vectorised over segments.

    Examples:
        >>> _segments_hit_rects(np.array([[-2.0, 0.0], [-2.0, 2.0]]), np.array([[2.0, 0.0], [2.0, 2.0]]),
        ...                     np.array([[-1.0, 1.0, -1.0, 1.0]])).tolist()
        [True, False]
    """
    p0 = np.asarray(p0, float)[..., None, :]
    p1 = np.asarray(p1, float)[..., None, :]
    d = p1 - p0
    x0, y0, dx, dy = p0[..., 0], p0[..., 1], d[..., 0], d[..., 1]
    u0, u1, v0, v1 = (rects[:, k] for k in range(4))
    P = np.stack(np.broadcast_arrays(-dx, dx, -dy, dy), -1)
    Q = np.stack(np.broadcast_arrays(x0 - u0, u1 - x0, y0 - v0, v1 - y0), -1)
    flat = np.abs(P) < 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        T = Q / np.where(flat, 1.0, P)
    t0 = np.max(np.where(~flat & (P < 0), T, 0.0), axis=-1)
    t1 = np.min(np.where(~flat & (P > 0), T, 1.0), axis=-1)
    hit = ~np.any(flat & (Q < 0), axis=-1) & (t0 <= t1)
    return np.any(hit, axis=-1)


def _tee_outline(step: float, agent_r: float):
    """Candidate contact points on the T's outline with outward normals, body coordinates.

    Points closer than the pusher's radius to a concave corner are left out (a pusher there would touch
    both faces), and so are the last 3 px before a convex corner (a push there slides off).
    """
    # (start, end, outward normal, concave ends) walking the outline.
    edges = [
        ((-60, 0), (60, 0), (0, -1), (False, False)),     # top of the bar
        ((60, 0), (60, 30), (1, 0), (False, False)),      # right end of the bar
        ((60, 30), (15, 30), (0, 1), (False, True)),      # underside of the bar, right
        ((15, 30), (15, 120), (1, 0), (True, False)),     # right of the stem
        ((15, 120), (-15, 120), (0, 1), (False, False)),  # foot of the stem
        ((-15, 120), (-15, 30), (-1, 0), (False, True)),  # left of the stem
        ((-15, 30), (-60, 30), (0, 1), (True, False)),    # underside of the bar, left
        ((-60, 30), (-60, 0), (-1, 0), (False, False)),   # left end of the bar
    ]
    pts, nrm = [], []
    for a, b, n, (conc_a, conc_b) in edges:
        a, b = np.asarray(a, float), np.asarray(b, float)
        length = float(np.linalg.norm(b - a))
        lo = agent_r + 1.0 if conc_a else 3.0
        hi = length - (agent_r + 1.0 if conc_b else 3.0)
        k = max(int(np.floor((hi - lo) / step)), 0) + 1
        for s in np.linspace(lo, hi, k):
            pts.append(a + (b - a) * s / length)
            nrm.append(n)
    return np.asarray(pts, float), np.asarray(nrm, float)


def _offset_ring(hull: np.ndarray, d: float, per_corner: int = 3) -> np.ndarray:
    """Points ``d`` outside a convex polygon, in order around it; each corner is rounded by an arc."""
    n = len(hull)
    centre = hull.mean(axis=0)
    out = []
    for k in range(n):
        prev, cur, nxt = hull[k - 1], hull[k], hull[(k + 1) % n]
        angles = []
        for a, b in ((prev, cur), (cur, nxt)):
            e = b - a
            nrm = np.array([e[1], -e[0]]) / np.linalg.norm(e)
            if nrm @ (a - centre) < 0:
                nrm = -nrm
            angles.append(np.arctan2(nrm[1], nrm[0]))
        da = (angles[1] - angles[0] + np.pi) % (2 * np.pi) - np.pi
        for t in np.linspace(0.0, 1.0, per_corner):
            ang = angles[0] + t * da
            out.append(cur + d * np.array([np.cos(ang), np.sin(ang)]))
    return np.asarray(out)


class PushTExpert(DataPolicy):
    """A scripted, noisy Push-T expert that moves and turns the T toward the goal pose.

    The T slides without friction and stops as soon as nothing pushes it (pymunk damping 0), so a push at
    outline point ``p`` with outward normal ``n`` moves it quasi-statically along ``f = -n`` and turns it by
    ``(p - com) x f / I``. Each candidate contact is scored by how well that motion matches the desired one
    (toward the goal's centre of mass, and toward the goal angle, with a ``spin_cost`` on turning once the
    angle is nearly right), less a little for the walk to it. The pusher keeps a chosen contact (in the
    T's body frame, so it follows the T) until a clearly better one appears or it has pushed there for
    ``commit`` steps. It walks to a contact along the shortest path of a visibility graph around the T
    (two rings of waypoints outside the T's convex hull, kept inside the walls; the T grown by the
    pusher's radius is the obstacle) and then pushes. Once the T is within ``place_px`` / ``place_rad``
    of the goal pose it walks to the goal's pusher position without touching it. Actions are relative PD
    targets, ``a = clip((waypoint - agent) / 100, -1, 1)``, plus Gaussian noise of std ``noise``.

    With ``noise_max`` each episode draws its own noise std uniformly in ``[noise, noise_max]``, so one
    collection holds clean pushes beside near-random ones: a world model trained on it has seen the
    action sequences a planner proposes, not only the expert's (at ``noise_max=0.6`` the noise
    outweighs the largest deliberate step, ``max_move / 100 = 0.4``).

    Examples:
        >>> from envs.pusht import PushT
        >>> scene, rng = PushT(), np.random.default_rng(0)
        >>> scene.reset_to(*scene.sample_task(rng))
        >>> policy = PushTExpert(noise=0.1, noise_max=0.6)
        >>> levels = []
        >>> for _ in range(3):
        ...     policy.reset(scene, rng)
        ...     levels.append(policy.episode_noise)
        >>> all(0.1 <= n <= 0.6 for n in levels), len(set(levels))
        (True, 3)
    """

    name = "pusht"

    def __init__(self, noise: float = 0.1, push_depth: float = 20.0, max_move: float = 40.0,
                 angle_weight: float = 1.0, walk_cost: float = 0.002, commit: int = 12,
                 switch_margin: float = 0.25, place_px: float = 8.0, place_rad: float = 0.15,
                 spin_cost: float = 0.3, noise_max: float | None = None):
        from envs import pusht as P
        self._P = P
        self.noise = float(noise)
        if noise_max is not None and not noise_max >= self.noise:
            raise ValueError(f"noise_max must be >= noise ({self.noise}), got {noise_max}")
        self.noise_max = None if noise_max is None else float(noise_max)
        self.episode_noise = self.noise
        self.push_depth = float(push_depth)
        self.max_move = float(max_move)
        self.angle_weight = float(angle_weight)
        self.spin_cost = float(spin_cost)
        self.walk_cost = float(walk_cost)
        self.commit = int(commit)
        self.switch_margin = float(switch_margin)
        self.place_px, self.place_rad = float(place_px), float(place_rad)
        self.r = float(P.AGENT_RADIUS)
        self.cog = np.asarray(P.BLOCK_COG, float)
        self.gyration = float(np.sqrt(P.BLOCK_MOMENT / P.BLOCK_MASS))
        self.pts, self.nrm = _tee_outline(7.5, self.r)
        self.gap = 3.0  # pusher surface to T surface before a push
        hull = np.array([[-60, 0], [60, 0], [60, 30], [15, 120], [-15, 120], [-60, 30]], float)
        # The obstacle is each rectangle grown by the pusher's radius (square corners: conservative);
        # the inner ring clears those corners (27 px > 15.5 sqrt 2), the outer one gives room near walls.
        self.rects = (tuple(P.BAR_RECT), tuple(P.STEM_RECT))
        self.margin = self.r + 0.5
        self.nodes = np.concatenate([_offset_ring(hull, self.r + 12.0), _offset_ring(hull, self.r + 45.0)])
        self.lo, self.hi = 5.0 + self.r + 2.0, 506.0 - self.r - 2.0  # pusher targets inside the walls
        # Visibility among nodes and from nodes to the contacts' approach points is fixed in the T's
        # frame; only nodes moved inside the walls need a fresh look.
        self.approach_b = self.pts + self.nrm * (self.r + self.gap)
        self._nn_free = ~self._hits(self.nodes[:, None, :], self.nodes[None, :, :])
        self._na_vis = ~self._hits(self.nodes[None, :, :], self.approach_b[:, None, :])
        self._contact: int | None = None
        self._held = 0

    def reset(self, scene, rng) -> None:
        self._contact, self._held = None, 0
        if self.noise_max is not None:  # drawn only then, so the default datasets keep their streams
            self.episode_noise = float(rng.uniform(self.noise, self.noise_max))

    # -- geometry ---------------------------------------------------------------------------------
    @staticmethod
    def _pose(state):
        pos, theta = np.asarray(state[2:4], float), float(state[4])
        return pos, _rot(theta)

    def _hits(self, a_body: np.ndarray, b_body: np.ndarray, margin: float | None = None) -> np.ndarray:
        """Whether straight walks ``a -> b`` (body coordinates) cross the T grown by ``margin`` px."""
        m = self.margin if margin is None else margin
        return _segments_hit_rects(a_body, b_body, np.asarray(self.rects) + np.array([-m, m, -m, m]))

    def _agent_margin(self, ab: np.ndarray) -> float:
        """The obstacle margin for walks starting at the pusher (body ``ab``).

        A pusher in contact sits inside the T grown by its full radius; its own walks are checked against
        the T grown only as far as the pusher's current clearance, so it can leave but not pass through.
        """
        clear = min(max(u0 - ab[0], ab[0] - u1, v0 - ab[1], ab[1] - v1) for u0, u1, v0, v1 in self.rects)
        return float(np.clip(clear - 0.5, 0.0, self.margin))

    def _plan(self, agent, pos, rot):
        """Shortest walking distances from the pusher to the graph nodes (a dense visibility graph).

        Returns the nodes (world), their body coordinates, distances and each node's first hop from the
        pusher (as a node index, -1 for a direct walk).
        """
        raw = pos + self.nodes @ rot.T
        nodes = np.clip(raw, self.lo, self.hi)
        moved = np.flatnonzero(np.any(nodes != raw, axis=1))
        nb = self.nodes.copy()
        nb[moved] = (nodes[moved] - pos) @ rot
        ab = (agent - pos) @ rot
        m = len(nodes)
        free = self._nn_free.copy()
        if len(moved):
            rows = ~self._hits(nb[moved][:, None, :], nb[None, :, :])
            free[moved, :] = rows
            free[:, moved] = rows.T
        length = np.linalg.norm(nodes[:, None, :] - nodes[None, :, :], axis=-1)
        edge = np.where(free, length, np.inf)
        direct = ~self._hits(ab[None, :], nb, self._agent_margin(ab))
        dist = np.where(direct, np.linalg.norm(nodes - agent, axis=1), np.inf)
        first = np.where(direct, np.arange(m), -1)
        for _ in range(m):  # Bellman-Ford relaxation, all nodes at once
            via = dist[:, None] + edge
            k = np.argmin(via, axis=0)
            cand = via[k, np.arange(m)]
            better = cand < dist - 1e-9
            if not better.any():
                break
            dist = np.where(better, cand, dist)
            first = np.where(better, first[k], first)
        return nodes, nb, dist, first, moved

    def _route(self, agent, dests, pos, rot, plan, approaches: bool = False):
        """Walking distance to each destination, whether it is in plain view, and the last node before it.

        ``approaches`` says that ``dests`` are the contacts' approach points (cached visibility).
        """
        nodes, nb, dist, first, moved = plan
        dests = np.atleast_2d(dests)
        db = self.approach_b if approaches else (dests - pos) @ rot
        ab = (agent - pos) @ rot
        direct = ~self._hits(ab[None, :], db, self._agent_margin(ab))
        if approaches:
            vis = self._na_vis.copy()
            if len(moved):
                vis[:, moved] = ~self._hits(nb[moved][None, :, :], db[:, None, :])
        else:
            vis = ~self._hits(nb[None, :, :], db[:, None, :])  # (dest, node)
        via = np.where(vis, dist[None, :] + np.linalg.norm(dests[:, None, :] - nodes[None, :, :], axis=-1),
                       np.inf)
        best = np.argmin(via, axis=1)
        cost = np.where(direct, np.linalg.norm(dests - agent, axis=1), via[np.arange(len(dests)), best])
        return cost, direct, best

    def _walk(self, agent, dest, pos, rot, plan):
        """The next point on the shortest walk to ``dest`` (``dest`` itself when in plain view)."""
        cost, direct, best = self._route(agent, dest, pos, rot, plan)
        if direct[0]:
            return np.asarray(dest, float)
        nodes, _, dist, first, _ = plan
        if not np.isfinite(cost[0]) or first[best[0]] < 0:  # no way round: step away from the T
            rel = agent - (pos + rot @ self.cog)
            return agent + rel / max(float(np.linalg.norm(rel)), 1e-6) * self.max_move
        return nodes[first[best[0]]]

    def scores(self, state: np.ndarray, goal: np.ndarray, walk: np.ndarray | None = None) -> np.ndarray:
        """How well a push at each candidate contact moves the T toward ``goal`` (higher is better).

        ``walk`` (px per candidate) is the pusher's walking distance to each contact; unreachable
        contacts and contacts whose approach lies outside the walls score ``-inf``.
        """
        pos, rot = self._pose(state)
        com = pos + rot @ self.cog
        goal_com = goal[2:4] + _rot(float(goal[4])) @ self.cog
        e = goal_com - com
        v_des = e / max(float(np.linalg.norm(e)), 40.0)
        e_ang = float(self._P.wrap_angle(goal[4] - state[4]))
        w_des = float(np.clip(e_ang / 0.5, -1.0, 1.0))
        p = pos + self.pts @ rot.T
        f = -(self.nrm @ rot.T)
        turn = _cross(p - com, f) / self.gyration
        # Reward turning toward the goal angle; near it, discourage turning at all.
        spin = self.spin_cost * (1.0 - abs(w_des)) * np.abs(turn)
        score = f @ v_des + self.angle_weight * (w_des * turn - spin)
        approach = p - f * (self.r + self.gap)
        outside = np.any((approach < self.lo) | (approach > self.hi), axis=1)
        if walk is not None:
            score = score - self.walk_cost * np.where(np.isfinite(walk), walk, 0.0)
            outside |= ~np.isfinite(walk)
        return np.where(outside, -np.inf, score)

    # -- control ----------------------------------------------------------------------------------
    def waypoint(self, state: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Where the noise-free pusher wants to be after this step (px)."""
        state, goal = np.asarray(state, float), np.asarray(goal, float)
        agent = state[0:2]
        pos, rot = self._pose(state)
        com = pos + rot @ self.cog
        goal_com = goal[2:4] + _rot(float(goal[4])) @ self.cog
        placed = (np.linalg.norm(goal_com - com) < self.place_px
                  and abs(float(self._P.wrap_angle(goal[4] - state[4]))) < self.place_rad)
        plan = self._plan(agent, pos, rot)
        if placed:
            # The T is in place: bring the pusher to the goal's pusher position without touching it.
            self._contact = None
            target = self._walk(agent, np.clip(goal[0:2], self.lo, self.hi), pos, rot, plan)
        else:
            target = self._push_target(state, goal, agent, pos, rot, plan)
        move = target - agent
        n = float(np.linalg.norm(move))
        if n > self.max_move:
            move = move * (self.max_move / n)
        return np.clip(agent + move, self.lo, self.hi)

    def _push_target(self, state, goal, agent, pos, rot, plan) -> np.ndarray:
        """Choose (or keep) a contact and return the pusher's next target for it."""
        p = pos + self.pts @ rot.T
        f = -(self.nrm @ rot.T)
        approach = p - f * (self.r + self.gap)
        touching = np.minimum(np.linalg.norm(agent - approach, axis=1),
                              np.linalg.norm(agent - (p - f * self.r), axis=1) - 4.0) < 8.0
        walk, _, _ = self._route(agent, approach, pos, rot, plan, approaches=True)
        walk = np.where(touching, 0.0, walk)
        s = self.scores(state, goal, walk)
        best = int(np.argmax(s))
        c = self._contact
        keep = (c is not None and self._held < self.commit and np.isfinite(s[c])
                and s[c] > 0.0 and s[c] >= s[best] - self.switch_margin)
        if not keep:
            if c != best:
                self._held = 0
            c = self._contact = best
        if touching[c]:
            self._held += 1
            return p[c] - f[c] * self.r + f[c] * self.push_depth  # push along f through the contact
        return self._walk(agent, approach[c], pos, rot, plan)

    def act(self, scene, rng) -> np.ndarray:
        state = scene.get_state()
        goal = np.asarray(scene.goal_state, dtype=np.float64)
        target = self.waypoint(state, goal)
        action = (target - state[0:2]) / self._P.ACTION_SCALE
        if self.episode_noise > 0:
            action = action + rng.normal(0.0, self.episode_noise, size=2)
        return self._out(action, 2)


# ------------------------------------------------------------------------------------------------------
# Reacher
# ------------------------------------------------------------------------------------------------------
class ReacherRandom(DataPolicy):
    """Uniform random actions in [-1, 1]^2 (docs/datasets.md: the Reacher data are random)."""

    name = "reacher"

    def act(self, scene, rng) -> np.ndarray:
        return rng.uniform(-1.0, 1.0, size=int(scene.action_dim)).astype(np.float64)


# ------------------------------------------------------------------------------------------------------
# Cube
# ------------------------------------------------------------------------------------------------------
@contextlib.contextmanager
def _global_numpy_seeded(rng: np.random.Generator):
    """Seed numpy's legacy global RNG from ``rng`` for the block, then restore what it held."""
    saved = np.random.get_state()
    np.random.seed(int(rng.integers(0, 2**32)))
    try:
        yield
    finally:
        np.random.set_state(saved)


class CubeOracle(DataPolicy):
    """ogbench's scripted pick-and-place oracle, run as ogbench's own "play" dataset generator runs it.

    ``oracle="plan"`` (default) is ``CubePlanOracle(noise=0.1, noise_smoothing=0.5)``, the non-Markovian
    oracle with temporally correlated plan noise that ogbench's (and the image benchmark's) "play" cube
    datasets were collected with; ``oracle="markov"`` is ``CubeMarkovOracle(min_norm=0.4)`` with ogbench's
    "noisy" dataset noise, a per-episode level ``xi ~ U(0, noise)`` and Gaussian action noise of std
    ``(xi, xi, xi, 3 xi, 10 xi)``. The oracles draw from numpy's global RNG (in ``reset`` only); that RNG is
    seeded from ``rng`` around the call and restored afterwards.

    A plan takes about 90 of the 200 steps. Whenever one is over (``oracle.done``), ogbench's generator
    draws a new target (``set_new_target``) and starts the next task, for the whole episode: so does this
    policy (``retarget=True``, :meth:`envs.cube.Cube.new_target`, which moves ``scene.goal_state``), which
    keeps the cube moving in most 25-step stretches. With ``retarget=False`` the oracle plans again toward
    the episode's fixed goal while it is not reached, then rests (a single task per episode).

    The plan oracle reads a clock (``info['time']``); it gets the number of control steps since its last
    ``reset`` instead of the simulator's absolute time, so episodes do not depend on what ran before.
    """

    name = "cube"

    def __init__(self, oracle: str = "plan", noise: float = 0.1, noise_smoothing: float = 0.5,
                 min_norm: float = 0.4, retarget: bool = True):
        if oracle not in ("plan", "markov"):
            raise ValueError(f"cube: oracle must be 'plan' or 'markov', got {oracle!r}")
        self.kind = oracle
        self.noise = float(noise)
        self.noise_smoothing = float(noise_smoothing)
        self.min_norm = float(min_norm)
        self.retarget = bool(retarget)
        self._oracle = None
        self._env = None
        self._t0 = 0.0
        self._xi = 0.0
        self.tasks = 0

    def _make(self, env):
        if self._oracle is None or self._env is not env:
            import warnings
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                from ogbench.manipspace.oracles.markov.cube_markov import CubeMarkovOracle
                from ogbench.manipspace.oracles.plan.cube_plan import CubePlanOracle
            if self.kind == "plan":
                self._oracle = CubePlanOracle(env=env, noise=self.noise, noise_smoothing=self.noise_smoothing)
            else:
                self._oracle = CubeMarkovOracle(env=env, min_norm=self.min_norm)
            self._env = env
        return self._oracle

    def _info(self, scene) -> dict:
        info = scene.info()
        dt = float(scene.env._control_timestep)
        k = int(round((float(info["time"][0]) - self._t0) / dt))
        info["time"] = np.array([k * dt])
        return info

    def _restart(self, scene, rng) -> None:
        oracle = self._make(scene.env)
        self._t0 = float(scene.info()["time"][0])
        info = self._info(scene)
        with _global_numpy_seeded(rng):
            oracle.reset(None, info)
        self.tasks += 1

    def reset(self, scene, rng) -> None:
        import mujoco
        # ogbench computes contact forces (the oracles' ``gripper_contact``) after each step only; a state
        # just written by ``reset_to`` would otherwise show the forces of whatever ran before it. This
        # writes derived quantities only, never the state.
        mujoco.mj_rnePostConstraint(scene.env.model, scene.env.data)
        self.tasks = 0
        self._restart(scene, rng)
        if self.kind == "markov":
            self._xi = float(rng.uniform(0.0, self.noise))

    def act(self, scene, rng) -> np.ndarray:
        oracle = self._oracle
        if oracle is None:
            raise RuntimeError("cube: call reset(scene, rng) before act")
        if oracle.done:
            if self.retarget:
                scene.new_target(rng)
                self._restart(scene, rng)
            elif scene.goal_state is not None and not scene.success(scene.get_state(), scene.goal_state):
                self._restart(scene, rng)
        action = np.asarray(oracle.select_action(None, self._info(scene)), dtype=np.float64)
        if self.kind == "markov":
            xi = self._xi
            action = action + rng.normal(0.0, [xi, xi, xi, 3 * xi, 10 * xi])
        return self._out(action, 5)


# ------------------------------------------------------------------------------------------------------
POLICIES = {"tworoom": TwoRoomExpert, "pusht": PushTExpert, "reacher": ReacherRandom, "cube": CubeOracle}


def make_policy(name: str, **kwargs) -> DataPolicy:
    """The data policy of a scene by name; ``kwargs`` go to its constructor.

    An argument the policy does not take is refused with the ones it does.

    Examples:
        >>> type(make_policy("reacher")).__name__
        'ReacherRandom'
        >>> make_policy("maze")
        Traceback (most recent call last):
        ...
        ValueError: unknown policy 'maze'; valid names: cube, pusht, reacher, tworoom
        >>> make_policy("tworoom", noise=0.5)
        Traceback (most recent call last):
        ...
        ValueError: the tworoom data policy takes no argument 'noise'; it takes: action_noise, repeat_prob, door_tol
    """
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; valid names: {', '.join(sorted(POLICIES))}")
    params = list(inspect.signature(POLICIES[name]).parameters)
    for key in kwargs:
        if key not in params:
            raise ValueError(f"the {name} data policy takes no argument {key!r}; it takes: "
                             f"{', '.join(params) or 'none'}")
    return POLICIES[name](**kwargs)
