"""The built-in parts, made procedurally: connecting rods A-D and a bolt (paper 4.1, 5.1).

Part frame: origin at the centre of mass, length along x (a rod's big end at -x, the
bolt's head at -x), a rod's thickness along z. Vertices are stored as float32 (what a
PLY holds), so the part in memory is the part on disk.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from funcbin.labels import taxonomy
from funcbin.labels.part import Hole, Part, Region

log = logging.getLogger(__name__)

CLEARANCE_M = 0.005  # paper 5.1: hole 4 cm -> shaft 3.5 cm, 6 cm -> 5.5 cm


@dataclass(frozen=True)
class RodSpec:
    """A connecting rod, metres. Big end (ring around the big hole) at -x."""

    name: str
    length_m: float  # overall, outer edge of the big ring to outer edge of the small ring
    big_hole_m: float
    big_outer_m: float  # big ring outer diameter = the rod's width
    small_hole_m: float
    small_outer_m: float
    bar_width_big_m: float  # bar width where it meets the big ring
    bar_width_small_m: float
    thickness_m: float
    segments_big: int = 64  # outer-circle segments of the big ring
    segments_small: int = 48

    @property
    def width_m(self) -> float:
        return max(self.big_outer_m, self.small_outer_m)


RODS: tuple[RodSpec, ...] = (
    RodSpec("rod_A", 0.150, 0.040, 0.052, 0.020, 0.032, 0.018, 0.014, 0.012),
    RodSpec("rod_B", 0.180, 0.060, 0.080, 0.030, 0.046, 0.030, 0.022, 0.015),
    RodSpec("rod_C", 0.200, 0.040, 0.064, 0.025, 0.040, 0.022, 0.022, 0.018),
    RodSpec("rod_D", 0.220, 0.060, 0.100, 0.035, 0.056, 0.040, 0.026, 0.020),
)


@dataclass(frozen=True)
class BoltSpec:
    name: str = "bolt"
    head_diameter_m: float = 0.019
    head_height_m: float = 0.008
    major_diameter_m: float = 0.012
    minor_diameter_m: float = 0.0098
    shank_length_m: float = 0.040
    pitch_m: float = 0.00175 * 2  # ridges twice the M12 pitch: fewer faces, same look in depth
    sections: int = 24
    socket_diameter_m: float = 0.015  # the trials' socket: a 15 mm bore for the 12 mm shank


BOLT = BoltSpec()


@dataclass(frozen=True)
class PlateSpec:
    """A flat lug: a rectangular face (grasping) ending in a ring (action_assist) round
    one hole (action) that goes onto a peg. The ring's outer diameter is the plate's width;
    its centre at -x."""

    name: str = "plate_A"
    length_m: float = 0.080  # ring's outer edge to the face's far end
    width_m: float = 0.036
    thickness_m: float = 0.012  # a parallel gripper takes it by its long sides, as a rod's bar
    hole_m: float = 0.020
    segments: int = 64


PLATE = PlateSpec()


# ------------------------------------------------------------------------------ rods


def _line_circle(a: np.ndarray, b: np.ndarray, c: np.ndarray, r: float, near_b: bool) -> np.ndarray:
    """The point where segment a->b crosses the circle (c, r), the root nearer a or b."""
    d = b - a
    f = a - c
    qa, qb, qc = d @ d, 2 * f @ d, f @ f - r * r
    disc = math.sqrt(qb * qb - 4 * qa * qc)
    t = ((-qb + disc) if not near_b else (-qb - disc)) / (2 * qa)
    return a + t * d


def _circle_with(c: np.ndarray, r: float, n: int, extra_angles: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """Angles (sorted in [0, 2pi)) and (k, 2) points of an n-gon on (c, r), with
    ``extra_angles`` inserted and regular points too close to them dropped."""
    step = 2 * math.pi / n
    reg = np.arange(n) * step
    extra = np.mod(np.asarray(extra_angles, dtype=np.float64), 2 * math.pi)
    keep = np.ones(n, dtype=bool)
    for e in extra:
        gap = np.abs(np.angle(np.exp(1j * (reg - e))))
        keep &= gap > 0.35 * step
    ang = np.sort(np.concatenate([reg[keep], extra]))
    pts = c[None, :] + r * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    return ang, pts


def _arc(ang: np.ndarray, pts: np.ndarray, start: float, stop: float) -> np.ndarray:
    """Points of a circle from angle ``start`` to ``stop`` going clockwise (decreasing)."""
    two = 2 * math.pi
    start, stop = start % two, stop % two
    i0 = int(np.argmin(np.abs(np.angle(np.exp(1j * (ang - start))))))
    i1 = int(np.argmin(np.abs(np.angle(np.exp(1j * (ang - stop))))))
    out = [i0]
    i = i0
    while i != i1:
        i = (i - 1) % len(ang)
        out.append(i)
    return pts[out]


def _extrude(poly, height: float):
    import trimesh

    return trimesh.creation.extrude_polygon(poly, height=height, engine="earcut")


def _wall_keys(mesh) -> dict:
    """{frozenset of two xy points: [face ids]} for the vertical wall faces of a prism."""
    v = np.asarray(mesh.vertices)
    keys: dict = {}
    for fi, face in enumerate(np.asarray(mesh.faces)):
        z = v[face, 2]
        if np.ptp(z) == 0:
            continue  # a cap
        xy = frozenset(tuple(p) for p in v[face, :2].tolist())
        keys.setdefault(xy, []).append(fi)
    return keys


def _merge_pieces(pieces: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices, faces, piece index per vertex) of extruded pieces joined into one part:
    the walls the bar (piece 0) shares with a ring are inside the part and dropped."""
    import trimesh

    keys = [_wall_keys(m) for m in pieces]
    drop = [set() for _ in pieces]
    for ring in range(1, len(pieces)):  # walls the bar shares with a ring are inside the part
        for k, fids in keys[ring].items():
            if k in keys[0]:
                drop[ring].update(fids)
                drop[0].update(keys[0][k])
    verts, faces, labels = [], [], []
    offset = 0
    for i, m in enumerate(pieces):
        keep = np.array([fi not in drop[i] for fi in range(len(m.faces))])
        sub = trimesh.Trimesh(m.vertices, m.faces[keep], process=False)
        sub.remove_unreferenced_vertices()
        verts.append(np.asarray(sub.vertices))
        faces.append(np.asarray(sub.faces) + offset)
        labels.append(np.full(len(sub.vertices), i, dtype=np.int64))
        offset += len(sub.vertices)
    v = np.concatenate(verts)
    f = np.concatenate(faces)
    piece = np.concatenate(labels)
    return v, f, piece


