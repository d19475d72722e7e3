"""The fitting objective's compiled (numba) kernels: the fused population kernel and the error finish.

Their Python entry points, which prepare the arrays, are in :mod:`facecast.fit.objective`. Numba
compiles the module constants below into the kernels (and caches the machine code on disk).
"""

from __future__ import annotations

import numpy as np
from numba import njit

PENALTY = 2.0  # the largest possible error of two z-scored textures (correlation -1)
# What a reference pixel the camera does not see costs, in squared z-score units: a match with
# correlation 0.5. Without it a pose that hides most of the face (a few pixels match anything) wins.
HIDDEN_COST = 1.0


@njit(cache=True)
def finish_numba(mom, n_px, min_visible, detrend, err):  # pragma: no cover
    """``objective.moments_to_errors`` compiled, one chromosome at a time: mom (n, N_MOMENTS) float64 in
    ``objective.MOMENTS`` order -> err (n,). The 3x3 normal equations are solved by their adjugate."""
    for i in range(mom.shape[0]):
        r = mom[i]
        cnt = r[0]
        safe = max(cnt, 1.0)
        if detrend:
            reg = 1e-9 * safe
            s00 = r[0] + reg
            s01 = r[1]
            s02 = r[2]
            s11 = r[3] + reg
            s12 = r[4]
            s22 = r[5] + reg
            c00 = s11 * s22 - s12 * s12
            c01 = s02 * s12 - s01 * s22
            c02 = s01 * s12 - s02 * s11
            c11 = s00 * s22 - s02 * s02
            c12 = s01 * s02 - s00 * s12
            c22 = s00 * s11 - s01 * s01
            det = s00 * c00 + s01 * c01 + s02 * c02
            g0, g1, g2 = r[6], r[7], r[8]
            m0, m1, m2 = r[9], r[10], r[11]
            # b^T S^-1 c for the pairs (g, g), (m, m), (g, m)
            ig0 = (c00 * g0 + c01 * g1 + c02 * g2) / det
            ig1 = (c01 * g0 + c11 * g1 + c12 * g2) / det
            ig2 = (c02 * g0 + c12 * g1 + c22 * g2) / det
            im0 = (c00 * m0 + c01 * m1 + c02 * m2) / det
            im1 = (c01 * m0 + c11 * m1 + c12 * m2) / det
            im2 = (c02 * m0 + c12 * m1 + c22 * m2) / det
            ss_g = r[12] - (g0 * ig0 + g1 * ig1 + g2 * ig2)
            ss_m = r[13] - (m0 * im0 + m1 * im1 + m2 * im2)
            ss_gm = r[14] - (g0 * im0 + g1 * im1 + g2 * im2)
        else:
            ss_g = r[12] - r[6] ** 2 / safe
            ss_m = r[13] - r[9] ** 2 / safe
            ss_gm = r[14] - r[6] * r[9] / safe
        prod = max(ss_g, 0.0) * max(ss_m, 0.0)
        corr = ss_gm / np.sqrt(prod) if prod > 1e-12 * safe * safe else 0.0
        corr = min(max(corr, -1.0), 1.0)
        frac = cnt / n_px
        if frac >= min_visible:
            err[i] = np.sqrt(frac * max(2.0 - 2.0 * corr, 0.0) + (1.0 - frac) * HIDDEN_COST)
        else:
            err[i] = PENALTY + (min_visible - frac) / min_visible


@njit(cache=True, fastmath=False)
def _shape_one(c, shape_mean, shape_basis, shape):  # pragma: no cover
    """shape(C) = shape_mean + C @ shape_basis into ``shape`` (68, 3) for one chromosome."""
    for k in range(shape_mean.shape[0]):
        x = shape_mean[k, 0]
        y = shape_mean[k, 1]
        z = shape_mean[k, 2]
        for j in range(c.shape[0]):
            x += c[j] * shape_basis[j, k, 0]
            y += c[j] * shape_basis[j, k, 1]
            z += c[j] * shape_basis[j, k, 2]
        shape[k, 0] = x
        shape[k, 1] = y
        shape[k, 2] = z


