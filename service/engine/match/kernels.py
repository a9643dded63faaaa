"""Compiled loops for the two matching stages that read scattered rows: the fine pooled score and the exact
masked score (``matching.py`` holds what they compute and why), for the coarse stage of a query's few objects
on their 8-bit rows (``blockwise_uint8_gemv``), for the alignment's warped scores (``warped_template_scores``:
a few hundred rows under a few hundred warps, whose bilinear reads numpy would make in temporaries), and for the
correspondence stage's small per-pair work, which numpy would spend in call overhead: a template's sub-cell lean
(``correspondence.template_lean``), the mutual pairs of a cosine matrix with their sub-cell positions
(``correspondence.cell_correspondences``), the normal equations of the rotation-prior refinement
(``correspondence.rotation_prior_refine``) and the PnP's guided RANSAC (``guided_pnp_ransac``: hundreds of tiny
Gauss–Newton solves).

numpy has no segment-wise dot product, so in numpy these stages gather every row they read into a new array
first (the exact stage also a copy of the query row each masked row meets), then multiply and reduce in
further passes. Here each row is read once, where it lies, and reduced at once. ``add_rows_at``
helps re-derive the pre-stages' pooled vectors from a bank's int8 rows when it is loaded.

The signatures are compiled when this module is first imported, so no query pays for compilation: about
1 s the first time, then loaded from numba's cache (next to this file, else in ``NUMBA_CACHE_DIR`` or the
user's cache folder). Where none of those is writable they are compiled at every start instead.
"""

from __future__ import annotations

import numba
import numpy as np

# reassoc lets LLVM split each dot product over several SIMD accumulators; contract fuses multiply-adds.
# The sums then differ from numpy's in the last bits only (tested against the numpy references).
_FAST = {"reassoc", "contract"}


def compiled(signatures):
    """``numba.njit`` of ``signatures``, without the GIL, cached where a cache folder is writable (fastmath as
    ``_FAST`` says, which integer loops do not feel)."""
    def compile_(func):
        try:
            return numba.njit(signatures, nogil=True, cache=True, fastmath=_FAST)(func)
        except RuntimeError:  # numba found no writable cache folder (a read-only install without a home)
            return numba.njit(signatures, nogil=True, fastmath=_FAST)(func)
    return compile_


@compiled([
    "void(int8[:, ::1], float32[::1], int16[::1], int64[::1], float32[:, ::1], int64[::1], float32, float32[::1])",
    "void(int8[:, ::1], float32[::1], int32[::1], int64[::1], float32[:, ::1], int64[::1], float32, float32[::1])",
])
def masked_cosine_scores(codes, scales, locations, offsets, query, templates, threshold, out):
    """out[i] = the mean over template ``templates[i]``'s masked rows of cos · 1[cos > threshold].

    Args:
        codes: (K, D) masked descriptor rows as int8 codes, row k standing for ``codes[k] · scales[k]``
            (unit length), template n's in [offsets[n], offsets[n + 1]). One byte per value halves what a
            query reads against float16, and lets the rows stay in a memory-mapped bank file.
        scales: (K,) float32. locations: (K,) each row's location on the flattened grid, a row of ``query``.
        query: (P, D) L2-normalised query descriptors.
        out: (len(templates),) written; 0 for a template with no masked row.
    """
    dim = codes.shape[1]
    for i in range(templates.shape[0]):
        start = offsets[templates[i]]
        stop = offsets[templates[i] + 1]
        total = 0.0
        for k in range(start, stop):
            location = locations[k]
            dot = np.float32(0.0)
            for d in range(dim):
                dot += np.float32(codes[k, d]) * query[location, d]
            cos = dot * scales[k]
            if cos > threshold:
                total += cos
        out[i] = total / max(stop - start, 1)


@compiled("void(float32[:, ::1], int64[::1], float32[::1], float32[:, ::1])")
def add_rows_at(values, keys, weights, out):
    """out[keys[k]] += values[k] · weights[k] for every row k (numpy's ``np.add.at``, without its overhead)."""
    width = values.shape[1]
    for k in range(values.shape[0]):
        key = keys[k]
        weight = weights[k]
        for j in range(width):
            out[key, j] += values[k, j] * weight


