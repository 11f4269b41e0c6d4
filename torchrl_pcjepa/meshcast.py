"""Exact ray casting against moving meshes: surface-area BVHs over MuJoCo's triangles, nearest first.

``mujoco.mj_multiRay`` visits every node of its median-split mesh BVH that a ray crosses, with no
ordering and no pruning by the hit already found; on the dense visual meshes of the Cube arm that
costs ~15 µs per ray. Here the same triangles get surface-area-heuristic trees once, and each ray
visits the nearer child first and stops at the closest hit so far, which starts at the ray's
static-scene hit. Only the pixels inside each mesh's projected bounding box are visited.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["MeshSet", "build_bvh", "cast_meshes", "pixel_rects"]

_STACK = 64


@numba.njit(cache=True, inline="always")
def _slab(ox, oy, oz, ix, iy, iz, box, tmax):
    """Entry distance of a local ray (origin o, inverse direction i) into box (min | max) within
    [0, tmax], or -1. Zero direction components carry an infinite inverse (IEEE slabs)."""
    t0, t1 = 0.0, tmax
    for a in range(3):
        o = ox if a == 0 else (oy if a == 1 else oz)
        inv = ix if a == 0 else (iy if a == 1 else iz)
        n = (box[a] - o) * inv
        f = (box[a + 3] - o) * inv
        if n != n or f != f:  # 0 * inf: the ray runs inside this slab's plane
            continue
        if n > f:
            n, f = f, n
        t0 = max(t0, n)
        t1 = min(t1, f)
        if t0 > t1:
            return -1.0
    return t0


@numba.njit(cache=True, inline="always")
def _triangle(ox, oy, oz, dx, dy, dz, tri):
    """Möller–Trumbore distance along a local ray to a triangle stored as 9 coordinates, or -1."""
    ax, ay, az = tri[0], tri[1], tri[2]
    e1x, e1y, e1z = tri[3] - ax, tri[4] - ay, tri[5] - az
    e2x, e2y, e2z = tri[6] - ax, tri[7] - ay, tri[8] - az
    px, py, pz = dy * e2z - dz * e2y, dz * e2x - dx * e2z, dx * e2y - dy * e2x
    det = e1x * px + e1y * py + e1z * pz
    if abs(det) < 1e-18:
        return -1.0
    inv = 1.0 / det
    sx, sy, sz = ox - ax, oy - ay, oz - az
    u = (sx * px + sy * py + sz * pz) * inv
    if u < 0.0 or u > 1.0:
        return -1.0
    qx, qy, qz = sy * e1z - sz * e1y, sz * e1x - sx * e1z, sx * e1y - sy * e1x
    v = (dx * qx + dy * qy + dz * qz) * inv
    if v < 0.0 or u + v > 1.0:
        return -1.0
    return (e2x * qx + e2y * qy + e2z * qz) * inv


_LEAF = 4
_BINS = 16


@numba.njit(cache=True)
def build_bvh(vert, face):
    """A binned-SAH bounding volume hierarchy over one mesh's triangles.

    Returns ``(box (M, 6) as min|max, left (M,), right (M,), first (M,), count (M,), order (F,))``:
    internal nodes have ``count == 0`` and children ``left``/``right``; leaves hold the triangles
    ``order[first:first + count]``. Surface-area splits keep sibling boxes from overlapping the way a
    median split of long, thin CAD triangles does, which is what makes nearest-first traversal cheap.
    """
    nf = face.shape[0]
    tmin = np.empty((nf, 3))
    tmax = np.empty((nf, 3))
    cen = np.empty((nf, 3))
    for f in range(nf):
        for a in range(3):
            x0, x1, x2 = vert[face[f, 0], a], vert[face[f, 1], a], vert[face[f, 2], a]
            tmin[f, a] = min(x0, x1, x2)
            tmax[f, a] = max(x0, x1, x2)
            cen[f, a] = 0.5 * (tmin[f, a] + tmax[f, a])
    cap = 2 * nf + 1
    box = np.empty((cap, 6))
    left = np.full(cap, -1, np.int64)
    right = np.full(cap, -1, np.int64)
    first = np.zeros(cap, np.int64)
    count = np.zeros(cap, np.int64)
    order = np.arange(nf)
    todo = np.empty((cap, 3), np.int64)  # node, start, end
    todo[0] = (0, 0, nf)
    ntodo, nnodes = 1, 1
    bmin = np.empty((_BINS, 3))
    bmax = np.empty((_BINS, 3))
    bcnt = np.empty(_BINS, np.int64)
    while ntodo > 0:
        ntodo -= 1
        node, lo, hi = todo[ntodo]
        for a in range(3):
            box[node, a] = np.inf
            box[node, a + 3] = -np.inf
        cmin = np.full(3, np.inf)
        cmax = np.full(3, -np.inf)
        for i in range(lo, hi):
            f = order[i]
            for a in range(3):
                box[node, a] = min(box[node, a], tmin[f, a])
                box[node, a + 3] = max(box[node, a + 3], tmax[f, a])
                cmin[a] = min(cmin[a], cen[f, a])
                cmax[a] = max(cmax[a], cen[f, a])
        n = hi - lo
        if n <= _LEAF:
            first[node], count[node] = lo, n
            continue
        best_cost, best_axis, best_split = np.inf, -1, -1
        for a in range(3):
            ext = cmax[a] - cmin[a]
            if ext <= 0.0:
                continue
            bcnt[:] = 0
            bmin[:] = np.inf
            bmax[:] = -np.inf
            for i in range(lo, hi):
                f = order[i]
                b = min(_BINS - 1, int((cen[f, a] - cmin[a]) / ext * _BINS))
                bcnt[b] += 1
                for k in range(3):
                    bmin[b, k] = min(bmin[b, k], tmin[f, k])
                    bmax[b, k] = max(bmax[b, k], tmax[f, k])
            for split in range(1, _BINS):
                cost = 0.0
                for side in range(2):
                    b0, b1 = (0, split) if side == 0 else (split, _BINS)
                    c = 0
                    mn = np.full(3, np.inf)
                    mx = np.full(3, -np.inf)
                    for b in range(b0, b1):
                        if bcnt[b] == 0:
                            continue
                        c += bcnt[b]
                        for k in range(3):
                            mn[k] = min(mn[k], bmin[b, k])
                            mx[k] = max(mx[k], bmax[b, k])
                    if c > 0:
                        e = mx - mn
                        cost += c * (e[0] * e[1] + e[1] * e[2] + e[2] * e[0])
                if cost < best_cost:
                    best_cost, best_axis, best_split = cost, a, split
        if best_axis < 0:  # all centroids coincide: split the list in half
            mid = (lo + hi) // 2
        else:
            ext = cmax[best_axis] - cmin[best_axis]
            i, j = lo, hi - 1
            while i <= j:
                f = order[i]
                b = min(_BINS - 1, int((cen[f, best_axis] - cmin[best_axis]) / ext * _BINS))
                if b < best_split:
                    i += 1
                else:
                    order[i], order[j] = order[j], order[i]
                    j -= 1
            mid = i
            if mid == lo or mid == hi:
                mid = (lo + hi) // 2
        left[node], right[node] = nnodes, nnodes + 1
        todo[ntodo] = (nnodes, lo, mid)
        todo[ntodo + 1] = (nnodes + 1, mid, hi)
        ntodo += 2
        nnodes += 2
    return box[:nnodes].copy(), left[:nnodes].copy(), right[:nnodes].copy(), \
        first[:nnodes].copy(), count[:nnodes].copy(), order


@numba.njit(cache=True)
def pixel_rects(origin, cam_rot, xpos, xmat, aabb, tan_x, tan_y, width, height):
    """Per geom, the pixel rectangle ``[r0, r1) x [c0, c1)`` its bounding box can cover.

    A box in front of the sensor projects inside the bounding rectangle of its eight projected
    corners (perspective keeps convex hulls); one pixel of margin absorbs rounding. A box reaching
    behind the sensor plane covers every pixel.
    """
    n = xpos.shape[0]
    out = np.zeros((n, 4), np.int64)
    for g in range(n):
        R = xmat[g]
        umin, umax, vmin, vmax = np.inf, -np.inf, np.inf, -np.inf
        behind = 0
        infront = True
        for corner in range(8):
            lx = aabb[g, 0] + (aabb[g, 3] if corner & 1 else -aabb[g, 3])
            ly = aabb[g, 1] + (aabb[g, 4] if corner & 2 else -aabb[g, 4])
            lz = aabb[g, 2] + (aabb[g, 5] if corner & 4 else -aabb[g, 5])
            wx = xpos[g, 0] + R[0] * lx + R[1] * ly + R[2] * lz - origin[0]
            wy = xpos[g, 1] + R[3] * lx + R[4] * ly + R[5] * lz - origin[1]
            wz = xpos[g, 2] + R[6] * lx + R[7] * ly + R[8] * lz - origin[2]
            cx = wx * cam_rot[0, 0] + wy * cam_rot[1, 0] + wz * cam_rot[2, 0]
            cy = wx * cam_rot[0, 1] + wy * cam_rot[1, 1] + wz * cam_rot[2, 1]
            z = -(wx * cam_rot[0, 2] + wy * cam_rot[1, 2] + wz * cam_rot[2, 2])
            if z <= 1e-9:
                infront = False
                behind += 1
                continue
            u, v = cx / z / tan_x, cy / z / tan_y
            umin, umax = min(umin, u), max(umax, u)
            vmin, vmax = min(vmin, v), max(vmax, v)
        if behind == 8:
            continue  # wholly behind the sensor
        if not infront or not (np.isfinite(umin) and np.isfinite(umax)):
            out[g, 1], out[g, 3] = height, width
            continue
        # pixel k has its centre at (k + 0.5) / m * 2 - 1; rows run top to bottom
        out[g, 2] = max(0, int(np.floor((umin + 1.0) / 2.0 * width - 0.5)) - 1)
        out[g, 3] = min(width, int(np.ceil((umax + 1.0) / 2.0 * width - 0.5)) + 2)
        out[g, 0] = max(0, int(np.floor((1.0 - vmax) / 2.0 * height - 0.5)) - 1)
        out[g, 1] = min(height, int(np.ceil((1.0 - vmin) / 2.0 * height - 0.5)) + 2)
    return out


class MeshSet:
    """Our BVHs for the moving meshes of a model, concatenated for :func:`cast_meshes`.

    Triangles are stored as coordinates in leaf order (float64, the geom frame) so that a leaf
    reads contiguous memory. Geoms sharing a mesh share its tree.

    Examples:
        >>> import mujoco
        >>> xml = '<mujoco><asset><mesh name="t" vertex="0 0 0 1 0 0 0 1 0 0 0 1"/></asset>' \\
        ...       '<worldbody><body><freejoint/><geom type="mesh" mesh="t"/></body></worldbody></mujoco>'
        >>> MeshSet(mujoco.MjModel.from_xml_string(xml), np.array([0])).tris.shape
        (4, 9)
    """

    def __init__(self, model, geom_ids: np.ndarray) -> None:
        self.geom_ids = np.asarray(geom_ids, np.int64)
        meshes = model.geom_dataid[self.geom_ids]
        parts, node_off, tri_off = {}, {}, {}
        n_nodes = n_tris = 0
        for mid in dict.fromkeys(meshes.tolist()):
            v0, nv = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
            f0, nf = model.mesh_faceadr[mid], model.mesh_facenum[mid]
            vert = model.mesh_vert[v0:v0 + nv].astype(np.float64)
            face = model.mesh_face[f0:f0 + nf].astype(np.int64)
            box, left, right, first, count, order = build_bvh(vert, face)
            parts[mid] = (box, left, right, first, count, vert[face[order]].reshape(-1, 9))
            node_off[mid], tri_off[mid] = n_nodes, n_tris
            n_nodes += len(box)
            n_tris += len(order)
        cat = [np.concatenate(a) for a in zip(*parts.values())]
        self.box, left, right, first, self.count, self.tris = cat
        offs = np.concatenate([np.full(len(p[0]), node_off[m]) for m, p in parts.items()])
        toffs = np.concatenate([np.full(len(p[0]), tri_off[m]) for m, p in parts.items()])
        internal = self.count == 0
        self.left = np.where(internal, left + offs, -1)
        self.right = np.where(internal, right + offs, -1)
        self.first = first + toffs
        self.root = np.array([node_off[m] for m in meshes], np.int64)


@numba.njit(cache=True)
def cast_meshes(origin, dirs, width, rects, xpos, xmat, geom_ids, root, box, left, right, first,
                count, tris, dist, geom):
    """Lower ``dist``/``geom`` in place where a ray meets one of the meshes nearer than it already is.

    ``dist`` holds each ray's current nearest hit (use the max range for misses); per mesh geom ``g``
    only the rays of ``rects[g]`` are cast, into the geom frame given by ``xpos[g]``, ``xmat[g]``, and
    traversed from node ``root[g]`` of the concatenated trees (see :class:`MeshSet`).
    """
    stack = np.empty(_STACK, np.int64)
    entry = np.empty(_STACK)  # entry distance of each stacked node: skipped once a hit is nearer
    for g in range(geom_ids.shape[0]):
        r0, r1, c0, c1 = rects[g, 0], rects[g, 1], rects[g, 2], rects[g, 3]
        if r0 >= r1 or c0 >= c1:
            continue
        R = xmat[g]
        px, py, pz = origin[0] - xpos[g, 0], origin[1] - xpos[g, 1], origin[2] - xpos[g, 2]
        ox = R[0] * px + R[3] * py + R[6] * pz
        oy = R[1] * px + R[4] * py + R[7] * pz
        oz = R[2] * px + R[5] * py + R[8] * pz
        for row in range(r0, r1):
            for col in range(c0, c1):
                k = row * width + col
                wx, wy, wz = dirs[k, 0], dirs[k, 1], dirs[k, 2]
                dx = R[0] * wx + R[3] * wy + R[6] * wz
                dy = R[1] * wx + R[4] * wy + R[7] * wz
                dz = R[2] * wx + R[5] * wy + R[8] * wz
                ix = 1.0 / dx if dx != 0.0 else np.inf
                iy = 1.0 / dy if dy != 0.0 else np.inf
                iz = 1.0 / dz if dz != 0.0 else np.inf
                best = dist[k]
                hit = False
                n = 0
                t_root = _slab(ox, oy, oz, ix, iy, iz, box[root[g]], best)
                if t_root >= 0.0:
                    stack[0], entry[0] = root[g], t_root
                    n = 1
                while n > 0:
                    n -= 1
                    if entry[n] > best:
                        continue
                    node = stack[n]
                    if count[node] > 0:
                        for i in range(first[node], first[node] + count[node]):
                            t = _triangle(ox, oy, oz, dx, dy, dz, tris[i])
                            if 0.0 <= t < best:
                                best = t
                                hit = True
                        continue
                    ca, cb = left[node], right[node]
                    ta = _slab(ox, oy, oz, ix, iy, iz, box[ca], best)
                    tb = _slab(ox, oy, oz, ix, iy, iz, box[cb], best)
                    # push the farther child first so the nearer one is explored (and prunes) first
                    if ta >= 0.0 and tb >= 0.0:
                        if ta < tb:
                            stack[n], entry[n], stack[n + 1], entry[n + 1] = cb, tb, ca, ta
                        else:
                            stack[n], entry[n], stack[n + 1], entry[n + 1] = ca, ta, cb, tb
                        n += 2
                    elif ta >= 0.0:
                        stack[n], entry[n] = ca, ta
                        n += 1
                    elif tb >= 0.0:
                        stack[n], entry[n] = cb, tb
                        n += 1
                if hit:
                    dist[k] = best
                    geom[k] = geom_ids[g]
