"""Compiled (Numba) kernels of the embedded-deformation tracker: warping, projective association, the normal
equations' block assembly and a block-Jacobi preconditioned conjugate gradient.

The warp field has ``N`` nodes at rest positions ``g`` (N, 3), each with a rotation ``R`` (N, 3, 3) and a
translation ``t`` (N, 3); a point ``v`` anchored to nodes ``k`` with weights ``w_k`` (summing to 1) moves to
``sum_k w_k (R_k (v - g_k) + g_k + t_k)``. A Gauss-Newton step solves for one increment per node,
``(d_omega, d_tau)`` (6 unknowns: ``R_k <- exp(d_omega) R_k``, ``t_k <- t_k + d_tau``). The normal equations are
kept as a symmetric block-sparse matrix of 6x6 blocks in CSR form: row ``i``'s blocks ``blocks[row_ptr[i]:
row_ptr[i + 1]]`` at columns ``cols[...]`` (sorted). The kernels are serial on purpose: a frame pair is small
(thousands of nodes, tens of thousands of residuals) and the job parallelises across frames (TEMPORAL.md: two
BLAS or OpenMP threads inside one small solve cost more than they give on this machine).
"""

from __future__ import annotations

import numba as nb
import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]
I32 = npt.NDArray[np.int32]
I64 = npt.NDArray[np.int64]


@nb.njit(inline="always")
def _rotated_offset(R: F64, g: F64, k: int, v: F64, s: int) -> tuple[float, float, float]:
    """``R_k (v_s - g_k)``: point s's offset from node k, turned by the node's rotation."""
    d0 = v[s, 0] - g[k, 0]
    d1 = v[s, 1] - g[k, 1]
    d2 = v[s, 2] - g[k, 2]
    return (
        R[k, 0, 0] * d0 + R[k, 0, 1] * d1 + R[k, 0, 2] * d2,
        R[k, 1, 0] * d0 + R[k, 1, 1] * d1 + R[k, 1, 2] * d2,
        R[k, 2, 0] * d0 + R[k, 2, 1] * d1 + R[k, 2, 2] * d2,
    )


@nb.njit(cache=True, nogil=True)
def warp_points(
    v: F64, n: F64, anchors: I32, weights: F64, g: F64, R: F64, t: F64, out_x: F64, out_n: F64
) -> None:
    """Warped positions ``out_x`` and unit normals ``out_n`` (S, 3) of points ``v`` with normals ``n`` (normals
    may be (0, 3): then only positions)."""
    with_normals = n.shape[0] == v.shape[0]
    for s in range(v.shape[0]):
        x0 = 0.0
        x1 = 0.0
        x2 = 0.0
        m0 = 0.0
        m1 = 0.0
        m2 = 0.0
        for a in range(anchors.shape[1]):
            k = anchors[s, a]
            w = weights[s, a]
            if w == 0.0:
                continue
            d0 = v[s, 0] - g[k, 0]
            d1 = v[s, 1] - g[k, 1]
            d2 = v[s, 2] - g[k, 2]
            for r in range(3):
                val = R[k, r, 0] * d0 + R[k, r, 1] * d1 + R[k, r, 2] * d2 + g[k, r] + t[k, r]
                if r == 0:
                    x0 += w * val
                elif r == 1:
                    x1 += w * val
                else:
                    x2 += w * val
            if with_normals:
                m0 += w * (R[k, 0, 0] * n[s, 0] + R[k, 0, 1] * n[s, 1] + R[k, 0, 2] * n[s, 2])
                m1 += w * (R[k, 1, 0] * n[s, 0] + R[k, 1, 1] * n[s, 1] + R[k, 1, 2] * n[s, 2])
                m2 += w * (R[k, 2, 0] * n[s, 0] + R[k, 2, 1] * n[s, 1] + R[k, 2, 2] * n[s, 2])
        out_x[s, 0] = x0
        out_x[s, 1] = x1
        out_x[s, 2] = x2
        if with_normals:
            norm = np.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
            if norm > 0.0:
                out_n[s, 0] = m0 / norm
                out_n[s, 1] = m1 / norm
                out_n[s, 2] = m2 / norm
            else:
                out_n[s, 0] = 0.0
                out_n[s, 1] = 0.0
                out_n[s, 2] = 0.0


