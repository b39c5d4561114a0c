"""Compiled (Numba) kernels of TSDF fusion on a block grid: integration with free-space carving and the closing
in one pass over the voxels, the closed voxels' relaxing, and marching cubes.

The grid is a set of ``n`` blocks of ``r^3`` voxels, as in Open3D's ``VoxelBlockGrid``: block ``b`` has the
integer key ``keys[b]`` (its corner in block units), voxel ``v = x + r (y + r z)`` of it sits at world position
``(keys[b] r + (x, y, z)) voxel_size``; values are ``(n, r^3)`` arrays. ``neighbours`` (n, 27) holds, per block,
the index of the block at offset ``(dx, dy, dz)`` in {-1, 0, 1}^3 (slot ``(dx+1) + 3 (dy+1) + 9 (dz+1)``), -1 where
that block is not in the grid. The integration reproduces Open3D's ``VoxelBlockGrid.integrate`` voxel for voxel
(depth read at the truncated projection, colour at the rounded one, the same truncation and running means:
tests/reconstruct/test_fusion.py compares the meshes of both engines), but does every camera, the free-space
pass and the closing in one pass, in parallel over blocks; marching cubes uses a table derived here
(:func:`mc_tables`) with a consistent face rule, so the mesh is watertight wherever the grid is.
"""

from __future__ import annotations

import heapq
import os

import numba as nb
import numpy as np
import numpy.typing as npt

# the parallel kernels run on OpenMP: numba's default first choice, TBB, needs a newer TBB than the one
# installed beside Open3D (numba warns, then falls back); the workers of the local executor are spawned, not
# forked, which is what OpenMP needs
nb.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]  # type: ignore[attr-defined]

F32 = npt.NDArray[np.float32]
I32 = npt.NDArray[np.int32]


def _corner(i: int) -> tuple[int, int, int]:
    return (i & 1, (i >> 1) & 1, (i >> 2) & 1)


def _edges() -> list[tuple[int, int, int]]:
    """The cube's 12 edges as (corner a, corner b, axis), b = a + 2^axis."""
    return [(a, a | (1 << axis), axis) for axis in range(3) for a in range(8) if not a & (1 << axis)]


def mc_tables() -> tuple[I32, I32, I32]:
    """Marching cubes tables for corner i at offset (i & 1, i >> 1 & 1, i >> 2 & 1), case bit i set where corner
    i is inside (tsdf < 0): per case its triangle count (256,), its triangles as edge indices (256, T, 3), and
    per edge (12, 4) the owning corner's offset and the edge's axis.

    Derived, not transcribed: on every cube face the crossing edges pair up (two of them; or four, where the
    face's diagonal corners share a sign, and then each inside corner is cut off on its own, the rule both
    cubes sharing the face apply), the pairs chain into loops, every loop is fanned into triangles, and each
    triangle is wound counter-clockwise seen from outside (its normal along the inside-to-outside corners)."""
    edges = _edges()
    edge_of = {(a, b): k for k, (a, b, _) in enumerate(edges)}
    mid = np.array([(np.add(_corner(a), _corner(b)) / 2.0) for a, b, _ in edges])
    faces = []  # per face, its 4 corners in cyclic order
    for axis in range(3):
        u, w = [ax for ax in range(3) if ax != axis]
        for side in (0, 1):
            base = side << axis
            faces.append([base, base | (1 << u), base | (1 << u) | (1 << w), base | (1 << w)])
    triangles: list[list[tuple[int, int, int]]] = []
    for case in range(256):
        inside = [(case >> i) & 1 == 1 for i in range(8)]
        partners: dict[int, list[int]] = {}
        for ring in faces:
            ring_edges = [
                edge_of[(min(ring[j], ring[(j + 1) % 4]), max(ring[j], ring[(j + 1) % 4]))] for j in range(4)
            ]
            crossing = [
                j for j in range(4) if inside[ring[j]] != inside[ring[(j + 1) % 4]]
            ]  # edge j joins ring[j] and ring[j + 1]
            if len(crossing) == 2:
                pairs = [(ring_edges[crossing[0]], ring_edges[crossing[1]])]
            elif len(crossing) == 4:  # each inside corner's two edges pair: inside corners stay apart
                pairs = [(ring_edges[(j - 1) % 4], ring_edges[j]) for j in range(4) if inside[ring[j]]]
            else:
                pairs = []
            for e0, e1 in pairs:
                partners.setdefault(e0, []).append(e1)
                partners.setdefault(e1, []).append(e0)
        tris: list[tuple[int, int, int]] = []
        todo = set(partners)
        while todo:
            start = min(todo)
            loop, prev, cur = [start], -1, start
            while True:
                nxt = [e for e in partners[cur] if e != prev]
                nxt_e = nxt[0] if nxt else partners[cur][0]
                if nxt_e == start:
                    break
                loop.append(nxt_e)
                prev, cur = cur, nxt_e
            todo -= set(loop)
            pts = mid[loop]
            centred = pts - pts.mean(axis=0)
            ccw_normal = np.cross(centred, np.roll(centred, -1, axis=0)).sum(axis=0)
            outward = np.zeros(3)
            for k in loop:
                a, _, axis = edges[k]
                outward[axis] += 1.0 if inside[a] else -1.0  # from the inside corner to the outside one
            if float(ccw_normal @ outward) < 0:
                loop = loop[::-1]
            tris += [(loop[0], loop[j], loop[j + 1]) for j in range(1, len(loop) - 1)]
        triangles.append(tris)
    t_max = max(len(t) for t in triangles)
    count = np.array([len(t) for t in triangles], np.int32)
    table = np.full((256, t_max, 3), -1, np.int32)
    for case, tris in enumerate(triangles):
        if tris:
            table[case, : len(tris)] = tris
    owner = np.array([(*_corner(a), axis) for a, _, axis in edges], np.int32)
    return count, table, owner