def _centred_solid(name: str, pieces: list):
    """(mesh, piece index per vertex, centre of mass (3,) it was moved by) of extruded pieces
    joined by ``_merge_pieces``: watertight once welded, origin at the centre of mass,
    vertices as float32 (what a PLY holds)."""
    import trimesh

    v, f, piece = _merge_pieces(pieces)
    welded = trimesh.Trimesh(v, f, process=True)
    if not welded.is_watertight:
        raise RuntimeError(f"{name}: generated mesh is not watertight")
    centre = np.asarray(welded.center_mass, dtype=np.float64)
    v = (v - centre).astype(np.float32).astype(np.float64)
    return trimesh.Trimesh(v, f, process=False), piece, centre


def make_rod(spec: RodSpec) -> Part:
    """A connecting rod: bar (grasping) between a big-end and a small-end ring
    (action_assist), each around a hole (action, no vertices)."""
    from shapely.geometry import Polygon

    L, t = spec.length_m, spec.thickness_m
    r1, r2 = spec.big_outer_m / 2, spec.small_outer_m / 2
    c1 = np.array([-L / 2 + r1, 0.0])
    c2 = np.array([L / 2 - r2, 0.0])
    h1, h2 = spec.bar_width_big_m / 2, spec.bar_width_small_m / 2
    if not (h1 < r1 and h2 < r2 and c2[0] - c1[0] > r1 + r2):
        raise ValueError(f"{spec.name}: rings and bar do not fit")
    if spec.big_hole_m / 2 >= r1 or spec.small_hole_m / 2 >= r2:
        raise ValueError(f"{spec.name}: hole wider than its ring")
    top_a, top_b = np.array([c1[0], h1]), np.array([c2[0], h2])
    p1t = _line_circle(top_a, top_b, c1, r1, near_b=False)
    p2t = _line_circle(top_a, top_b, c2, r2, near_b=True)
    phi1 = math.atan2(p1t[1] - c1[1], p1t[0] - c1[0])
    psi2 = math.atan2(p2t[1] - c2[1], p2t[0] - c2[0])
    ang1, pts1 = _circle_with(c1, r1, spec.segments_big, [phi1, -phi1])
    ang2, pts2 = _circle_with(c2, r2, spec.segments_small, [psi2, -psi2])
    inner1 = _circle_with(c1, spec.big_hole_m / 2, max(24, int(spec.segments_big * 0.75)), [])[1]
    inner2 = _circle_with(c2, spec.small_hole_m / 2, max(20, int(spec.segments_small * 0.75)), [])[1]

    ring1 = Polygon(pts1, holes=[inner1[::-1]])
    ring2 = Polygon(pts2, holes=[inner2[::-1]])
    arc1 = _arc(ang1, pts1, phi1, -phi1)  # big ring's side facing the bar, top to bottom
    arc2 = _arc(ang2, pts2, -psi2, psi2)  # small ring's side facing the bar, bottom to top
    bar = Polygon(np.concatenate([arc1, arc2]))
    if not (ring1.is_valid and ring2.is_valid and bar.is_valid):
        raise ValueError(f"{spec.name}: invalid outline")

    pieces = [_extrude(bar, t), _extrude(ring1, t), _extrude(ring2, t)]
    mesh, piece, centre = _centred_solid(spec.name, pieces)

    fid = taxonomy.function_id
    vertex_function = np.array([fid("grasping"), fid("action_assist"), fid("action_assist")], dtype=np.uint8)[piece]
    vertex_region = piece.astype(np.int32)  # 0 bar, 1 big ring, 2 small ring
    z_mid = float(t / 2 - centre[2])
    hole1 = Hole([c1[0] - centre[0], c1[1] - centre[1], z_mid], [0, 0, 1], spec.big_hole_m, t)
    hole2 = Hole([c2[0] - centre[0], c2[1] - centre[1], z_mid], [0, 0, 1], spec.small_hole_m, t)
    regions = [
        Region(0, "bar", "grasping", None, None, None),
        Region(1, "big_end_ring", "action_assist", "big_end", hole1, None),
        Region(2, "small_end_ring", "action_assist", "small_end", hole2, None),
        Region(3, "big_end_hole", "action", "big_end", hole1, 1),
        Region(4, "small_end_hole", "action", "small_end", hole2, 2),
    ]
    meta = {
        "assembly_region": "big_end_hole",
        "shaft_diameter_m": round(spec.big_hole_m - CLEARANCE_M, 6),
        "clearance_m": CLEARANCE_M,
        "length_m": spec.length_m,
        "width_m": spec.width_m,
        "thickness_m": spec.thickness_m,
        "source": "labels.make",
    }
    return Part(spec.name, "connecting_rod", mesh, vertex_function, vertex_region, regions, meta)


