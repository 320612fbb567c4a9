"""Point-cloud geometry for the estimator (paper 4.2.3-4.2.4): planes, normals,
rays, circle fits, nearest points and the pair score SC (eq. 2).

Camera frame is OpenCV's (x right, y down, z forward), metres.
"""

from __future__ import annotations

import numpy as np


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares plane through ``points`` (n, 3), n >= 3.

    Returns ``(centroid (3,), unit normal (3,))``; the normal is oriented toward the
    camera (negative z in the camera frame), so it points out of a seen surface.
    """
    p = np.asarray(points, dtype=np.float64)
    c = p.mean(axis=0)
    q = p - c
    # the smallest right singular vector of q = the eigenvector of q^T q (3x3) with
    # the smallest eigenvalue: same plane, far cheaper than an SVD of n points
    _, vecs = np.linalg.eigh(q.T @ q)
    n = vecs[:, 0]
    if n[2] > 0:
        n = -n
    return c, n / np.linalg.norm(n)


def fit_plane_robust(points: np.ndarray, inlier_m: float, iters: int = 3):
    """Plane fit refined on the points within ``inlier_m`` of the previous fit.

    Returns ``(centroid, normal, inlier mask (n,) bool)``. Used for a ring whose
    visible points include some of the bore wall: the top face dominates.
    """
    p_all = np.asarray(points, dtype=np.float64)
    # the refits run on at most 512 evenly spaced points (same plane, a fraction of the cost)
    p = p_all[np.linspace(0, len(p_all) - 1, min(len(p_all), 512)).astype(np.int64)]
    keep = np.ones(len(p), dtype=bool)
    c, n = fit_plane(p)
    for _ in range(iters):
        d = np.abs((p - c) @ n)
        new = d <= max(inlier_m, float(np.median(d)))
        if new.sum() < 3 or np.array_equal(new, keep):
            break
        keep = new
        c, n = fit_plane(p[keep])
    p = p_all
    keep = np.abs((p - c) @ n) <= inlier_m
    if keep.sum() >= 3:
        c, n = fit_plane(p[keep])  # final fit on every inlier
        keep = np.abs((p - c) @ n) <= inlier_m
    if keep.sum() < 3:
        keep = np.ones(len(p), dtype=bool)
    return c, n, keep


def pixel_rays(us: np.ndarray, vs: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Unnormalised ray directions (n, 3) with z = 1 through continuous image coords."""
    us = np.asarray(us, dtype=np.float64)
    vs = np.asarray(vs, dtype=np.float64)
    return np.stack([(us - K[0, 2]) / K[0, 0], (vs - K[1, 2]) / K[1, 1], np.ones_like(us)], axis=1)