@nb.njit(cache=True, nogil=True)
def associate(
    x: F64,
    nx: F64,
    R_cw: F64,
    t_cw: F64,
    k: F64,
    centres: F64,
    points: F32,
    normals: F32,
    sizes: I32,
    max_distance: float,
    min_normal_dot: float,
    out_point: I32,
    out_q: F64,
    out_qn: F64,
) -> int:
    """Projective data association: each warped point ``x`` (normal ``nx``) is projected into every camera
    (world -> camera ``R_cw``, ``t_cw``; pinhole ``k`` = fx, fy, cx, cy); where the pixel it lands on (rounded)
    has a target point and normal (``points``/``normals`` (C, H, W, 3), world; a zero normal = none), the
    point faces that camera, lies within ``max_distance`` of the target point and its normal agrees (dot >
    ``min_normal_dot``), one residual is recorded: its point index, target point and normal. Returns the
    count (at most S * C)."""
    m = 0
    for s in range(x.shape[0]):
        if nx[s, 0] == 0.0 and nx[s, 1] == 0.0 and nx[s, 2] == 0.0:
            continue
        for c in range(R_cw.shape[0]):
            # facing the camera
            f = (
                nx[s, 0] * (centres[c, 0] - x[s, 0])
                + nx[s, 1] * (centres[c, 1] - x[s, 1])
                + nx[s, 2] * (centres[c, 2] - x[s, 2])
            )
            if f <= 0.0:
                continue
            X = R_cw[c, 0, 0] * x[s, 0] + R_cw[c, 0, 1] * x[s, 1] + R_cw[c, 0, 2] * x[s, 2] + t_cw[c, 0]
            Y = R_cw[c, 1, 0] * x[s, 0] + R_cw[c, 1, 1] * x[s, 1] + R_cw[c, 1, 2] * x[s, 2] + t_cw[c, 1]
            Z = R_cw[c, 2, 0] * x[s, 0] + R_cw[c, 2, 1] * x[s, 1] + R_cw[c, 2, 2] * x[s, 2] + t_cw[c, 2]
            if Z < 0.05:
                continue
            u = int(np.floor(k[c, 0] * X / Z + k[c, 2] + 0.5))
            vv = int(np.floor(k[c, 1] * Y / Z + k[c, 3] + 0.5))
            if u < 0 or vv < 0 or u >= sizes[c, 1] or vv >= sizes[c, 0]:
                continue
            q0 = points[c, vv, u, 0]
            q1 = points[c, vv, u, 1]
            q2 = points[c, vv, u, 2]
            n0 = normals[c, vv, u, 0]
            n1 = normals[c, vv, u, 1]
            n2 = normals[c, vv, u, 2]
            if n0 == 0.0 and n1 == 0.0 and n2 == 0.0:
                continue
            d0 = x[s, 0] - q0
            d1 = x[s, 1] - q1
            d2 = x[s, 2] - q2
            if d0 * d0 + d1 * d1 + d2 * d2 > max_distance * max_distance:
                continue
            if nx[s, 0] * n0 + nx[s, 1] * n1 + nx[s, 2] * n2 < min_normal_dot:
                continue
            out_point[m] = s
            out_q[m, 0] = q0
            out_q[m, 1] = q1
            out_q[m, 2] = q2
            out_qn[m, 0] = n0
            out_qn[m, 1] = n1
            out_qn[m, 2] = n2
            m += 1
    return m


