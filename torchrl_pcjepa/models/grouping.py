"""Point-cloud tokenization for the encoder (docs/models.md): drop misses, FPS centres, ball neighbours.

Every choice here is a function of the point *coordinates*, never of their order, so the encoder is
invariant to permuting a scan:

- FPS starts at the valid point with the lexicographically smallest ``(x, y, z)`` and breaks exact
  distance ties towards the lexicographically smaller point.
- The ball query ranks the candidates inside a ball by a pseudo-random 63-bit key hashed from the
  float32 bit patterns of each point and the seed, and keeps the ``n_samples`` smallest keys. That
  is a uniform draw without replacement, reproducible from the seed. A point has one key per seed,
  so overlapping balls agree on which of their shared points they prefer.

The fast paths are numba kernels, parallel over clouds; :func:`reference_fps` and
:func:`reference_ball_query` are plain-torch statements of the same rules, kept here for the tests and
``benchmarks/grouping.py``, which check that both give identical indices.
"""

from __future__ import annotations

from contextlib import contextmanager

import numba
import numpy as np
import torch
from torch import Tensor

from torchrl_pcjepa.sensor import SENTINEL

__all__ = ["pack_valid", "drop_low", "farthest_point_sample", "ball_query", "group", "point_keys",
           "reference_fps", "reference_ball_query"]

# splitmix64 constants, as the signed int64 values of the same bits (torch has no uint64 shifts)
_GAMMA = 0x9E3779B97F4A7C15 - (1 << 64)
_MIX1 = 0xBF58476D1CE4E5B9 - (1 << 64)
_MIX2 = 0x94D049BB133111EB - (1 << 64)
# the grid cell is a hair wider than the radius so that float rounding can never put a point
# accepted by the float32 distance test two cells away from its centre
_CELL_SLACK = 1.0 + 1e-4


# --------------------------------------------------------------------------------------------------
# packing


def pack_valid(clouds: Tensor) -> tuple[Tensor, Tensor]:
    """Drop the sentinel misses of each cloud, keeping the order of the rest, and pad to a batch.

    Args:
        clouds: ``(B, N, 3)`` or one ``(N, 3)`` cloud; misses are ``-1`` in all three coordinates.

    Returns:
        ``points (B, M, 3)`` float32 with ``M`` the largest valid count (padding is zeros) and
        ``lengths (B,)`` int64, the valid count of each cloud.

    Examples:
        >>> c = torch.tensor([[[1., 2., 3.], [-1., -1., -1.], [4., 5., 6.]]])
        >>> pts, n = pack_valid(c)
        >>> pts.tolist(), n.tolist()
        ([[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]], [2])
    """
    if clouds.dim() == 2:
        clouds = clouds.unsqueeze(0)
    if clouds.dim() != 3 or clouds.shape[-1] != 3:
        raise ValueError(f"clouds must have shape (B, N, 3) or (N, 3), got {tuple(clouds.shape)}")
    # numpy, single-threaded: a chain of small multi-threaded torch ops stalled for ~20 ms per cloud
    # on a busy 2-core machine, 40x the work
    c = _np_points(clouds)
    if not np.isfinite(c).all():
        raise ValueError("clouds contain NaN or infinite coordinates")
    valid = (c != SENTINEL).any(-1)
    lengths = valid.sum(1)
    if not lengths.all():
        raise ValueError(f"all-miss scan at batch index {np.argmin(lengths)}: no valid point to group")
    points = np.zeros((len(c), lengths.max(), 3), np.float32)
    for b, n in enumerate(lengths):
        points[b, :n] = c[b, valid[b]]
    return torch.from_numpy(points), torch.from_numpy(lengths.astype(np.int64))


# --------------------------------------------------------------------------------------------------
# farthest point sampling


