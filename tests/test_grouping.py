import doctest
import os
import subprocess
import sys

import pytest
import torch

from torchrl_pcjepa import make_env
from torchrl_pcjepa.models import grouping
from torchrl_pcjepa.models.grouping import (ball_query, farthest_point_sample, group, pack_valid,
                                            reference_ball_query, reference_fps)


def _clouds(valid_counts, n=3000, seed=0):
    """A padded batch of random clouds in a 2 m box, each with its misses scattered at random slots."""
    g = torch.Generator().manual_seed(seed)
    clouds = torch.full((len(valid_counts), n, 3), -1.0)
    for b, m in enumerate(valid_counts):
        slots = torch.randperm(n, generator=g)[:m]
        clouds[b, slots] = torch.rand(m, 3, generator=g) * 2.0 - torch.tensor([0.0, 1.0, 0.5])
    return clouds


def _grid_cloud():
    """A ground plane on a 6.25 cm grid plus a box: exactly representable coordinates, many exact ties."""
    xs = torch.arange(40) * 0.0625
    plane = torch.cartesian_prod(xs, xs, torch.zeros(1))
    box = torch.cartesian_prod(xs[10:20], xs[10:20], xs[1:8])
    return torch.cat([plane, box])[None]


@pytest.fixture(scope="module")
def pusht_scans():
    env = make_env("pusht", seed=0)
    return torch.stack([env.reset()["point_cloud"] for _ in range(2)])


def _assert_matches_reference(clouds, k, radius, n_samples=32, seed=0):
    points, lengths = pack_valid(clouds)
    centres = farthest_point_sample(points, lengths, k)
    assert torch.equal(centres, reference_fps(points, lengths, k))
    nbr = ball_query(points, lengths, centres, radius, n_samples, seed)
    assert torch.equal(nbr, reference_ball_query(points, lengths, centres, radius, n_samples, seed))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fast_matches_reference_on_padded_random_batches(seed):
    clouds = _clouds([3000, 2411, 1750, 40], seed=seed)  # the last has fewer points than centres
    _assert_matches_reference(clouds, k=64, radius=0.2, seed=seed)
    _assert_matches_reference(clouds, k=32, radius=0.05, n_samples=16, seed=seed)  # sparse balls


def test_fast_matches_reference_with_exact_distance_ties():
    _assert_matches_reference(_grid_cloud(), k=128, radius=0.13)


def test_fast_matches_reference_on_real_scans(pusht_scans):
    _assert_matches_reference(pusht_scans, k=256, radius=0.18)


def test_pack_valid_keeps_order_and_pads():
    clouds = _clouds([300, 120], n=500)
    points, lengths = pack_valid(clouds)
    assert lengths.tolist() == [300, 120] and points.shape == (2, 300, 3)
    for b in range(2):
        keep = ~(clouds[b] == -1).all(-1)
        assert torch.equal(points[b, :lengths[b]], clouds[b, keep])
    assert torch.equal(points[1, 120:], torch.zeros(180, 3))
    single, n = pack_valid(clouds[1])
    assert torch.equal(single, points[1:, :120]) and n.tolist() == [120]


def test_fps_starts_at_the_lexicographic_minimum_and_spreads_out():
    points, lengths = pack_valid(_clouds([2000]))
    p = points[0]
    idx = farthest_point_sample(points, lengths, 50)[0]
    assert idx[0] == min(range(2000), key=lambda i: p[i].tolist())
    assert len(set(idx.tolist())) == 50
    for j in range(1, 50):  # centre j is the farthest point from the centres before it
        d = ((p[:, None] - p[idx[:j]][None]) ** 2).sum(-1).min(1).values
        assert d[idx[j]] >= d.max() * (1 - 1e-6)  # up to the rounding of another summation order


def test_fps_repeats_cyclically_when_the_cloud_is_smaller_than_k():
    points, lengths = pack_valid(_clouds([7]))
    idx = farthest_point_sample(points, lengths, 20)[0]
    assert sorted(idx[:7].tolist()) == list(range(7))
    assert torch.equal(idx, idx[torch.arange(20) % 7])


def test_small_balls_repeat_their_candidates_cyclically():
    far = torch.tensor([[5.0, 5.0, 5.0]]) + 0.01 * torch.rand(5, 3)
    cloud = torch.cat([_clouds([500])[0], far])
    points, lengths = pack_valid(cloud)
    centres = torch.tensor([[lengths.item() - 1]])  # a point of the isolated cluster of 5
    nbr = ball_query(points, lengths, centres, radius=0.1)[0, 0]
    assert set(nbr.tolist()) == set(range(lengths.item() - 5, lengths.item()))
    assert torch.equal(nbr, nbr[torch.arange(32) % 5])