@njit(cache=True, fastmath=False)
def euler_terms(a, b, c):  # pragma: no cover
    """The nine entries, row by row, of R = Rz(c) @ Ry(b) @ Rx(a) (``euler_to_matrix``'s order of
    products)."""
    cp, sp = np.cos(a), np.sin(a)
    cy, sy = np.cos(b), np.sin(b)
    cr, sr = np.cos(c), np.sin(c)
    return (cr * cy, cr * sy * sp - sr * cp, cr * sy * cp + sr * sp,
            sr * cy, sr * sy * sp + cr * cp, sr * sy * cp - cr * sp,
            -sy, cy * sp, cy * cp)


@njit(cache=True, fastmath=False)
def _geometry_one(shape, pose, K, Rc, tc, centre, triangles, lm, vis, world, depth):  # pragma: no cover
    """Landmarks (68, 2) into ``lm`` and triangle visibility (n_tri,) into ``vis`` for one chromosome's
    shape (68, 3) and pose (7,); world (68, 3) and depth (68,) are scratch."""
    n_pts = shape.shape[0]
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = euler_terms(pose[0], pose[1], pose[2])
    scale = pose[5]
    for k in range(n_pts):
        x = shape[k, 0]
        y = shape[k, 1]
        z = shape[k, 2]
        wx = scale * (r00 * x + r01 * y + r02 * z) + pose[3]
        wy = scale * (r10 * x + r11 * y + r12 * z) + pose[4]
        wz = scale * (r20 * x + r21 * y + r22 * z) + pose[6]
        world[k, 0] = wx
        world[k, 1] = wy
        world[k, 2] = wz
        px = Rc[0, 0] * wx + Rc[0, 1] * wy + Rc[0, 2] * wz + tc[0]
        py = Rc[1, 0] * wx + Rc[1, 1] * wy + Rc[1, 2] * wz + tc[1]
        pz = Rc[2, 0] * wx + Rc[2, 1] * wy + Rc[2, 2] * wz + tc[2]
        depth[k] = pz
        lm[k, 0] = K[0, 0] * px / pz + K[0, 1] * py / pz + K[0, 2]
        lm[k, 1] = K[1, 1] * py / pz + K[1, 2]
    for t in range(triangles.shape[0]):
        a = triangles[t, 0]
        b = triangles[t, 1]
        d = triangles[t, 2]
        e1x = world[b, 0] - world[a, 0]
        e1y = world[b, 1] - world[a, 1]
        e1z = world[b, 2] - world[a, 2]
        e2x = world[d, 0] - world[a, 0]
        e2y = world[d, 1] - world[a, 1]
        e2z = world[d, 2] - world[a, 2]
        nx = e1y * e2z - e1z * e2y
        ny = e1z * e2x - e1x * e2z
        nz = e1x * e2y - e1y * e2x
        vx = centre[0] - (world[a, 0] + world[b, 0] + world[d, 0]) / 3.0
        vy = centre[1] - (world[a, 1] + world[b, 1] + world[d, 1]) / 3.0
        vz = centre[2] - (world[a, 2] + world[b, 2] + world[d, 2]) / 3.0
        vis[t] = (nx * vx + ny * vy + nz * vz > 0) and depth[a] > 1e-6 and depth[b] > 1e-6 \
            and depth[d] > 1e-6


@njit(cache=True, fastmath=False)
def pose_points_nb(shapes, P, out):  # pragma: no cover
    """``objective.pose_points``: shapes (n, k, 3), P (n, 6 or 7) -> out (n, k, 3), the numpy reference's
    arithmetic in its order (the rotation as ``euler_to_matrix_batch`` writes it; each coordinate's
    three products summed as np.einsum sums them, the first and third, then the second; then scaled,
    then shifted)."""
    depth = P.shape[1] > 6
    for i in range(shapes.shape[0]):
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = euler_terms(P[i, 0], P[i, 1], P[i, 2])
        s = P[i, 5]
        tz = P[i, 6] if depth else 0.0
        for k in range(shapes.shape[1]):
            x = shapes[i, k, 0]
            y = shapes[i, k, 1]
            z = shapes[i, k, 2]
            out[i, k, 0] = ((r00 * x + r02 * z) + r01 * y) * s + P[i, 3]
            out[i, k, 1] = ((r10 * x + r12 * z) + r11 * y) * s + P[i, 4]
            wz = ((r20 * x + r22 * z) + r21 * y) * s
            out[i, k, 2] = wz + tz if depth else wz