@compiled("void(int8[:, ::1], float32[::1], int64[::1], int64[::1], float32[:, ::1], float32[::1])")
def scaled_int8_dots(codes, scales, rows, query_of_row, queries, out):
    """out[i] = scales[r] · (codes[r] · queries[query_of_row[i]]) with r = rows[i]: int8 rows with one scale
    each, each against its own object's query vector, without gathering or widening the rows first."""
    width = codes.shape[1]
    for i in range(rows.shape[0]):
        row = rows[i]
        query = query_of_row[i]
        total = np.float32(0.0)
        for j in range(width):
            total += np.float32(codes[row, j]) * queries[query, j]
        out[i] = total * scales[row]


@compiled("void(uint8[:, :, ::1], float32[::1], float32[::1], float32[::1])")
def blockwise_uint8_gemv(codes, scales, vector, out):
    """out = W · vector for a ``quantised_gemv.QuantisedRows`` W: codes (rows, blocks, block) uint8, the code of
    row r, block b standing for (code − 128) · scales[r · blocks + b]; ``vector`` (blocks · block,) float32,
    zero-padded past W's columns. One object's coarse product on its 8-bit rows, which are a quarter of the
    bytes of float32 rows (the stage is memory-bound)."""
    rows, blocks, block = codes.shape
    for r in range(rows):
        total = np.float32(0.0)
        for b in range(blocks):
            partial = np.float32(0.0)
            for j in range(block):
                partial += (np.float32(codes[r, b, j]) - np.float32(128.0)) * vector[b * block + j]
            total += partial * scales[r * blocks + b]
        out[r] = total


@compiled("void(float32[:, :, ::1], int64[:, ::1], float64[::1], float64[:, ::1], float32, int64[::1], "
           "float64[:, :, ::1])")
def warped_template_scores(cosine, cells, scales, shifts, threshold, starts, out):
    """out[k, s, t] = template k's thresholded masked score under the warp (scales[s], shifts[t]): the mean over
    its rows i of v · 1[v > threshold], v the bilinear read of ``cosine[i]`` at the warped position of
    ``cells[i]``, a corner off the (H, W) grid reading 0 (``alignment.warped_scores`` says what and why).

    Args:
        cosine: (M, H, W) the rows' cosine maps; template k's rows are [starts[k], starts[k + 1]) (the last to M).
        cells: (M, 2) (row, col) of each row on its template's grid. scales: (S,). shifts: (T, 2) in cells.
        out: (K, S, T) written; 0 for a template with no row.
    """
    m, height, width = cosine.shape
    centre_row, centre_col = height / 2, width / 2
    for k in range(starts.shape[0]):
        first = starts[k]
        last = starts[k + 1] if k + 1 < starts.shape[0] else m
        for s in range(scales.shape[0]):
            scale = scales[s]
            for t in range(shifts.shape[0]):
                total = 0.0
                for i in range(first, last):
                    row = scale * (cells[i, 0] + 0.5 - centre_row) + centre_row - 0.5 + shifts[t, 0]
                    col = scale * (cells[i, 1] + 0.5 - centre_col) + centre_col - 0.5 + shifts[t, 1]
                    row0 = np.floor(row)
                    col0 = np.floor(col)
                    w_row = row - row0
                    w_col = col - col0
                    r = int(row0)
                    c = int(col0)
                    v00 = v01 = v10 = v11 = 0.0
                    if 0 <= r < height:
                        if 0 <= c < width:
                            v00 = cosine[i, r, c]
                        if 0 <= c + 1 < width:
                            v01 = cosine[i, r, c + 1]
                    if 0 <= r + 1 < height:
                        if 0 <= c < width:
                            v10 = cosine[i, r + 1, c]
                        if 0 <= c + 1 < width:
                            v11 = cosine[i, r + 1, c + 1]
                    top = v00 + w_col * (v01 - v00)
                    bottom = v10 + w_col * (v11 - v10)
                    value = top + w_row * (bottom - top)
                    if value > threshold:
                        total += value
                out[k, s, t] = total / (last - first) if last > first else 0.0