TRI_COUNT, TRI_TABLE, EDGE_OWNER = mc_tables()


def use_threads() -> int:
    """Sets the calling thread's Numba thread count: ``OMP_NUM_THREADS`` where it is set (the local executor and
    Ray give each worker its share of the CPUs there, as for Open3D's OpenMP), else every CPU; returns it."""
    limit = int(nb.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]
    want = os.environ.get("OMP_NUM_THREADS", "").strip()
    n = min(limit, int(want)) if want.isdigit() and int(want) > 0 else limit
    nb.set_num_threads(n)
    return n


def block_neighbours(keys: I32) -> I32:
    """(n, 27) index of each block's neighbour at offset (dx, dy, dz), slot (dx+1) + 3 (dy+1) + 9 (dz+1); -1 none."""
    n = int(keys.shape[0])
    out = np.full((n, 27), -1, np.int32)
    if n == 0:
        return out
    k = keys.astype(np.int64)
    lo = k.min(axis=0) - 1
    lut = np.full(tuple(k.max(axis=0) - lo + 2), -1, np.int32)
    kz = k - lo
    lut[kz[:, 0], kz[:, 1], kz[:, 2]] = np.arange(n, dtype=np.int32)
    for dz in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                out[:, (dx + 1) + 3 * (dy + 1) + 9 * (dz + 1)] = lut[
                    kz[:, 0] + dx, kz[:, 1] + dy, kz[:, 2] + dz
                ]
    return out


@nb.njit(inline="always")
def _at(neighbours: I32, b: int, x: int, y: int, z: int, r: int) -> tuple[np.int64, np.int64]:
    """(block, voxel) of voxel (x, y, z) of block b, each coordinate in [-1, r]; block -1 where not in the grid."""
    dx = -1 if x < 0 else (1 if x >= r else 0)
    dy = -1 if y < 0 else (1 if y >= r else 0)
    dz = -1 if z < 0 else (1 if z >= r else 0)
    if dx == 0 and dy == 0 and dz == 0:
        return np.int64(b), np.int64(x + r * (y + r * z))
    bb = neighbours[b, (dx + 1) + 3 * (dy + 1) + 9 * (dz + 1)]
    return np.int64(bb), np.int64((x - dx * r) + r * ((y - dy * r) + r * (z - dz * r)))