@nb.njit(cache=True, nogil=True)
def _block(row_ptr: I64, cols: I32, i: int, j: int) -> int:
    """Index of block (i, j) in the CSR pattern (binary search in row i); -1 if it is not in the pattern."""
    lo = int(row_ptr[i])
    hi = int(row_ptr[i + 1]) - 1
    while lo <= hi:
        mid = (lo + hi) // 2
        c = cols[mid]
        if c == j:
            return mid
        if c < j:
            lo = mid + 1
        else:
            hi = mid - 1
    return -1


@nb.njit(cache=True, nogil=True)
def _huber(r: float, delta: float) -> float:
    """IRLS weight of the Huber loss at residual magnitude ``|r|``."""
    a = abs(r)
    return 1.0 if a <= delta else delta / a


@nb.njit(cache=True, nogil=True)
def assemble_point_to_plane(
    H: F64,
    b: F64,
    row_ptr: I64,
    cols: I32,
    point: I32,
    q: F64,
    qn: F64,
    count: int,
    x: F64,
    v: F64,
    anchors: I32,
    weights: F64,
    g: F64,
    R: F64,
    weight: float,
    delta: float,
) -> float:
    """Adds the point-to-plane residuals ``qn . (x - q)`` (Huber ``delta``, times ``weight``) to the normal
    equations ``H`` (blocks, 6, 6) and ``b`` (N, 6) (``b`` is the gradient J^T r); returns their energy."""
    K = anchors.shape[1]
    J = np.zeros((K, 6))
    energy = 0.0
    for m in range(count):
        s = point[m]
        r = qn[m, 0] * (x[s, 0] - q[m, 0]) + qn[m, 1] * (x[s, 1] - q[m, 1]) + qn[m, 2] * (x[s, 2] - q[m, 2])
        wr = weight * _huber(r, delta)
        energy += wr * r * r
        for a in range(K):
            w = weights[s, a]
            b0, b1, b2 = _rotated_offset(R, g, anchors[s, a], v, s)
            # d r / d omega = w (b x qn), d r / d tau = w qn
            J[a, 0] = w * (b1 * qn[m, 2] - b2 * qn[m, 1])
            J[a, 1] = w * (b2 * qn[m, 0] - b0 * qn[m, 2])
            J[a, 2] = w * (b0 * qn[m, 1] - b1 * qn[m, 0])
            J[a, 3] = w * qn[m, 0]
            J[a, 4] = w * qn[m, 1]
            J[a, 5] = w * qn[m, 2]
        for a in range(K):
            if weights[s, a] == 0.0:
                continue
            ka = anchors[s, a]
            for p in range(6):
                b[ka, p] += wr * J[a, p] * r
            for c in range(K):
                if weights[s, c] == 0.0:
                    continue
                blk = _block(row_ptr, cols, ka, anchors[s, c])
                for p in range(6):
                    jp = wr * J[a, p]
                    for o in range(6):
                        H[blk, p, o] += jp * J[c, o]
    return energy