@njit(cache=True, fastmath=False)
def visible_nb(world, depth, triangles, centre, vis):  # pragma: no cover
    """``objective.geometry``'s triangle visibility: world (n, k, 3), depth (n, k) -> vis (n, n_tri), a
    triangle facing the camera centre (np.cross's normal, the dot product summed in np.einsum's order)
    with every corner in front of the camera."""
    for i in range(world.shape[0]):
        for t in range(triangles.shape[0]):
            a = triangles[t, 0]
            b = triangles[t, 1]
            d = triangles[t, 2]
            e1x = world[i, b, 0] - world[i, a, 0]
            e1y = world[i, b, 1] - world[i, a, 1]
            e1z = world[i, b, 2] - world[i, a, 2]
            e2x = world[i, d, 0] - world[i, a, 0]
            e2y = world[i, d, 1] - world[i, a, 1]
            e2z = world[i, d, 2] - world[i, a, 2]
            nx = e1y * e2z - e1z * e2y
            ny = e1z * e2x - e1x * e2z
            nz = e1x * e2y - e1y * e2x
            vx = centre[0] - (world[i, a, 0] + world[i, b, 0] + world[i, d, 0]) / 3.0
            vy = centre[1] - (world[i, a, 1] + world[i, b, 1] + world[i, d, 1]) / 3.0
            vz = centre[2] - (world[i, a, 2] + world[i, b, 2] + world[i, d, 2]) / 3.0
            vis[i, t] = ((nx * vx + nz * vz) + ny * vy > 0) and depth[i, a] > 1e-6 \
                and depth[i, b] > 1e-6 and depth[i, d] > 1e-6


# Warped-box corners closer than this (pixels) to the image border take the per-pixel bounds checks.
_BORDER_MARGIN = 1e-6


