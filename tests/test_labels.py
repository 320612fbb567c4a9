"""labels/: annotated parts, built-in rods and bolt, painted meshes, consistency checks."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from funcbin import labels
from funcbin.errors import UserError
from funcbin.labels import taxonomy
from funcbin.labels.make import RODS, builtin_parts
from funcbin.labels.partio import palette_colors, sidecar_path

PARTS_DIR = Path(__file__).resolve().parents[1] / "labels" / "parts"
NAMES = ["rod_A", "rod_B", "rod_C", "rod_D", "bolt"]


@pytest.fixture(scope="module")
def built():
    return {p.name: p for p in builtin_parts()}


def _same_regions(a, b):
    assert [r.name for r in a.regions] == [r.name for r in b.regions]
    for ra, rb in zip(a.regions, b.regions, strict=True):
        assert (ra.id, ra.function, ra.region_class, ra.parent) == (rb.id, rb.function, rb.region_class, rb.parent)
        assert (ra.hole is None) == (rb.hole is None)
        if ra.hole is not None:
            assert ra.hole.allclose(rb.hole, atol=1e-6), (ra.hole, rb.hole)


def _painted(part, path: Path, rgb=None) -> Path:
    """Write ``part`` as a palette-coloured mesh at ``path`` with no sidecar."""
    colors = palette_colors(part.vertex_function) if rgb is None else rgb
    m = trimesh.Trimesh(part.mesh.vertices, part.mesh.faces, vertex_colors=colors, process=False)
    m.export(path)
    return path


# ----------------------------------------------------------------------- built-ins


def test_committed_parts_are_what_make_writes(tmp_path):
    from funcbin.labels.make import make_parts

    make_parts(tmp_path)
    for name in NAMES:
        for suffix in (".ply", ".labels.json"):
            assert (tmp_path / f"{name}{suffix}").read_bytes() == (PARTS_DIR / f"{name}{suffix}").read_bytes(), name


@pytest.mark.parametrize("name", NAMES)
def test_every_builtin_part_checks_clean(name):
    part = labels.load_part(PARTS_DIR / f"{name}.ply")
    errors = [f for f in labels.check_part(part) if f.level == "error"]
    assert errors == []
    assert (part.vertex_function > 0).all() and (part.vertex_region >= 0).all()
    assert set(part.face_function.tolist()) == {taxonomy.function_id(r.function) for r in part.regions if part.region_vertex_counts()[r.id]}
    merged = trimesh.Trimesh(part.mesh.vertices, part.mesh.faces, process=True)
    assert merged.is_watertight
    assert 300 <= len(part.mesh.faces) <= 3000
    # part frame: origin at the centre of mass
    assert np.allclose(merged.center_mass, 0, atol=1e-5)


def test_every_face_has_one_label(built):
    for part in built.values():
        fv = part.vertex_function[part.mesh.faces]
        fr = part.vertex_region[part.mesh.faces]
        assert (fv == fv[:, :1]).all() and (fr == fr[:, :1]).all(), part.name


def test_rods_span_the_papers_ranges(built):
    rods = [built[s.name] for s in RODS]
    lengths, widths = [], []
    for rod in rods:
        ext = np.ptp(rod.mesh.vertices, axis=0)
        length, width, thick = ext
        assert 0.15 - 1e-6 <= length <= 0.22 + 1e-6
        assert 0.05 <= width <= 0.10 + 1e-6
        assert 0.012 - 1e-6 <= thick <= 0.02 + 1e-6
        lengths.append(length)
        widths.append(width)
        big, small = rod.region("big_end_hole"), rod.region("small_end_hole")
        assert big.hole.diameter_m in (pytest.approx(0.04, abs=1e-6), pytest.approx(0.06, abs=1e-6))
        assert small.hole.diameter_m < big.hole.diameter_m
        assert big.hole.centre[0] < 0 < small.hole.centre[0]  # big end at -x
        assert rod.meta["assembly_region"] == "big_end_hole"
        assert rod.meta["clearance_m"] == 0.005
        assert rod.meta["shaft_diameter_m"] == pytest.approx(big.hole.diameter_m - 0.005)
        assert rod.regions[big.parent].name == "big_end_ring"
        assert rod.region_vertex_counts()[big.id] == 0
    # the set spans the ranges, and uses both hole sizes
    assert min(lengths) == pytest.approx(0.15, abs=1e-6) and max(lengths) == pytest.approx(0.22, abs=1e-6)
    assert max(widths) == pytest.approx(0.10, abs=1e-6) and min(widths) < 0.06
    assert {round(r.region("big_end_hole").hole.diameter_m, 3) for r in rods} == {0.04, 0.06}


def test_bolt_head_grasps_and_shank_acts(built):
    bolt = built["bolt"]
    assert bolt.family == "bolt"
    assert [(r.name, r.function) for r in bolt.regions] == [("head", "grasping"), ("shank", "action")]
    counts = bolt.region_vertex_counts()
    assert counts[0] > 0 and counts[1] > 0  # the bolt's action region has vertices
    x = bolt.mesh.vertices[:, 0]
    assert x[bolt.vertex_region == 0].mean() < x[bolt.vertex_region == 1].mean()  # head at -x
    assert all(c["function"] != "action_assist" for c in taxonomy.categories("bolt"))


def test_hole_metadata_matches_geometry(built):
    for part in built.values():
        if part.family != "connecting_rod":
            continue
        mesh = trimesh.Trimesh(part.mesh.vertices, part.mesh.faces, process=False)
        for r in part.holes:
            h = r.hole
            e1 = np.cross(h.axis, [1.0, 0, 0])
            e1 /= np.linalg.norm(e1)
            start = h.centre - h.axis * 0.5
            origins = [start, start + e1 * (h.diameter_m / 2 - 0.002), start + e1 * (h.diameter_m / 2 + 0.002), start - e1 * (h.diameter_m / 2 + 0.002)]
            hits = mesh.ray.intersects_any(np.array(origins), np.tile(h.axis, (4, 1)))
            assert hits.tolist() == [False, False, True, True], (part.name, r.name)
            # the bore is as deep as the ring is thick
            ring_v = part.mesh.vertices[part.vertex_region == r.parent]
            assert np.ptp(ring_v @ h.axis) == pytest.approx(h.depth_m, abs=1e-6)


# ------------------------------------------------------------------- file formats


@pytest.mark.parametrize("name", NAMES)
def test_painted_ply_round_trip_gives_identical_labels_and_regions(built, tmp_path, name):
    part = built[name]
    path = labels.save_part(part, tmp_path / f"{name}.ply", sidecar=False)
    assert not sidecar_path(path).exists()
    back = labels.load_part(path)
    assert back.family == part.family and back.name == part.name
    assert np.array_equal(back.mesh.vertices, part.mesh.vertices)
    assert np.array_equal(back.vertex_function, part.vertex_function)
    assert np.array_equal(back.vertex_region, part.vertex_region)
    _same_regions(back, part)


def test_sidecar_round_trip_keeps_meta(built, tmp_path):
    part = built["rod_B"]
    path = labels.save_part(part, tmp_path / "r.ply")
    back = labels.load_part(path)
    assert back.meta == part.meta
    _same_regions(back, part)
    assert json.loads(sidecar_path(path).read_text())["format"] == "funcbin-part/1"


def test_hand_painted_colours_within_tolerance_read_right(built, tmp_path):
    part = built["rod_C"]
    rgb = palette_colors(part.vertex_function).astype(np.int64)
    rng = np.random.default_rng([7, 0])
    noisy = np.clip(rgb[:, :3] + rng.integers(-35, 36, size=(len(rgb), 3)), 0, 255).astype(np.uint8)
    path = _painted(part, tmp_path / "hand.ply", np.concatenate([noisy, rgb[:, 3:].astype(np.uint8)], axis=1))
    back = labels.load_part(path)
    assert np.array_equal(back.vertex_function, part.vertex_function)
    with pytest.raises(UserError, match="outside the palette"):
        labels.load_part(path, tolerance=10)


def test_painted_glb_and_obj_read_like_ply(built, tmp_path):
    part = built["rod_A"]
    for ext in ("glb", "obj"):
        back = labels.load_part(_painted(part, tmp_path / f"rod.{ext}"))
        assert np.array_equal(back.vertex_function, part.vertex_function), ext
        _same_regions(back, part)


def test_holes_are_fitted_in_any_pose(built, tmp_path):
    part = built["rod_D"]
    T = trimesh.transformations.random_rotation_matrix(np.random.default_rng([3, 1]).random(3))
    T[:3, 3] = [0.1, -0.2, 0.05]
    moved = trimesh.Trimesh(part.mesh.vertices, part.mesh.faces, process=False)
    moved.apply_transform(T)
    path = _painted(labels.Part(part.name, part.family, moved, part.vertex_function, part.vertex_region, part.regions), tmp_path / "moved.ply")
    back = labels.load_part(path)
    for name in ("big_end_hole", "small_end_hole"):
        want, got = part.region(name).hole, back.region(name).hole
        assert np.allclose(got.centre, T[:3, :3] @ want.centre + T[:3, 3], atol=1e-5)
        assert abs(float(got.axis @ (T[:3, :3] @ want.axis))) == pytest.approx(1.0, abs=1e-6)
        assert got.diameter_m == pytest.approx(want.diameter_m, abs=1e-5)
        assert got.depth_m == pytest.approx(want.depth_m, abs=1e-5)


def test_regions_default_to_connected_components_named_by_family(built, tmp_path):
    # two bolts in one painted file: each same-function connected piece is a region,
    # ordered by function then first face, names numbered when they repeat
    bolt = built["bolt"]
    nv = len(bolt.mesh.vertices)
    v = np.concatenate([bolt.mesh.vertices, bolt.mesh.vertices + [0.0, 0.05, 0.0]])
    f = np.concatenate([bolt.mesh.faces, bolt.mesh.faces + nv])
    vf = np.concatenate([bolt.vertex_function, bolt.vertex_function])
    path = tmp_path / "two.ply"
    trimesh.Trimesh(v, f, vertex_colors=palette_colors(vf), process=False).export(path)
    back = labels.load_part(path)
    assert [(r.name, r.function) for r in back.regions] == [
        ("head_0", "grasping"), ("head_1", "grasping"), ("shank_0", "action"), ("shank_1", "action")
    ]
    want = np.concatenate([np.where(bolt.vertex_region == 0, 0, 2), np.where(bolt.vertex_region == 0, 1, 3)])
    assert np.array_equal(back.vertex_region, want)
    # a rod missing its small-end ring: the count rule names what is missing
    rod = built["rod_A"]
    keep = rod.face_region != rod.region("small_end_ring").id
    cut = trimesh.Trimesh(rod.mesh.vertices, rod.mesh.faces[keep], vertex_colors=palette_colors(rod.vertex_function), process=False)
    cut.remove_unreferenced_vertices()
    cut.export(tmp_path / "cut.ply")
    part = labels.load_part(tmp_path / "cut.ply")
    msgs = [x.message for x in labels.check_part(part) if x.level == "error"]
    assert any("needs exactly 1 action_assist_small_end region(s), found 0" in m for m in msgs), msgs
    assert any(x.rule == "watertight" for x in labels.check_part(part))


# -------------------------------------------------------------- corrupted copies


@pytest.mark.parametrize("name", NAMES)
def test_corrupted_copies_fail_with_the_intended_message(built, tmp_path, name):
    part = built[name]

    # a region removed: repaint one region as another function
    vf = part.vertex_function.copy()
    if part.family == "connecting_rod":
        vf[part.vertex_region == part.region("small_end_ring").id] = taxonomy.function_id("grasping")
        expect = "needs exactly 1 action_assist_small_end region(s), found 0"
    else:
        vf[part.vertex_region == part.region("head").id] = taxonomy.function_id("action")
        expect = "needs at least 1 grasping region(s), found 0"
    p = _painted(part, tmp_path / "removed.ply", palette_colors(vf))
    msgs = [f.message for f in labels.check_part(labels.load_part(p)) if f.level == "error"]
    assert any(expect in m for m in msgs), msgs

    # millimetres stored as metres
    big = trimesh.Trimesh(part.mesh.vertices * 1000, part.mesh.faces, vertex_colors=palette_colors(part.vertex_function), process=False)
    big.export(tmp_path / "mm.ply")
    with pytest.raises(UserError, match=r"mm\.ply: .*looks like millimetres: scale by 0\.001"):
        labels.load_part(tmp_path / "mm.ply")

    # one vertex repainted off the palette
    rgb = palette_colors(part.vertex_function)
    rgb[5, :3] = (10, 200, 30)
    with pytest.raises(UserError, match=r"off\.ply: 1 vertices have colours outside the palette: \(10, 200, 30\) x1"):
        labels.load_part(_painted(part, tmp_path / "off.ply", rgb))

    # a sidecar of another mesh
    shutil.copy(PARTS_DIR / f"{name}.ply", tmp_path / "x.ply")
    other = "bolt" if name != "bolt" else "rod_A"
    shutil.copy(PARTS_DIR / f"{other}.labels.json", tmp_path / "x.labels.json")
    with pytest.raises(UserError, match=r"x\.labels\.json: vertex_function has \d+ entries but x\.ply has \d+ vertices"):
        labels.load_part(tmp_path / "x.ply")


def test_a_filled_hole_and_tilted_ring_are_consistency_errors(built):
    import copy

    from funcbin.labels.part import Hole

    part = copy.deepcopy(built["rod_B"])
    h = part.region("big_end_hole").hole
    # the hole's metadata put onto solid material (the bar): not open, not inside the ring
    part.regions[part.region("big_end_hole").id].hole = Hole([0.0, 0.0, 0.0], h.axis, h.diameter_m, h.depth_m)
    msgs = " | ".join(f.message for f in labels.check_part(part) if f.level == "error")
    assert "a ray along the axis of hole 'big_end_hole' through its centre hits the part" in msgs
    assert "ring 'big_end_ring' does not go round hole 'big_end_hole'" in msgs
    assert "inside its 30.0 mm radius" in msgs
    # a hole axis at 90 deg to the bar's normal breaks geometric consistency
    part = copy.deepcopy(built["rod_B"])
    part.regions[part.region("small_end_hole").id].hole = Hole(h.centre, [1.0, 0, 0], h.diameter_m, h.depth_m)
    msgs = " | ".join(f.message for f in labels.check_part(part) if f.level == "error")
    assert "'bar' (grasping) and 'small_end_hole' (action) point 90 deg apart" in msgs


def test_unlabelled_and_mismatched_sidecar_values_are_errors(built, tmp_path):
    part = built["rod_A"]
    path = labels.save_part(part, tmp_path / "r.ply")
    d = json.loads(sidecar_path(path).read_text())
    d["vertex_function"][0] = 0
    sidecar_path(path).write_text(json.dumps(d))
    with pytest.raises(UserError, match=r"r\.ply: 1 of \d+ vertices have no function"):
        labels.load_part(path)


# ------------------------------------------------------------------------- bad input


def test_bad_files_raise_one_line_user_errors(tmp_path):
    with pytest.raises(UserError, match="nope.ply: file not found"):
        labels.load_part(tmp_path / "nope.ply")
    (tmp_path / "text.ply").write_text("this is not a mesh\n")
    with pytest.raises(UserError, match=r"text\.ply: not a mesh"):
        labels.load_part(tmp_path / "text.ply")
    trimesh.creation.box(extents=(0.1, 0.05, 0.02)).export(tmp_path / "plain.ply")
    with pytest.raises(UserError, match=r"plain\.ply: the mesh has no vertex colours and no sidecar plain\.labels\.json"):
        labels.load_part(tmp_path / "plain.ply")
    with pytest.raises(UserError, match="unknown family"):
        labels.load_part(PARTS_DIR / "rod_A.ply", family="gear")


def test_family_is_inferred_or_given(built, tmp_path):
    path = _painted(built["bolt"], tmp_path / "b.ply")
    assert labels.load_part(path).family == "bolt"
    path = _painted(built["rod_A"], tmp_path / "r.ply")
    assert labels.load_part(path).family == "connecting_rod"
    # the same rod read as a bolt breaks the bolt's rules
    part = labels.load_part(path, family="bolt", validate=False)
    assert part.family == "bolt"
    assert any(f.rule == "function" for f in labels.check_part(part))


def test_painting_a_rods_hole_wall_as_action_is_explained(built, tmp_path):
    from funcbin.labels.geometry import split_shared_vertices

    rod = built["rod_A"]
    h = rod.region("big_end_hole").hole
    d = rod.mesh.vertices - h.centre
    rad = np.linalg.norm(d - np.outer(d @ h.axis, h.axis), axis=1)
    on_wall = np.abs(rad - h.diameter_m / 2) < 1e-5
    wall_faces = np.all(on_wall[rod.mesh.faces], axis=1)
    assert wall_faces.sum() >= 2 * 24
    fl = rod.face_function.copy()
    fl[wall_faces] = taxonomy.function_id("action")
    v, f, lab = split_shared_vertices(rod.mesh.vertices, rod.mesh.faces, fl)
    trimesh.Trimesh(v, f, vertex_colors=palette_colors(lab), process=False).export(tmp_path / "red.ply")
    part = labels.load_part(tmp_path / "red.ply")
    msgs = [x.message for x in labels.check_part(part) if x.level == "error"]
    assert any("a connecting_rod's action is the hole itself (empty space)" in m for m in msgs), msgs


def test_a_ring_detached_from_the_bar_is_a_consistency_error(built, tmp_path):
    rod = built["rod_C"]
    v = rod.mesh.vertices.copy()
    v[rod.vertex_region == rod.region("small_end_ring").id] += [0.01, 0.0, 0.0]
    _painted(labels.Part("c", rod.family, trimesh.Trimesh(v, rod.mesh.faces, process=False), rod.vertex_function, rod.vertex_region, rod.regions), tmp_path / "c.ply")
    findings = labels.check_part(labels.load_part(tmp_path / "c.ply"))
    msgs = [x.message for x in findings if x.level == "error"]
    assert msgs == ["action_assist region 'small_end_ring' touches no grasping region; they must meet"]
    assert "watertight" in [x.rule for x in findings]


@pytest.mark.parametrize("name", ["rod_A", "rod_D"])
def test_a_rod_painted_per_vertex_with_shared_boundary_vertices_reads_right(built, tmp_path, name):
    # MeshLab-style painting: one vertex per position, boundary vertices take one colour
    part = built[name]
    welded = trimesh.Trimesh(part.mesh.vertices, part.mesh.faces, vertex_colors=palette_colors(part.vertex_function), process=True)
    assert len(welded.vertices) < len(part.mesh.vertices)
    welded.export(tmp_path / "welded.ply")
    back = labels.load_part(tmp_path / "welded.ply")
    assert [f.message for f in labels.check_part(back) if f.level == "error"] == []
    assert [r.name for r in back.regions] == [r.name for r in part.regions]
    for r in part.holes:
        assert back.region(r.name).hole.allclose(r.hole, atol=1e-5)


def test_any_mesh_plus_sidecar_reads_the_sidecar(built, tmp_path):
    part = built["rod_B"]
    trimesh.Trimesh(part.mesh.vertices, part.mesh.faces, process=False).export(tmp_path / "plain.obj")  # no colours
    shutil.copy(PARTS_DIR / "rod_B.labels.json", tmp_path / "plain.labels.json")
    back = labels.load_part(tmp_path / "plain.obj")
    assert back.name == "rod_B" and back.meta == part.meta
    assert np.array_equal(back.vertex_function, part.vertex_function)
    assert np.array_equal(back.vertex_region, part.vertex_region)
    _same_regions(back, part)


def test_broken_sidecars_are_user_errors(tmp_path):
    shutil.copy(PARTS_DIR / "rod_A.ply", tmp_path / "r.ply")
    good = json.loads((PARTS_DIR / "rod_A.labels.json").read_text())
    cases = [
        ("{not json", "not a readable labels sidecar"),
        (json.dumps({**good, "format": "other/9"}), "format is not 'funcbin-part/1'"),
        (json.dumps({k: v for k, v in good.items() if k != "regions"}), "missing key 'regions'"),
        (json.dumps({**good, "vertex_region": "abc"}), "vertex_region must be a list of integers"),
        (json.dumps({**good, "regions": [{"id": 0}]}), "bad region entry"),
        (json.dumps({**good, "family": "gear"}), "family 'gear' unknown"),
    ]
    for text, msg in cases:
        (tmp_path / "r.labels.json").write_text(text)
        with pytest.raises(UserError, match=r"r\.labels\.json: " + msg.replace("(", r"\(")):
            labels.load_part(tmp_path / "r.ply")


@pytest.mark.parametrize("unit,factor", [("in", 0.0254), ("mm", 0.001)])
def test_a_part_exported_in_inches_or_millimetres_gets_the_factor_that_makes_it_pass(tmp_path, unit, factor):
    part = labels.load_part(PARTS_DIR / "rod_A.ply")
    rgb = palette_colors(part.vertex_function)
    v = np.asarray(part.mesh.vertices)
    path = tmp_path / f"rod_{unit}.ply"
    trimesh.Trimesh(v / factor, part.mesh.faces, vertex_colors=rgb, process=False).export(path)
    with pytest.raises(UserError, match=rf"scale by {factor}") as e:
        labels.load_part(path)
    assert ("inches" in str(e.value).split(".ply: ", 1)[1]) == (unit == "in")
    # the advised rescale gives back a part that checks clean
    fixed = tmp_path / f"rod_{unit}_fixed.ply"
    trimesh.Trimesh((v / factor) * factor, part.mesh.faces, vertex_colors=rgb, process=False).export(fixed)
    assert not [f for f in labels.check_part(labels.load_part(fixed)) if f.level == "error"]


def test_flipped_faces_are_named_as_such():
    part = labels.load_part(PARTS_DIR / "rod_A.ply")
    f = np.asarray(part.mesh.faces).copy()
    f[::2] = f[::2, ::-1]  # every other face wound the other way
    flipped = trimesh.Trimesh(part.mesh.vertices, f, process=False)
    bad = dataclasses.replace(part, mesh=flipped)
    msgs = [x.message for x in labels.check_part(bad) if x.level == "error"]
    assert any("faces are wound against their neighbours (flipped normals)" in m for m in msgs), msgs
    everted = trimesh.Trimesh(part.mesh.vertices, np.asarray(part.mesh.faces)[:, ::-1], process=False)
    inside_out = dataclasses.replace(part, mesh=everted)
    assert any("inside-out" in x.message for x in labels.check_part(inside_out) if x.level == "error")
    assert not [x for x in labels.check_part(part) if x.rule == "winding"]