@nb.njit(cache=True, nogil=True)
def assemble_point_to_point(
    H: F64,
    b: F64,
    row_ptr: I64,
    cols: I32,
    x: F64,
    targets: F64,
    tnormals: F64,
    v: F64,
    anchors: I32,
    weights: F64,
    g: F64,
    R: F64,
    weight: float,
    delta: float,
) -> float:
    """Adds the residuals ``P (x - target)`` of sparse matches (source points ``v`` warped to ``x``; 3 per match,
    Huber ``delta`` on their length, times ``weight``) to ``H`` and ``b``; returns their energy. ``P`` projects
    onto the target's tangent plane (``I - n n^T`` with the target normal ``n`` of ``tnormals``; a zero normal
    keeps the whole point-to-point residual): a match lifted with depth is noisy along the camera ray, i.e.
    along the normal, which the depth term measures better, while its tangential part is what depth cannot
    see."""
    K = anchors.shape[1]
    J = np.zeros((K, 3, 6))
    P = np.eye(3)
    energy = 0.0
    for s in range(v.shape[0]):
        n0 = tnormals[s, 0]
        n1 = tnormals[s, 1]
        n2 = tnormals[s, 2]
        P[0, 0] = 1.0 - n0 * n0
        P[0, 1] = -n0 * n1
        P[0, 2] = -n0 * n2
        P[1, 0] = -n1 * n0
        P[1, 1] = 1.0 - n1 * n1
        P[1, 2] = -n1 * n2
        P[2, 0] = -n2 * n0
        P[2, 1] = -n2 * n1
        P[2, 2] = 1.0 - n2 * n2
        d0 = x[s, 0] - targets[s, 0]
        d1 = x[s, 1] - targets[s, 1]
        d2 = x[s, 2] - targets[s, 2]
        e0 = P[0, 0] * d0 + P[0, 1] * d1 + P[0, 2] * d2
        e1 = P[1, 0] * d0 + P[1, 1] * d1 + P[1, 2] * d2
        e2 = P[2, 0] * d0 + P[2, 1] * d1 + P[2, 2] * d2
        norm = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        wr = weight * _huber(norm, delta)
        energy += wr * norm * norm
        for a in range(K):
            w = weights[s, a]
            c0, c1, c2 = _rotated_offset(R, g, anchors[s, a], v, s)
            # d e / d omega = -w [c]x, d e / d tau = w I
            J[a, 0, 0] = 0.0
            J[a, 0, 1] = w * c2
            J[a, 0, 2] = -w * c1
            J[a, 1, 0] = -w * c2
            J[a, 1, 1] = 0.0
            J[a, 1, 2] = w * c0
            J[a, 2, 0] = w * c1
            J[a, 2, 1] = -w * c0
            J[a, 2, 2] = 0.0
            for r in range(3):
                for o in range(3):
                    J[a, r, 3 + o] = w if r == o else 0.0
            # the projected residual's Jacobian: P J
            for p in range(6):
                c0 = J[a, 0, p]
                c1 = J[a, 1, p]
                c2 = J[a, 2, p]
                J[a, 0, p] = P[0, 0] * c0 + P[0, 1] * c1 + P[0, 2] * c2
                J[a, 1, p] = P[1, 0] * c0 + P[1, 1] * c1 + P[1, 2] * c2
                J[a, 2, p] = P[2, 0] * c0 + P[2, 1] * c1 + P[2, 2] * c2
        for a in range(K):
            if weights[s, a] == 0.0:
                continue
            ka = anchors[s, a]
            for p in range(6):
                b[ka, p] += wr * (J[a, 0, p] * e0 + J[a, 1, p] * e1 + J[a, 2, p] * e2)
            for c in range(K):
                if weights[s, c] == 0.0:
                    continue
                blk = _block(row_ptr, cols, ka, anchors[s, c])
                for p in range(6):
                    for o in range(6):
                        H[blk, p, o] += wr * (
                            J[a, 0, p] * J[c, 0, o] + J[a, 1, p] * J[c, 1, o] + J[a, 2, p] * J[c, 2, o]
                        )
    return energy