@numba.njit(cache=True, inline="always")
def _lex_less(p, i, j):
    """Whether point ``i`` of ``p (n, 3)`` precedes point ``j`` in (x, y, z) order."""
    for a in range(3):
        if p[i, a] != p[j, a]:
            return p[i, a] < p[j, a]
    return False


@numba.njit(cache=True)
def _fps_cloud(p, n, k, out, start):
    """FPS over ``p[:n]`` into ``out (k,)`` from point ``start`` (−1: the lexicographically smallest);
    indices repeat cyclically once all ``n`` are taken."""
    cur = start
    if cur < 0:
        cur = 0
        for i in range(1, n):
            if _lex_less(p, i, cur):
                cur = i
    mind = np.full(n, np.inf, np.float32)
    for j in range(min(k, n)):
        out[j] = cur
        cx, cy, cz = p[cur, 0], p[cur, 1], p[cur, 2]
        best, nxt = np.float32(-1.0), 0
        for i in range(n):
            dx, dy, dz = p[i, 0] - cx, p[i, 1] - cy, p[i, 2] - cz
            d = dx * dx + dy * dy + dz * dz
            if d < mind[i]:
                mind[i] = d
            d = mind[i]
            if d > best or (d == best and _lex_less(p, i, nxt)):
                best, nxt = d, i
        cur = nxt
    for j in range(n, k):
        out[j] = out[j - n]


@contextmanager
def _torch_threads():
    """Run numba's parallel kernels on torch's thread count, and leave that count as it was.

    Numba's OpenMP layer shares libgomp with torch: left alone, its first parallel kernel sets the
    process's OpenMP threads to every core, so a process that asked torch for one thread got two,
    and beside other jobs its small matrix products then ran a hundred times slower.
    """
    threads = torch.get_num_threads()
    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    try:
        yield
    finally:
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)


@numba.njit(cache=True, parallel=True)
def _fps_batch(points, lengths, k, out, starts):
    """:func:`_fps_cloud` of every cloud of ``points (B, M, 3)``, the clouds spread over threads."""
    for b in numba.prange(points.shape[0]):
        _fps_cloud(points[b], lengths[b], k, out[b], starts[b])


def farthest_point_sample(points: Tensor, lengths: Tensor, k: int, starts: Tensor | None = None) -> Tensor:
    """Deterministic, order-invariant farthest point sampling of ``k`` centres per cloud.

    Starts at the lexicographically smallest valid point (or at ``starts``, one index per cloud);
    each next centre is the valid point with the largest squared (float32) distance to the centres
    so far, exact ties going to the lexicographically smaller point. With fewer than ``k`` valid
    points the indices repeat cyclically.

    Args:
        points, lengths: as returned by :func:`pack_valid`.
        k: centres per cloud.
        starts: ``(B,)`` first centre of each cloud, or None.

    Returns:
        ``(B, k)`` int64 indices into ``points``.

    Examples:
        >>> pts = torch.tensor([[[0., 0., 0.], [1., 0., 0.], [0.2, 0., 0.], [-3., 0., 0.]]])
        >>> farthest_point_sample(pts, torch.tensor([3]), 4).tolist()  # the 4th point is padding
        [[0, 1, 2, 0]]
    """
    if k < 1:
        raise ValueError(f"k must be positive, got {k}")
    out = np.empty((points.shape[0], k), np.int64)
    p, n = _np_points(points), lengths.numpy()
    first = np.full(len(n), -1, np.int64) if starts is None else np.asarray(starts, np.int64)
    if starts is not None and ((first < 0) | (first >= n)).any():
        raise ValueError(f"FPS starts {first.tolist()} lie outside the clouds' {n.tolist()} valid points")
    # one cloud runs on this thread: in a one-iteration parallel region numba's OpenMP worker spins
    # idle, and on a busy 2-core machine that made FPS of one 8000-point scan 3x slower (7.5 ms, 2.3 ms)
    if len(n) == 1:
        _fps_cloud(p[0], n[0], k, out[0], first[0])
    else:
        with _torch_threads():
            _fps_batch(p, n, k, out, first)
    return torch.from_numpy(out)


