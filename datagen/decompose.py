"""Convex decomposition of a part for physics, cached on disk, that keeps holes open.

A connecting rod is concave (two rings around holes); pybullet needs convex pieces.
The decomposition is written as one multi-hull OBJ (one ``o`` group per hull), which
pybullet loads as ``GEOM_MESH`` into a compound of convex hulls with no 16-piece limit
(``createCollisionShapeArray`` silently drops pieces past 16).

Methods
-------
``regions`` (default for labelled parts with hole metadata): every region with a hole
(an ``action_assist`` ring) is cut into ``sectors`` wedges around the hole axis and each
wedge replaced by its convex hull; every other region by its convex hull. Exact outside
the holes; inside a hole each wedge's chord intrudes by ``r (1 - cos(pi / sectors))``.
``coacd``: CoACD (approximate convex decomposition) for parts the region rule does not
fit (a region that is not convex). ``auto`` uses ``regions`` when its hulls add less
than ``max_excess`` of the part's volume, else ``coacd``.

``hole_coverage`` measures what matters: the fraction of each hole's bore the hulls fill.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
from pathlib import Path

import numpy as np

from funcbin.errors import UserError
from funcbin.io import write_text

log = logging.getLogger(__name__)

VERSION = 2  # bump when the decomposition output changes for the same inputs
METHODS = ("auto", "regions", "coacd")
# the libraries whose output the hulls are: another release may cut other hulls from the same
# mesh, and the cache (under the home folder) is shared by every checkout and venv
HULL_LIBRARIES = ("coacd", "trimesh", "numpy", "scipy")


@functools.cache
def library_versions() -> dict[str, str]:
    """``{package: installed version}`` of HULL_LIBRARIES (read from metadata, not imported;
    once a process: ~5 ms)."""
    from importlib import metadata

    out = {}
    for name in HULL_LIBRARIES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def collision_obj(
    part,
    cache_dir: str | Path,
    method: str = "auto",
    sectors: int = 16,
    coacd_threshold: float = 0.05,
    max_excess: float = 0.05,
) -> Path:
    """Path of the multi-hull OBJ of ``part`` (labels.Part), computed once and cached.

    The file name carries a hash of the mesh bytes, the labels and the parameters, so an
    edited part or other parameters give a new file; the file is written atomically, so
    concurrent workers at worst compute it twice.
    """
    if method not in METHODS:
        raise UserError(f"decomposition method {method!r}: unknown; use one of {', '.join(METHODS)}")
    params = {"method": method, "sectors": int(sectors), "coacd_threshold": float(coacd_threshold),
              "max_excess": float(max_excess), "version": VERSION, "libraries": library_versions()}
    key = part_hash(part, params)
    from funcbin.paths import cache_dir as resolve_cache

    cache_dir = resolve_cache(cache_dir)
    path = cache_dir / f"{part.name}.{key[:16]}.obj"
    if path.is_file():
        return path
    hulls = decompose(part, method, sectors=sectors, coacd_threshold=coacd_threshold,
                      max_excess=max_excess)
    cover = hole_coverage(part, hulls)
    log.info("%s: %d hulls, hole coverage %s", part.name, len(hulls),
             ", ".join(f"{k} {v:.3f}" for k, v in cover.items()) or "no holes")
    write_text(path, obj_text(hulls, header=f"funcbin collision hulls of {part.name}; {json.dumps(params, sort_keys=True)}"))
    return path


def part_hash(part, params: dict) -> str:
    """sha256 hex of the part's mesh, labels, hole metadata and ``params``."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(part.mesh.vertices, dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(part.mesh.faces, dtype="<i8").tobytes())
    h.update(np.ascontiguousarray(part.vertex_region, dtype="<i4").tobytes())
    for r in part.regions:
        hole = r.hole
        h.update(json.dumps([r.id, r.name, r.function, r.region_class, r.parent]).encode())
        if hole is not None:
            h.update(np.asarray([*hole.centre, *hole.axis, hole.diameter_m, hole.depth_m], "<f8").tobytes())
    h.update(json.dumps(params, sort_keys=True).encode())
    return h.hexdigest()


def decompose(part, method: str = "auto", sectors: int = 16, coacd_threshold: float = 0.05,
              max_excess: float = 0.05) -> list:
    """List of convex ``trimesh.Trimesh`` hulls in the part frame."""
    if method in ("auto", "regions"):
        hulls = region_hulls(part, sectors)
        if method == "regions":
            return hulls
        excess = excess_volume(part, hulls)
        if excess <= max_excess:
            return hulls
        log.info("%s: region hulls add %.1f %% volume; using coacd", part.name, 100 * excess)
    return coacd_hulls(part, coacd_threshold)


def _basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    ref = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = ref - np.dot(ref, a) * a
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(a, e1)