@njit(cache=True, fastmath=False)
def population_numba_v1(images, C, P, shape_mean, shape_basis, Ks, Rs, ts, centres, textures, soa,
                        triangles, tri_start, bary_affine, tri_bbox, tri_moments, out,
                        lm_out):  # pragma: no cover
    """The first fused kernel (kernel "numba-v1", kept to compare against): one scalar pass per pixel that
    samples and sums every moment; the same arguments and sums as :func:`population_numba`. A visible
    triangle whose warped pixel box lies inside the image takes its mask moments from ``tri_moments`` and
    samples without bounds checks (through an unsigned flat index); one that crosses the image border
    takes the per-pixel checks.
    """
    n = C.shape[0]
    n_cam, h, w = images.shape
    n_tri = triangles.shape[0]
    xmax = w - 1.0
    ymax = h - 1.0
    lo = _BORDER_MARGIN
    vis = np.empty(n_tri, dtype=np.bool_)
    n_pts = shape_mean.shape[0]
    shape = np.empty((n_pts, 3))
    world = np.empty((n_pts, 3))
    depth = np.empty(n_pts)
    flat = images.reshape(n_cam, h * w)
    one = np.uint64(1)
    uw = np.uint64(w)
    uw1 = np.uint64(w + 1)
    for i in range(n):
        _shape_one(C[i], shape_mean, shape_basis, shape)
        M = textures[i]
        for k in range(n_cam):
            lm = lm_out[k, i]
            _geometry_one(shape, P[i], Ks[k], Rs[k], ts[k], centres[k], triangles, lm, vis, world, depth)
            image = images[k]
            img = flat[k]
            a_n = 0.0
            a_x = 0.0
            a_y = 0.0
            a_xx = 0.0
            a_xy = 0.0
            a_yy = 0.0
            t_m = 0.0
            t_mx = 0.0
            t_my = 0.0
            t_mm = 0.0
            b_g = 0.0
            b_gx = 0.0
            b_gy = 0.0
            b_gg = 0.0
            b_gm = 0.0
            for t in range(n_tri):
                if not vis[t]:
                    continue
                s0 = tri_start[t]
                s1 = tri_start[t + 1]
                a00 = 0.0
                a01 = 0.0
                a02 = 0.0
                a10 = 0.0
                a11 = 0.0
                a12 = 0.0
                for j in range(3):
                    qx = lm[triangles[t, j], 0]
                    qy = lm[triangles[t, j], 1]
                    a00 += qx * bary_affine[t, j, 0]
                    a01 += qx * bary_affine[t, j, 1]
                    a02 += qx * bary_affine[t, j, 2]
                    a10 += qy * bary_affine[t, j, 0]
                    a11 += qy * bary_affine[t, j, 1]
                    a12 += qy * bary_affine[t, j, 2]
                inside = True
                for cx in range(2):
                    for cy in range(2):
                        bx = tri_bbox[t, cx]
                        by = tri_bbox[t, 2 + cy]
                        u = a00 * bx + a01 * by + a02
                        v = a10 * bx + a11 * by + a12
                        if not (u >= lo and u <= xmax - lo and v >= lo and v <= ymax - lo):
                            inside = False
                if inside:
                    a_n += tri_moments[t, 0]
                    a_x += tri_moments[t, 1]
                    a_y += tri_moments[t, 2]
                    a_xx += tri_moments[t, 3]
                    a_xy += tri_moments[t, 4]
                    a_yy += tri_moments[t, 5]
                    for p in range(s0, s1):
                        x = soa[0, p]
                        y = soa[1, p]
                        u = a00 * x + a01 * y + a02
                        v = a10 * x + a11 * y + a12
                        x0 = int(u)  # u, v > 0 inside the image: truncation is the floor
                        y0 = int(v)
                        ffx = u - x0
                        ffy = v - y0
                        # an unsigned index spares numba's negative-index wraparound
                        c = np.uint64(y0 * w + x0)
                        v00 = img[c]
                        v01 = img[c + one]
                        v10 = img[c + uw]
                        v11 = img[c + uw1]
                        top = v00 + (v01 - v00) * ffx
                        g = top + ((v10 + (v11 - v10) * ffx) - top) * ffy
                        m = np.float64(M[p])
                        sx = soa[2, p]
                        sy = soa[3, p]
                        t_m += m
                        t_mx += m * sx
                        t_my += m * sy
                        t_mm += m * m
                        b_g += g
                        b_gx += g * sx
                        b_gy += g * sy
                        b_gg += g * g
                        b_gm += g * m
                    continue
                for p in range(s0, s1):
                    x = soa[0, p]
                    y = soa[1, p]
                    u = a00 * x + a01 * y + a02
                    v = a10 * x + a11 * y + a12
                    if not (u >= 0.0 and u <= xmax and v >= 0.0 and v <= ymax):
                        continue
                    x0 = min(int(u), w - 2)
                    y0 = min(int(v), h - 2)
                    ffx = u - x0
                    ffy = v - y0
                    v00 = image[y0, x0]
                    v01 = image[y0, x0 + 1]
                    v10 = image[y0 + 1, x0]
                    v11 = image[y0 + 1, x0 + 1]
                    top = v00 + (v01 - v00) * ffx
                    g = top + ((v10 + (v11 - v10) * ffx) - top) * ffy
                    m = np.float64(M[p])
                    sx = soa[2, p]
                    sy = soa[3, p]
                    a_n += 1.0
                    a_x += sx
                    a_y += sy
                    a_xx += sx * sx
                    a_xy += sx * sy
                    a_yy += sy * sy
                    t_m += m
                    t_mx += m * sx
                    t_my += m * sy
                    t_mm += m * m
                    b_g += g
                    b_gx += g * sx
                    b_gy += g * sy
                    b_gg += g * g
                    b_gm += g * m
            o = out[i, k]
            o[0] = a_n
            o[1] = a_x
            o[2] = a_y
            o[3] = a_xx
            o[4] = a_xy
            o[5] = a_yy
            o[6] = b_g
            o[7] = b_gx
            o[8] = b_gy
            o[9] = t_m
            o[10] = t_mx
            o[11] = t_my
            o[12] = b_gg
            o[13] = t_mm
            o[14] = b_gm


# The default kernel's floating-point freedoms: reassociation (its sums in any order, so they run on vector
# registers) and contraction (fused multiply-adds). Each moves a moment by a few units in its last place, the
# objective by ~1e-15 relative, at worst a few 1e-11 (tests/test_fit_kernels.py holds it within 1e-9 of the
# first kernel).
_FAST = {"reassoc", "contract"}


