import mujoco
import numpy as np
import pytest

from envs import Mount, make_scene
from torchrl_pcjepa.sensor import SENTINEL, RangeSensor, pinhole_directions

SCENES = ["tworoom", "pusht", "reacher"]


def test_pinhole_grid_follows_the_spec_formula():
    d = pinhole_directions(100, 100, 45.0)
    tan_y = np.tan(np.radians(22.5))
    # pixel (row 0, column 0): x = (0.5/100*2-1) tan_x, y = (1 - 0.5/100*2) tan_y, z = -1
    expected = np.array([(0.5 / 100 * 2 - 1) * tan_y, (1 - 0.5 / 100 * 2) * tan_y, -1.0])
    np.testing.assert_allclose(d[0], expected / np.linalg.norm(expected))
    # column index runs fastest, left to right
    assert d[1, 0] > d[0, 0] and d[100, 1] < d[0, 1]
    wide = pinhole_directions(200, 100, 45.0)
    assert abs(wide[0, 0] / -wide[0, 2]) == pytest.approx(2 * abs(d[0, 0] / -d[0, 2]), rel=1e-2)


@pytest.mark.parametrize("name,eye,radius", [
    ("tworoom", (1.9956, 1.9956, 2.8222), np.hypot(1.12 * np.sqrt(2), 0.20)),
    ("pusht", (2.2705, 2.2705, 3.2110), np.hypot(1.28 * np.sqrt(2), 0.15)),
    ("reacher", (0.4010, 0.4010, 0.5671), np.hypot(0.75 * np.tan(np.pi / 8), 0.08)),
])
def test_oblique_poses_match_the_spec(name, eye, radius):
    mount = make_scene(name).mount
    np.testing.assert_allclose(mount.eye, eye, atol=1e-4)
    assert mount.fovy_deg == pytest.approx(47.156, abs=1e-3)
    assert np.linalg.norm(mount.eye) == pytest.approx(2.5 * radius)


def test_cube_sensor_sits_on_the_front_pixels_camera(cube_env):
    np.testing.assert_allclose(cube_env.sensor.origin, (1.053, -0.014, 0.639), atol=1e-6)
    assert cube_env.sensor.fovy_deg == 45.0 and cube_env.sensor.max_range == 20.0


def test_sensor_frame_axes():
    scene = make_scene("tworoom")
    s = RangeSensor(scene.model, scene.mount)
    fwd = s.world_to_sensor(s.origin + s.directions[50 * 100 + 50] * 2.0)
    assert fwd[0] > 1.9 and abs(fwd[1]) < 0.05 and abs(fwd[2]) < 0.05
    left = s.world_to_sensor(s.origin + s.directions[50 * 100 + 0])   # leftmost column
    up = s.world_to_sensor(s.origin + s.directions[0 * 100 + 50])     # top row
    assert left[1] > 0.3 and up[2] > 0.3
    p = np.random.default_rng(0).normal(size=(20, 3))
    np.testing.assert_allclose(s.sensor_to_world(s.world_to_sensor(p)), p, atol=1e-12)


@pytest.mark.parametrize("name", SCENES)
def test_fast_scan_equals_plain_multiray(name, rng):
    scene = make_scene(name)
    s = RangeSensor(scene.model, scene.mount)
    for _ in range(5):
        start, goal = scene.sample_task(rng)
        scene.reset_to(start, goal)
        for _ in range(10):
            scene.step(rng.uniform(-1, 1, scene.action_dim))
        data = scene.pose(scene.get_state())
        fast, plain = s.cast(data), s.cast_plain(data)
        np.testing.assert_array_equal(fast.geom, plain.geom)
        np.testing.assert_allclose(fast.dist, plain.dist, atol=1e-9)


def test_fast_scan_equals_plain_on_the_cube_meshes(cube_env, rng):
    scene, s = cube_env.scene, cube_env.sensor
    start, goal = scene.sample_task(rng)
    scene.reset_to(start, goal)
    agree = []
    for _ in range(8):
        for _ in range(5):
            scene.step(rng.uniform(-1, 1, 5))
        data = scene.pose(scene.get_state())
        fast, plain = s.cast(data), s.cast_plain(data)
        agree.append(np.mean(np.abs(fast.dist - plain.dist) <= 1e-3))
        assert np.isin(fast.geom, s._mesh_ids).sum() > 100  # the arm is in view
    assert min(agree) >= 0.999