# --------------------------------------------------------------------------------------------------
# ball query


@numba.njit(cache=True, inline="always")
def _splitmix64(z):
    z = z + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@numba.njit(cache=True)
def _keys_cloud(bits, n, seed_hash, out):
    """Keys of ``n`` points from their float32 bit patterns ``bits (n, 3)`` (uint32 as uint64)."""
    for i in range(n):
        h = _splitmix64(((bits[i, 0] << np.uint64(32)) | bits[i, 1]) ^ seed_hash)
        out[i] = np.int64(_splitmix64(h ^ bits[i, 2]) >> np.uint64(1))


@numba.njit(cache=True)
def _ball_cloud(p, keys, n, centres, r2, cell, m, out, cand_key, cand_idx):
    """Ball query of one cloud ``p[:n]`` with point ``keys`` into ``out (k, m)``, by a grid of ``cell``.

    The points are sorted by cell id with x the fastest axis, so the three cells along x of each
    (dy, dz) neighbour row are one contiguous run found by two binary searches.
    """
    lo = np.empty(3)
    hi = np.empty(3)
    for a in range(3):
        lo[a], hi[a] = np.inf, -np.inf
    for i in range(n):
        for a in range(3):
            lo[a] = min(lo[a], p[i, a])
            hi[a] = max(hi[a], p[i, a])
    # a border cell on each side, so a neighbour row never wraps onto the next one
    dims = np.empty(3, np.int64)
    for a in range(3):
        dims[a] = int((hi[a] - lo[a]) / cell) + 3
    cid = np.empty(n, np.int64)
    for i in range(n):
        c = 0
        for a in (2, 1, 0):
            c = c * dims[a] + int((p[i, a] - lo[a]) / cell) + 1
        cid[i] = c
    order = np.argsort(cid, kind="mergesort")
    scid = cid[order]
    sp = np.empty((n, 3), np.float32)  # sorted copies: a neighbour run reads contiguous memory
    skey = np.empty(n, np.int64)
    for s in range(n):
        sp[s] = p[order[s]]
        skey[s] = keys[order[s]]
    row_y, row_z = dims[0], dims[0] * dims[1]
    for q in range(centres.shape[0]):
        ci = centres[q]
        cx, cy, cz = p[ci, 0], p[ci, 1], p[ci, 2]
        c = cid[ci]
        count = 0  # candidates so far; the best min(count, m) are kept sorted by (key, index)
        for oz in range(-1, 2):
            for oy in range(-1, 2):
                mid = c + oz * row_z + oy * row_y
                start = np.searchsorted(scid, mid - 1)
                end = np.searchsorted(scid, mid + 1, side="right")
                for s in range(start, end):
                    dx, dy, dz = sp[s, 0] - cx, sp[s, 1] - cy, sp[s, 2] - cz
                    if dx * dx + dy * dy + dz * dz > r2:
                        continue
                    key, idx = skey[s], order[s]
                    count += 1
                    slot = min(count, m) - 1
                    if count > m and (key > cand_key[slot]
                                      or (key == cand_key[slot] and idx > cand_idx[slot])):
                        continue
                    # insertion step: shift the larger kept ones up by one
                    while slot > 0 and (cand_key[slot - 1] > key
                                        or (cand_key[slot - 1] == key and cand_idx[slot - 1] > idx)):
                        cand_key[slot], cand_idx[slot] = cand_key[slot - 1], cand_idx[slot - 1]
                        slot -= 1
                    cand_key[slot], cand_idx[slot] = key, idx
        kept = min(count, m)  # >= 1: the centre lies in its own ball
        for j in range(m):
            out[q, j] = cand_idx[j % kept]