@njit(cache=True, fastmath=_FAST)
def population_numba(images, C, P, shape_mean, shape_basis, Ks, Rs, ts, centres, tex_mean, tex_prod, soa,
                     triangles, tri_start, bary_affine, tri_bbox, tri_moments, out,
                     lm_out):  # pragma: no cover
    """The fused kernel for a population in every camera at once: images (n_cam, H, W) float32, C (n, n_C),
    P (n, 7), Ks, Rs (n_cam, 3, 3), ts, centres (n_cam, 3); the model textures M(C) = tex_mean + tex_prod,
    float32, as the kernel adds them: tex_mean (n_px,) and tex_prod (n, n_px) = float32(C) @ tex_basis, one
    matrix product for the whole population (so M is ``objective.model_texture`` to the bit), shared by
    the cameras; soa (4, n_px) the pixels' [x, y, sx, sy] rows; out (n, n_cam, N_MOMENTS) gets the sums in
    ``objective.MOMENTS`` order, lm_out (n_cam, n, 68, 2).

    Each visible triangle takes two short loops over its pixels: (1) the warped positions, their bilinear
    weights and flat image indices (on vector registers), (2) the four image reads, the bilinear value
    and the sums (vector registers but for the reads). A triangle whose warped pixel box lies inside the
    image takes its mask moments from ``tri_moments`` and reads without bounds checks, through unsigned
    indices; one that crosses the image border keeps, in loop (1), only its pixels inside the image
    (their shading coordinates and model texture copied alongside) and sums their mask moments in (2).
    The same sums as :func:`population_numba_v1` up to the order of the additions and fused
    multiply-adds.
    """
    n = C.shape[0]
    n_cam, h, w = images.shape
    n_tri = triangles.shape[0]
    xmax = w - 1.0
    ymax = h - 1.0
    lo = _BORDER_MARGIN
    vis = np.empty(n_tri, dtype=np.bool_)
    n_pts = shape_mean.shape[0]
    shape = np.empty((n_pts, 3))
    world = np.empty((n_pts, 3))
    depth = np.empty(n_pts)
    most = 1
    for t in range(n_tri):
        most = max(most, tri_start[t + 1] - tri_start[t])
    # one triangle's scratch: bilinear weights, flat indices; a border triangle's kept pixels
    fxb = np.empty(most)
    fyb = np.empty(most)
    ib = np.empty(most, dtype=np.uint32)
    sxb = np.empty(most)
    syb = np.empty(most)
    mb = np.empty(most, dtype=np.float32)
    flat = images.reshape(n_cam, h * w)
    w32 = np.int32(w)
    h32 = np.int32(h)
    one = np.uint64(1)
    uw = np.uint64(w)
    uw1 = np.uint64(w + 1)
    xr = soa[0]
    yr = soa[1]
    sxr = soa[2]
    syr = soa[3]
    for i in range(n):
        _shape_one(C[i], shape_mean, shape_basis, shape)
        Mp = tex_prod[i]
        for k in range(n_cam):
            lm = lm_out[k, i]
            _geometry_one(shape, P[i], Ks[k], Rs[k], ts[k], centres[k], triangles, lm, vis, world, depth)
            img = flat[k]
            a_n = 0.0
            a_x = 0.0
            a_y = 0.0
            a_xx = 0.0
            a_xy = 0.0
            a_yy = 0.0
            t_m = 0.0
            t_mx = 0.0
            t_my = 0.0
            t_mm = 0.0
            b_g = 0.0
            b_gx = 0.0
            b_gy = 0.0
            b_gg = 0.0
            b_gm = 0.0
            for t in range(n_tri):
                if not vis[t]:
                    continue
                s0 = tri_start[t]
                s1 = tri_start[t + 1]
                a00 = 0.0
                a01 = 0.0
                a02 = 0.0
                a10 = 0.0
                a11 = 0.0
                a12 = 0.0
                for j in range(3):
                    qx = lm[triangles[t, j], 0]
                    qy = lm[triangles[t, j], 1]
                    a00 += qx * bary_affine[t, j, 0]
                    a01 += qx * bary_affine[t, j, 1]
                    a02 += qx * bary_affine[t, j, 2]
                    a10 += qy * bary_affine[t, j, 0]
                    a11 += qy * bary_affine[t, j, 1]
                    a12 += qy * bary_affine[t, j, 2]
                inside = True
                for cx in range(2):
                    for cy in range(2):
                        bx = tri_bbox[t, cx]
                        by = tri_bbox[t, 2 + cy]
                        u = a00 * bx + a01 * by + a02
                        v = a10 * bx + a11 * by + a12
                        if not (u >= lo and u <= xmax - lo and v >= lo and v <= ymax - lo):
                            inside = False
                # unsigned table indices: with signed ones numba corrects negative indices lane by lane, which
                # keeps the loops below from loading whole vectors
                u0 = np.uint64(s0)
                if inside:
                    nq = s1 - s0
                    for q in range(nq):  # (1)
                        x = xr[u0 + np.uint64(q)]
                        y = yr[u0 + np.uint64(q)]
                        u = a00 * x + a01 * y + a02
                        v = a10 * x + a11 * y + a12
                        x0 = np.int32(u)  # u, v > 0 inside the image: truncation is the floor
                        y0 = np.int32(v)
                        fxb[q] = u - x0
                        fyb[q] = v - y0
                        ib[q] = np.uint32(y0 * w32 + x0)
                    a_n += tri_moments[t, 0]
                    a_x += tri_moments[t, 1]
                    a_y += tri_moments[t, 2]
                    a_xx += tri_moments[t, 3]
                    a_xy += tri_moments[t, 4]
                    a_yy += tri_moments[t, 5]
                    for q in range(nq):  # (2)
                        ffx = fxb[q]
                        c = np.uint64(ib[q])  # unsigned: no negative-index wraparound
                        v00 = img[c]
                        v10 = img[c + uw]
                        top = v00 + (img[c + one] - v00) * ffx
                        g = top + ((v10 + (img[c + uw1] - v10) * ffx) - top) * fyb[q]
                        m = np.float64(tex_mean[u0 + np.uint64(q)] + Mp[u0 + np.uint64(q)])
                        sx = sxr[u0 + np.uint64(q)]
                        sy = syr[u0 + np.uint64(q)]
                        t_m += m
                        t_mx += m * sx
                        t_my += m * sy
                        t_mm += m * m
                        b_g += g
                        b_gx += g * sx
                        b_gy += g * sy
                        b_gg += g * g
                        b_gm += g * m
                    continue
                nq = 0
                for pp in range(s1 - s0):  # (1), keeping the pixels inside the image
                    p = u0 + np.uint64(pp)
                    x = xr[p]
                    y = yr[p]
                    u = a00 * x + a01 * y + a02
                    v = a10 * x + a11 * y + a12
                    if not (u >= 0.0 and u <= xmax and v >= 0.0 and v <= ymax):
                        continue
                    x0 = min(np.int32(u), w32 - 2)
                    y0 = min(np.int32(v), h32 - 2)
                    fxb[nq] = u - x0
                    fyb[nq] = v - y0
                    ib[nq] = np.uint32(y0 * w32 + x0)
                    sxb[nq] = sxr[p]
                    syb[nq] = syr[p]
                    mb[nq] = tex_mean[p] + Mp[p]
                    nq += 1
                a_n += nq
                for q in range(nq):  # (2)
                    ffx = fxb[q]
                    c = np.uint64(ib[q])
                    v00 = img[c]
                    v10 = img[c + uw]
                    top = v00 + (img[c + one] - v00) * ffx
                    g = top + ((v10 + (img[c + uw1] - v10) * ffx) - top) * fyb[q]
                    m = np.float64(mb[q])
                    sx = sxb[q]
                    sy = syb[q]
                    a_x += sx
                    a_y += sy
                    a_xx += sx * sx
                    a_xy += sx * sy
                    a_yy += sy * sy
                    t_m += m
                    t_mx += m * sx
                    t_my += m * sy
                    t_mm += m * m
                    b_g += g
                    b_gx += g * sx
                    b_gy += g * sy
                    b_gg += g * g
                    b_gm += g * m
            o = out[i, k]
            o[0] = a_n
            o[1] = a_x
            o[2] = a_y
            o[3] = a_xx
            o[4] = a_xy
            o[5] = a_yy
            o[6] = b_g
            o[7] = b_gx
            o[8] = b_gy
            o[9] = t_m
            o[10] = t_mx
            o[11] = t_my
            o[12] = b_gg
            o[13] = t_mm
            o[14] = b_gm