@compiled("void(float32[:, ::1], int64[::1], int64, int64, float64[:, ::1])")
def outline_lean(rows, locations, height, width, out):
    """out[m] = the (row, col) vertex offsets of the parabolas through (cosine of masked cell m with its masked
    neighbour before, 1, cosine with the one after) along each grid axis, a neighbour outside the mask counting
    0, each within ±0.5 and 0 where the samples do not curve downwards (``correspondence.template_lean``).

    Args:
        rows: (M, D) unit descriptors of one template's masked cells. locations: (M,) their flat grid indices
            on a ``height`` × ``width`` grid.
    """
    count = locations.shape[0]
    dim = rows.shape[1]
    slot = np.full(height * width, -1, np.int64)
    for m in range(count):
        slot[locations[m]] = m
    for m in range(count):
        row = locations[m] // width
        col = locations[m] % width
        for axis in range(2):
            step_row = 1 if axis == 0 else 0
            step_col = 1 - step_row
            sides = np.zeros(2)
            for side in range(2):
                sign = -1 if side == 0 else 1
                r = row + sign * step_row
                c = col + sign * step_col
                if 0 <= r < height and 0 <= c < width:
                    k = slot[r * width + c]
                    if k >= 0:
                        dot = np.float32(0.0)
                        for d in range(dim):
                            dot += rows[m, d] * rows[k, d]
                        sides[side] = dot
            curvature = sides[0] - 2.0 + sides[1]
            step = 0.0
            if curvature < 0:
                step = min(max(0.5 * (sides[0] - sides[1]) / curvature, -0.5), 0.5)
            out[m, axis] = step


@compiled("int64(float32[:, ::1], int64, int64, float32, float64[:, ::1], int64[::1], float64[:, ::1], "
           "float64[:, ::1])")
def mutual_cell_pairs(cosine, height, width, min_cosine, lean, rows_out, cells_out, centres_out):
    """The mutual nearest neighbours of a (M, H·W) template-cell × query-cell cosine matrix, with sub-cell
    positions (``correspondence.cell_correspondences`` says what and why); returns how many, K.

    Template cell m pairs with query cell q = argmax_q cosine[m] when m = argmax_m cosine[:, q] (the first
    maximum on ties, as numpy's argmax) and cosine[m, q] ≥ ``min_cosine``. Writes, for k < K in increasing m:
    rows_out[k] = m; centres_out[k] = (row + 0.5, col + 0.5) of q; cells_out[k] = that plus the vertex offset
    of the parabola through q's cosines and its two neighbours along each axis, less ``lean[m]``, within ±0.5,
    0 at the grid's edge or where the three do not curve downwards.

    Args:
        lean: (M, 2). rows_out: (M,); cells_out, centres_out: (M, 2), their first K rows written.
    """
    count, cells = cosine.shape
    best_template = np.zeros(cells, np.int64)
    for q in range(cells):
        for m in range(1, count):
            if cosine[m, q] > cosine[best_template[q], q]:
                best_template[q] = m
    kept = 0
    for m in range(count):
        best = 0
        for q in range(1, cells):
            if cosine[m, q] > cosine[m, best]:
                best = q
        if best_template[best] != m or not cosine[m, best] >= min_cosine:
            continue
        row = best // width
        col = best % width
        peak = cosine[m, best]
        offsets = np.zeros(2)
        for axis in range(2):
            position, size, step = (row, height, width) if axis == 0 else (col, width, 1)
            if 0 < position < size - 1:
                before = cosine[m, best - step]
                after = cosine[m, best + step]
                curvature = before - np.float32(2.0) * peak + after
                vertex = np.float32(0.0)
                if curvature < 0:
                    vertex = min(max(np.float32(0.5) * (before - after) / curvature, np.float32(-0.5)),
                                 np.float32(0.5))
                offsets[axis] = min(max(np.float64(vertex) - lean[m, axis], -0.5), 0.5)
        rows_out[kept] = m
        centres_out[kept, 0] = row + 0.5
        centres_out[kept, 1] = col + 0.5
        cells_out[kept, 0] = row + 0.5 + offsets[0]
        cells_out[kept, 1] = col + 0.5 + offsets[1]
        kept += 1
    return kept