@nb.njit(cache=True, nogil=True)
def assemble_smoothness(
    H: F64, b: F64, row_ptr: I64, cols: I32, edges: I32, g: F64, R: F64, t: F64, weight: float
) -> float:
    """Adds the embedded-deformation smoothness ``R_i (g_j - g_i) + g_i + t_i - (g_j + t_j)`` of every directed
    edge (i, j) (times ``weight``) to ``H`` and ``b``; returns its energy."""
    energy = 0.0
    Ji = np.zeros((3, 6))
    for e in range(edges.shape[0]):
        i = edges[e, 0]
        j = edges[e, 1]
        d0 = g[j, 0] - g[i, 0]
        d1 = g[j, 1] - g[i, 1]
        d2 = g[j, 2] - g[i, 2]
        c0 = R[i, 0, 0] * d0 + R[i, 0, 1] * d1 + R[i, 0, 2] * d2
        c1 = R[i, 1, 0] * d0 + R[i, 1, 1] * d1 + R[i, 1, 2] * d2
        c2 = R[i, 2, 0] * d0 + R[i, 2, 1] * d1 + R[i, 2, 2] * d2
        r0 = c0 + g[i, 0] + t[i, 0] - g[j, 0] - t[j, 0]
        r1 = c1 + g[i, 1] + t[i, 1] - g[j, 1] - t[j, 1]
        r2 = c2 + g[i, 2] + t[i, 2] - g[j, 2] - t[j, 2]
        energy += weight * (r0 * r0 + r1 * r1 + r2 * r2)
        res = (r0, r1, r2)
        Ji[0, 0] = 0.0
        Ji[0, 1] = c2
        Ji[0, 2] = -c1
        Ji[1, 0] = -c2
        Ji[1, 1] = 0.0
        Ji[1, 2] = c0
        Ji[2, 0] = c1
        Ji[2, 1] = -c0
        Ji[2, 2] = 0.0
        for r in range(3):
            for o in range(3):
                Ji[r, 3 + o] = 1.0 if r == o else 0.0
        # J_j = [0, -I]
        bii = _block(row_ptr, cols, i, i)
        bij = _block(row_ptr, cols, i, j)
        bji = _block(row_ptr, cols, j, i)
        bjj = _block(row_ptr, cols, j, j)
        for p in range(6):
            b[i, p] += weight * (Ji[0, p] * r0 + Ji[1, p] * r1 + Ji[2, p] * r2)
            for o in range(6):
                H[bii, p, o] += weight * (Ji[0, p] * Ji[0, o] + Ji[1, p] * Ji[1, o] + Ji[2, p] * Ji[2, o])
        for r in range(3):
            b[j, 3 + r] -= weight * res[r]
            H[bjj, 3 + r, 3 + r] += weight
            for p in range(6):
                # H_ij = J_i^T J_j = -J_i[:, p] for column 3 + r; H_ji its transpose
                H[bij, p, 3 + r] -= weight * Ji[r, p]
                H[bji, 3 + r, p] -= weight * Ji[r, p]
    return energy


@nb.njit(cache=True, nogil=True)
def _matvec(H: F64, row_ptr: I64, cols: I32, x: F64, out: F64) -> None:
    n = row_ptr.shape[0] - 1
    for i in range(n):
        for p in range(6):
            out[i, p] = 0.0
        for blk in range(row_ptr[i], row_ptr[i + 1]):
            j = cols[blk]
            for p in range(6):
                acc = 0.0
                for o in range(6):
                    acc += H[blk, p, o] * x[j, o]
                out[i, p] += acc
    return


@nb.njit(cache=True, nogil=True)
def pcg(H: F64, row_ptr: I64, cols: I32, b: F64, iterations: int, tolerance: float) -> tuple[F64, int]:
    """Solves ``H x = b`` (block CSR, symmetric positive definite) by conjugate gradients preconditioned with
    the inverse of every 6x6 diagonal block; stops after ``iterations`` or when the residual norm falls below
    ``tolerance`` times its start. Returns x (N, 6) and the iterations used."""
    n = row_ptr.shape[0] - 1
    Minv = np.zeros((n, 6, 6))
    for i in range(n):
        d = _block(row_ptr, cols, i, i)
        Minv[i] = np.linalg.inv(H[d])
    x = np.zeros((n, 6))
    r = b.copy()
    z = np.zeros((n, 6))
    for i in range(n):
        z[i] = Minv[i] @ r[i]
    p = z.copy()
    Ap = np.zeros((n, 6))
    rz = np.sum(r * z)
    r0 = np.sqrt(np.sum(r * r))
    if r0 == 0.0:
        return x, 0
    used = 0
    for it in range(iterations):
        _matvec(H, row_ptr, cols, p, Ap)
        pAp = np.sum(p * Ap)
        if pAp <= 0.0:
            break
        alpha = rz / pAp
        x += alpha * p
        r -= alpha * Ap
        used = it + 1
        if np.sqrt(np.sum(r * r)) < tolerance * r0:
            break
        for i in range(n):
            z[i] = Minv[i] @ r[i]
        rz_new = np.sum(r * z)
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, used