@numba.njit(cache=True)
def _ball_one(points, bits, n, centres, seed_hash, r2, cell, m, out):
    """Keys and ball query of one cloud, with its own candidate buffers."""
    keys = np.empty(n, np.int64)
    _keys_cloud(bits, n, seed_hash, keys)
    cand_key = np.empty(m, np.int64)
    cand_idx = np.empty(m, np.int64)
    _ball_cloud(points, keys, n, centres, r2, cell, m, out, cand_key, cand_idx)


@numba.njit(cache=True, parallel=True)
def _ball_batch(points, bits, lengths, centres, seed_hash, r2, cell, m, out):
    """:func:`_ball_one` of every cloud, the clouds spread over threads."""
    for b in numba.prange(points.shape[0]):
        _ball_one(points[b], bits[b], lengths[b], centres[b], seed_hash, r2, cell, m, out[b])


def ball_query(points: Tensor, lengths: Tensor, centres: Tensor, radius: float, n_samples: int = 32,
               seed: int = 0) -> Tensor:
    """``n_samples`` neighbours per centre drawn uniformly without replacement within ``radius``.

    A point is a candidate when its squared float32 distance to the centre is at most
    ``float32(radius**2)``. Candidates are ranked by :func:`point_keys` and the ``n_samples``
    smallest keys are kept, in key order; a ball with fewer candidates repeats them cyclically.

    Args:
        points, lengths: as returned by :func:`pack_valid`.
        centres: ``(B, k)`` int64 indices of valid points, e.g. from :func:`farthest_point_sample`.
        radius: ball radius in metres.
        n_samples: neighbours per ball.
        seed: selects the draw; the same seed gives the same neighbours whatever the point order.

    Returns:
        ``(B, k, n_samples)`` int64 indices into ``points``.

    Examples:
        >>> pts = torch.tensor([[[0., 0., 0.], [0.1, 0., 0.], [5., 0., 0.]]])
        >>> nb = ball_query(pts, torch.tensor([3]), torch.tensor([[0, 2]]), radius=0.2, n_samples=4)
        >>> sorted(set(nb[0, 0].tolist())), nb[0, 1].tolist()
        ([0, 1], [2, 2, 2, 2])
    """
    if not radius > 0 or n_samples < 1:
        raise ValueError(f"need radius > 0 and n_samples >= 1, got {radius} and {n_samples}")
    _check_centres(centres, lengths)
    out = np.empty((*centres.shape, n_samples), np.int64)
    p, n, c = _np_points(points), lengths.numpy(), centres.numpy()
    bits = p.view(np.uint32).astype(np.uint64)
    args = (_seed_hash(seed), _radius2(radius), float(radius) * _CELL_SLACK, n_samples)
    if len(n) == 1:  # on this thread, as in farthest_point_sample
        _ball_one(p[0], bits[0], n[0], c[0], *args, out[0])
    else:
        with _torch_threads():
            _ball_batch(p, bits, n, c, *args, out)
    return torch.from_numpy(out)


# --------------------------------------------------------------------------------------------------
# the whole grouping stage


def drop_low(clouds: Tensor, plane: tuple[float, float, float, float], min_height: float) -> Tensor:
    """The clouds with every return less than ``min_height`` above ``plane`` = (n, d) turned into a
    miss (``n·p + d`` is a point's height over the plane; see ``RangeSensor.ground_plane``).

    Raises ``ValueError`` naming the cloud where no return stands that high, since an empty cloud
    has nothing to tokenize.

    Examples:
        >>> c = torch.tensor([[[0., 0., 0.01], [1., 1., 0.25], [-1., -1., -1.]]])  # floor, box, miss
        >>> drop_low(c, (0., 0., 1., 0.), 0.03).tolist()
        [[[-1.0, -1.0, -1.0], [1.0, 1.0, 0.25], [-1.0, -1.0, -1.0]]]
    """
    normal = torch.tensor(plane[:3], dtype=clouds.dtype, device=clouds.device)
    hit = (clouds != SENTINEL).any(-1)
    low = hit & (clouds @ normal + plane[3] < min_height)
    kept = (hit & ~low).sum(-1).reshape(-1)
    if not kept.all():
        raise ValueError(f"no return {min_height} m or more above the ground in cloud "
                         f"{int(torch.argmin(kept))}: ground removal left nothing to tokenize")
    return torch.where(low.unsqueeze(-1), torch.full_like(clouds, SENTINEL), clouds)