# ------------------------------------------------------------------------------ bolt


def make_bolt(spec: BoltSpec = BOLT) -> Part:
    """A bolt along x, head (grasping) at -x, ridged shank (action) towards +x."""
    import trimesh

    from funcbin.labels.geometry import split_shared_vertices

    rh, hh = spec.head_diameter_m / 2, spec.head_height_m
    rM, rm = spec.major_diameter_m / 2, spec.minor_diameter_m / 2
    ch = 0.0008  # head chamfer
    prof = [(0.0, 0.0), (rh - ch, 0.0), (rh, ch), (rh, hh - ch / 2), (rh - ch / 2, hh), (rM, hh)]
    top = hh + spec.shank_length_m
    n_ridges = int(round((spec.shank_length_m - 2 * spec.pitch_m) / spec.pitch_m))
    z = hh + spec.pitch_m  # plain neck under the head
    prof.append((rM, z))
    for _ in range(n_ridges):
        prof.append((rm, z + spec.pitch_m / 2))
        prof.append((rM, z + spec.pitch_m))
        z += spec.pitch_m
    prof += [(rM, top - 0.001), (rm, top), (0.0, top)]
    profile = np.array(prof, dtype=np.float64)
    solid = trimesh.creation.revolve(profile, sections=spec.sections)
    v = np.asarray(solid.vertices, dtype=np.float64)
    f = np.asarray(solid.faces, dtype=np.int64)
    head = np.all(v[f, 2] <= hh + 1e-12, axis=1)
    face_region = np.where(head, 0, 1)
    v, f, vreg = split_shared_vertices(v, f, face_region)
    # axis z -> x: (x, y, z) -> (z, y, -x) keeps a right-handed frame, head at low x
    v = np.stack([v[:, 2], v[:, 1], -v[:, 0]], axis=1)
    welded = trimesh.Trimesh(v, f, process=True)
    if not welded.is_watertight:
        raise RuntimeError("bolt: generated mesh is not watertight")
    if welded.volume < 0:
        f = f[:, ::-1]
    welded = trimesh.Trimesh(v, f, process=True)
    centre = np.asarray(welded.center_mass, dtype=np.float64)
    v = (v - centre).astype(np.float32).astype(np.float64)
    mesh = trimesh.Trimesh(v, f, process=False)
    fid = taxonomy.function_id
    vertex_function = np.array([fid("grasping"), fid("action")], dtype=np.uint8)[vreg]
    regions = [
        Region(0, "head", "grasping", None, None, None),
        Region(1, "shank", "action", None, None, None),
    ]
    meta = {
        "assembly_region": "shank",  # the shank's tip goes into a socket (labels.geometry.assembly_peg)
        "axis": [1.0, 0.0, 0.0],
        "socket_diameter_m": spec.socket_diameter_m,
        "major_diameter_m": spec.major_diameter_m,
        "shank_length_m": spec.shank_length_m,
        "head_diameter_m": spec.head_diameter_m,
        "source": "labels.make",
    }
    return Part(spec.name, "bolt", mesh, vertex_function, vreg.astype(np.int32), regions, meta)