@nb.njit(cache=True, nogil=True)
def apply_increment(R: F64, t: F64, dx: F64, out_R: F64, out_t: F64) -> None:
    """``out_R_k = exp(d_omega_k) R_k`` (Rodrigues) and ``out_t_k = t_k + d_tau_k`` for every node."""
    for k in range(R.shape[0]):
        w0 = dx[k, 0]
        w1 = dx[k, 1]
        w2 = dx[k, 2]
        theta = np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        E = np.eye(3)
        if theta > 1e-12:
            a0 = w0 / theta
            a1 = w1 / theta
            a2 = w2 / theta
            s = np.sin(theta)
            c = 1.0 - np.cos(theta)
            E[0, 0] = 1.0 + c * (a0 * a0 - 1.0)
            E[0, 1] = -s * a2 + c * a0 * a1
            E[0, 2] = s * a1 + c * a0 * a2
            E[1, 0] = s * a2 + c * a0 * a1
            E[1, 1] = 1.0 + c * (a1 * a1 - 1.0)
            E[1, 2] = -s * a0 + c * a1 * a2
            E[2, 0] = -s * a1 + c * a0 * a2
            E[2, 1] = s * a0 + c * a1 * a2
            E[2, 2] = 1.0 + c * (a2 * a2 - 1.0)
        out_R[k] = E @ R[k]
        for r in range(3):
            out_t[k, r] = t[k, r] + dx[k, 3 + r]


@nb.njit(cache=True, nogil=True)
def point_to_plane_energy(
    point: I32, q: F64, qn: F64, count: int, x: F64, weight: float, delta: float
) -> float:
    """The robust energy of fixed correspondences at warped positions ``x`` (the LM step's acceptance test)."""
    energy = 0.0
    for m in range(count):
        s = point[m]
        r = qn[m, 0] * (x[s, 0] - q[m, 0]) + qn[m, 1] * (x[s, 1] - q[m, 1]) + qn[m, 2] * (x[s, 2] - q[m, 2])
        a = abs(r)
        energy += weight * (r * r if a <= delta else delta * (2.0 * a - delta))
    return energy


@nb.njit(cache=True, nogil=True)
def point_to_point_energy(x: F64, targets: F64, tnormals: F64, weight: float, delta: float) -> float:
    energy = 0.0
    for s in range(x.shape[0]):
        d0 = x[s, 0] - targets[s, 0]
        d1 = x[s, 1] - targets[s, 1]
        d2 = x[s, 2] - targets[s, 2]
        dn = d0 * tnormals[s, 0] + d1 * tnormals[s, 1] + d2 * tnormals[s, 2]
        e0 = d0 - dn * tnormals[s, 0]
        e1 = d1 - dn * tnormals[s, 1]
        e2 = d2 - dn * tnormals[s, 2]
        a = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        energy += weight * (a * a if a <= delta else delta * (2.0 * a - delta))
    return energy


@nb.njit(cache=True, nogil=True)
def smoothness_energy(edges: I32, g: F64, R: F64, t: F64, weight: float) -> float:
    energy = 0.0
    for e in range(edges.shape[0]):
        i = edges[e, 0]
        j = edges[e, 1]
        for r in range(3):
            c = (
                R[i, r, 0] * (g[j, 0] - g[i, 0])
                + R[i, r, 1] * (g[j, 1] - g[i, 1])
                + R[i, r, 2] * (g[j, 2] - g[i, 2])
            )
            d = c + g[i, r] + t[i, r] - g[j, r] - t[j, r]
            energy += weight * d * d
    return energy


