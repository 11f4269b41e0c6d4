"""Canonical-frame voxel tokens: the ground plane, the grid, Vox-WM statistics, the frozen-backbone adapter."""

import math

import pytest
import torch
from torch import nn

from torchrl_pcjepa import make_env
from torchrl_pcjepa.models.voxel import (GRID_DIMS, FrozenBackboneTokens, GroundPlane, VoxelGrid, fit_grid,
                                         fit_ground_plane, reference_vox_tokens, vox_tokens)
from torchrl_pcjepa.sensor import SENTINEL


@pytest.fixture(scope="module")
def tworoom():
    env = make_env("tworoom", seed=0)
    clouds = torch.stack([env.reset()["point_cloud"] for _ in range(4)])
    plane = fit_ground_plane(clouds)
    return clouds, plane, fit_grid(clouds, plane, GRID_DIMS["tworoom"])


def test_the_fitted_ground_is_z_zero_and_the_walls_stand_on_it(tworoom):
    clouds, plane, grid = tworoom
    can = plane.to_canonical(clouds[0][~(clouds[0] == SENTINEL).all(-1)])
    ground = can[:, 2].abs() < 0.005
    assert ground.float().mean() > 0.5  # most returns are floor, and the floor is z = 0
    assert can[:, 2].min() > -0.01 and 0.15 < can[:, 2].max() < 0.3  # the walls rise about 0.2 m
    r = torch.tensor(plane.rotation)
    assert torch.allclose(r @ r.T, torch.eye(3, dtype=r.dtype), atol=1e-9) and torch.det(r) > 0
    assert grid.cells == 270 and grid.low[2] < 0 < grid.high[2]


def test_a_tilted_plane_is_found_among_clutter():
    g = torch.Generator().manual_seed(0)
    xy = torch.rand(3000, 2, generator=g) * 4 - 2
    tilt = torch.tensor([[1.0, 0.0, 0.0], [0.0, math.cos(0.6), -math.sin(0.6)], [0.0, math.sin(0.6), math.cos(0.6)]])
    floor = torch.cat([xy, torch.zeros(3000, 1)], 1) @ tilt.T + torch.tensor([3.0, 0.0, -1.0])
    clutter = torch.rand(800, 3, generator=g) * 2 + torch.tensor([2.0, -1.0, -0.5])
    plane = fit_ground_plane(torch.cat([floor, clutter])[None])
    assert plane.to_canonical(floor)[:, 2].abs().max() < 1e-4  # float32 points


def test_tokens_ignore_point_order_duplicates_and_misses(tworoom):
    clouds, plane, grid = tworoom
    cloud = clouds[0]
    base = vox_tokens(cloud, grid, plane)
    shuffled = cloud[torch.randperm(len(cloud), generator=torch.Generator().manual_seed(1))]
    doubled = torch.cat([cloud, cloud[:3000], torch.full((500, 3), SENTINEL)])  # duplicates and misses
    assert torch.equal(vox_tokens(shuffled, grid, plane), base)
    assert torch.equal(vox_tokens(doubled, grid, plane), base)


def test_tokens_match_the_cell_by_cell_reference_and_empty_cells_are_zero(tworoom):
    clouds, plane, grid = tworoom
    tok = vox_tokens(clouds, grid, plane)
    for b in range(2):
        assert torch.allclose(tok[b], reference_vox_tokens(clouds[b], grid, plane), atol=1e-6)
    empty = tok[..., 0] == 0
    assert empty.any() and (tok[empty] == 0).all() and (tok[~empty][:, 0] == 1).all()
    assert tok[..., 2:17].abs().max() <= 1.0  # offsets, spreads and covariances in half-cells


def test_a_single_point_cell_has_the_statistics_of_that_point():
    grid = VoxelGrid((2, 1, 1), (0.0, 0.0, 0.0), (2.0, 1.0, 1.0))
    tok = vox_tokens(torch.tensor([[1.505, 0.755, 0.255]]), grid)  # voxel centre (1.505, 0.755, 0.255)
    assert (tok[0] == 0).all()
    t = tok[1]
    expected_offset = torch.tensor([0.01, 0.51, -0.49])  # (centre − cell centre) / half-cell
    assert t[0] == 1 and torch.isclose(t[1], torch.tensor(math.log(2) / math.log(257)))
    for sl in (slice(2, 5), slice(11, 14), slice(14, 17)):  # mean, min, max
        assert torch.allclose(t[sl], expected_offset, atol=1e-5)
    assert (t[5:11] == 0).all()  # no spread, no covariance
    assert t[17:].tolist() == [0, 0, 0, 0, 0, 0, 1, 0]  # sub-cell (+x, +y, −z)


def test_the_backbone_adapter_pools_projects_and_refuses_what_it_cannot_use(tworoom):
    clouds, plane, grid = tworoom
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 32), nn.ReLU(), nn.Linear(32, 24))
    adapter = FrozenBackboneTokens(net, 24, grid, plane, width=16, input_scale=4.0, seed=3)
    tok = adapter(clouds[:2])
    assert tok.shape == (2, 270, 16)
    occupied = vox_tokens(clouds[:2], grid, plane)[..., 0] > 0
    assert (tok[~occupied] == 0).all() and (tok[occupied].abs().sum(-1) > 0).all()
    p = adapter.projection
    assert torch.allclose(p @ p.T, torch.eye(16), atol=1e-5)  # orthonormal rows: 48 → 16
    assert torch.equal(FrozenBackboneTokens(net, 24, grid, plane, width=16, seed=3).projection, p)  # seeded
    assert not any(q.requires_grad for q in adapter.backbone.parameters())
    shuffled = clouds[0][torch.randperm(clouds.shape[1], generator=torch.Generator().manual_seed(2))]
    assert torch.allclose(adapter(shuffled), tok[0], atol=1e-5)
    with pytest.raises(ValueError, match="expected"):
        FrozenBackboneTokens(net, 7, grid, plane)(clouds[0])
    with pytest.raises(ValueError, match="needs a backbone"):
        FrozenBackboneTokens(None, 24, grid, plane)


def test_the_identity_plane_leaves_canonical_points_alone():
    plane = GroundPlane(((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), (0.0, 0.0, 0.0))
    pts = torch.rand(10, 3)
    assert torch.equal(plane.to_canonical(pts), pts)