@compiled("boolean(float64[:, ::1], float64[:, ::1], float64[:, ::1], float64[::1], float64, float64, float64, "
           "float64, float64, float64[:, ::1], float64[::1])")
def reprojection_normal_equations(points, pixels, R, t, fx, fy, cx, cy, sigma_px, normal, gradient):
    """The Gauss–Newton normal equations (JᵀJ (6, 6), Jᵀr (6,)) of the pairs' reprojection errors over
    ``sigma_px``, in a left rotation perturbation (camera frame) and the translation, at pose (R, t);
    ``correspondence.rotation_prior_refine`` adds its prior to them. False (nothing written) when a point is
    not in front of the camera.

    Args:
        points: (N, 3) object points in mm. pixels: (N, 2) (u, v). R: (3, 3). t: (3,).
    """
    n = points.shape[0]
    rotated = np.empty((n, 3))
    for i in range(n):
        for a in range(3):
            rotated[i, a] = R[a, 0] * points[i, 0] + R[a, 1] * points[i, 1] + R[a, 2] * points[i, 2]
        if not rotated[i, 2] + t[2] > 0:
            return False
    normal[:] = 0.0
    gradient[:] = 0.0
    jacobian = np.empty((2, 6))
    for i in range(n):
        a, b, c = rotated[i, 0], rotated[i, 1], rotated[i, 2]
        z = c + t[2]
        u_x = (a + t[0]) / z
        v_y = (b + t[1]) / z
        gx = fx / z / sigma_px
        gy = fy / z / sigma_px
        residual_u = (u_x * fx + cx - pixels[i, 0]) / sigma_px
        residual_v = (v_y * fy + cy - pixels[i, 1]) / sigma_px
        # d(pixel)/d(camera point) is [[fx/z, 0, -fx x/z²], [0, fy/z, -fy y/z²]]; d(camera point)/d(rotation
        # perturbation δ) is -[R X]×: each row below is that product written out, then d/d(translation).
        jacobian[0, 0], jacobian[0, 1], jacobian[0, 2] = -gx * u_x * b, gx * (c + u_x * a), -gx * b
        jacobian[1, 0], jacobian[1, 1], jacobian[1, 2] = -gy * (c + v_y * b), gy * v_y * a, gy * a
        jacobian[0, 3], jacobian[0, 4], jacobian[0, 5] = gx, 0.0, -gx * u_x
        jacobian[1, 3], jacobian[1, 4], jacobian[1, 5] = 0.0, gy, -gy * v_y
        for j in range(6):
            gradient[j] += jacobian[0, j] * residual_u + jacobian[1, j] * residual_v
            for k in range(6):
                normal[j, k] += jacobian[0, j] * jacobian[0, k] + jacobian[1, j] * jacobian[1, k]
    return True


@compiled("boolean(float64[:, ::1], float64[:, ::1], float64[:, ::1], float64[::1], float64, float64, float64, "
          "float64, float64[:, ::1], float64[::1], float64[:, ::1], float64[::1])")