def test_neighbours_lie_within_the_radius():
    centres, neighbours = group(_clouds([3000, 1000]), k=64, radius=0.15)
    d2 = ((neighbours - centres[:, :, None]) ** 2).sum(-1)
    assert d2.max() <= torch.tensor(0.15 * 0.15, dtype=torch.float32)


def test_permuting_points_changes_nothing():
    for cloud in (_clouds([2500])[0], _grid_cloud()[0]):
        perm = torch.randperm(len(cloud), generator=torch.Generator().manual_seed(1))
        a = group(cloud, k=64, radius=0.2, seed=5)
        b = group(cloud[perm], k=64, radius=0.2, seed=5)
        assert torch.equal(a[0], b[0])
        assert torch.equal(a[1], b[1])  # same selection, even in the same order


def test_seeds_draw_different_uniform_selections():
    cloud = torch.rand(64, 3, generator=torch.Generator().manual_seed(0)) * 0.1  # all in one ball
    points, lengths = pack_valid(cloud)
    centres = torch.tensor([[0]])
    draws = torch.stack([ball_query(points, lengths, centres, 1.0, 32, seed=s)[0, 0]
                         for s in range(400)])
    assert (draws[1:] != draws[0]).any(1).all()
    assert all(len(set(d)) == 32 for d in draws.tolist())  # without replacement
    freq = torch.zeros(64).index_add_(0, draws.flatten(), torch.ones(draws.numel())) / 400
    assert freq.min() > 0.4 and freq.max() < 0.6  # each point is kept half the time (±4 sd)


def test_sentinels_are_never_selected():
    # returns crowded around the sentinel would pick it up if it were not dropped
    cloud = torch.full((2000, 3), -1.0)
    cloud[::2] = -1.0 + 0.05 * torch.randn(1000, 3, generator=torch.Generator().manual_seed(0))
    centres, neighbours = group(cloud, k=32, radius=0.2)
    valid = cloud[::2]
    for pts in (centres.reshape(-1, 3), neighbours.reshape(-1, 3)):
        assert not (pts == -1.0).all(-1).any()
        assert (pts[:, None] == valid[None]).all(-1).any(1).all()


@pytest.mark.parametrize("cloud, message", [
    (torch.zeros(2, 100, 2), r"shape \(B, N, 3\)"),
    (torch.zeros(100), r"shape \(B, N, 3\)"),
    (torch.tensor([[[0.0, float("nan"), 0.0]]]), "NaN or infinite"),
    (torch.tensor([[[0.0, float("inf"), 0.0]]]), "NaN or infinite"),
    (torch.stack([torch.zeros(10, 3), torch.full((10, 3), -1.0)]), "all-miss scan at batch index 1"),
])
def test_bad_clouds_are_refused(cloud, message):
    with pytest.raises(ValueError, match=message):
        group(cloud, k=8, radius=0.1)


def test_bad_arguments_are_refused():
    points, lengths = pack_valid(_clouds([100, 50]))
    with pytest.raises(ValueError, match="valid points"):
        ball_query(points, lengths, torch.tensor([[0], [60]]), 0.1)
    with pytest.raises(ValueError, match="radius > 0"):
        ball_query(points, lengths, torch.tensor([[0], [0]]), 0.0)
    with pytest.raises(ValueError, match="k must be positive"):
        farthest_point_sample(points, lengths, 0)


def test_docstring_examples():
    assert doctest.testmod(grouping, extraglobs={"torch": torch}).failed == 0


def test_a_random_fps_start_draws_other_centres_by_seed_and_only_when_asked():
    g = torch.Generator().manual_seed(0)
    cloud = torch.rand(2, 400, 3, generator=g)
    first = group(cloud, 16, 0.3, 8, seed=5)[0]
    a, b = group(cloud, 16, 0.3, 8, seed=5, random_start=True)[0], group(cloud, 16, 0.3, 8, seed=6, random_start=True)[0]
    assert torch.equal(group(cloud, 16, 0.3, 8, seed=6)[0], first)  # the seed draws balls, not centres
    assert not torch.equal(a, first) and not torch.equal(a, b)
    assert torch.equal(a, group(cloud, 16, 0.3, 8, seed=5, random_start=True)[0])
    with pytest.raises(ValueError, match="outside"):
        farthest_point_sample(*pack_valid(cloud), 4, torch.tensor([0, 400]))


