"""Canonical-frame voxel tokens for the frozen-encoder world models (paper §3.2.1, Appendix A).

A scan becomes a fixed grid of tokens, the same cells in every frame of a scene:

1. **Canonical frame.** The scene's ground plane is fitted once, robustly, from scans
   (:func:`fit_ground_plane`: RANSAC, then a least-squares refit on the inliers); points are rotated
   so that its normal is +z and translated so that it is z = 0, the gravity-aligned frame.
2. **Voxel deduplication.** Points snap to the centres of 1 cm voxels, one point per occupied voxel,
   so the density of the scan pattern does not weigh cells and the result depends neither on the
   order of the points nor on duplicates within a voxel.
3. **The grid.** A per-scene box in the canonical frame (:func:`fit_grid`, from the same scans) is
   cut into ``dims`` cells (Cube/Reacher 8×8×4 = 256, Push-T 12×11×2 = 264, Two-Room 10×9×3 = 270).
4. **Tokens.** Vox-WM's token of a cell is 25 statistics of its points' offsets from the cell centre,
   in units of the half-cell (so offsets lie in [−1, 1] whatever the scene's scale), in this order:
   occupancy, ``log(1+n)/log(1+256)``, mean (3), standard deviation (3), the off-diagonal
   covariances xy, xz, yz (3), minimum (3), maximum (3), and the occupancy of the 2×2×2 sub-cells
   (8, index 4·[x>0] + 2·[y>0] + [z>0]). Empty cells are zero tokens. :class:`FrozenBackboneTokens` instead pools a frozen per-point feature network's
   features per cell (mean ‖ max) and projects them to 192 values by a fixed seeded random
   orthogonal matrix (Utonia-WM).

Examples:
    >>> cloud = torch.rand(2, 500, 3) * torch.tensor([1.0, 1.0, 0.2])   # canonical frame, metres
    >>> grid = VoxelGrid(dims=(4, 4, 2), low=(0.0, 0.0, 0.0), high=(1.0, 1.0, 0.2))
    >>> vox_tokens(cloud, grid).shape
    torch.Size([2, 32, 25])
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from torchrl_pcjepa.sensor import SENTINEL

__all__ = ["GRID_DIMS", "GroundPlane", "VoxelGrid", "fit_ground_plane", "fit_grid", "canonical_points",
           "voxel_centres", "vox_tokens", "reference_vox_tokens", "FrozenBackboneTokens", "VOX_FEATURES"]

VOX_FEATURES = 25
VOXEL = 0.01  # metres: the deduplication voxel
_HALF = 2048  # voxel indices within ±20 m of the canonical origin (the sensors reach 8 m)
# The paper's token grid of each scene (docs/models.md).
GRID_DIMS = {"cube": (8, 8, 4), "reacher": (8, 8, 4), "pusht": (12, 11, 2), "tworoom": (10, 9, 3)}


@dataclass(frozen=True)
class GroundPlane:
    """The rigid map from the sensor frame to the canonical frame: ``p ↦ R (p − origin)``.

    ``rotation`` rows are the canonical axes in sensor coordinates (row 2 is the plane normal,
    pointing to the sensor's side); ``origin`` is the sensor's foot on the plane.
    """

    rotation: tuple[tuple[float, float, float], ...]
    origin: tuple[float, float, float]

    def to_canonical(self, points: torch.Tensor) -> torch.Tensor:
        r = torch.tensor(self.rotation, dtype=points.dtype, device=points.device)
        o = torch.tensor(self.origin, dtype=points.dtype, device=points.device)
        return (points - o) @ r.T


@dataclass(frozen=True)
class VoxelGrid:
    """``dims`` cells spanning the canonical-frame box ``low``–``high`` (metres)."""

    dims: tuple[int, int, int]
    low: tuple[float, float, float]
    high: tuple[float, float, float]

    @property
    def cells(self) -> int:
        return math.prod(self.dims)

    def cell_size(self, device=None) -> torch.Tensor:
        return (torch.tensor(self.high, device=device) - torch.tensor(self.low, device=device)) / \
            torch.tensor(self.dims, device=device)


def _valid(cloud: torch.Tensor) -> torch.Tensor:
    return ~(cloud == SENTINEL).all(-1)


def fit_ground_plane(clouds: torch.Tensor, iterations: int = 200, tolerance: float = 0.01,
                     seed: int = 0) -> GroundPlane:
    """The dominant plane of sensor-frame scans ``(F, N, 3)`` (misses at the sentinel): RANSAC with
    ``iterations`` seeded three-point draws and a ``tolerance`` (m) inlier band, then a least-squares
    refit on the inliers. The largest plane of every scene here is its floor or table top.

    Examples:
        >>> xy = torch.rand(1, 2000, 2) * 4 - 2
        >>> floor = torch.cat([xy, torch.full((1, 2000, 1), -1.5)], -1)     # z = -1.5 in the sensor frame
        >>> plane = fit_ground_plane(floor)
        >>> plane.to_canonical(floor)[..., 2].abs().max() < 1e-4
        tensor(True)
    """
    pts = clouds.reshape(-1, 3)
    pts = pts[_valid(pts)].double()
    if len(pts) < 3:
        raise ValueError("fitting a ground plane needs returns: the scans hold fewer than 3 points")
    g = torch.Generator().manual_seed(seed)
    sub = pts[torch.randperm(len(pts), generator=g)[:20000]]  # inlier counts on a fixed subsample
    best, best_count = None, -1
    for _ in range(iterations):
        a, b, c = sub[torch.randint(len(sub), (3,), generator=g)]
        n = torch.linalg.cross(b - a, c - a)
        if n.norm() < 1e-9:
            continue
        n = n / n.norm()
        count = int(((sub - a) @ n).abs().lt(tolerance).sum())
        if count > best_count:
            best, best_count = (n, a), count
    n, a = best
    inliers = pts[((pts - a) @ n).abs() < tolerance]
    centre = inliers.mean(0)
    normal = torch.linalg.svd(inliers - centre, full_matrices=False).Vh[-1]
    if float((torch.zeros(3, dtype=normal.dtype) - centre) @ normal) < 0:
        normal = -normal  # +z toward the sensor, which looks down on its scene
    # Canonical x: the sensor's viewing axis (+x in the sensor frame) projected on the plane.
    x = torch.tensor([1.0, 0.0, 0.0], dtype=normal.dtype)
    x = x - (x @ normal) * normal
    if x.norm() < 1e-6:
        x = torch.tensor([0.0, 1.0, 0.0], dtype=normal.dtype) - normal[1] * normal
    x = x / x.norm()
    y = torch.linalg.cross(normal, x)
    origin = ((centre @ normal) * normal)  # the sensor's (the sensor frame's origin's) foot on the plane
    rot = torch.stack([x, y, normal])
    return GroundPlane(tuple(map(tuple, rot.tolist())), tuple(origin.tolist()))


def canonical_points(cloud: torch.Tensor, plane: GroundPlane) -> tuple[torch.Tensor, torch.Tensor]:
    """Canonical-frame points ``(..., N, 3)`` and the mask of returns ``(..., N)``."""
    valid = _valid(cloud)
    return plane.to_canonical(cloud), valid


def voxel_centres(points: torch.Tensor, valid: torch.Tensor, voxel: float = VOXEL) -> tuple[torch.Tensor, torch.Tensor]:
    """One point per occupied ``voxel``: ``(centres (M, 3), batch index (M,))`` of a batch ``(B, N, 3)``.

    Centres are the voxels' own centres, so the result is the same set for any order of the points
    and any duplicates within a voxel.
    """
    b = torch.arange(points.shape[0], device=points.device)[:, None].expand(valid.shape)[valid]
    keys = torch.floor(points[valid] / voxel).long() + _HALF
    if len(keys) and (keys.min() < 0 or keys.max() >= 2 * _HALF):
        raise ValueError(f"points lie beyond ±{_HALF * voxel:.0f} m of the canonical origin")
    # One int64 per (cloud, voxel): a 1-D unique is several times faster than a row-wise one.
    packed = ((b * (2 * _HALF) + keys[:, 0]) * (2 * _HALF) + keys[:, 1]) * (2 * _HALF) + keys[:, 2]
    uniq = torch.unique(packed)
    ijk = torch.stack([(uniq // (2 * _HALF) ** 2) % (2 * _HALF), (uniq // (2 * _HALF)) % (2 * _HALF),
                       uniq % (2 * _HALF)], 1) - _HALF
    return (ijk.to(points.dtype) + 0.5) * voxel, uniq // (2 * _HALF) ** 3


def _cell_of(centres: torch.Tensor, grid: VoxelGrid):
    """Each voxel centre's cell (flat index) and its offset from that cell's centre in half-cells;
    voxels outside the box are dropped."""
    lo = torch.tensor(grid.low, dtype=centres.dtype, device=centres.device)
    size = grid.cell_size(centres.device).to(centres.dtype)
    dims = torch.tensor(grid.dims, device=centres.device)
    ijk = torch.floor((centres - lo) / size).long()
    inside = ((ijk >= 0) & (ijk < dims)).all(-1)
    ijk = ijk[inside]
    offset = ((centres[inside] - lo) / size - ijk - 0.5) * 2  # in [−1, 1)
    flat = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    return flat, offset, inside


def vox_tokens(cloud: torch.Tensor, grid: VoxelGrid, plane: GroundPlane | None = None) -> torch.Tensor:
    """Vox-WM tokens ``(B, cells, 25)`` of clouds ``(B, N, 3)``: sensor-frame with ``plane``, or
    already canonical without. Vectorised: one scatter per statistic over all cells and clouds."""
    squeeze = cloud.dim() == 2
    cloud = cloud[None] if squeeze else cloud
    pts, valid = canonical_points(cloud, plane) if plane is not None else (cloud, _valid(cloud))
    centres, batch = voxel_centres(pts.double(), valid)
    flat, off, inside = _cell_of(centres, grid)
    idx = batch[inside] * grid.cells + flat
    total = cloud.shape[0] * grid.cells
    n = torch.bincount(idx, minlength=total).double()
    occupied = n > 0
    nn_ = n.clamp_min(1)[:, None]

    def summed(values):
        return torch.zeros(total, values.shape[1], dtype=values.dtype).index_add_(0, idx, values)

    mean = summed(off) / nn_
    centred = off - mean[idx]
    var = summed(centred * centred) / nn_
    cov = summed(torch.stack([centred[:, 0] * centred[:, 1], centred[:, 0] * centred[:, 2],
                              centred[:, 1] * centred[:, 2]], 1)) / nn_
    big = torch.full((total, 3), math.inf, dtype=off.dtype)
    lo = big.scatter_reduce(0, idx[:, None].expand(-1, 3), off, "amin")
    hi = (-big).scatter_reduce(0, idx[:, None].expand(-1, 3), off, "amax")
    sub = ((off > 0).long() * torch.tensor([4, 2, 1])).sum(1)
    subcells = (torch.bincount(idx * 8 + sub, minlength=total * 8).reshape(total, 8) > 0).double()
    tok = torch.cat([occupied.double()[:, None], (torch.log1p(n) / math.log1p(256))[:, None], mean, var.sqrt(),
                     cov, lo, hi, subcells], 1)
    tok = torch.where(occupied[:, None], tok, torch.zeros_like(tok)).float()
    tok = tok.reshape(cloud.shape[0], grid.cells, VOX_FEATURES)
    return tok[0] if squeeze else tok


def reference_vox_tokens(cloud: torch.Tensor, grid: VoxelGrid, plane: GroundPlane | None = None) -> torch.Tensor:
    """The same tokens computed cell by cell with plain masks (the straightforward version the
    benchmark and the tests compare :func:`vox_tokens` with). One cloud ``(N, 3)`` → ``(cells, 25)``."""
    pts, valid = canonical_points(cloud[None], plane) if plane is not None else (cloud[None], _valid(cloud[None]))
    centres, _ = voxel_centres(pts.double(), valid)
    lo = torch.tensor(grid.low, dtype=torch.float64)
    size = grid.cell_size().double()
    out = torch.zeros(grid.cells, VOX_FEATURES, dtype=torch.float64)
    cell = 0
    for i in range(grid.dims[0]):
        for j in range(grid.dims[1]):
            for k in range(grid.dims[2]):
                ijk = torch.tensor([i, j, k], dtype=torch.float64)
                rel = (centres - lo) / size - ijk
                pts_ = ((rel - 0.5) * 2)[((rel >= 0) & (rel < 1)).all(-1)]
                if len(pts_):
                    c = pts_ - pts_.mean(0)
                    cov = c.T @ c / len(pts_)
                    sub = ((pts_ > 0).long() * torch.tensor([4, 2, 1])).sum(1)
                    occ = torch.zeros(8, dtype=torch.float64)
                    occ[sub.unique()] = 1
                    out[cell] = torch.cat([torch.tensor([1.0, math.log1p(len(pts_)) / math.log1p(256)],
                                                        dtype=torch.float64),
                                           pts_.mean(0), cov.diagonal().sqrt(),
                                           torch.stack([cov[0, 1], cov[0, 2], cov[1, 2]]), pts_.amin(0), pts_.amax(0),
                                           occ])
                cell += 1
    return out.float()


def fit_grid(clouds: torch.Tensor, plane: GroundPlane, dims, quantile: float = 0.005) -> VoxelGrid:
    """The scene's token box from canonical scans: x and y between the ``quantile`` and
    ``1 − quantile`` of the returns, z from 1 cm below the ground to the top quantile."""
    pts, valid = canonical_points(clouds, plane)
    p = pts[valid].double()
    p = p[torch.randperm(len(p), generator=torch.Generator().manual_seed(0))[:200000]]
    lo = torch.quantile(p, quantile, dim=0)
    hi = torch.quantile(p, 1 - quantile, dim=0)
    return VoxelGrid(tuple(int(d) for d in dims), (float(lo[0]), float(lo[1]), -0.01),
                     (float(hi[0]), float(hi[1]), float(hi[2])))


class FrozenBackboneTokens(nn.Module):
    """Tokens from any frozen per-point feature network: voxel-deduplicated canonical points →
    ``backbone`` → per-cell mean ‖ max of the features → a fixed random orthogonal projection to
    ``width`` (a seeded Gaussian matrix, orthonormalised by QR). Empty cells are zero tokens.

    Args:
        backbone: an ``nn.Module`` mapping coordinates ``(M, 3)`` to features ``(M, F)``; it is put in
            eval mode and never trained (Utonia's Point Transformer V3 for Utonia-WM).
        features: ``F``, the backbone's feature width.
        grid, plane: the scene's token grid and ground plane.
        width: token width (the paper's 192).
        input_scale: coordinates are multiplied by it before the backbone (Utonia's tabletop factor 4.0).
        seed: seed of the projection.

    Examples:
        >>> net = nn.Sequential(nn.Linear(3, 16), nn.ReLU())
        >>> grid = VoxelGrid((2, 2, 1), (0.0, 0.0, 0.0), (1.0, 1.0, 0.5))
        >>> plane = GroundPlane(((1, 0, 0), (0, 1, 0), (0, 0, 1)), (0.0, 0.0, 0.0))
        >>> FrozenBackboneTokens(net, 16, grid, plane, width=8)(torch.rand(3, 100, 3)).shape
        torch.Size([3, 4, 8])
    """

    def __init__(self, backbone: nn.Module, features: int, grid: VoxelGrid, plane: GroundPlane, width: int = 192,
                 input_scale: float = 1.0, seed: int = 0) -> None:
        super().__init__()
        if backbone is None:
            raise ValueError("FrozenBackboneTokens needs a backbone module (coordinates (M, 3) → features (M, F))")
        self.backbone = backbone.eval().requires_grad_(False)
        self.features, self.grid, self.plane, self.input_scale = features, grid, plane, input_scale
        g = torch.Generator().manual_seed(seed)
        q, _ = torch.linalg.qr(torch.randn(max(width, 2 * features), min(width, 2 * features), generator=g))
        # (width, 2F): orthonormal rows when it compresses, orthonormal columns when it widens.
        self.register_buffer("projection", (q.T if width <= 2 * features else q).contiguous())

    @torch.no_grad()
    def forward(self, cloud: torch.Tensor) -> torch.Tensor:
        squeeze = cloud.dim() == 2
        cloud = cloud[None] if squeeze else cloud
        pts, valid = canonical_points(cloud, self.plane)
        centres, batch = voxel_centres(pts.double(), valid)
        feats = self.backbone((centres * self.input_scale).float())
        if feats.shape != (len(centres), self.features):
            raise ValueError(f"the backbone returned features {tuple(feats.shape)}, expected "
                             f"({len(centres)}, {self.features})")
        flat, _, inside = _cell_of(centres, self.grid)
        idx = batch[inside] * self.grid.cells + flat
        f = feats[inside]
        total = cloud.shape[0] * self.grid.cells
        n = torch.bincount(idx, minlength=total).clamp_min(1)[:, None]
        mean = torch.zeros(total, self.features).index_add_(0, idx, f) / n
        mx = torch.full((total, self.features), -math.inf).scatter_reduce(
            0, idx[:, None].expand(-1, self.features), f, "amax")
        pooled = torch.cat([mean, mx], 1)
        occupied = torch.bincount(idx, minlength=total) > 0
        pooled = torch.where(occupied[:, None], pooled, torch.zeros_like(pooled))
        tok = (pooled @ self.projection.T).reshape(cloud.shape[0], self.grid.cells, -1)
        return tok[0] if squeeze else tok
