"""Push-T scene: pymunk dynamics as the benchmark steps them, success rule, mirror geometry."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from envs.pusht import BAR, STEM, WALLS, PushT, px_to_world, wrap_angle

FAR = [100.0, 100.0, 380.0, 150.0, 0.0, 0.0, 0.0]  # agent well away from the T
# Episodes stepped by stable-worldmodel 0.1.1's own Push-T env (tests/data/record_swm.py).
BENCHMARK = Path(__file__).parent / "data" / "swm_pusht_walls.npz"


@pytest.fixture
def scene():
    return PushT()


def test_class_attributes(scene):
    assert (scene.name, scene.action_dim, scene.state_dim, scene.target_dim) == ("pusht", 2, 7, 9)
    assert scene.max_episode_steps == 300
    assert scene.mount.max_range == 12.0
    np.testing.assert_allclose(scene.mount.eye, (2.2705, 2.2705, 3.2110), atol=1e-4)


def test_state_round_trip_is_exact(scene):
    rng = np.random.default_rng(0)
    for _ in range(200):
        start, goal = scene.sample_task(rng)
        for s in (start, goal):
            scene.set_state(s)
            got = scene.get_state()
            assert got.dtype == np.float64 and got.shape == (7,)
            assert np.array_equal(got, s)
    moving = np.array([123.456789, 321.0987, 200.125, 301.333, 5.9, -12.5, 44.25])
    scene.set_state(moving)
    assert np.array_equal(scene.get_state(), moving)


def test_set_state_reduces_angle_mod_2pi(scene):
    s = np.array(FAR)
    s[4] = -0.5
    scene.set_state(s)
    assert scene.get_state()[4] == pytest.approx(2 * np.pi - 0.5, abs=1e-15)
    assert 0.0 <= scene.get_state()[4] < 2 * np.pi


def test_sample_task_distribution(scene):
    a = PushT().sample_task(np.random.default_rng(7))
    b = scene.sample_task(np.random.default_rng(7))
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    starts = np.array([scene.sample_task(np.random.default_rng(i))[0] for i in range(300)])
    assert np.all((starts[:, :2] >= 50) & (starts[:, :2] <= 450))
    assert np.all((starts[:, 2:4] >= 100) & (starts[:, 2:4] <= 400))
    assert np.all((starts[:, 4] >= 0) & (starts[:, 4] < 2 * np.pi))
    assert np.all(starts[:, 5:] == 0)


def _hand_pd(p0, v0, a, substeps=10, dt=0.01):
    """The PD law integrated independently of pymunk (semi-implicit Euler, kinematic body)."""
    p, v = np.array(p0, float), np.array(v0, float)
    target = p + 100.0 * np.asarray(a, float)
    for _ in range(substeps):
        acc = 100.0 * (target - p) - 20.0 * v
        v = v + acc * dt
        p = p + v * dt
    return p, v


def test_agent_follows_pd_law(scene):
    scene.set_state(np.array(FAR))
    p, v = np.array(FAR[:2]), np.zeros(2)
    for a in ([1.0, 0.0], [0.0, -0.5], [-0.3, 0.7]):
        scene.step(np.array(a))
        p, v = _hand_pd(p, v, a)
        s = scene.get_state()
        np.testing.assert_allclose(s[:2], p, rtol=0, atol=1e-9)
        np.testing.assert_allclose(s[5:], v, rtol=0, atol=1e-9)
    # From rest, one step of a = (1, 0) moves the agent 29.567... px toward a target 100 px away.
    scene.set_state(np.array(FAR))
    scene.step(np.array([1.0, 0.0]))
    assert scene.get_state()[0] - FAR[0] == pytest.approx(_hand_pd([0, 0], [0, 0], [1, 0])[0][0])
    assert scene.get_state()[0] - FAR[0] == pytest.approx(29.5671786, abs=1e-6)
    assert np.array_equal(scene.get_state()[2:5], FAR[2:5])  # the T was not touched


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_out_of_range_actions_act_as_clipped(scene, dtype):
    # The benchmark would throw the pusher 30,000 px for an action of 1000; every scene clips instead.
    def after(action):
        scene.set_state(np.array(FAR))
        scene.step(np.array(action, dtype))
        return scene.get_state()

    assert np.array_equal(after([1000.0, -3.0]), after([1.0, -1.0]))
    assert np.array_equal(after([2.0, 0.5]), after([1.0, 0.5]))
    assert after([1000.0, 0.0])[0] - FAR[0] == pytest.approx(29.5671786, abs=1e-5)


def test_every_finite_state_is_accepted(scene):
    # None is impossible: the kinematic pusher passes through walls and can push the T through them,
    # and the benchmark's own starts put the T over a wall.
    outside = np.array([-300.0, 900.0, 700.0, -50.0, 10.0, 5e3, -5e3])
    scene.set_state(outside)
    assert np.array_equal(scene.get_state()[[0, 1, 2, 3, 5, 6]], outside[[0, 1, 2, 3, 5, 6]])
    scene.step(np.zeros(2))
    assert np.all(np.isfinite(scene.get_state()))


def test_pushing_moves_and_turns_the_t(scene):
    # T upright at (256, 200): stem spans y 230..320, x 241..271. Pusher below it, off-centre.
    start = np.array([266.0, 380.0, 256.0, 200.0, 0.0, 0.0, 0.0])
    scene.set_state(start)
    for _ in range(8):
        scene.step(np.array([0.0, -0.6]))
    s = scene.get_state()
    assert s[3] < start[3] - 20.0  # pushed up the canvas
    assert abs(((s[4] + np.pi) % (2 * np.pi)) - np.pi) > 0.02  # and turned
    assert s[1] < start[1] - 60.0  # the kinematic pusher is not held back


def test_agent_is_not_stopped_by_walls(scene):
    scene.set_state(np.array([40.0, 256.0, 380.0, 150.0, 0.0, 0.0, 0.0]))
    for _ in range(5):
        scene.step(np.array([-1.0, 0.0]))
    assert scene.get_state()[0] < 5.0 - 15.0  # fully through the wall at x = 5


def test_success_rule(scene):
    g = np.array([200.0, 200.0, 300.0, 300.0, 1.0, 0.0, 0.0])
    assert scene.success(g, g)
    s = g.copy()
    s[[0, 2]] += 9.9  # joint distance 14.0 < 20
    assert scene.success(s, g)
    s[[1, 3]] += 9.9  # joint distance 19.8 < 20
    assert scene.success(s, g)
    s[0] += 1.0  # now above 20 px jointly although no coordinate moved 20
    assert not scene.success(s, g)
    s = g.copy()
    s[4] = 1.0 + np.pi / 9 - 1e-6
    assert scene.success(s, g)
    s[4] = 1.0 + np.pi / 9 + 1e-6
    assert not scene.success(s, g)
    s = g.copy()
    s[5:] = (500.0, -500.0)  # velocity does not count
    assert scene.success(s, g)
    a, b = g.copy(), g.copy()
    a[4], b[4] = 0.01, 2 * np.pi - 0.01  # close across the wrap
    assert scene.success(a, b) and scene.success(b, a)
    b[4] = np.pi
    assert not scene.success(a, b)


def test_step_reports_success_against_goal(scene):
    start = np.array(FAR)
    goal = start.copy()
    goal[0] += 40.0
    scene.reset_to(start, goal)
    assert not scene.step(np.zeros(2))
    assert scene.step(np.array([1.0, 0.0]))  # moves 29.57 px: 10.4 px from the goal


def test_replay_from_fresh_space_is_identical(scene):
    rng = np.random.default_rng(3)
    start = np.array([250.0, 420.0, 256.0, 220.0, 0.3, 0.0, 0.0])
    actions = rng.uniform(-1, 1, size=(30, 2))
    actions[:, 1] = -np.abs(actions[:, 1])  # mostly toward the T, so contacts happen

    def run():
        scene.set_state(start)
        return np.array([scene.get_state()] + [scene.step(a) or scene.get_state() for a in actions])

    first = run()
    assert not np.array_equal(first[-1, 2:5], start[2:5])  # the T was pushed
    for a in rng.uniform(-1, 1, size=(20, 2)):  # disturb the scene's space in between
        scene.step(a)
    assert np.array_equal(run(), first)
    other = PushT()
    other.set_state(start)
    assert np.array_equal(np.array([other.get_state()] + [other.step(a) or other.get_state()
                                                          for a in actions]), first)


def test_bad_inputs_raise(scene):
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        scene.set_state(np.zeros(6))
    with pytest.raises(ValueError, match="NaN"):
        scene.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match=r"action must have shape \(2,\)"):
        scene.step(np.zeros(3))
    with pytest.raises(ValueError, match="goal_state"):
        scene.reset_to(np.array(FAR), np.zeros(6))
    with pytest.raises(ValueError, match="NaN"):
        scene.pose(np.array([np.nan] + FAR[1:]))


def test_pose_moves_mocaps(scene):
    s = np.array([100.0, 400.0, 300.0, 200.0, np.pi / 3, 0.0, 0.0])
    before = scene.get_state()
    data = scene.pose(s)
    assert np.array_equal(scene.get_state(), before)  # the physics is untouched
    m = scene.model
    bid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
    gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
    np.testing.assert_allclose(data.xpos[bid("block")][:2], px_to_world(s[2:4]), atol=1e-12)
    expected = ((300 - 256) * 0.005, (256 - 200) * 0.005)
    np.testing.assert_allclose(data.xpos[bid("block")][:2], expected)
    heading = data.xmat[bid("block")].reshape(3, 3)[:, 0]
    np.testing.assert_allclose(heading, (np.cos(-np.pi / 3), np.sin(-np.pi / 3), 0.0), atol=1e-12)
    np.testing.assert_allclose(data.xpos[bid("agent")][:2], px_to_world(s[:2]), atol=1e-12)
    # The stem's centre sits 75 px down the body's v axis: pixel = origin + R(angle) (0, 75).
    c, si = np.cos(np.pi / 3), np.sin(np.pi / 3)
    stem_px = s[2:4] + np.array([-si * 75.0, c * 75.0])
    stem = data.geom_xpos[gid("block_stem")]
    np.testing.assert_allclose(stem[:2], px_to_world(stem_px), atol=1e-12)
    assert data.geom_xpos[gid("block_stem")][2] == pytest.approx(0.075)
    np.testing.assert_allclose(m.geom_size[gid("block_bar")], (0.3, 0.075, 0.075))
    np.testing.assert_allclose(m.geom_size[gid("block_stem")], (0.075, 0.225, 0.075))


def test_target_world_matches_pose(scene):
    s = np.array([100.0, 400.0, 300.0, 200.0, 2.0, 5.0, 0.0])
    points, dirs = scene.target_world(s)
    assert points.shape == (2, 3) and dirs.shape == (1, 3)
    assert points.size + dirs.size == scene.target_dim
    data = scene.pose(s)
    bid = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_BODY, "block")
    np.testing.assert_allclose(points[1, :2], data.xpos[bid][:2], atol=1e-12)
    np.testing.assert_allclose(points[:, 2], 0.075)
    np.testing.assert_allclose(dirs[0], data.xmat[bid].reshape(3, 3)[:, 0], atol=1e-12)


def test_mirror_scene_layout(scene):
    m = scene.model
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_GRAVITY
    assert m.nmocap == 2
    ground = scene.ground_geoms[0]
    assert ground >= 0 and m.geom_type[ground] == mujoco.mjtGeom.mjGEOM_PLANE
    np.testing.assert_allclose(m.geom_size[ground][:2], (2.56, 2.56))  # the canvas and beyond
    names = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) for i in range(m.ngeom)}
    assert not any("goal" in n for n in names)


def test_render(scene):
    s = np.array([100.0, 400.0, 300.0, 200.0, 0.5, 0.0, 0.0])
    scene.reset_to(s, np.array([256.0, 256.0, 256.0, 256.0, 0.8, 0.0, 0.0]))
    img = scene.render(s)
    assert img.shape == (256, 256, 3) and img.dtype == np.uint8
    assert tuple(img[200, 50]) == (65, 105, 225)  # pusher at canvas (100, 400)
    colours = {tuple(c) for c in img.reshape(-1, 3)}
    assert {(119, 136, 153), (144, 238, 144), (211, 211, 211), (255, 255, 255)} <= colours


@pytest.fixture(scope="module")
def benchmark():
    with np.load(BENCHMARK) as rec:
        return dict(rec)


def _wall_gap(state) -> float:
    """How far (px) the T's nearest corner is from the surface of the nearest wall."""
    c, s = np.cos(state[4]), np.sin(state[4])
    corners = state[2:4] + np.array(BAR + STEM) @ np.array([[c, s], [-s, c]])
    lo, hi = WALLS[0][1][0], WALLS[2][1][0]  # the walls' centre lines, x and y alike
    return float(np.minimum(corners - lo, hi - corners).min()) - 2.0  # wall radius 2 px