def group(clouds: Tensor, k: int, radius: float, n_samples: int = 32,
          seed: int = 0, random_start: bool = False) -> tuple[Tensor, Tensor]:
    """Tokenize raw scans: drop misses, take ``k`` FPS centres and ``n_samples`` ball neighbours each.

    Args:
        clouds: ``(B, N, 3)`` (or one ``(N, 3)``) sensor-frame points with misses at ``-1``.
        k, radius, n_samples, seed: see :func:`farthest_point_sample` and :func:`ball_query`.
        random_start: start each cloud's FPS at a valid point drawn by ``seed`` instead of the
            lexicographically smallest (a training augmentation: the same scan, another set of centres).

    Returns:
        ``centres (B, k, 3)`` and ``neighbours (B, k, n_samples, 3)``, float32 absolute coordinates
        (subtract the centres for offsets); unbatched for an ``(N, 3)`` input.

    Examples:
        >>> cloud = torch.rand(1000, 3)
        >>> cloud[::2] = -1.0  # half the rays missed
        >>> centres, neighbours = group(cloud, k=16, radius=0.3, n_samples=8)
        >>> centres.shape, neighbours.shape
        (torch.Size([16, 3]), torch.Size([16, 8, 3]))
        >>> bool(((neighbours - centres[:, None]).norm(dim=-1) <= 0.3 + 1e-6).all())
        True
    """
    points, lengths = pack_valid(clouds)
    starts = None
    if random_start:
        starts = torch.from_numpy(np.random.default_rng(seed).integers(0, lengths.numpy()))
    idx = farthest_point_sample(points, lengths, k, starts)
    nbr = ball_query(points, lengths, idx, radius, n_samples, seed)
    p, rows = points.numpy(), np.arange(len(points))[:, None]  # numpy, as in pack_valid
    centres = torch.from_numpy(p[rows, idx.numpy()])
    neighbours = torch.from_numpy(p[rows[..., None], nbr.numpy()])
    if clouds.dim() == 2:
        return centres[0], neighbours[0]
    return centres, neighbours


# --------------------------------------------------------------------------------------------------
# plain-torch references (tests and benchmarks only)


def point_keys(points: Tensor, seed: int = 0) -> Tensor:
    """The ball-query ranking key of every point: splitmix64 of its float32 bits and the seed.

    Plain torch, on int64 with emulated logical shifts; the numba kernels compute the same keys.

    Examples:
        >>> pts = torch.tensor([[0.5, 1.0, -2.0], [0.5, 1.0, -2.0], [0.5, 1.0, 2.0]])
        >>> k = point_keys(pts)
        >>> bool(k[0] == k[1]), bool(k[0] == k[2]), bool((k >= 0).all())
        (True, False, True)
    """
    bits = points.to(torch.float32).contiguous().view(torch.int32).to(torch.int64) & 0xFFFFFFFF
    h = _splitmix64_torch(((bits[..., 0] << 32) | bits[..., 1]) ^ _seed_hash_signed(seed))
    return _srl(_splitmix64_torch(h ^ bits[..., 2]), 1)