def _gauss_newton_step(points, pixels, R, t, fx, fy, cx, cy, normal, gradient, system, step):
    """One Gauss–Newton step of the pairs' reprojection errors (``reprojection_normal_equations``, unweighted),
    applied to (R, t) in place; False (R, t untouched) where a point is not in front of the camera, the normal
    equations are singular or the step turns more than a radian.

    Args:
        normal (6, 6), gradient (6,), system (6, 7), step (6,): scratch.
    """
    if not reprojection_normal_equations(points, pixels, R, t, fx, fy, cx, cy, 1.0, normal, gradient):
        return False
    system[:, :6] = normal
    system[:, 6] = -gradient  # the step solves JᵀJ δ = −Jᵀr
    for col in range(6):  # Gaussian elimination with partial pivoting
        pivot = col
        for row in range(col + 1, 6):
            if abs(system[row, col]) > abs(system[pivot, col]):
                pivot = row
        if not abs(system[pivot, col]) > 1e-12 * (1.0 + abs(system[0, 0]) + abs(system[3, 3])):
            return False
        if pivot != col:
            for k in range(7):
                system[col, k], system[pivot, k] = system[pivot, k], system[col, k]
        for row in range(col + 1, 6):
            factor = system[row, col] / system[col, col]
            for k in range(col, 7):
                system[row, k] -= factor * system[col, k]
    for row in range(5, -1, -1):
        total = system[row, 6]
        for k in range(row + 1, 6):
            total -= system[row, k] * step[k]
        step[row] = total / system[row, row]
    angle = np.sqrt(step[0] * step[0] + step[1] * step[1] + step[2] * step[2])
    if not angle <= 1.0:  # also NaN
        return False
    if angle > 1e-12:  # R <- exp([step]x) R (Rodrigues)
        kx, ky, kz = step[0] / angle, step[1] / angle, step[2] / angle
        s, v = np.sin(angle), 1.0 - np.cos(angle)
        e00, e01, e02 = 1.0 - v * (ky * ky + kz * kz), v * kx * ky - s * kz, v * kx * kz + s * ky
        e10, e11, e12 = v * kx * ky + s * kz, 1.0 - v * (kx * kx + kz * kz), v * ky * kz - s * kx
        e20, e21, e22 = v * kx * kz - s * ky, v * ky * kz + s * kx, 1.0 - v * (kx * kx + ky * ky)
        for col in range(3):
            r0, r1, r2 = R[0, col], R[1, col], R[2, col]
            R[0, col] = e00 * r0 + e01 * r1 + e02 * r2
            R[1, col] = e10 * r0 + e11 * r1 + e12 * r2
            R[2, col] = e20 * r0 + e21 * r1 + e22 * r2
    t[0] += step[3]
    t[1] += step[4]
    t[2] += step[5]
    return True


@compiled("int64(float64[:, ::1], float64[:, ::1], float64[:, ::1], float64[::1], float64, float64, float64, float64, "
          "float64, int64[::1], float64[::1])")
def _pose_inliers(points, pixels, R, t, fx, fy, cx, cy, limit, inliers_out, error_out):
    """How many pairs (R, t) reprojects within squared distance ``limit``, in front of the camera; writes
    their indices to the start of ``inliers_out`` and the sum of their squared errors to ``error_out[0]``."""
    count, error = 0, 0.0
    for i in range(points.shape[0]):
        z = R[2, 0] * points[i, 0] + R[2, 1] * points[i, 1] + R[2, 2] * points[i, 2] + t[2]
        if not z > 0:
            continue
        du = (R[0, 0] * points[i, 0] + R[0, 1] * points[i, 1] + R[0, 2] * points[i, 2] + t[0]) / z * fx + cx - pixels[i, 0]
        dv = (R[1, 0] * points[i, 0] + R[1, 1] * points[i, 1] + R[1, 2] * points[i, 2] + t[1]) / z * fy + cy - pixels[i, 1]
        squared = du * du + dv * dv
        if squared < limit:
            inliers_out[count] = i
            count += 1
            error += squared
    error_out[0] = error
    return count


@compiled("int64(float64[:, ::1], float64[:, ::1], float64, float64, float64, float64, float64[:, ::1], "
          "float64[::1], float64, int64, float64, int64, float64[:, ::1], float64[::1], boolean[::1])")
