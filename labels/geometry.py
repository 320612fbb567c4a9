"""Mesh geometry for labels: regions from painted faces, holes fitted from rings.

Pure functions on numpy arrays (vertices ``(V, 3) float`` metres, faces ``(F, 3) int``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# positions closer than this (metres) are one point when welding for topology
WELD_DECIMALS = 7


def weld(vertices: np.ndarray) -> np.ndarray:
    """(V,) int: an index per vertex, equal for vertices at the same position."""
    v = np.asarray(vertices, dtype=np.float64)
    if len(v) == 0:
        return np.zeros(0, dtype=np.int64)
    _, inverse = np.unique(np.round(v, WELD_DECIMALS), axis=0, return_inverse=True)
    return inverse.reshape(-1).astype(np.int64)


def face_components(vertices: np.ndarray, faces: np.ndarray, face_label: np.ndarray) -> np.ndarray:
    """(F,) int component id per face: faces with the same label sharing an edge.

    Vertices are welded by position first, so a mesh split at colour seams (as
    Blender's PLY export writes it) still connects. Components are numbered in order
    of their first face.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    faces = np.asarray(faces, dtype=np.int64)
    nf = len(faces)
    if nf == 0:
        return np.zeros(0, dtype=np.int64)
    wf = weld(vertices)[faces]
    edges = np.sort(np.concatenate([wf[:, [0, 1]], wf[:, [1, 2]], wf[:, [2, 0]]]), axis=1)
    owner = np.tile(np.arange(nf), 3)
    order = np.lexsort((edges[:, 1], edges[:, 0]))
    e, o = edges[order], owner[order]
    same = np.all(e[1:] == e[:-1], axis=1)
    a, b = o[:-1][same], o[1:][same]
    keep = face_label[a] == face_label[b]
    a, b = a[keep], b[keep]
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(nf, nf))
    _, comp = connected_components(graph, directed=False)
    # renumber by first face so the numbering does not depend on scipy's internals
    _, first = np.unique(comp, return_index=True)
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    return rank[comp]


def face_normals_areas(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, 3) unit normals (zero for degenerate faces) and (F,) areas, m^2."""
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(cross, axis=1)
    normals = np.divide(cross, norm[:, None], out=np.zeros_like(cross), where=norm[:, None] > 0)
    return normals, norm / 2.0


def canonical_axis(axis: np.ndarray) -> np.ndarray:
    """Unit ``axis`` with the sign that makes its largest-magnitude component positive."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    return -a if a[np.argmax(np.abs(a))] < 0 else a


def plane_normals(normals: np.ndarray, areas: np.ndarray, cos_tol: float = 0.996, k: int = 8,
                  min_share: float = 0.02) -> list[np.ndarray]:
    """Up to ``k`` directions (3,) face area lies flat across, most area first: each
    distinct face normal (sign-folded) is a candidate, scored by the area of the faces
    parallel or anti-parallel to it, refined as their area-weighted mean; directions within
    ``cos_tol`` of a better one, or holding under ``min_share`` of the area, are left out.
    Distinct normals, not the largest faces, are the candidates: on a CAD tessellation a
    bore's tall wall faces outnumber and outweigh the small faces of the flat face around it."""
    n = np.asarray(normals, dtype=np.float64)
    a = np.asarray(areas, dtype=np.float64)
    ok = np.linalg.norm(n, axis=1) > 0
    if not ok.any():
        raise ValueError("region has no non-degenerate faces")
    n, a = n[ok], a[ok]
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    folded = n * np.sign(n[np.arange(len(n)), np.argmax(np.abs(n), axis=1)])[:, None]  # canonical_axis, row-wise
    # distinct normals binned (about 0.6 deg), the 64 bins of most area are the candidates
    _, first, inv = np.unique(np.round(folded, 2), axis=0, return_index=True, return_inverse=True)
    binned = np.bincount(inv.reshape(-1), weights=a)
    top = np.sort(first[np.argsort(-binned, kind="stable")[:64]])
    cand = folded[top]
    score = np.array([a[np.abs(n @ c) > cos_tol].sum() for c in cand])
    out: list[np.ndarray] = []
    for idx in np.argsort(-score, kind="stable"):
        if score[idx] < min_share * a.sum() or len(out) == k:
            break
        aligned = np.abs(n @ cand[idx]) > cos_tol
        s = np.sign(n[aligned] @ cand[idx])[:, None]
        d = canonical_axis(((n[aligned] * s) * a[aligned, None]).sum(axis=0))
        if all(abs(float(d @ o)) < cos_tol for o in out):
            out.append(d)
    return out