def reference_fps(points: Tensor, lengths: Tensor, k: int) -> Tensor:
    """The classic FPS loop in plain torch, under the same rules as :func:`farthest_point_sample`.

    The points are first put in lexicographic order, so that the classic start at index 0 and
    ``argmax`` taking the first maximum implement the order-invariant start and tie rule.

    Examples:
        >>> pts = torch.rand(2, 500, 3)
        >>> n = torch.tensor([500, 300])
        >>> torch.equal(reference_fps(pts, n, 64), farthest_point_sample(pts, n, 64))
        True
    """
    out = torch.empty(points.shape[0], k, dtype=torch.int64)
    for b, n in enumerate(lengths.tolist()):
        perm = _lex_order(points[b, :n])
        p = points[b, perm]
        taken = torch.empty(min(k, n), dtype=torch.int64)
        mind = torch.full((n,), float("inf"))
        cur = torch.tensor(0)
        for j in range(len(taken)):
            taken[j] = cur
            d = p - p[cur]
            mind = torch.minimum(mind, d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
            cur = mind.argmax()
        out[b] = perm[taken[torch.arange(k) % n]]
    return out


def reference_ball_query(points: Tensor, lengths: Tensor, centres: Tensor, radius: float,
                         n_samples: int = 32, seed: int = 0) -> Tensor:
    """:func:`ball_query` by a full ``(k, n)`` distance matrix per cloud, in plain torch.

    Examples:
        >>> pts = torch.rand(1, 2000, 3)
        >>> n, c = torch.tensor([2000]), torch.tensor([[0, 5, 9]])
        >>> torch.equal(reference_ball_query(pts, n, c, 0.1, 16), ball_query(pts, n, c, 0.1, 16))
        True
    """
    _check_centres(centres, lengths)
    r2 = torch.tensor(_radius2(radius))
    out = torch.empty(*centres.shape, n_samples, dtype=torch.int64)
    for b, n in enumerate(lengths.tolist()):
        p = points[b, :n]
        d = p[centres[b]][:, None] - p[None]  # (k, n, 3)
        inside = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2] <= r2
        keys = torch.where(inside, point_keys(p, seed), torch.iinfo(torch.int64).max)
        kept = min(n_samples, n)
        best = keys.topk(kept, dim=1, largest=False).indices  # sorted by key, candidates first
        cyc = torch.arange(n_samples) % inside.sum(1, keepdim=True)
        out[b] = best.gather(1, cyc)
    return out


# --------------------------------------------------------------------------------------------------
# helpers


def _np_points(points: Tensor) -> np.ndarray:
    return points.detach().to("cpu", torch.float32).contiguous().numpy()


def _radius2(radius: float) -> float:
    """The squared radius both the kernels and the references compare float32 distances against."""
    return float(np.float32(radius * radius))


def _seed_hash(seed: int) -> np.uint64:
    return np.uint64(_splitmix64(np.uint64(seed % (1 << 64))))


def _seed_hash_signed(seed: int) -> int:
    return int(_seed_hash(seed).astype(np.int64))


def _check_centres(centres: Tensor, lengths: Tensor) -> None:
    if centres.dim() != 2 or centres.shape[0] != lengths.shape[0]:
        raise ValueError(f"centres must have shape (B, k) with B={lengths.shape[0]}, "
                         f"got {tuple(centres.shape)}")
    if ((centres < 0) | (centres >= lengths[:, None])).any():
        raise ValueError("centres must index valid points (0 <= index < lengths[b])")


def _srl(x: Tensor, s: int) -> Tensor:
    """Logical right shift of int64 bit patterns."""
    return (x >> s) & ((1 << (64 - s)) - 1)


def _splitmix64_torch(z: Tensor) -> Tensor:
    # int64 add and multiply wrap like uint64 ones; only the shifts need emulating
    z = z + _GAMMA
    z = (z ^ _srl(z, 30)) * _MIX1
    z = (z ^ _srl(z, 27)) * _MIX2
    return z ^ _srl(z, 31)


def _lex_order(p: Tensor) -> Tensor:
    """Indices sorting ``p (n, 3)`` by (x, y, z), equal points keeping their order."""
    perm = torch.arange(p.shape[0])
    for a in (2, 1, 0):
        perm = perm[torch.sort(p[perm, a], stable=True).indices]
    return perm