def test_misses_take_the_sentinel_and_max_range_cuts():
    scene = make_scene("tworoom")
    near = RangeSensor(scene.model, Mount(scene.mount.eye, (0, 0, 0), scene.mount.fovy_deg, 0.5))
    cloud = near.scan(scene.pose(np.array([100.0, 100.0])))
    assert cloud.shape == (10000, 3) and cloud.dtype == np.float32
    assert (cloud == SENTINEL).all()
    s = RangeSensor(scene.model, scene.mount)
    hit = s.cast(scene.pose(np.array([100.0, 100.0])))
    cloud = s.to_points(hit.dist)
    assert ((cloud == SENTINEL).all(1) == (hit.dist < 0)).all()
    ranges = np.linalg.norm(cloud[hit.dist >= 0], axis=1)
    np.testing.assert_allclose(ranges, hit.dist[hit.dist >= 0], rtol=1e-6)


def test_translucent_and_hidden_geoms_are_invisible():
    xml = """<mujoco><worldbody>
      <geom name="ground" type="plane" size="5 5 0.1"/>
      <geom name="glass" type="box" pos="0 0 1" size="1 1 0.01" rgba="1 1 1 0.2"/>
      <geom name="collision" type="box" pos="0 0 0.5" size="1 1 0.01" group="3"/>
    </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    s = RangeSensor(model, Mount(eye=(0, 0, 3), lookat=(0, 0, 0), fovy_deg=30, max_range=10), 8, 8)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    hit = s.cast(data)
    assert (hit.geom == 0).all()  # only the ground is seen
    np.testing.assert_allclose(hit.dist[27], 3.0, rtol=0.02)


def test_goal_marker_never_appears_in_a_cube_scan(cube_env):
    marker = mujoco.mj_name2id(cube_env.scene.model, mujoco.mjtObj.mjOBJ_GEOM, "target_object_0")
    assert not cube_env.sensor.visible[marker]
    td = cube_env.reset()
    hit = cube_env.sensor.cast(cube_env.scene.pose(td["goal_state"].numpy()))
    assert marker not in hit.geom


@pytest.mark.parametrize("kw,msg", [({"width": 0}, "width"), ({"height": 5000}, "height"),
                                    ({"width": 10.5}, "width")])
def test_bad_resolution_is_named(kw, msg):
    scene = make_scene("tworoom")
    with pytest.raises(ValueError, match=msg):
        RangeSensor(scene.model, scene.mount, **kw)


def test_moving_camera_is_refused():
    xml = """<mujoco><worldbody><body><freejoint/><geom size="0.1"/>
      <camera name="c"/></body></worldbody></mujoco>"""
    with pytest.raises(ValueError, match="moving body"):
        RangeSensor(mujoco.MjModel.from_xml_string(xml), Mount(camera="c", max_range=5))


@pytest.mark.parametrize("name", SCENES)
def test_ground_plane_gives_each_return_its_height_over_the_floor(name):
    scene = make_scene(name)
    s = RangeSensor(scene.model, scene.mount)
    plane = np.array(s.ground_plane(scene.model, scene.ground_geoms[0]))
    assert np.isclose(np.linalg.norm(plane[:3]), 1.0)
    hit = s.cast(scene.pose(scene.sample_task(np.random.default_rng(0))[0]))
    pts = s.to_points(hit.dist)[hit.dist >= 0]
    floor = np.isin(hit.geom[hit.dist >= 0], scene.ground_geoms)
    height = pts @ plane[:3] + plane[3]
    world_z = s.sensor_to_world(pts)[:, 2]
    np.testing.assert_allclose(height, world_z - scene.model.geom_pos[scene.ground_geoms[0], 2], atol=1e-5)
    assert np.abs(height[floor]).max() < 1e-4 and (height[~floor] > -1e-4).all()
    with pytest.raises(ValueError, match="not a plane"):
        s.ground_plane(scene.model, int(np.flatnonzero(scene.model.geom_type != mujoco.mjtGeom.mjGEOM_PLANE)[0]))
