"""Mesh geometry for labels: regions from painted faces, holes fitted from rings.

Pure functions on numpy arrays (vertices ``(V, 3) float`` metres, faces ``(F, 3) int``).
"""

from __future__ import annotations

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


def dominant_plane_normal(normals: np.ndarray, areas: np.ndarray, cos_tol: float = 0.996) -> np.ndarray:
    """The direction (3,) most face area is parallel or anti-parallel to (a ring's axis)."""
    idx = np.argsort(-areas, kind="stable")[:64]
    best, best_score = None, -1.0
    for i in idx:
        c = normals[i]
        if not np.any(c):
            continue
        score = float(areas[np.abs(normals @ c) > cos_tol].sum())
        if score > best_score + 1e-15:
            best, best_score = c, score
    if best is None:
        raise ValueError("region has no non-degenerate faces")
    # refine: area-weighted mean of the aligned normals (sign-folded)
    aligned = np.abs(normals @ best) > cos_tol
    s = np.sign(normals[aligned] @ best)[:, None]
    return canonical_axis(((normals[aligned] * s) * areas[aligned, None]).sum(axis=0))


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
    """Holes through a ring, fitted from the inner boundary loops of the part's flat face.

    ``faces`` (F, 3) are the whole part's, ``ring`` (F,) bool marks the ring's faces.
    The axis is the normal most of the ring's area is parallel to. The faces of the
    whole part facing along it form the flat face (so a boundary between labels that
    runs across the ring's face does not matter); in each connected piece of that
    face every boundary loop but the outermost is a hole, and a hole belongs to the
    ring when most of the loop's points are corners of the ring's faces. Each hole:
    centre (3,) = the loop's mean moved to the ring's mid-thickness, axis (3,),
    diameter = twice the distance from the axis to the nearest ring vertex (the
    narrowest point of the bore), depth = the ring's extent along the axis.
    Returns dicts ``centre, axis, diameter_m, depth_m``, largest first.
    """
    v = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    ring = np.asarray(ring, dtype=bool)
    if not ring.any():
        return []
    normals, areas = face_normals_areas(v, faces)
    axis = dominant_plane_normal(normals[ring], areas[ring])
    along = normals @ axis
    cap = along > 0.98
    if not (cap & ring).any():
        cap = along < -0.98
    w = weld(v)
    rep = np.zeros((w.max() + 1, 3))
    rep[w] = v
    ring_points = np.unique(w[faces[ring]])
    cap_idx = np.flatnonzero(cap)
    pieces = face_components(v, faces[cap_idx], np.zeros(len(cap_idx), dtype=np.int64))
    used = v[np.unique(faces[ring])]
    h = used @ axis
    lo, hi = float(h.min()), float(h.max())
    holes = []
    for k in range(int(pieces.max()) + 1 if len(pieces) else 0):
        loops = [lp for lp in boundary_loops(w[faces[cap_idx[pieces == k]]]) if len(lp) >= min_loop_vertices]
        if len(loops) < 2:
            continue
        diag = [float(np.ptp(rep[lp], axis=0).max()) for lp in loops]
        outer = int(np.argmax(diag))
        for i, lp in enumerate(loops):
            if i == outer or np.isin(lp, ring_points).mean() < 0.5:
                continue
            c = rep[lp].mean(axis=0)
            c = c - (c @ axis) * axis + 0.5 * (lo + hi) * axis
            d = used - c
            radial = d - (d @ axis)[:, None] * axis
            r = float(np.linalg.norm(radial, axis=1).min())
            holes.append({"centre": c, "axis": axis.copy(), "diameter_m": 2.0 * r, "depth_m": hi - lo})
    holes.sort(key=lambda hd: -hd["diameter_m"])
    return holes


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