def intersect_plane(rays: np.ndarray, c: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Points (n, 3) where camera rays (from the origin) meet the plane (c, n)."""
    denom = rays @ n
    denom = np.where(np.abs(denom) < 1e-9, 1e-9, denom)
    t = (c @ n) / denom
    return rays * t[:, None]


def plane_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (e1, e2) spanning the plane with normal ``n``."""
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def fit_circle_2d(xy: np.ndarray) -> tuple[np.ndarray, float]:
    """Algebraic (Kasa) circle fit to (n, 2) points, n >= 3: returns (centre (2,), radius)."""
    xy = np.asarray(xy, dtype=np.float64)
    m = xy.mean(axis=0)
    q = xy - m  # centred for conditioning
    A = np.column_stack([2 * q, np.ones(len(q))])
    b = (q**2).sum(axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    centre = sol[:2]
    r = float(np.sqrt(max(sol[2] + centre @ centre, 0.0)))
    return centre + m, r


def fit_circle_3d(points: np.ndarray, c: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, float]:
    """Circle fit to ``points`` (k, 3) lying in the plane (c, n): centre (3,), radius (m)."""
    e1, e2 = plane_basis(n)
    q = np.asarray(points, dtype=np.float64) - c
    centre2, r = fit_circle_2d(np.column_stack([q @ e1, q @ e2]))
    return c + centre2[0] * e1 + centre2[1] * e2, r


def nearest_points(a: np.ndarray, b: np.ndarray, tree_b=None) -> tuple[np.ndarray, np.ndarray, float]:
    """Closest pair between point sets ``a`` (n, 3) and ``b`` (m, 3) (scipy cKDTree).

    ``tree_b``: a prebuilt ``cKDTree`` of ``b`` (then ``b`` may be None).
    Returns ``(a_point, b_point, distance_m)``.
    """
    from scipy.spatial import cKDTree

    tree = tree_b if tree_b is not None else cKDTree(b)
    d, idx = tree.query(a, k=1)
    i = int(np.argmin(d))
    return a[i], tree.data[idx[i]], float(d[i])


def normal_term(xn: np.ndarray, yn: np.ndarray) -> float:
    """Eq. 2 first term without its weight: 1 - 2 acos(xn . yn) / pi (1 = parallel)."""
    cos = float(np.clip(np.dot(xn, yn), -1.0, 1.0))
    return 1.0 - 2.0 * float(np.arccos(cos)) / np.pi


def pair_score(xn, yn, distance_m: float, same_object: bool, w1: float, w2: float, w3: float) -> float:
    """Eq. 2: SC = w1 (1 - 2 acos(xn.yn)/pi) + w2 (1 - |xp - yp|) + w3 object_recog.

    ``distance_m`` is |xp - yp| in metres (the nearest points of the two regions).
    """
    return (
        w1 * normal_term(xn, yn) + w2 * (1.0 - float(distance_m)) + w3 * (1.0 if same_object else 0.0)
    )


def fit_plane_ransac(points: np.ndarray, inlier_m: float, iters: int = 48, max_points: int = 600):
    """Plane of the dominant flat face of ``points`` (n, 3): RANSAC, then least squares.

    Deterministic (fixed sampling seed). Planes from random triples of (at most
    ``max_points`` evenly spaced) points are scored by their inliers within
    ``inlier_m``; the best one is refitted (least squares) on its inliers twice. A
    bar's visible side walls and a neighbour's edge inside the crop drop out, where a
    plain least-squares fit tilts toward them. Returns ``(centroid, normal toward the
    camera, inlier mask (n,) bool)``; fewer than 3 inliers: the least-squares plane.
    """
    p_all = np.asarray(points, dtype=np.float64)
    n_all = len(p_all)
    if n_all < 6:
        c, n = fit_plane(p_all)
        return c, n, np.ones(n_all, dtype=bool)
    p = p_all[np.linspace(0, n_all - 1, min(n_all, max_points)).astype(np.int64)]
    rng = np.random.default_rng(0)
    tri = rng.integers(0, len(p), size=(iters, 3))
    a, b, c3 = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
    nrm = np.cross(b - a, c3 - a)
    ln = np.linalg.norm(nrm, axis=1)
    good = ln > 1e-12
    best_c, best_n = fit_plane(p)
    best_k = int((np.abs((p - best_c) @ best_n) <= inlier_m).sum())
    if good.any():
        nrm = nrm[good] / ln[good, None]
        dist = np.abs((p[None, :, :] - a[good][:, None, :]) @ nrm[..., None])[..., 0]  # (k, n)
        counts = (dist <= inlier_m).sum(axis=1)
        k = int(np.argmax(counts))
        if counts[k] > best_k:
            best_c, best_n = a[good][k], nrm[k]
    c, n = best_c, best_n
    for _ in range(2):
        keep = np.abs((p_all - c) @ n) <= inlier_m
        if keep.sum() < 3:
            break
        c, n = fit_plane(p_all[keep])
    keep = np.abs((p_all - c) @ n) <= inlier_m
    if keep.sum() < 3:
        c, n = fit_plane(p_all)
        keep = np.ones(n_all, dtype=bool)
    if n[2] > 0:
        n = -n
    return c, n / np.linalg.norm(n), keep


def long_axis(points: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, float]:
    """Principal (long) axis of ``points`` (n, 3) in the plane with ``normal``.

    PCA of the points projected onto the plane. Returns ``(unit axis (3,),
    elongation)``: elongation = ratio of the two in-plane variances (>= 1; 1 = no
    preferred direction, a bar of length L and width w gives about (L / w)^2).
    """
    e1, e2 = plane_basis(normal)
    q = np.asarray(points, dtype=np.float64)
    q = q - q.mean(axis=0)
    xy = np.column_stack([q @ e1, q @ e2])
    vals, vecs = np.linalg.eigh(xy.T @ xy)
    v = vecs[:, 1]
    axis = v[0] * e1 + v[1] * e2
    axis /= np.linalg.norm(axis)
    if axis[0] < -1e-9 or (abs(axis[0]) <= 1e-9 and axis[1] < 0):
        axis = -axis
    return axis, float(vals[1] / max(vals[0], 1e-18))


def rounded(x, nd: int = 6) -> list[float]:
    """``x`` flattened to a list of floats rounded to ``nd`` places (what the JSON holds)."""
    return [round(float(v), nd) for v in np.asarray(x, dtype=np.float64).ravel()]