@nb.njit(cache=True, nogil=True)
def node_residuals(
    point: I32, q: F64, qn: F64, count: int, x: F64, anchors: I32, weights: F64, n_nodes: int
) -> tuple[F64, F64]:
    """Per node: the anchor-weighted mean |point-to-plane residual| of the residuals it takes part in, and
    the total anchor weight of those residuals (its support: 0 = no data reached it)."""
    acc = np.zeros(n_nodes)
    support = np.zeros(n_nodes)
    for m in range(count):
        s = point[m]
        r = abs(
            qn[m, 0] * (x[s, 0] - q[m, 0]) + qn[m, 1] * (x[s, 1] - q[m, 1]) + qn[m, 2] * (x[s, 2] - q[m, 2])
        )
        for a in range(anchors.shape[1]):
            w = weights[s, a]
            acc[anchors[s, a]] += w * r
            support[anchors[s, a]] += w
    out = np.zeros(n_nodes)
    for k in range(n_nodes):
        if support[k] > 0.0:
            out[k] = acc[k] / support[k]
    return out, support


@nb.njit(cache=True, nogil=True)
def point_normal_maps(z: F32, k: F64, R: F64, t: F64, edge_jump_rel: float, out_p: F32, out_n: F32) -> None:
    """World points and unit normals (H, W, 3) of a depth map ``z`` (metres, 0 = none) of a pinhole camera
    (``k`` = fx, fy, cx, cy; camera -> world ``R``, ``t``). Normals from central differences of the
    back-projected points, turned towards the camera; zero where a 4-neighbour has no depth or differs by more
    than ``edge_jump_rel`` of the depth (a depth edge), and at the image border (points there too)."""
    h, w = z.shape
    fx, fy, cx, cy = k[0], k[1], k[2], k[3]
    for v in range(h):
        for u in range(w):
            for c in range(3):
                out_p[v, u, c] = 0.0
                out_n[v, u, c] = 0.0
    for v in range(1, h - 1):
        for u in range(1, w - 1):
            zc = z[v, u]
            if zc <= 0.0:
                continue
            lim = edge_jump_rel * zc
            zl = z[v, u - 1]
            zr = z[v, u + 1]
            zu = z[v - 1, u]
            zd = z[v + 1, u]
            if zl <= 0.0 or zr <= 0.0 or zu <= 0.0 or zd <= 0.0:
                continue
            if abs(zl - zc) > lim or abs(zr - zc) > lim or abs(zu - zc) > lim or abs(zd - zc) > lim:
                continue
            # du = p(u+1) - p(u-1), dv = p(v+1) - p(v-1), in the camera frame
            du0 = (u + 1 - cx) / fx * zr - (u - 1 - cx) / fx * zl
            du1 = (v - cy) / fy * (zr - zl)
            du2 = zr - zl
            dv0 = (u - cx) / fx * (zd - zu)
            dv1 = (v + 1 - cy) / fy * zd - (v - 1 - cy) / fy * zu
            dv2 = zd - zu
            n0 = du1 * dv2 - du2 * dv1
            n1 = du2 * dv0 - du0 * dv2
            n2 = du0 * dv1 - du1 * dv0
            norm = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
            if norm <= 0.0:
                continue
            p0 = (u - cx) / fx * zc
            p1 = (v - cy) / fy * zc
            p2 = zc
            if n0 * p0 + n1 * p1 + n2 * p2 > 0.0:  # towards the camera (at the origin)
                norm = -norm
            n0 /= norm
            n1 /= norm
            n2 /= norm
            for c in range(3):
                out_p[v, u, c] = R[c, 0] * p0 + R[c, 1] * p1 + R[c, 2] * p2 + t[c]
                out_n[v, u, c] = R[c, 0] * n0 + R[c, 1] * n1 + R[c, 2] * n2