def region_hulls(part, sectors: int = 16, open_holes: bool = True) -> list:
    """Convex hulls of the part's regions, rings split into ``sectors`` wedges.

    A wedge is cut from the ring's triangles with two planes through the hole axis
    (trimesh slice_faces_plane), so its hull is exact at the cut; the wedges' boundaries
    start at the part's +x direction projected onto the hole plane. A region around part
    of a ring (a plate's face that wraps its hole), whose one hull would fill the bore, is
    cut into wedges about that hole the same way.
    """
    import trimesh

    if sectors < 3:
        raise ValueError("sectors must be >= 3")
    verts = np.asarray(part.mesh.vertices, dtype=np.float64)
    faces = np.asarray(part.mesh.faces)
    face_region = np.asarray(part.vertex_region)[faces[:, 0]]
    hulls = []
    rings = [r.hole for r in part.regions if r.hole is not None and r.function == "action"]
    for region in part.regions:
        sel = faces[face_region == region.id]
        if len(sel) == 0:
            continue  # a hole's action region has no vertices
        if region.hole is not None:
            pieces = []
            for pts, on_cut in _sector_points(verts, sel, region.hole, sectors):
                pieces.append(_open_chord(pts, on_cut, region.hole, sectors) if open_holes else pts)
        else:
            pts = verts[np.unique(sel)]
            # a region that wraps part of a ring (a lug's face around its hole) is concave:
            # its one hull would fill the bore, so it is cut into wedges about that hole too
            hole = next((h for h in rings if _fills_bore(pts, h)), None)
            pieces = [pts] if hole is None else [p for p, _ in _sector_points(verts, sel, hole, sectors)]
        for pts in pieces:
            if len(pts) < 4 or np.linalg.matrix_rank(pts - pts.mean(0), tol=1e-7) < 3:
                continue
            hulls.append(trimesh.convex.convex_hull(pts))
    if not hulls:
        raise UserError(f"{part.name}: no convex pieces could be made from the mesh")
    return hulls


def _sector_points(verts: np.ndarray, sel: np.ndarray, hole, sectors: int) -> list:
    """The faces ``sel`` of ``verts`` cut into ``sectors`` wedges about ``hole``'s axis: per
    non-empty wedge ``(points (n, 3), on a cut plane (n,) bool)``."""
    from trimesh.intersections import slice_faces_plane

    c = np.asarray(hole.centre, dtype=np.float64)
    e1, e2 = _basis(hole.axis)
    out = []
    for i in range(sectors):
        t0, t1 = 2 * np.pi * i / sectors, 2 * np.pi * (i + 1) / sectors
        n0 = -np.sin(t0) * e1 + np.cos(t0) * e2  # keep angle >= t0
        n1 = np.sin(t1) * e1 - np.cos(t1) * e2  # keep angle <= t1
        v, f = verts, sel
        for n in (n0, n1):
            v, f = slice_faces_plane(v, f, n, c)[:2]
            if len(f) == 0:
                break
        if len(f):
            pts = v[np.unique(f)]
            out.append((pts, (np.abs((pts - c) @ n0) < 1e-7) | (np.abs((pts - c) @ n1) < 1e-7)))
    return out


def _fills_bore(points: np.ndarray, hole, n: int = 16) -> bool:
    """Whether the convex hull of ``points`` reaches into ``hole``'s bore (points at half its
    radius, over its depth)."""
    from scipy.spatial import ConvexHull

    if len(points) < 4 or np.linalg.matrix_rank(points - points.mean(0), tol=1e-7) < 3:
        return False
    a = np.asarray(hole.axis, np.float64) / np.linalg.norm(hole.axis)
    e1, e2 = _basis(a)
    t = 2 * np.pi * np.arange(n) / n
    ring = 0.5 * hole.diameter_m / 2 * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2)
    along = np.linspace(-0.25, 0.25, 3)[:, None, None] * hole.depth_m * a
    probe = (np.asarray(hole.centre, np.float64) + ring[None] + along).reshape(-1, 3)
    eq = ConvexHull(points).equations
    return bool(np.any(np.all(probe @ eq[:, :3].T + eq[:, 3] <= -1e-9, axis=1)))


def _open_chord(pts: np.ndarray, on_cut: np.ndarray, hole, sectors: int) -> np.ndarray:
    """Make a ring wedge's inner face the tangent to the hole at the wedge's middle.

    Points nearer the axis than ``r_out = r / cos(pi / sectors)`` are dropped, except
    those on the two cut planes, which move radially out to ``r_out``. The wedges'
    hulls then form a polygon circumscribed about the hole, so the bore stays open
    (coverage 0) while the ring loses a sliver of its inner wall near each cut
    (``r (1 / cos(pi / sectors) - 1)`` deep at most); the outer side stays exact.
    """
    c = np.asarray(hole.centre, dtype=np.float64)
    a = np.asarray(hole.axis, np.float64) / np.linalg.norm(hole.axis)
    r = hole.diameter_m / 2
    rel = pts - c
    along = rel @ a
    radial = rel - along[:, None] * a
    dist = np.linalg.norm(radial, axis=1)
    r_out = r / np.cos(np.pi / sectors)
    near = dist < r_out
    if not near.any():
        return pts
    if dist.max() <= r_out + 1e-4 or np.count_nonzero(~near | on_cut) < 4:
        return pts  # a ring too thin to keep a wall behind the chord: leave it be
    moved = pts[near & on_cut]
    scale = r_out / np.maximum(dist[near & on_cut], 1e-12)
    moved = c + along[near & on_cut, None] * a + radial[near & on_cut] * scale[:, None]
    return np.concatenate([pts[~near], moved])