def dominant_plane_normal(normals: np.ndarray, areas: np.ndarray, cos_tol: float = 0.996) -> np.ndarray:
    """The direction (3,) most face area is parallel or anti-parallel to (a ring's axis)."""
    return plane_normals(normals, areas, cos_tol, k=1, min_share=0.0)[0]


def boundary_loops(faces_welded: np.ndarray) -> list[np.ndarray]:
    """Welded vertex ids of each boundary loop (edges used by one face) of a face set."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(faces_welded, dtype=np.int64)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    bnd = uniq[counts == 1]
    if len(bnd) == 0:
        return []
    verts, local = np.unique(bnd, return_inverse=True)
    local = local.reshape(-1, 2)
    n = len(verts)
    graph = coo_matrix((np.ones(len(local)), (local[:, 0], local[:, 1])), shape=(n, n))
    ncomp, comp = connected_components(graph, directed=False)
    return [verts[comp == k] for k in range(ncomp)]


def fit_ring_holes(
    vertices: np.ndarray, faces: np.ndarray, ring: np.ndarray, min_loop_vertices: int = 6
) -> list[dict]:
    """Holes through a ring, fitted from the inner boundary loops of the part's flat faces.

    ``faces`` (F, 3) are the whole part's, ``ring`` (F,) bool marks the ring's faces.
    Each direction the ring's area lies flat across (``plane_normals``: a rod's ring has
    one, a bracket's holes may have several) is a candidate axis. The faces of the whole
    part facing along it form a flat face (so a boundary between labels that runs across
    the ring's face does not matter); in each connected piece of that face every boundary
    loop but the outline is a hole, and a hole belongs to the ring when most of the
    loop's points are corners of the ring's faces. Each hole: axis (3,); diameter = twice
    the distance from the axis through the loop's circle's centre to the nearest ring
    vertex (the narrowest point: a counterbore or countersink measures its bore); depth =
    the extent along the axis of the ring's vertices on that narrowest cylinder (the
    bore); centre (3,) on the axis at the middle of the bore. Loops of one bore on two flat faces (a
    counterbore's mouth and floor) are one hole. Returns dicts ``centre, axis,
    diameter_m, depth_m``, largest first.
    """
    v = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    ring = np.asarray(ring, dtype=bool)
    if not ring.any():
        return []
    normals, areas = face_normals_areas(v, faces)
    w = weld(v)
    rep = np.zeros((w.max() + 1, 3))
    rep[w] = v
    ring_points = np.unique(w[faces[ring]])
    used = v[np.unique(faces[ring])]
    holes = []
    for axis in plane_normals(normals[ring], areas[ring]):
        holes += _holes_along(axis, normals, ring, faces, v, w, rep, ring_points, used, min_loop_vertices)
    return _one_per_bore(holes)


def _holes_along(axis, normals, ring, faces, v, w, rep, ring_points, used, min_loop_vertices) -> list[dict]:
    """``fit_ring_holes``' holes about one candidate ``axis``."""
    along = normals @ axis
    cap = along > 0.98
    if not (cap & ring).any():
        cap = along < -0.98
    cap_idx = np.flatnonzero(cap)
    pieces = face_components(v, faces[cap_idx], np.zeros(len(cap_idx), dtype=np.int64))
    holes = []
    for k in range(int(pieces.max()) + 1 if len(pieces) else 0):
        loops = boundary_loops(w[faces[cap_idx[pieces == k]]])
        if len(loops) < 2:
            continue
        diag = [float(np.ptp(rep[lp], axis=0).max()) for lp in loops]
        outer = int(np.argmax(diag))  # the face's outline: any polygon (a CAD plate's has 4 corners)
        for i, lp in enumerate(loops):
            if i == outer or len(lp) < min_loop_vertices or np.isin(lp, ring_points).mean() < 0.5:
                continue
            c = _circle_centre(rep[lp], axis)
            d = used - c
            dist = np.linalg.norm(d - (d @ axis)[:, None] * axis, axis=1)
            r = float(dist.min())
            # the bore: the ring's points on the narrowest cylinder (not a counterbore's or
            # countersink's wider mouth, nor the rest of a bracket); the centre at its middle
            h = used[dist <= 1.02 * r + 2e-4] @ axis
            lo, hi = float(h.min()), float(h.max())
            c = c - (c @ axis) * axis + 0.5 * (lo + hi) * axis
            holes.append({"centre": c, "axis": axis.copy(), "diameter_m": 2.0 * r, "depth_m": hi - lo})
    return holes


def _circle_centre(points: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Centre (3,) of the circle through ``points`` (n, 3) in the plane normal to ``axis``
    (least squares, Kasa): unlike the points' mean it does not lean towards where a
    tessellation puts more vertices. The mean where the points are (nearly) collinear."""
    p = np.asarray(points, dtype=np.float64)
    m = p.mean(axis=0)
    u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    q = np.column_stack([(p - m) @ u, (p - m) @ v])
    A = np.column_stack([2.0 * q, np.ones(len(q))])
    if len(q) < 3 or np.linalg.matrix_rank(A) < 3:
        return m
    sol, *_ = np.linalg.lstsq(A, (q ** 2).sum(axis=1), rcond=None)
    return m + sol[0] * u + sol[1] * v


def _one_per_bore(holes: list[dict]) -> list[dict]:
    """Holes on one bore counted once, largest first: a counterbore's or countersink's
    mouth and the bore below it are loops of two flat faces around the same axis line;
    the bore keeps the narrowest diameter (every loop of one bore measures the same)."""
    holes = sorted(holes, key=lambda hd: -hd["diameter_m"])
    out: list[dict] = []
    for h in holes:
        same = [o for o in out if abs(float(h["axis"] @ o["axis"])) > 0.99
                and float(np.linalg.norm(h["centre"] - o["centre"])) < 0.25 * min(h["diameter_m"], o["diameter_m"])]
        if not same:
            out.append(h)
        else:
            same[0]["diameter_m"] = min(same[0]["diameter_m"], h["diameter_m"])
    return out


def split_shared_vertices(vertices: np.ndarray, faces: np.ndarray, face_label: np.ndarray):
    """Duplicate every vertex used by faces of different labels, so each face has one label.

    Returns ``(vertices (V', 3), faces (F, 3), vertex_label (V',))``; vertex order is
    the first use in face order, deterministic.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    lab = np.asarray(face_label)
    key = np.stack([f.reshape(-1), np.repeat(lab, 3)], axis=1)
    uniq, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    remap = np.empty(len(uniq), dtype=np.int64)
    remap[order] = np.arange(len(uniq))
    new_faces = remap[inverse.reshape(-1)].reshape(-1, 3)
    new_vertices = v[uniq[order, 0]]
    return new_vertices, new_faces, uniq[order, 1]


@dataclass(frozen=True)
class Peg:
    """A part's peg (a bolt's shank), part frame: ``centre`` its tip on its axis, ``axis``
    the unit direction out of the tip, ``diameter_m``. Read like a hole (centre, axis,
    diameter) by the judge and the trial's measures: the tip goes into a socket."""

    centre: np.ndarray
    axis: np.ndarray
    diameter_m: float


def assembly_peg(part) -> tuple[str, Peg] | None:
    """``(region name, Peg)`` when ``meta["assembly_region"]`` names an action region with no
    hole (a shank: it goes into a socket), else None. Its axis is ``meta["axis"]`` (or the
    region's principal axis), pointing away from the grasping regions; the tip is the
    region's farthest extent along it, on the axis line; the diameter ``major_diameter_m``
    (or twice the region's largest distance from the axis)."""
    name = part.meta.get("assembly_region")
    region = next((r for r in part.regions if r.name == name), None)
    if region is None or region.function != "action" or region.hole is not None:
        return None
    v = np.asarray(part.mesh.vertices, dtype=np.float64)
    vreg = np.asarray(part.vertex_region)
    pts = v[vreg == region.id]
    c = pts.mean(axis=0)
    axis = part.meta.get("axis")
    axis = np.asarray(axis, dtype=np.float64) if axis is not None else np.linalg.svd(pts - c, full_matrices=False)[2][0]
    axis = axis / np.linalg.norm(axis)
    grasp = v[np.isin(vreg, [r.id for r in part.regions if r.function == "grasping"])]
    if len(grasp) and (c - grasp.mean(axis=0)) @ axis < 0:
        axis = -axis
    rel = pts - c
    radial = np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1)
    d = float(part.meta.get("major_diameter_m") or 2.0 * radial.max())
    return name, Peg(c + float((rel @ axis).max()) * axis, axis, d)
