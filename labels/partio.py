"""Reading and writing annotated parts: palette-coloured meshes and label sidecars.

A part on disk is a mesh (PLY, OBJ, GLB, ... anything trimesh reads) whose vertex
colours follow the palette of ``labels.taxonomy``, optionally with a sidecar
``<stem>.labels.json`` beside it (CONTRACTS.md). The sidecar wins when present;
otherwise labels come from the colours, regions are the connected components of
same-function faces and holes are fitted from the action-assist rings.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from funcbin.errors import UserError
from funcbin.labels import taxonomy
from funcbin.labels.part import Hole, Part, Region

log = logging.getLogger(__name__)

SIDECAR_FORMAT = "funcbin-part/1"
SIDECAR_SUFFIX = ".labels.json"
MESH_SUFFIXES = (".ply", ".obj", ".glb", ".gltf", ".stl", ".off")
DEFAULT_TOLERANCE = 40  # max per-channel distance (0..255) from a palette colour

def sidecar_path(mesh_path: str | Path) -> Path:
    """``dir/rod_A.ply`` -> ``dir/rod_A.labels.json``."""
    p = Path(mesh_path)
    return p.with_name(p.stem + SIDECAR_SUFFIX)


def palette_colors(vertex_function: np.ndarray) -> np.ndarray:
    """(V,) function ids -> (V, 4) uint8 RGBA palette colours (unlabelled: black)."""
    lut = np.zeros((max(taxonomy.BY_ID) + 1, 4), dtype=np.uint8)
    lut[:, 3] = 255
    for f in taxonomy.FUNCTIONS:
        lut[f.id, :3] = f.color
    return lut[np.asarray(vertex_function, dtype=np.int64)]


def classify_colors(rgb: np.ndarray, tolerance: int = DEFAULT_TOLERANCE) -> tuple[np.ndarray, dict]:
    """(V, 3) uint8 colours -> (V,) function ids (0 where no palette colour is near) and
    ``{(r, g, b): count}`` of the colours that matched nothing, most frequent first."""
    rgb = np.asarray(rgb, dtype=np.int64)[:, :3]
    pal = np.array([f.color for f in taxonomy.FUNCTIONS], dtype=np.int64)
    dist = np.abs(rgb[:, None, :] - pal[None, :, :]).max(axis=2)
    best = dist.argmin(axis=1)
    ids = np.array([f.id for f in taxonomy.FUNCTIONS], dtype=np.uint8)[best]
    bad = dist[np.arange(len(rgb)), best] > tolerance
    ids[bad] = taxonomy.UNLABELLED
    unknown: dict = {}
    if bad.any():
        cols, counts = np.unique(rgb[bad], axis=0, return_counts=True)
        for i in np.lexsort((cols[:, 2], cols[:, 1], cols[:, 0], -counts)):
            unknown[tuple(int(c) for c in cols[i])] = int(counts[i])
    return ids, unknown


def format_unknown(unknown: dict, limit: int = 6) -> str:
    items = [f"({r}, {g}, {b}) x{n}" for (r, g, b), n in list(unknown.items())[:limit]]
    more = f" and {len(unknown) - limit} more" if len(unknown) > limit else ""
    return ", ".join(items) + more


def palette_text() -> str:
    return ", ".join(f"{f.name} {f.color}" for f in taxonomy.FUNCTIONS)


# ---------------------------------------------------------------------------- reading


def read_mesh(path: str | Path):
    """A ``trimesh.Trimesh`` exactly as stored (no vertex merging or reordering)."""
    import trimesh

    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: file not found; give the path of a mesh (.ply, .obj, .glb)")
    if path.is_dir():
        raise UserError(f"{path}: is a folder; give the path of a mesh file (.ply, .obj, .glb)")
    try:
        loaded = trimesh.load(str(path), process=False, maintain_order=True)
    except Exception as e:  # trimesh raises many types for unreadable files
        raise UserError(f"{path}: not a mesh trimesh can read ({type(e).__name__}: {str(e)[:80]}); export it as PLY, OBJ or GLB") from None
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        if not geoms:
            raise UserError(f"{path}: the file holds no triangle mesh; export the part as a mesh")
        loaded = geoms[0] if len(geoms) == 1 else trimesh.util.concatenate(geoms)
    if not isinstance(loaded, trimesh.Trimesh):
        raise UserError(f"{path}: holds a {type(loaded).__name__}, not a triangle mesh; export the part as a mesh")
    if len(loaded.vertices) == 0 or len(loaded.faces) == 0:
        raise UserError(f"{path}: the mesh is empty (no faces); export the part's geometry")
    return loaded


def mesh_vertex_rgb(mesh) -> np.ndarray | None:
    """(V, 3) uint8 vertex colours, or None when the mesh has none."""
    visual = mesh.visual
    kind = getattr(visual, "kind", None)
    if kind == "vertex":
        return np.asarray(visual.vertex_colors)[:, :3].astype(np.uint8)
    if kind == "texture":
        try:
            return np.asarray(visual.to_color().vertex_colors)[:, :3].astype(np.uint8)
        except Exception:  # texture without image / uv
            return None
    return None


def load_part(
    path: str | Path,
    family: str | None = None,
    tolerance: int = DEFAULT_TOLERANCE,
    validate: bool = True,
) -> Part:
    """Read an annotated part: mesh + sidecar, or a palette-painted mesh.

    ``family`` is used when the file does not say (sidecar wins); otherwise a part
    with action-assist regions is a ``connecting_rod`` and one without is a ``bolt``.
    ``tolerance``: max per-channel colour distance from a palette colour. With
    ``validate`` the sanity rules of :func:`labels.consistency.sanity_findings` that
    make a part unusable (unlabelled vertices, millimetre scale, ...) raise UserError.
    """
    path = Path(path)
    if not 0 <= int(tolerance) <= 255:
        raise UserError(f"--tolerance {tolerance}: must be 0..255 (per-channel colour distance)")
    if family is not None and taxonomy.find_family(family, near=path) is None:
        raise UserError(f"--family {family}: unknown family; known: {', '.join(taxonomy.FAMILIES)}, or write "
                        f"{family}.family.yaml beside {path.name} (docs/labels.md)")
    mesh = read_mesh(path)
    side = sidecar_path(path)
    if side.is_file():
        part = _from_sidecar(mesh, path, side)
        if family is not None and family != part.family:
            raise UserError(f"{side}: says family {part.family!r} but {family!r} was asked for; drop --family or fix the sidecar")
    else:
        part = _from_colors(mesh, path, family, tolerance)
    if validate:
        from funcbin.labels.consistency import sanity_findings

        errors = [f for f in sanity_findings(part) if f.level == "error"]
        if errors:
            raise UserError(f"{path}: {errors[0].message}")
    return part


def _from_sidecar(mesh, path: Path, side: Path) -> Part:
    import json

    try:
        d = json.loads(side.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"{side}: not a readable labels sidecar ({e}); delete it to read labels from the colours") from None
    if not isinstance(d, dict) or d.get("format") != SIDECAR_FORMAT:
        raise UserError(f"{side}: format is not {SIDECAR_FORMAT!r}; write it with labels.save_part or delete it")
    for key in ("name", "family", "vertex_function", "vertex_region", "regions"):
        if key not in d:
            raise UserError(f"{side}: missing key {key!r}; write it with labels.save_part")
    if taxonomy.find_family(str(d["family"]), near=path) is None:
        raise UserError(f"{side}: family {d['family']!r} unknown; known: {', '.join(taxonomy.FAMILIES)}, or write "
                        f"{d['family']}.family.yaml beside {path.name} (docs/labels.md)")
    nv = len(mesh.vertices)
    for key in ("vertex_function", "vertex_region"):
        if not isinstance(d[key], list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in d[key]):
            raise UserError(f"{side}: {key} must be a list of integers, one per mesh vertex")
        if len(d[key]) != nv:
            raise UserError(
                f"{side}: {key} has {len(d[key])} entries but {path.name} has {nv} vertices; "
                "the sidecar belongs to another mesh: regenerate it or delete it to read labels from the colours"
            )
    try:
        regions = [Region.from_dict(r) for r in d["regions"]]
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise UserError(f"{side}: bad region entry ({e}); write it with labels.save_part") from None
    for i, r in enumerate(regions):
        if r.id != i:
            raise UserError(f"{side}: regions[{i}] has id {r.id}; ids must be 0..R-1 in order")
        if r.function not in taxonomy.BY_NAME:
            raise UserError(f"{side}: region {r.name!r} has unknown function {r.function!r}; known: {', '.join(taxonomy.BY_NAME)}")
    if not isinstance(d.get("meta") or {}, dict):
        raise UserError(f"{side}: meta must be a mapping of plain values")
    vf = np.asarray(d["vertex_function"], dtype=np.int64)
    vr = np.asarray(d["vertex_region"], dtype=np.int64)
    if vf.size and (vf.min() < 0 or vf.max() > max(taxonomy.BY_ID)):
        raise UserError(f"{side}: vertex_function values must be 0..{max(taxonomy.BY_ID)}")
    if vr.size and (vr.min() < -1 or vr.max() >= len(regions)):
        raise UserError(f"{side}: vertex_region values must be region ids 0..{len(regions) - 1}")
    _check_paint(mesh, vf, path, side, d.get("meta") or {})
    return Part(
        name=str(d["name"]),
        family=d["family"],
        mesh=mesh,
        vertex_function=vf,
        vertex_region=vr,
        regions=regions,
        meta=dict(d.get("meta") or {}),
    )


def _check_paint(mesh, vf: np.ndarray, path: Path, side: Path, meta: dict) -> None:
    """A mesh painted in the palette must agree with its sidecar: a repaint after the sidecar
    was written would otherwise be overridden by it without a word."""
    rgb = mesh_vertex_rgb(mesh)
    if rgb is None:
        return  # no paint (any mesh + a sidecar): the sidecar alone labels it
    painted, _ = classify_colors(rgb)
    known = painted != taxonomy.UNLABELLED
    if known.mean() < 0.9:
        return  # not a palette paint (a CAD export's own colours)
    # vertices the sidecar leaves unlabelled are the sanity rules' to report
    differ = int((known & (vf != taxonomy.UNLABELLED) & (painted != vf)).sum())
    if differ:
        keys = ", ".join(sorted(meta)) or "none"
        raise UserError(f"{side}: {differ} vertices of {path.name} are painted another function than this sidecar "
                        f"says (repainted after it was written?): `funcbin parts relabel {path}` takes the new paint "
                        f"and keeps the sidecar's name, family and meta ({keys}); or delete the sidecar")


def relabel(path: str | Path, tolerance: int = DEFAULT_TOLERANCE) -> Path:
    """Labels from the mesh's paint, the sidecar's name, family and meta kept: the sidecar
    rewritten (atomically). Returns the sidecar path."""
    import json

    from funcbin.io import dumps_json, write_text

    path = Path(path)
    side = sidecar_path(path)
    try:
        old = json.loads(side.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"{side}: no readable sidecar to keep the meta of ({e}); `funcbin parts check` reads "
                        "the paint alone") from None
    old = old if isinstance(old, dict) else {}
    fam = old.get("family") if isinstance(old.get("family"), str) and taxonomy.find_family(old["family"], near=path) else None
    new = _from_colors(read_mesh(path), path, fam, tolerance)
    new = build_part(str(old.get("name") or new.name), new.mesh, new.vertex_function, fam or new.family,
                     meta=dict(old.get("meta") or {}))
    from funcbin.labels.consistency import sanity_findings

    errors = [f for f in sanity_findings(new) if f.level == "error"]
    if errors:  # the old sidecar stays as it was
        raise UserError(f"{path}: {errors[0].message}")
    write_text(side, dumps_json(part_to_sidecar(new)))
    return side


def _from_colors(mesh, path: Path, family: str | None, tolerance: int) -> Part:
    rgb = mesh_vertex_rgb(mesh)
    if rgb is None:
        raise UserError(
            f"{path}: the mesh has no vertex colours and no sidecar {sidecar_path(path).name}; "
            f"paint its functions as vertex colours ({palette_text()}) and export with colours"
        )
    vf, unknown = classify_colors(rgb, tolerance)
    if unknown:
        raise UserError(
            f"{path}: {int(sum(unknown.values()))} vertices have colours outside the palette: "
            f"{format_unknown(unknown)}; repaint them with {palette_text()}"
        )
    return build_part(path.stem, mesh, vf, family)


def build_part(name: str, mesh, vertex_function: np.ndarray, family: str | None = None, meta: dict | None = None) -> Part:
    """A Part from a mesh and per-vertex function ids: regions = connected components of
    same-function faces, holes fitted from each action-assist ring.

    Surface regions are ordered by (function id, region class: big_end, small_end,
    none; first face); hole regions follow, in the order of their rings. A rod's ring
    around the biggest hole is ``big_end``, the others ``small_end``.
    """
    from funcbin.labels.geometry import face_components, fit_ring_holes
    from funcbin.labels.part import _face_majority

    vf = np.asarray(vertex_function, dtype=np.uint8)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    ff = _face_majority(vf, faces)
    fam = family or ("connecting_rod" if (ff == taxonomy.function_id("action_assist")).any() else "bolt")
    comp = face_components(vertices, faces, ff)
    ncomp = int(comp.max()) + 1 if len(comp) else 0
    first_face = np.full(ncomp, len(faces))
    np.minimum.at(first_face, comp, np.arange(len(faces)))
    comp_function = ff[first_face]

    assist_id = taxonomy.function_id("action_assist")
    holes_of: dict[int, list[dict]] = {}
    for c in range(ncomp):
        if comp_function[c] == assist_id:
            holes_of[c] = fit_ring_holes(vertices, faces, comp == c)
    classes: dict[int, str | None] = {c: None for c in range(ncomp)}
    fam_def = taxonomy.FAMILIES[fam]
    ranked = fam_def.classes_of("action_assist")
    if ranked:  # rings take the family's classes by hole diameter, largest first (a rod: big_end, small_end)
        rings = sorted(holes_of, key=lambda c: (-(holes_of[c][0]["diameter_m"] if holes_of[c] else 0.0), first_face[c]))
        for k, c in enumerate(rings):
            classes[c] = ranked[min(k, len(ranked) - 1)]

    order = sorted(range(ncomp), key=lambda c: (int(comp_function[c]), fam_def.class_rank(classes[c]), int(first_face[c])))
    regions: list[Region] = []
    new_id = {}
    for c in order:
        fn = taxonomy.BY_ID[int(comp_function[c])].name
        new_id[c] = len(regions)
        hole = Hole(**holes_of[c][0]) if holes_of.get(c) else None
        regions.append(Region(len(regions), fam_def.region_name(fn, classes[c]), fn, classes[c], hole, None))
    for c in order:
        for hd in holes_of.get(c, []):
            ring = regions[new_id[c]]
            regions.append(
                Region(len(regions), fam_def.region_name("hole", ring.region_class), "action", ring.region_class, Hole(**hd), ring.id)
            )
    _dedupe_names(regions)

    # each vertex takes the region of the first face using it that has the vertex's own
    # function, else of the first face using it; a vertex in no face keeps -1
    vr = np.full(len(vertices), -1, dtype=np.int64)
    fr = np.array([new_id[c] for c in range(ncomp)], dtype=np.int64)[comp] if ncomp else comp
    corner_v = faces.reshape(-1)
    corner_r = np.repeat(fr, 3)
    agree = np.repeat(ff, 3) == vf[corner_v]
    for mask in (agree, ~agree):
        u, first = np.unique(corner_v[mask], return_index=True)
        todo = vr[u] == -1
        vr[u[todo]] = corner_r[mask][first[todo]]
    return Part(name=name, family=fam, mesh=mesh, vertex_function=vf, vertex_region=vr, regions=regions, meta=dict(meta or {}))


def _dedupe_names(regions: list[Region]) -> None:
    from collections import Counter

    counts = Counter(r.name for r in regions)
    seen: Counter = Counter()
    for r in regions:
        if counts[r.name] > 1:
            base = r.name
            r.name = f"{base}_{seen[base]}"
            seen[base] += 1


# ---------------------------------------------------------------------------- writing


def part_to_sidecar(part: Part) -> dict:
    """The sidecar JSON object of ``part`` (plain values)."""
    return {
        "format": SIDECAR_FORMAT,
        "name": part.name,
        "family": part.family,
        "vertex_function": [int(v) for v in part.vertex_function],
        "vertex_region": [int(v) for v in part.vertex_region],
        "regions": [r.to_dict() for r in part.regions],
        "meta": part.meta,
    }


def mesh_bytes(part: Part) -> bytes:
    """Binary PLY of the part's mesh with palette vertex colours (same part, same bytes)."""
    import trimesh

    m = trimesh.Trimesh(
        vertices=np.asarray(part.mesh.vertices), faces=np.asarray(part.mesh.faces), process=False
    )
    m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=palette_colors(part.vertex_function))
    return trimesh.exchange.ply.export_ply(m, encoding="binary", include_attributes=False)


def save_part(part: Part, path: str | Path, sidecar: bool = True) -> Path:
    """Write ``part`` as a palette-coloured PLY at ``path`` and (``sidecar``) its
    ``.labels.json`` beside it, each atomically. Returns the mesh path."""
    from funcbin.io import dumps_json, write_bytes, write_text

    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise UserError(f"{path}: parts are written as .ply; give a path ending in .ply")
    data = mesh_bytes(part)
    text = dumps_json(part_to_sidecar(part)) if sidecar else None
    write_bytes(path, data)
    if text is not None:
        write_text(sidecar_path(path), text)
    return path