def coacd_hulls(part, threshold: float = 0.05) -> list:
    """CoACD hulls (seed 0, deterministic for the same input)."""
    import coacd
    import trimesh

    coacd.set_log_level("error")
    m = coacd.Mesh(np.asarray(part.mesh.vertices, np.float64), np.asarray(part.mesh.faces, np.int32))
    out = coacd.run_coacd(m, threshold=threshold, seed=0)
    return [trimesh.convex.convex_hull(np.asarray(v)) for v, _ in out]


def obj_text(hulls, header: str = "") -> str:
    """Multi-hull OBJ: one ``o hull_i`` group per hull, vertices in micrometres precision."""
    lines = [f"# {header}"] if header else []
    base = 1
    for i, h in enumerate(hulls):
        lines.append(f"o hull_{i}")
        lines.extend(f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in np.asarray(h.vertices))
        lines.extend(f"f {a + base} {b + base} {c + base}" for a, b, c in np.asarray(h.faces))
        base += len(h.vertices)
    return "\n".join(lines) + "\n"


def read_obj_hulls(path: str | Path) -> list[np.ndarray]:
    """The hulls of a multi-hull OBJ as a list of (n_i, 3) vertex arrays.

    (trimesh.load merges the ``o`` groups, so they are split here.)
    """
    hulls: list[list[list[float]]] = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        if line.startswith("o "):
            hulls.append([])
        elif line.startswith("v "):
            if not hulls:
                hulls.append([])
            hulls[-1].append([float(t) for t in line.split()[1:4]])
    return [np.asarray(h, dtype=np.float64) for h in hulls if h]


def _inside_any(points: np.ndarray, hull_points: list[np.ndarray], tol: float = 1e-9) -> np.ndarray:
    from scipy.spatial import ConvexHull

    inside = np.zeros(len(points), dtype=bool)
    for pts in hull_points:
        eq = ConvexHull(pts).equations  # (m, 4): n . x + d <= 0 inside
        lo, hi = pts.min(0), pts.max(0)
        cand = np.flatnonzero(~inside & np.all((points >= lo - tol) & (points <= hi + tol), axis=1))
        if len(cand) == 0:
            continue
        s = points[cand] @ eq[:, :3].T + eq[:, 3]
        inside[cand[np.all(s <= tol, axis=1)]] = True
    return inside


def _hull_points(hulls) -> list[np.ndarray]:
    return [np.asarray(h.vertices if hasattr(h, "vertices") else h, dtype=np.float64) for h in hulls]


def hole_coverage(part, hulls, spacing_m: float = 0.0005, levels: int = 5) -> dict[str, float]:
    """Fraction of each hole's bore (cylinder of the hole's diameter and depth) inside hulls.

    Returns ``{hole region name: fraction}``; 0 means the hole is fully open.
    Sampled on a square grid of ``spacing_m`` over ``levels`` disks along the axis.
    """
    hp = _hull_points(hulls)
    out = {}
    for region in part.regions:
        if region.hole is None or region.function != "action":
            continue
        hole = region.hole
        r = hole.diameter_m / 2
        g = np.arange(-r + spacing_m / 2, r, spacing_m)
        uu, vv = np.meshgrid(g, g)
        keep = uu**2 + vv**2 <= r * r
        uu, vv = uu[keep], vv[keep]
        e1, e2 = _basis(hole.axis)
        a = np.asarray(hole.axis, np.float64) / np.linalg.norm(hole.axis)
        ts = (np.arange(levels) + 0.5) / levels * hole.depth_m - hole.depth_m / 2
        pts = np.concatenate([np.asarray(hole.centre) + uu[:, None] * e1 + vv[:, None] * e2 + t * a
                              for t in ts])
        out[region.name] = float(_inside_any(pts, hp).mean())
    return out


def excess_volume(part, hulls, spacing_m: float = 0.0015) -> float:
    """Volume inside the hulls but outside the part mesh, as a fraction of the part volume."""
    mesh = part.mesh
    lo, hi = mesh.bounds
    axes = [np.arange(lo[i] + spacing_m / 2, hi[i], spacing_m) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    in_hull = _inside_any(grid, _hull_points(hulls))
    if not in_hull.any():
        return 0.0
    in_mesh = np.zeros(len(grid), dtype=bool)
    in_mesh[in_hull] = mesh.contains(grid[in_hull])
    extra = np.count_nonzero(in_hull & ~in_mesh) * spacing_m**3
    return float(extra / max(abs(mesh.volume), 1e-12))