def make_plate(spec: PlateSpec = PLATE) -> Part:
    """A plate (family ``plate``, labels/families/plate.yaml): the face between the ring
    and the far end, the ring round its hole; assembled by the hole onto a peg."""
    from shapely.geometry import Polygon

    r, t = spec.width_m / 2, spec.thickness_m
    c = np.array([-spec.length_m / 2 + r, 0.0])
    if spec.hole_m / 2 >= r or spec.length_m <= 2 * r:
        raise ValueError(f"{spec.name}: hole wider than its ring, or no face beside the ring")
    ang, outer = _circle_with(c, r, spec.segments, [math.pi / 2, -math.pi / 2])
    inner = _circle_with(c, spec.hole_m / 2, max(24, int(spec.segments * 0.75)), [])[1]
    ring = Polygon(outer, holes=[inner[::-1]])
    far = spec.length_m / 2
    face = Polygon(np.concatenate([_arc(ang, outer, math.pi / 2, -math.pi / 2), [[far, -r], [far, r]]]))
    if not (ring.is_valid and face.is_valid):
        raise ValueError(f"{spec.name}: invalid outline")
    mesh, piece, centre = _centred_solid(spec.name, [_extrude(face, t), _extrude(ring, t)])
    fid = taxonomy.function_id
    hole = Hole([c[0] - centre[0], c[1] - centre[1], float(t / 2 - centre[2])], [0, 0, 1], spec.hole_m, t)
    regions = [Region(0, "face", "grasping", None, None, None), Region(1, "ring", "action_assist", None, hole, None),
               Region(2, "hole", "action", None, hole, 1)]
    meta = {"assembly_region": "hole", "shaft_diameter_m": round(spec.hole_m - CLEARANCE_M, 6),
            "clearance_m": CLEARANCE_M, "length_m": spec.length_m, "width_m": spec.width_m,
            "thickness_m": spec.thickness_m, "source": "labels.make"}
    return Part(spec.name, "plate", mesh,
                np.array([fid("grasping"), fid("action_assist")], dtype=np.uint8)[piece], piece.astype(np.int32),
                regions, meta)


def builtin_parts() -> list[Part]:
    """Rods A-D, the bolt, then the plate."""
    return [make_rod(s) for s in RODS] + [make_bolt(), make_plate()]


def make_parts(out_dir: str | Path) -> list[Path]:
    """Write every built-in part (PLY + sidecar) into ``out_dir``; returns the PLY paths."""
    from funcbin.labels.partio import save_part

    out = Path(out_dir)
    paths = []
    for part in builtin_parts():
        p = save_part(part, out / f"{part.name}.ply")
        log.info("%s: %d vertices, %d faces", p, len(part.mesh.vertices), len(part.mesh.faces))
        paths.append(p)
    return paths