def test_restoring_a_moving_state_matches_the_benchmark(scene, benchmark):
    # The benchmark writes a state and steps its space once: the pusher moves on by velocity·dt and
    # the T's resting contacts with the wall are recorded before the first action.
    states, actions, nexts = (benchmark[k] for k in ("restore_state", "restore_action", "restore_next"))
    assert all(-3.0 < _wall_gap(s) < 0.5 for s in states)  # the T touching or pressed into a wall
    assert (np.abs(states[:, 5:]) > 1.0).all()  # the pusher moving
    assert (np.abs(states[:, 4]) >= 2 * np.pi).any() or (states[:, 4] < 0).any()  # raw angles
    for s, a, n in zip(states, actions, nexts):
        scene.set_state(s)
        got = scene.get_state()
        assert np.array_equal(got[[0, 1, 2, 3, 5, 6]], s[[0, 1, 2, 3, 5, 6]]) and got[4] == s[4] % (2 * np.pi)
        scene.step(a)
        assert np.array_equal(scene.get_state(), n), (s, scene.get_state() - n)


@pytest.mark.parametrize("actions", ["action32", "action64"])
def test_benchmark_episodes_pressing_the_t_into_walls_replay(scene, benchmark, actions):
    # float32 actions are those the benchmark's World feeds its env; its PD arithmetic then runs in
    # float32, which the scene follows.
    key = "" if actions == "action32" else "64"
    states, raw, acts = benchmark["state" + key], benchmark["raw_angle" + key], benchmark[actions]
    assert acts.dtype == (np.float32 if key == "" else np.float64)
    assert len(states) >= 8 and acts.shape[1] >= 100
    for ep in range(len(states)):
        assert min(_wall_gap(s) for s in states[ep]) < 0.5, ep  # every episode presses the T on a wall
        start = states[ep, 0].copy()
        start[4] = raw[ep, 0]
        scene.set_state(start)
        replay = [scene.get_state()]
        for a in acts[ep]:
            scene.step(a)
            replay.append(scene.get_state())
        replay = np.array(replay)
        px = np.abs(replay[:, :4] - states[ep][:, :4]).max()
        rad = np.abs(wrap_angle(replay[:, 4] - states[ep][:, 4])).max()
        assert px <= 1e-6 and rad <= 1e-9, (ep, px, rad)


def test_exit_with_a_live_scene_prints_nothing():
    # pymunk's space finaliser ran after interpreter teardown had cleared its module and printed
    # a traceback at the end of every Push-T command
    code = "from envs.pusht import PushT\ns = PushT()\ns.step([0.3, -0.2])\n"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parents[1])
    assert run.returncode == 0, run.stderr
    assert "Traceback" not in run.stderr and "Exception ignored" not in run.stderr, run.stderr