def guided_pnp_ransac(points, pixels, fx, fy, cx, cy, R_guess, t_guess, inlier_px, max_hypotheses, confidence, seed,
                      R_out, t_out, inliers_out):
    """A locally optimised RANSAC for the pose of (N, 3) ``points`` seen at (N, 2) ``pixels``, each hypothesis
    solved from three pairs by Gauss–Newton started at the guess (``correspondence.pnp_pose`` says why); returns
    the most inliers found and writes that pose and its inlier mask.

    A hypothesis: three distinct pairs drawn by a xorshift generator seeded with ``seed`` (an answer is
    reproducible), six Gauss–Newton steps of their reprojection errors from (``R_guess``, ``t_guess``), dropped
    where a step fails (``_gauss_newton_step``) or the three do not then reproject within a tenth of
    ``inlier_px``. Its inliers: the pairs reprojecting within ``inlier_px``, in front of the camera; the most
    inliers win, then the smaller sum of their squared errors. A new best is optimised locally (Chum et al.'s
    LO-RANSAC): three Gauss–Newton steps on all its inliers, kept where that gains. The guess itself is
    hypothesis 0; the loop stops after ``max_hypotheses`` or once a clean three-pair sample had ``confidence``
    of being drawn at the best inlier share.

    Args:
        R_out (3, 3), t_out (3,), inliers_out (N,): written (the guess and its inliers where nothing beats it).
    """
    n = points.shape[0]
    limit = inlier_px * inlier_px
    R, t = np.empty((3, 3)), np.empty(3)
    normal, gradient, system, step = np.empty((6, 6)), np.empty(6), np.empty((6, 7)), np.empty(6)
    chosen = np.zeros(3, np.int64)
    subset_points, subset_pixels = np.empty((n, 3)), np.empty((n, 2))  # the pairs a step solves, gathered
    inliers, best_inliers = np.empty(n, np.int64), np.empty(n, np.int64)
    error = np.empty(1)
    best_count, best_error = -1, np.inf
    state = np.uint64(seed) * np.uint64(2685821657736338717) + np.uint64(1)
    needed = max_hypotheses
    hypothesis = 0
    while hypothesis <= needed:
        R[:, :] = R_guess
        t[:] = t_guess
        if hypothesis > 0:
            if n < 3:
                break
            for k in range(3):  # three distinct pairs
                while True:
                    state ^= state << np.uint64(13)
                    state ^= state >> np.uint64(7)
                    state ^= state << np.uint64(17)
                    pick = np.int64(state % np.uint64(n))
                    if k == 0 or (pick != chosen[0] and (k == 1 or pick != chosen[1])):
                        break
                chosen[k] = pick
                subset_points[k] = points[pick]
                subset_pixels[k] = pixels[pick]
            usable = True
            for _ in range(6):
                if not _gauss_newton_step(subset_points[:3], subset_pixels[:3], R, t, fx, fy, cx, cy, normal,
                                          gradient, system, step):
                    usable = False
                    break
            hypothesis += 1
            if not usable or _pose_inliers(subset_points[:3], subset_pixels[:3], R, t, fx, fy, cx, cy, 0.01 * limit,
                                           inliers, error) < 3:
                continue
        else:
            hypothesis += 1
        count = _pose_inliers(points, pixels, R, t, fx, fy, cx, cy, limit, inliers, error)
        # a new best, then its local optimisation: three times at most its inliers solved together, kept while
        # that finds more (or closer) pairs
        for optimised in range(4):
            if not (count > best_count or (count == best_count and error[0] < best_error)):
                break
            best_count, best_error = count, error[0]
            R_out[:, :] = R
            t_out[:] = t
            best_inliers[:count] = inliers[:count]
            if optimised == 3 or best_count < 3:
                break
            for k in range(best_count):
                subset_points[k] = points[best_inliers[k]]
                subset_pixels[k] = pixels[best_inliers[k]]
            if not _gauss_newton_step(subset_points[:best_count], subset_pixels[:best_count], R, t, fx, fy, cx, cy,
                                      normal, gradient, system, step):
                break
            count = _pose_inliers(points, pixels, R, t, fx, fy, cx, cy, limit, inliers, error)
        share = best_count / n
        clean = share * share * share
        if clean >= 1.0:
            needed = min(needed, hypothesis - 1)
        elif clean > 0.0:  # the standard count from the start: log(1 - confidence) / log(1 - share³)
            needed = min(needed, int(np.ceil(np.log(1.0 - confidence) / np.log(1.0 - clean))))
    inliers_out[:] = False
    for k in range(best_count):
        inliers_out[best_inliers[k]] = True
    return best_count