def test_the_encoder_draws_fps_starts_only_while_training_when_configured():
    from conftest import tiny_config
    from torchrl_pcjepa.models import PointJEPA

    cfg = tiny_config("tworoom")
    cfg.train.fps_start = "random"
    jepa = PointJEPA(cfg)
    assert jepa.encoder.random_fps and not PointJEPA(tiny_config("tworoom")).encoder.random_fps
    cloud = torch.rand(1, 500, 3) * torch.tensor([2.0, 2.0, 0.3]) + torch.tensor([3.0, -1.0, -0.5])
    jepa.eval()
    assert torch.equal(jepa.encode(cloud), jepa.encode(cloud))  # evaluation: the first point, always


@pytest.mark.heavy
def test_grouping_leaves_torch_on_the_threads_it_was_given():
    # numba's OpenMP kernels once reset the process's threads to every core: torch asked for one
    # thread ran on two, and beside other jobs its small matrix products ran 100x slower
    code = ("import torch; from torchrl_pcjepa.models.grouping import group; torch.set_num_threads(1); "
            "group(torch.rand(4, 500, 3), 16, 0.2, 8, 1); print(torch.get_num_threads())")
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "1"


def _frames_holding_each_moving_body(scene: str, tokens: int, frames: int = 20) -> dict[str, float]:
    """Share of reset frames in which some token's ball holds a return of each moving body."""
    import mujoco
    import numpy as np

    from torchrl_pcjepa.models.config import SCENE_GEOMETRY

    env = make_env(scene, seed=0)
    m, radius = env.scene.model, SCENE_GEOMETRY[scene].radius
    weld = m.body_weldid[m.geom_bodyid]
    held: dict[str, list[bool]] = {}
    for _ in range(frames):
        env.reset()
        hit = env.sensor.cast(env.scene.pose(env.scene.get_state()))
        valid = hit.dist >= 0
        geom = np.maximum(hit.geom, 0)
        body = weld[geom][valid]
        points, lengths = pack_valid(torch.from_numpy(env.sensor.to_points(hit.dist)).float())
        balls = ball_query(points, lengths, farthest_point_sample(points, lengths, tokens), radius, 16)
        in_balls = np.unique(body[balls.flatten().numpy()])
        for b in np.unique(body[env.sensor.moving[geom][valid]]):
            held.setdefault(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b), []).append(b in in_balls)
    return {name: float(np.mean(v)) for name, v in held.items()}


def test_the_cpu_preset_tokens_see_the_pusht_pusher():
    # Push-T's CPU preset once took 64 FPS centres: their balls held a pusher return in about half
    # the frames (in 22 % of the dataset's), so no Push-T model could learn what the pusher does
    from torchrl_pcjepa.models.config import SCENE_GEOMETRY

    held = _frames_holding_each_moving_body("pusht", SCENE_GEOMETRY["pusht"].cpu_tokens)
    assert set(held) == {"agent", "block"}
    assert min(held.values()) >= 0.9, held
    assert _frames_holding_each_moving_body("pusht", 64)["agent"] < 0.8  # what the check catches


def test_ground_removal_leaves_the_latent_of_what_stands_on_the_ground(pusht_scans):
    # The encoder with a ground plane tokenizes the returns above it and nothing else: a scan
    # and the same scan with its floor returns cut away encode alike, bit for bit.
    import dataclasses

    from torchrl_pcjepa.models.config import preset
    from torchrl_pcjepa.models.encoder import PointEncoder

    env = make_env("pusht", seed=0)
    plane = env.sensor.ground_plane(env.scene.model, env.scene.ground_geoms[0])
    cfg = dataclasses.replace(preset("cpu", "pusht").encoder, tokens=16, ground=plane, min_height=0.03)
    enc = PointEncoder(cfg).eval()
    height = pusht_scans @ torch.tensor(plane[:3], dtype=torch.float32) + plane[3]
    standing = (pusht_scans != -1).any(-1) & (height >= 0.03)
    assert 50 < int(standing[0].sum()) < 1000  # the T and the pusher, among 8,000 returns
    cut = torch.where(standing.unsqueeze(-1), pusht_scans, torch.full_like(pusht_scans, -1.0))
    assert torch.equal(enc(pusht_scans), enc(cut))
    assert not torch.equal(PointEncoder(dataclasses.replace(cfg, ground=None)).eval()(pusht_scans), enc(cut))


def test_ground_removal_refuses_a_cloud_with_nothing_above_the_ground():
    from torchrl_pcjepa.models.grouping import drop_low

    floor = torch.cat([torch.rand(2, 100, 2), torch.full((2, 100, 1), 0.01)], -1)
    floor[1, 0, 2] = 0.5  # the second cloud keeps one point
    with pytest.raises(ValueError, match="cloud 0: ground removal left nothing"):
        drop_low(floor, (0.0, 0.0, 1.0, 0.0), 0.03)
    assert int((drop_low(floor[1], (0.0, 0.0, 1.0, 0.0), 0.03) != -1).any(-1).sum()) == 1