@nb.njit(parallel=True, cache=True, fastmath=False)
def integrate(
    keys: I32,
    r: int,
    voxel_size: float,
    in_view: npt.NDArray[np.bool_],  # (n, C): the camera's own surface blocks (Open3D integrates those only)
    R: F32,  # (C, 3, 3) world -> camera
    t: F32,  # (C, 3)
    K_depth: F32,  # (C, 4) fx, fy, cx, cy of the depth images
    K_colour: F32,  # (C, 4) of the colour images
    depth: npt.NDArray[np.uint16],  # (C, H, W) mm; 0 none; far_mm: seen empty
    sizes: I32,  # (C, 2) each depth image's (h, w) inside the padded stack
    colour: npt.NDArray[np.uint8],  # (C, Hc, Wc, 3); shape (C, 0, 0, 3) without colour
    colour_sizes: I32,  # (C, 2)
    far_mm: int,
    depth_max_m: float,
    trunc_m: float,
    carve: bool,
    fill: bool,
    fill_xy_r2: F32,  # (3,) the fill volume's centre x, y and radius^2
    fill_z: F32,  # (2,) its z range
    closed_weight: float,
    closed_colour: float,
    tsdf: F32,  # (n, r^3) outputs
    weight: F32,
    rgb: F32,  # (n, r^3, 3)
    seen: npt.NDArray[np.uint8],  # (n, r^3): 1 surface observed, 2 free (carved), 3 inside (filled), 0 none
) -> None:
    """One pass over every voxel of every block: the running TSDF and colour means over the cameras (Open3D's
    integrate), then, with ``carve``, the closing of voxels no surface observation reached: free (tsdf +1)
    where a camera saw empty space through them, and with ``fill`` inside (tsdf -1) where none did and they lie
    in the fill volume; closed voxels get ``closed_weight`` and ``closed_colour``."""
    n = keys.shape[0]
    n_cams = R.shape[0]
    with_colour = colour.shape[1] > 0
    vs = np.float32(voxel_size)
    trunc = np.float32(trunc_m)
    dmax = np.float32(depth_max_m)
    one = np.float32(1.0)
    far = np.uint16(far_mm)
    wmax = sizes[:, 1].astype(np.float32) - one
    hmax = sizes[:, 0].astype(np.float32) - one
    cwmax = colour_sizes[:, 1].astype(np.float32) - one
    chmax = colour_sizes[:, 0].astype(np.float32) - one
    cw = np.float32(closed_weight)
    cc = np.float32(closed_colour)
    r2 = r * r
    for b in nb.prange(n):
        for zz in range(r):
            z = np.float32(keys[b, 2] * r + zz) * vs
            for yy in range(r):
                y = np.float32(keys[b, 1] * r + yy) * vs
                for xx in range(r):
                    v = xx + r * yy + r2 * zz
                    x = np.float32(keys[b, 0] * r + xx) * vs
                    ts = np.float32(0.0)
                    w = np.float32(0.0)
                    c0 = np.float32(0.0)
                    c1 = np.float32(0.0)
                    c2 = np.float32(0.0)
                    free = False
                    for c in range(n_cams):
                        zc = R[c, 2, 0] * x + R[c, 2, 1] * y + R[c, 2, 2] * z + t[c, 2]
                        if zc <= 0:
                            continue
                        xc = R[c, 0, 0] * x + R[c, 0, 1] * y + R[c, 0, 2] * z + t[c, 0]
                        yc = R[c, 1, 0] * x + R[c, 1, 1] * y + R[c, 1, 2] * z + t[c, 1]
                        u = K_depth[c, 0] * xc / zc + K_depth[c, 2]
                        vv = K_depth[c, 1] * yc / zc + K_depth[c, 3]
                        if not (u >= 0 and vv >= 0 and u <= wmax[c] and vv <= hmax[c]):
                            continue
                        ui = int(u)
                        vi = int(vv)
                        d_mm = depth[c, vi, ui]
                        if d_mm == 0:
                            continue
                        if d_mm == far:
                            free = True
                            continue
                        if not in_view[b, c]:
                            continue
                        d = np.float32(d_mm) / np.float32(1000.0)
                        sdf = d - zc
                        if d > dmax or sdf < -trunc:
                            continue
                        if sdf > trunc:
                            sdf = trunc
                        sdf = sdf / trunc
                        inv = one / (w + one)
                        ts = (w * ts + sdf) * inv
                        if with_colour:
                            # Open3D: unproject (ui, vi) at depth 1 with the depth K, project with the
                            # colour K, round (C's round() for uf >= 0)
                            xn = (np.float32(ui) - K_depth[c, 2]) / K_depth[c, 0]
                            yn = (np.float32(vi) - K_depth[c, 3]) / K_depth[c, 1]
                            uf = K_colour[c, 0] * xn + K_colour[c, 2]
                            vf = K_colour[c, 1] * yn + K_colour[c, 3]
                            if uf >= 0 and vf >= 0 and uf <= cwmax[c] and vf <= chmax[c]:
                                uc = int(uf + np.float32(0.5))
                                vc = int(vf + np.float32(0.5))
                                c0 = (w * c0 + np.float32(colour[c, vc, uc, 0])) * inv
                                c1 = (w * c1 + np.float32(colour[c, vc, uc, 1])) * inv
                                c2 = (w * c2 + np.float32(colour[c, vc, uc, 2])) * inv
                        w += one
                    state = np.uint8(1) if w > 0 else np.uint8(0)
                    if w == 0 and carve:
                        if free:
                            state = np.uint8(2)
                        elif fill:
                            dx = x - fill_xy_r2[0]
                            dy = y - fill_xy_r2[1]
                            if dx * dx + dy * dy <= fill_xy_r2[2] and z >= fill_z[0] and z <= fill_z[1]:
                                state = np.uint8(3)
                            else:
                                state = np.uint8(2)
                        if state != 0:
                            ts = one if state == 2 else -one
                            w = cw
                            c0 = c1 = c2 = cc
                    tsdf[b, v] = ts
                    weight[b, v] = w
                    rgb[b, v, 0] = c0
                    rgb[b, v, 1] = c1
                    rgb[b, v, 2] = c2
                    seen[b, v] = state


