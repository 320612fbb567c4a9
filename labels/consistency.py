"""Sanity and functional consistency of annotated parts (paper 4.1.2), rules as data.

*Semantic* consistency: which function categories a family's part has and how many
(a rod: one bar or more, exactly one big-end and one small-end ring, each with its
hole). *Containment*: a hole's ``action`` region lies inside the ``action_assist``
ring that is its parent. *Geometric* consistency: the directions of grasping and
action regions agree within an angle (a rod lies flat: bar normal = hole axis), and
some regions touch (a rod's bar meets its rings).

``check_part(part)`` returns :class:`Finding` s; ``level`` is ``"error"`` or
``"warning"``. A part with no errors is fit for the dataset and trial stages.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from funcbin.labels import taxonomy


@dataclass(frozen=True)
class Finding:
    level: str  # "error" | "warning"
    rule: str  # short rule id, e.g. "count", "scale", "hole_open"
    message: str

    def __str__(self) -> str:
        return f"{self.level}: {self.message} [{self.rule}]"


@dataclass(frozen=True)
class FamilyRules:
    """Functional consistency of one part family.

    ``counts``: category name (taxonomy.category_name) -> (min, max) regions, max None
    = unbounded; a category of the family not named must not occur more than 0 times
    unless listed. ``hole_categories``: categories that must be holes (vertex-less
    action regions with a parent ring). ``adjacent``: pairs of functions whose
    regions must touch (at least one region of each pair). ``directions_agree``:
    (function a, function b, max angle deg): every region of a vs every region of b.
    """

    family: str
    counts: dict[str, tuple[int, int | None]]
    hole_categories: tuple[str, ...] = ()
    adjacent: tuple[tuple[str, str], ...] = ()
    directions_agree: tuple[tuple[str, str, float], ...] = ()
    required_meta: tuple[str, ...] = ()
    notes: dict = field(default_factory=dict)


def rules_of(fam) -> FamilyRules:
    """The consistency rules a family file states (labels/family.py)."""
    return FamilyRules(family=fam.name, counts=dict(fam.counts), hole_categories=fam.holes, adjacent=fam.adjacent,
                       directions_agree=fam.directions_agree, required_meta=fam.required_meta)


MAX_EXTENT_M = 1.0  # bigger than this: not metres (a bin-picking part is under a metre)
INCH_MAX_EXTENT = 40.0  # up to this (in file units): inches as likely as millimetres
MIN_EXTENT_M = 0.003  # smaller than this: probably not metres either


# ------------------------------------------------------------------------- sanity


def _flipped_faces(welded) -> int:
    """How many faces are wound against the rest of their connected piece (0: consistent)."""
    if welded.is_winding_consistent:
        return 0
    import trimesh

    fixed = welded.copy()
    trimesh.repair.fix_winding(fixed)
    changed = int((np.asarray(fixed.faces) != np.asarray(welded.faces)).any(axis=1).sum())
    return max(1, min(changed, len(welded.faces) - changed))


def sanity_findings(part) -> list[Finding]:
    """Family-independent rules: non-empty, every vertex labelled and in a region whose
    function it has, a size that looks like metres, watertight (warning)."""
    out: list[Finding] = []
    v = np.asarray(part.mesh.vertices, dtype=np.float64)
    f = np.asarray(part.mesh.faces, dtype=np.int64)
    if len(v) == 0 or len(f) == 0:
        return [Finding("error", "empty", "the mesh has no faces; export the part's geometry")]
    if not np.all(np.isfinite(v)):
        out.append(Finding("error", "finite", "some vertex coordinates are NaN or infinite; repair the mesh"))
        return out
    extent = float(np.ptp(v, axis=0).max())
    if extent > INCH_MAX_EXTENT:
        out.append(
            Finding(
                "error",
                "scale",
                f"largest extent is {extent:.4g} m, which looks like millimetres: scale by 0.001 "
                "(Blender: export with Scale 0.001, or set the scene unit scale)",
            )
        )
    elif extent > MAX_EXTENT_M:
        # CAD exports in inches land here: a 150 mm part is 5.9 units long
        out.append(
            Finding(
                "error",
                "scale",
                f"largest extent is {extent:.4g} m, which looks like inches or millimetres: if the file is "
                f"in inches (the part {extent * 25.4:.0f} mm long) scale by 0.0254, if in millimetres (the part "
                f"{extent:.3g} mm long) scale by 0.001",
            )
        )
    elif extent < MIN_EXTENT_M:
        out.append(Finding("warning", "scale", f"largest extent is only {extent * 1000:.3g} mm; parts are in metres"))
    vf = part.vertex_function
    vr = part.vertex_region
    if len(vf) != len(v) or len(vr) != len(v):
        out.append(Finding("error", "labels", f"{len(vf)} labels for {len(v)} vertices; relabel the mesh"))
        return out
    unl = int((vf == taxonomy.UNLABELLED).sum())
    if unl:
        out.append(Finding("error", "unlabelled", f"{unl} of {len(v)} vertices have no function; paint them ({_palette()})"))
    used = np.zeros(len(v), dtype=bool)
    used[f.reshape(-1)] = True
    loose = int((~used).sum())
    if loose:
        out.append(Finding("error", "loose", f"{loose} vertices belong to no face; delete loose geometry (Blender: Mesh > Clean Up > Delete Loose)"))
    bad_region = (vr < 0) | (vr >= len(part.regions))
    if bad_region[used].any():
        out.append(Finding("error", "region", f"{int(bad_region[used].sum())} vertices have no region id"))
    else:
        region_fn = np.array([taxonomy.function_id(r.function) if r.function in taxonomy.BY_NAME else 0 for r in part.regions] or [0])
        wrong = used & ~bad_region & (region_fn[np.clip(vr, 0, None)] != vf)
        if wrong.any():
            out.append(Finding("warning", "region", f"{int(wrong.sum())} vertices have a function other than their region's"))
    fv = vf[f]
    mixed = int((~((fv[:, 0] == fv[:, 1]) & (fv[:, 1] == fv[:, 2]))).sum())
    if mixed:
        out.append(Finding("warning", "mixed_faces", f"{mixed} faces have vertices of different functions (labelled by majority); split vertices at label boundaries"))
    import trimesh

    welded = trimesh.Trimesh(v, f, process=True)
    flipped = _flipped_faces(welded)
    if flipped:
        out.append(Finding("error", "winding", f"{flipped} of {len(welded.faces)} faces are wound against their "
                           "neighbours (flipped normals): recalculate the normals outside (Blender: Mesh > "
                           "Normals > Recalculate Outside) and export again"))
    elif welded.is_watertight and welded.volume < 0:
        out.append(Finding("error", "winding", "every face points into the part (inside-out normals): flip "
                           "the normals (Blender: Mesh > Normals > Flip) and export again"))
    if not welded.is_watertight:
        out.append(Finding("warning", "watertight", "the mesh is not watertight (after merging coincident vertices); physics treats it via convex hulls, check holes and flipped faces"))
        centre = welded.centroid
    else:
        centre = welded.center_mass
    off = float(np.linalg.norm(centre))
    if extent <= MAX_EXTENT_M and off > 0.25 * extent:
        out.append(Finding("warning", "origin", f"the origin is {off * 1000:.0f} mm from the part's centre; datagen places parts by their origin (Blender: Object > Set Origin > Origin to Center of Mass, then move the object to 0,0,0 before export)"))
    return out


def _palette() -> str:
    return ", ".join(f"{f.name} RGB {f.color}" for f in taxonomy.FUNCTIONS)


# -------------------------------------------------------------------- consistency


def region_direction(part, region) -> np.ndarray | None:
    """A region's direction (3,), unit: a hole's axis; else the normal of the region's
    dominant plane when most of its area is flat; else the axis its normals turn
    around (a cylinder's axis). None for a region without faces."""
    from funcbin.labels.geometry import canonical_axis, face_normals_areas

    if region.hole is not None:
        return canonical_axis(region.hole.axis)
    faces = np.asarray(part.mesh.faces)[part.face_region == region.id]
    if len(faces) == 0:
        return None
    n, a = face_normals_areas(part.mesh.vertices, faces)
    if a.sum() <= 0:
        return None
    from funcbin.labels.geometry import dominant_plane_normal

    d = dominant_plane_normal(n, a)
    if a[np.abs(n @ d) > 0.996].sum() >= 0.4 * a.sum():
        return d
    m = (n * a[:, None]).T @ n
    w, vecs = np.linalg.eigh(m)
    return canonical_axis(vecs[:, 0])


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = abs(float(np.clip(a @ b, -1.0, 1.0)))  # directions, not orientations
    return math.degrees(math.acos(c))


def consistency_findings(part) -> list[Finding]:
    """The family's rules (its family file) applied to ``part``."""
    out: list[Finding] = []
    if part.family not in taxonomy.FAMILIES:
        return [Finding("error", "family", f"unknown family {part.family!r}; known: {', '.join(taxonomy.FAMILIES)}")]
    fam = taxonomy.FAMILIES[part.family]
    rules = rules_of(fam)
    counts_v = part.region_vertex_counts()
    for r in part.regions:
        if r.function not in fam.functions:
            out.append(Finding("error", "function", f"region {r.name!r} is {r.function}, which a {part.family} does not have (it has {', '.join(fam.functions)})"))
        classes = fam.classes_of(r.function)
        if classes and r.region_class not in classes:
            out.append(Finding("error", "class", f"region {r.name!r} ({r.function}) needs a region class {' or '.join(classes)}, has {r.region_class!r}"))
        if counts_v[r.id] == 0 and r.hole is None:
            out.append(Finding("error", "empty_region", f"region {r.name!r} has no vertices and is not a hole"))
    cats: dict[str, list] = {}
    for r in part.regions:
        cats.setdefault(taxonomy.category_name(r.function, r.region_class if fam.classes_of(r.function) else None), []).append(r)
    for cat, (lo, hi) in rules.counts.items():
        n = len(cats.get(cat, []))
        if n < lo or (hi is not None and n > hi):
            want = f"exactly {lo}" if hi == lo else (f"at least {lo}" if hi is None else f"{lo}..{hi}")
            out.append(Finding("error", "count", f"a {part.family} needs {want} {cat} region(s), found {n}{_names(cats.get(cat, []))}"))
    for cat in sorted(set(cats) - set(rules.counts)):
        out.append(Finding("error", "count", f"a {part.family} has no {cat} regions, found {len(cats[cat])}{_names(cats[cat])}"))
    for cat in rules.hole_categories:
        for r in cats.get(cat, []):
            out.extend(_hole_findings(part, r))
    if rules.hole_categories:
        ringed = {r.parent for r in part.regions if r.parent is not None}
        for r in part.regions:
            if r.function == "action_assist" and r.id not in ringed:
                out.append(Finding("error", "ring", f"action_assist region {r.name!r} has no hole through it; paint action_assist only the ring around a through-hole, with a flat face around the hole"))
            if r.function == "action" and counts_v[r.id] > 0:
                out.append(Finding("error", "hole", f"action region {r.name!r} has vertices, but a {part.family}'s action is the hole itself (empty space); paint the hole's wall and its ring action_assist"))
    out.extend(_adjacency_findings(part, rules))
    for fa, fb, max_deg in rules.directions_agree:
        for ra in (r for r in part.regions if r.function == fa):
            da = region_direction(part, ra)
            for rb in (r for r in part.regions if r.function == fb):
                db = region_direction(part, rb)
                if da is None or db is None:
                    continue
                ang = _angle_deg(da, db)
                if ang > max_deg:
                    out.append(Finding("error", "directions", f"{ra.name!r} ({fa}) and {rb.name!r} ({fb}) point {ang:.0f} deg apart (at most {max_deg:.0f})"))
    missing = [k for k in rules.required_meta if k not in part.meta]
    if missing:
        out.append(Finding("warning", "meta", f"meta has no {', '.join(missing)} (the assembly trials need them); add them to the sidecar's \"meta\""))
    return out


def _names(regions) -> str:
    return f" ({', '.join(repr(r.name) for r in regions)})" if regions else ""


def _hole_findings(part, r) -> list[Finding]:
    """A hole: no vertices, a Hole, a parent action_assist ring of the same class that
    surrounds the hole's axis at about its radius, and nothing of the part on the axis."""
    out: list[Finding] = []
    if part.region_vertex_counts()[r.id] != 0:
        out.append(Finding("error", "hole", f"hole region {r.name!r} has vertices; a hole is empty space (paint its ring action_assist)"))
    if r.hole is None:
        return out + [Finding("error", "hole", f"hole region {r.name!r} has no hole metadata (centre, axis, diameter)")]
    if r.parent is None or not (0 <= r.parent < len(part.regions)):
        return out + [Finding("error", "containment", f"hole {r.name!r} has no parent ring")]
    ring = part.regions[r.parent]
    if ring.function != "action_assist":
        out.append(Finding("error", "containment", f"hole {r.name!r} lies in {ring.name!r}, which is {ring.function}, not action_assist"))
        return out
    if ring.region_class != r.region_class:
        out.append(Finding("error", "containment", f"hole {r.name!r} ({r.region_class}) lies in ring {ring.name!r} of class {ring.region_class}"))
    v = np.asarray(part.mesh.vertices, dtype=np.float64)[part.vertex_region == ring.id]
    if len(v) == 0:
        return out + [Finding("error", "containment", f"ring {ring.name!r} of hole {r.name!r} has no vertices")]
    h = r.hole
    d = v - h.centre
    along = d @ h.axis
    radial = d - along[:, None] * h.axis
    rad = np.linalg.norm(radial, axis=1)
    radius = h.diameter_m / 2
    if float(rad.min()) < radius - max(0.001, 0.05 * radius):
        out.append(Finding("error", "containment", f"ring {ring.name!r} reaches {rad.min() * 1000:.1f} mm from the axis of hole {r.name!r}, inside its {radius * 1000:.1f} mm radius"))
    # the ring must go round the hole: no angular gap over 60 deg among its near vertices
    e1 = np.cross(h.axis, [1.0, 0, 0] if abs(h.axis[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(h.axis, e1)
    near = rad < radius + max(0.003, 0.5 * radius)
    ang = np.sort(np.arctan2(radial[near] @ e2, radial[near] @ e1))
    gap = float(np.max(np.diff(np.concatenate([ang, ang[:1] + 2 * math.pi])))) if len(ang) else 2 * math.pi
    if gap > math.radians(60):
        out.append(Finding("error", "containment", f"ring {ring.name!r} does not go round hole {r.name!r} (a {math.degrees(gap):.0f} deg gap)"))
    if not (along.min() - 1e-4 <= 0 <= along.max() + 1e-4):
        out.append(Finding("error", "containment", f"the centre of hole {r.name!r} is outside the thickness of ring {ring.name!r}"))
    if _ray_hits(part, h.centre - h.axis * (h.depth_m + 1.0), h.axis):
        out.append(Finding("error", "hole_open", f"a ray along the axis of hole {r.name!r} through its centre hits the part; the hole is not open"))
    return out


def _ray_hits(part, origin: np.ndarray, direction: np.ndarray) -> bool:
    import trimesh

    m = trimesh.Trimesh(part.mesh.vertices, part.mesh.faces, process=False)
    return bool(m.ray.intersects_any(origin[None, :], direction[None, :])[0])


def _adjacency_findings(part, rules: FamilyRules) -> list[Finding]:
    from funcbin.labels.geometry import weld

    if not rules.adjacent:
        return []
    w = weld(part.mesh.vertices)
    out = []
    # a region's points are the (welded) corners of its faces, so a mesh painted per
    # vertex, whose boundary vertices are shared, and one with split vertices agree
    faces = np.asarray(part.mesh.faces)
    ff, fr = part.face_function, part.face_region
    for fa, fb in rules.adjacent:
        ia = taxonomy.function_id(fa)
        if not (ff == ia).any():
            continue  # the count rules already say what is missing
        wa = np.unique(w[faces[ff == ia]])
        for r in part.regions:
            mine = faces[fr == r.id]
            if r.function != fb or not len(mine):
                continue
            if len(np.intersect1d(wa, w[mine])) == 0:
                out.append(Finding("error", "adjacent", f"{fb} region {r.name!r} touches no {fa} region; they must meet"))
    return out


def check_part(part) -> list[Finding]:
    """Sanity then the family's consistency rules; errors first, then warnings."""
    out = sanity_findings(part)
    if not any(f.rule in ("empty", "finite", "labels") for f in out):
        out += consistency_findings(part)
    return [f for f in out if f.level == "error"] + [f for f in out if f.level != "error"]
