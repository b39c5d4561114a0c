"""The compiled TSDF kernels (reconstruct/tsdfkernels.py) on grids whose answer is known: the derived marching
cubes table closes every surface and winds it outwards, a sphere's level set lands on the sphere, the colour
fill follows the surface. (Their agreement with Open3D's VoxelBlockGrid on a simulated take is tested in
test_fusion.py.)"""

from __future__ import annotations

import numpy as np
import pytest

from reconstruct import tsdfkernels as K
from reconstruct.meshdata import MeshData


def _grid(field: np.ndarray, r: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A dense (X, Y, Z) field cut into r^3 blocks: keys (n, 3), values (n, r^3) with x fastest."""
    nx, ny, nz = (s // r for s in field.shape)
    keys = np.array([(i, j, k) for k in range(nz) for j in range(ny) for i in range(nx)], np.int32)
    blocks = np.stack(
        [
            field[i * r : (i + 1) * r, j * r : (j + 1) * r, k * r : (k + 1) * r].transpose(2, 1, 0).ravel()
            for i, j, k in keys
        ]
    )
    return keys, blocks.astype(np.float32), K.block_neighbours(keys)


def _edge_uses(t: np.ndarray) -> np.ndarray:
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return counts


def test_tables_cover_every_case_with_a_consistent_face_rule() -> None:
    """Cases 0 and 255 make nothing; a case and its complement cut the same edges; every triangle uses three
    different edges that the case crosses."""
    assert K.TRI_COUNT[0] == 0 and K.TRI_COUNT[255] == 0
    edges = [(a, a | (1 << ax)) for ax in range(3) for a in range(8) if not a & (1 << ax)]
    for case in range(1, 255):
        crossing = {k for k, (a, b) in enumerate(edges) if ((case >> a) & 1) != ((case >> b) & 1)}
        tris = K.TRI_TABLE[case, : K.TRI_COUNT[case]]
        assert set(tris.ravel()) == crossing, case
        assert all(len(set(t)) == 3 for t in tris)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_sign_fields_give_closed_outward_surfaces(seed: int) -> None:
    """Random inside/outside voxels (every one of the 256 cube cases occurs), the grid's border outside, over
    several blocks: every mesh edge is shared by exactly two triangles (no hole, also across block borders and
    in the ambiguous faces), and the enclosed volume is positive (outward winding)."""
    rng = np.random.default_rng(seed)
    field = np.where(rng.random((16, 12, 8)) < 0.45, -1.0, 1.0)
    field[[0, -1]] = field[:, [0, -1]] = field[:, :, [0, -1]] = 1.0
    keys, tsdf, nbrs = _grid(field)
    weight = np.ones_like(tsdf)
    rgb = np.zeros((*tsdf.shape, 3), np.float32)
    v, t, _ = K.marching_cubes(keys, nbrs, 4, 0.01, tsdf, weight, rgb, 0.5)
    assert t.shape[0] > 1000
    np.testing.assert_array_equal(_edge_uses(t), 2)
    cases = set()
    for x in range(15):
        for y in range(11):
            for z in range(7):
                c = field[x : x + 2, y : y + 2, z : z + 2]
                cases.add(
                    sum(
                        1 << (i & 1 | (i >> 1 & 1) << 1 | (i >> 2 & 1) << 2)
                        for i in range(8)
                        if c[i & 1, i >> 1 & 1, i >> 2 & 1] < 0
                    )
                )
    assert len(cases) > 200
    mesh = MeshData(v, t)
    volume = float(np.einsum("ij,ij->i", v[t[:, 0]], mesh.face_cross()).sum() / 6.0)
    assert volume > 0


def test_sphere_level_set_lies_on_the_sphere() -> None:
    """A signed distance field of a sphere: vertices at its radius to a small fraction of a voxel, face normals
    pointing away from its centre, colours interpolated like the positions."""
    r, vs, radius = 8, 0.01, 0.1
    n = 4 * r
    idx = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), axis=-1) * vs
    centre = np.full(3, (n - 1) * vs / 2)
    field = np.linalg.norm(idx - centre, axis=-1) - radius
    keys, tsdf, nbrs = _grid(field, r)
    weight = np.ones_like(tsdf)
    _, height, _ = _grid(idx[..., 2], r)
    rgb = np.repeat(height[..., None], 3, axis=2)
    v, t, col = K.marching_cubes(keys, nbrs, r, vs, tsdf, weight, rgb, 0.5)
    dist = np.linalg.norm(v - centre, axis=1)
    assert np.abs(dist - radius).max() < 0.05 * vs
    np.testing.assert_array_equal(_edge_uses(t), 2)
    fc = MeshData(v, t).face_cross()
    assert np.all(np.einsum("ij,ij->i", fc, v[t].mean(axis=1) - centre) > 0)
    np.testing.assert_allclose(col[:, 2], v[:, 2], atol=1e-6)


def test_cubes_with_a_corner_at_or_below_the_weight_threshold_make_no_surface() -> None:
    """Open3D's rule: a cube is meshed only if all 8 corners have weight above the threshold."""
    n = 8
    field = np.ones((n, n, n))
    field[3:5, 3:5, 3:5] = -1.0
    keys, tsdf, nbrs = _grid(field)
    weight = np.ones_like(tsdf)
    rgb = np.zeros((*tsdf.shape, 3), np.float32)
    _, t_all, _ = K.marching_cubes(keys, nbrs, 4, 0.01, tsdf, weight, rgb, 0.5)
    _, t_none, _ = K.marching_cubes(keys, nbrs, 4, 0.01, tsdf, weight, rgb, 1.0)
    assert t_all.shape[0] > 0 and t_none.shape[0] == 0


def test_unseen_colours_follow_the_surface_not_the_space() -> None:
    """A U-shaped strip: its left arm seen red, the bottom and right arm unseen, a seen blue patch at the tip of
    the right arm. The unseen vertex next to the red arm's foot becomes red; unseen vertices up the right arm
    near the blue tip become blue, though the red arm is nearer through space for some of them."""
    # strip of quads along a U path (x, z) with y in {0, 0.01}
    path = [(0.0, 0.3 - 0.02 * i) for i in range(16)] + [(0.02 * i, 0.0) for i in range(1, 4)]
    path += [(0.06, 0.02 * i) for i in range(0, 16)]
    pts = np.array(path)
    v = np.concatenate(
        [
            np.c_[pts[:, 0], np.zeros(len(pts)), pts[:, 1]],
            np.c_[pts[:, 0], np.full(len(pts), 0.01), pts[:, 1]],
        ]
    )
    m = len(pts)
    t = np.array(
        [[i, i + 1, m + i] for i in range(m - 1)] + [[i + 1, m + i + 1, m + i] for i in range(m - 1)],
        np.int32,
    )
    colours = np.zeros((2 * m, 3), np.uint8)
    seen = np.zeros(m, bool)
    seen[:10] = True  # the left arm's top part: red
    seen[-3:] = True  # the right arm's tip: blue
    seen2 = np.r_[seen, seen]
    colours[np.r_[np.arange(10), m + np.arange(10)]] = (255, 0, 0)
    colours[np.r_[np.arange(m - 3, m), m + np.arange(m - 3, m)]] = (0, 0, 255)
    out = colours.copy()
    K.fill_unseen_colours(v, t, out, ~seen2)
    assert tuple(out[10]) == (255, 0, 0)
    assert tuple(out[m - 4]) == (0, 0, 255)
    # the right arm at z = 0.2 is 6 cm from the left arm through space, 28+ cm along the strip from it
    i = len(path) - 6
    assert tuple(out[i]) == (0, 0, 255)
    assert not (out[~seen2] == 0).all(axis=1).any()


def test_vertex_components_match_a_graph_search() -> None:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    rng = np.random.default_rng(3)
    n = 3000
    t = rng.integers(0, n, (2000, 3)).astype(np.int32)
    mesh = MeshData(rng.random((n, 3)), t)
    rows = np.concatenate([t[:, 0], t[:, 1]])
    cols = np.concatenate([t[:, 1], t[:, 2]])
    graph = coo_matrix((np.ones(rows.size, np.int8), (rows, cols)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    np.testing.assert_array_equal(mesh.triangle_components(), labels[t[:, 0]])
    keep = rng.random(t.shape[0]) < 0.5
    sub = mesh.select_triangles(keep)
    np.testing.assert_array_equal(sub.vertices_m[sub.triangles], mesh.vertices_m[t[keep]])
    assert sub.n_vertices == np.unique(t[keep]).size


def test_kernels_take_the_workers_share_of_the_cpus(monkeypatch: pytest.MonkeyPatch) -> None:
    """OMP_NUM_THREADS (set by the local executor per worker, and by Ray per task) limits the kernels' threads."""
    import numba

    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert K.use_threads() == 1 and numba.get_num_threads() == 1
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert K.use_threads() == numba.config.NUMBA_NUM_THREADS == numba.get_num_threads()