@nb.njit(parallel=True, cache=True)
def relax(
    neighbours: I32,
    r: int,
    tsdf: F32,
    weight: F32,
    seen: npt.NDArray[np.uint8],
    weight_threshold: float,
    free_floor: float,
    iterations: int,
) -> None:
    """Jacobi iterations on the closed voxels (``seen`` 2 free, 3 inside): each takes the mean tsdf of its 6
    neighbours that marching cubes uses (weight above the threshold, across block borders); observed voxels stay
    fixed and free ones at least ``free_floor``. In place on ``tsdf``. Each closed voxel's neighbours are found
    once (an unusable one points at a zero past the end), then every iteration is 6 gathers per closed voxel."""
    n = tsdf.shape[0]
    r3 = r * r * r
    counts = np.zeros(n + 1, np.int64)
    for b in range(n):
        k = 0
        for v in range(r3):
            if seen[b, v] >= 2:
                k += 1
        counts[b + 1] = counts[b] + k
    m = counts[n]
    if m == 0 or iterations <= 0:
        return
    zero = n * r3  # index of the zero past the end
    nbr = np.empty((m, 6), np.int32)
    own = np.empty(m, np.int32)
    inv_count = np.empty(m, np.float32)
    floor = np.empty(m, np.float32)
    thr = np.float32(weight_threshold)
    for b in nb.prange(n):
        k = counts[b]
        for v in range(r3):
            if seen[b, v] < 2:
                continue
            x = v % r
            y = (v // r) % r
            z = v // (r * r)
            own[k] = b * r3 + v
            floor[k] = np.float32(free_floor) if seen[b, v] == 2 else np.float32(-np.inf)
            cnt = 0
            j = 0
            for axis in range(3):
                for step in (-1, 1):
                    xx = x + step if axis == 0 else x
                    yy = y + step if axis == 1 else y
                    zz = z + step if axis == 2 else z
                    bb, vv = _at(neighbours, b, xx, yy, zz, r)
                    if bb >= 0 and weight[bb, vv] > thr:
                        nbr[k, j] = bb * r3 + vv
                        cnt += 1
                    else:
                        nbr[k, j] = zero
                    j += 1
            # a closed voxel always has a usable neighbour? not at the grid's edge: then it keeps its value
            inv_count[k] = np.float32(1.0) / np.float32(cnt) if cnt > 0 else np.float32(0.0)
            k += 1
    values = np.zeros(n * r3 + 1, np.float32)
    values[: n * r3] = tsdf.reshape(-1)
    cur = np.empty(m, np.float32)
    for _ in range(iterations):
        for k in nb.prange(m):
            if inv_count[k] == 0:
                cur[k] = values[own[k]]
                continue
            q = nbr[k]
            s = values[q[0]] + values[q[1]] + values[q[2]] + values[q[3]] + values[q[4]] + values[q[5]]
            cur[k] = max(s * inv_count[k], floor[k])
        for k in nb.prange(m):
            values[own[k]] = cur[k]
    flat = tsdf.reshape(-1)
    for k in nb.prange(m):
        flat[own[k]] = cur[k]


@nb.njit(inline="always")
def _padded_codes(
    neighbours: I32, r: int, tsdf: F32, weight: F32, threshold: float, b: int, pad: npt.NDArray[np.uint8]
) -> None:
    """Block b's voxel codes (0 unusable: weight not above the threshold or no block, 1 outside, 2 inside)
    with a one-voxel border from its neighbours, pad[x + 1, y + 1, z + 1] for x, y, z in [-1, r]."""
    p = r + 2
    thr = np.float32(threshold)
    for zz in range(p):
        for yy in range(p):
            for xx in range(p):
                bb, vv = _at(neighbours, b, xx - 1, yy - 1, zz - 1, r)
                code = np.uint8(0)
                if bb >= 0 and weight[bb, vv] > thr:
                    code = np.uint8(2) if tsdf[bb, vv] < 0 else np.uint8(1)
                pad[xx, yy, zz] = code


@nb.njit(inline="always")
def _cube_case(pad: npt.NDArray[np.uint8], x: int, y: int, z: int) -> int:
    """Case of the cube with its corner at voxel (x, y, z) (from -1), -1 unless all 8 corners are usable."""
    case = 0
    for i in range(8):
        code = pad[x + 1 + (i & 1), y + 1 + ((i >> 1) & 1), z + 1 + ((i >> 2) & 1)]
        if code == 0:
            return -1
        if code == 2:
            case |= 1 << i
    return case


@nb.njit(parallel=True, cache=True)
def marching_cubes(
    keys: I32,
    neighbours: I32,
    r: int,
    voxel_size: float,
    tsdf: F32,
    weight: F32,
    rgb: F32,
    weight_threshold: float,
) -> tuple[npt.NDArray[np.float64], I32, F32]:
    """Vertices (world metres, float64), triangles (int32, counter-clockwise seen from outside) and vertex colours
    (interpolated like the vertices, the grid's units) of the zero level set, over cubes whose 8 corners all have
    weight above ``weight_threshold`` (Open3D's rule). Deterministic: vertices in block order, then voxel, then
    axis."""
    # the tables are module constants: Numba freezes them into the compiled code
    tri_count, tri_table, edge_owner = TRI_COUNT, TRI_TABLE, EDGE_OWNER
    n = tsdf.shape[0]
    r3 = r * r * r
    vid = np.empty((n, r3, 3), np.int32)
    cases = np.empty((n, r3), np.int16)
    vcount = np.zeros(n + 1, np.int64)
    tcount = np.zeros(n + 1, np.int64)
    for b in nb.prange(n):
        pad = np.empty((r + 2, r + 2, r + 2), np.uint8)
        _padded_codes(neighbours, r, tsdf, weight, weight_threshold, b, pad)
        kv = 0
        kt = 0
        outside = False
        inside = False
        for code in pad.ravel():
            outside |= code == 1
            inside |= code == 2
        if not (outside and inside):  # one sign (or none) all around: no cube here crosses the surface
            cases[b] = 0
            vid[b] = -1
            continue
        for z in range(r):
            for y in range(r):
                for x in range(r):
                    v = x + r * (y + r * z)
                    c = _cube_case(pad, x, y, z)
                    cases[b, v] = c
                    if c > 0:
                        kt += tri_count[c]
                    own = pad[x + 1, y + 1, z + 1]
                    for axis in range(3):
                        vid[b, v, axis] = -1
                        ex = x + 1 + (axis == 0)
                        ey = y + 1 + (axis == 1)
                        ez = z + 1 + (axis == 2)
                        other = pad[ex, ey, ez]
                        if own == 0 or other == 0 or own == other:
                            continue
                        # a vertex if one of the 4 cubes sharing this edge is complete
                        a1 = (axis + 1) % 3
                        a2 = (axis + 2) % 3
                        for s in range(4):
                            cx = x - ((s & 1) if a1 == 0 else 0) - ((s >> 1) if a2 == 0 else 0)
                            cy = y - ((s & 1) if a1 == 1 else 0) - ((s >> 1) if a2 == 1 else 0)
                            cz = z - ((s & 1) if a1 == 2 else 0) - ((s >> 1) if a2 == 2 else 0)
                            if _cube_case(pad, cx, cy, cz) >= 0:
                                vid[b, v, axis] = kv
                                kv += 1
                                break
        vcount[b + 1] = kv
        tcount[b + 1] = kt
    for b in range(n):
        vcount[b + 1] += vcount[b]
        tcount[b + 1] += tcount[b]
    verts = np.empty((vcount[n], 3), np.float64)
    cols = np.empty((vcount[n], 3), np.float32)
    tris = np.empty((tcount[n], 3), np.int32)
    for b in nb.prange(n):
        for v in range(r3):
            x = v % r
            y = (v // r) % r
            z = v // (r * r)
            for axis in range(3):
                if vid[b, v, axis] < 0:
                    continue
                k = vid[b, v, axis] + vcount[b]
                vid[b, v, axis] = k
                bb, vv = _at(neighbours, b, x + (axis == 0), y + (axis == 1), z + (axis == 2), r)
                t0 = tsdf[b, v]
                ratio = t0 / (t0 - tsdf[bb, vv])
                verts[k, 0] = (keys[b, 0] * r + x + (ratio if axis == 0 else 0.0)) * voxel_size
                verts[k, 1] = (keys[b, 1] * r + y + (ratio if axis == 1 else 0.0)) * voxel_size
                verts[k, 2] = (keys[b, 2] * r + z + (ratio if axis == 2 else 0.0)) * voxel_size
                for ch in range(3):
                    cols[k, ch] = (1 - ratio) * rgb[b, v, ch] + ratio * rgb[bb, vv, ch]
    # triangles read the vertex ids of the neighbour blocks too: they must all be final
    for b in nb.prange(n):
        kt = tcount[b]
        for v in range(r3):
            c = cases[b, v]
            if c <= 0:
                continue
            x = v % r
            y = (v // r) % r
            z = v // (r * r)
            for i in range(tri_count[c]):
                for j in range(3):
                    e = tri_table[c, i, j]
                    bb, vv = _at(
                        neighbours, b, x + edge_owner[e, 0], y + edge_owner[e, 1], z + edge_owner[e, 2], r
                    )
                    tris[kt, j] = vid[bb, vv, edge_owner[e, 3]]
                kt += 1
    return verts, tris, cols


@nb.njit(cache=True)
def fill_unseen_colours(
    vertices: npt.NDArray[np.float64],
    triangles: I32,
    colours: npt.NDArray[np.uint8],
    unseen: npt.NDArray[np.bool_],
) -> None:
    """Gives every ``unseen`` vertex the colour of the seen vertex nearest to it along the mesh (Dijkstra over
    the edges of the triangles that touch unseen vertices, from their seen vertices); grey where no seen vertex
    is connected. In place on ``colours``. Along the surface, not through space: a patch on the torso does
    not take the colour of an arm hanging beside it."""
    n = vertices.shape[0]
    # the edges of triangles with an unseen vertex, both directions, as CSR
    deg = np.zeros(n + 1, np.int64)
    for i in range(triangles.shape[0]):
        a, b, c = triangles[i, 0], triangles[i, 1], triangles[i, 2]
        if unseen[a] or unseen[b] or unseen[c]:
            deg[a + 1] += 2
            deg[b + 1] += 2
            deg[c + 1] += 2
    for i in range(n):
        deg[i + 1] += deg[i]
    adj = np.empty(deg[n], np.int64)
    fill = deg[:-1].copy()
    for i in range(triangles.shape[0]):
        a, b, c = triangles[i, 0], triangles[i, 1], triangles[i, 2]
        if unseen[a] or unseen[b] or unseen[c]:
            adj[fill[a]] = b
            adj[fill[a] + 1] = c
            fill[a] += 2
            adj[fill[b]] = a
            adj[fill[b] + 1] = c
            fill[b] += 2
            adj[fill[c]] = a
            adj[fill[c] + 1] = b
            fill[c] += 2
    dist = np.full(n, np.inf)
    source = np.full(n, -1, np.int64)
    heap = [(0.0, np.int64(0)) for _ in range(0)]
    for s in range(n):
        if not unseen[s] and deg[s + 1] > deg[s]:
            dist[s] = 0.0
            source[s] = s
            heap.append((0.0, np.int64(s)))
    heapq.heapify(heap)
    while heap:
        d, v = heapq.heappop(heap)
        if d > dist[v]:
            continue
        for k in range(deg[v], deg[v + 1]):
            w = adj[k]
            if not unseen[w]:
                continue
            dx = vertices[w, 0] - vertices[v, 0]
            dy = vertices[w, 1] - vertices[v, 1]
            dz = vertices[w, 2] - vertices[v, 2]
            nd = d + np.sqrt(dx * dx + dy * dy + dz * dz)
            if nd < dist[w]:
                dist[w] = nd
                source[w] = source[v]
                heapq.heappush(heap, (nd, w))
    for u in range(n):
        if unseen[u]:
            for ch in range(3):
                colours[u, ch] = colours[source[u], ch] if source[u] >= 0 else np.uint8(128)


def compile_kernels() -> None:
    """Compiles (or loads from Numba's cache) every kernel of the fusion pipeline with the argument types fusion
    passes, on a tiny grid: the set-up script calls it once, so no later process pays the ~20 s compilation."""
    from reconstruct import depthkernels
    from reconstruct.meshdata import MeshData

    r, n, c = 4, 2, 1
    keys = np.array([[0, 0, 0], [1, 0, 0]], np.int32)
    nbrs = block_neighbours(keys)
    depth = np.full((c, 6, 8), 1000, np.uint16)
    cams = np.zeros((c, 2), np.int32) + np.array([6, 8], np.int32)
    k = np.array([[4.0, 4.0, 4.0, 3.0]], np.float32)
    tsdf = np.empty((n, r**3), np.float32)
    weight = np.empty((n, r**3), np.float32)
    rgb = np.empty((n, r**3, 3), np.float32)
    state = np.empty((n, r**3), np.uint8)
    for colour in (np.zeros((c, 6, 8, 3), np.uint8), np.zeros((c, 0, 0, 3), np.uint8)):
        integrate(
            keys, r, 0.01, np.ones((n, c), bool), np.eye(3, dtype=np.float32)[None], np.zeros((c, 3), np.float32),
            k, k, depth, cams, colour, cams, 8500, 8.0, 0.04, True, True, np.zeros(3, np.float32),
            np.zeros(2, np.float32), 1.5, -1000.0, tsdf, weight, rgb, state,
        )  # fmt: skip
    relax(nbrs, r, tsdf, weight, state, 0.5, 0.02, 1)
    marching_cubes(keys, nbrs, r, 0.01, tsdf, weight, rgb, 0.5)
    square = MeshData(np.zeros((3, 3)), np.array([[0, 1, 2]], np.int32))
    fill_unseen_colours(square.vertices_m, square.triangles, np.zeros((3, 3), np.uint8), np.zeros(3, bool))
    square.without_small_components(1, 0.0)
    img = np.zeros((6, 8), np.uint16)
    ray = np.zeros((6, 8), np.float32)
    depthkernels.cut_depth(img, img, 30.0, 0.015, ray, ray, np.eye(3, dtype=np.float32), np.zeros(3, np.float32),
                           np.zeros(5, np.float32))  # fmt: skip
    depthkernels.upsample(img, 2, 8500, 0.03)
