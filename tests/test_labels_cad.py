"""labels: holes fitted on CAD-like meshes -- boolean-cut solids whose flat faces are long
fan triangles, counterbored and countersunk holes, bores along any axis, several holes."""

import numpy as np
import pytest

from funcbin.labels.geometry import face_normals_areas, fit_ring_holes


def _cyl(r, h, axis="z", at=(0.0, 0.0, 0.0), sections=64):
    import trimesh

    c = trimesh.creation.cylinder(radius=r, height=h, sections=sections)
    if axis == "x":
        c.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    c.apply_translation(at)
    return c


def _plate(hole: str, axis: str):
    """A 60 x 40 x 8 mm plate with a 10 mm hole (plain, counterbored 16 mm x 3 mm, or
    countersunk to 18 mm), its normal along ``axis``, moved off the origin; and the true
    centre of its bore (the narrowest part)."""
    import trimesh

    cuts = [_cyl(0.005, 0.03)]
    bore_z = (-0.004, 0.004)
    if hole == "counterbore":
        cuts.append(_cyl(0.008, 0.006, at=(0, 0, 0.004)))  # from the top face down 3 mm
        bore_z = (-0.004, 0.001)
    if hole == "countersink":
        cone = trimesh.creation.cone(radius=0.009, height=0.009, sections=64)
        cone.apply_transform(trimesh.transformations.rotation_matrix(np.pi, [1, 0, 0]))
        cone.apply_translation([0, 0, 0.0041])  # 18 mm at the top, 10 mm 4 mm down
        cuts.append(cone)
        bore_z = (-0.004, 0.004 - 0.0041 * 8 / 9 - 0.0001)
    m = trimesh.creation.box([0.06, 0.04, 0.008]).difference(trimesh.boolean.union(cuts) if len(cuts) > 1 else cuts[0])
    centre = np.array([0.0, 0.0, np.mean(bore_z)])
    T = np.eye(4)
    if axis == "x":
        T = trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0])
    T[:3, 3] += [0.01, 0.02, 0.03]
    m.apply_transform(T)
    return m, T[:3, :3] @ centre + T[:3, 3], T[:3, :3] @ [0.0, 0.0, 1.0]


@pytest.mark.parametrize("axis", ["z", "x"])
@pytest.mark.parametrize("hole", ["plain", "counterbore", "countersink"])
def test_a_cad_hole_is_found_once_within_half_a_millimetre(hole, axis):
    m, centre, ax = _plate(hole, axis)
    # a CAD tessellation: the plate's faces are a few long fan triangles
    _, areas = face_normals_areas(m.vertices, m.faces)
    edges = np.linalg.norm(m.vertices[m.faces] - m.vertices[np.roll(m.faces, 1, axis=1)], axis=2)
    assert (edges.max(axis=1) / np.maximum(edges.min(axis=1), 1e-12)).max() > 20
    holes = fit_ring_holes(m.vertices, m.faces, np.ones(len(m.faces), dtype=bool))
    assert len(holes) == 1, holes  # a counterbore's or countersink's mouth is not a second hole
    h = holes[0]
    assert abs(abs(float(h["axis"] @ ax)) - 1.0) < 1e-6
    assert np.linalg.norm(h["centre"] - centre) < 5e-4
    assert h["diameter_m"] == pytest.approx(0.010, abs=5e-4)  # the narrowest diameter


def test_holes_on_two_axes_of_a_bracket_and_three_in_a_plate():
    import trimesh

    foot = trimesh.creation.box([0.05, 0.04, 0.006])
    foot.apply_translation([0, 0, 0.003])
    wall = trimesh.creation.box([0.006, 0.04, 0.04])
    wall.apply_translation([-0.022, 0, 0.02])
    bracket = trimesh.boolean.union([foot, wall]).difference(
        trimesh.boolean.union([_cyl(0.003, 0.02, at=(0.01, 0, 0)), _cyl(0.004, 0.03, "x", at=(-0.022, 0, 0.025))]))
    holes = fit_ring_holes(bracket.vertices, bracket.faces, np.ones(len(bracket.faces), dtype=bool))
    got = sorted((round(h["diameter_m"] * 1000, 1), np.round(h["centre"] * 1000, 1).tolist()) for h in holes)
    assert got == [(6.0, [10.0, 0.0, 3.0]), (8.0, [-22.0, 0.0, 25.0])]  # each at the middle of its own bore

    plate = trimesh.creation.box([0.09, 0.03, 0.005]).difference(
        trimesh.boolean.union([_cyl(0.004, 0.02, at=(x, 0, 0)) for x in (-0.03, 0.0, 0.03)])).subdivide().subdivide()
    holes = fit_ring_holes(plate.vertices, plate.faces, np.ones(len(plate.faces), dtype=bool))
    assert sorted(round(float(h["centre"][0]) * 1000) for h in holes) == [-30, 0, 30]
    assert all(h["diameter_m"] == pytest.approx(0.008, abs=5e-4) for h in holes)  # many small faces


def test_a_deep_bore_whose_wall_and_sides_outweigh_its_end_faces():
    import trimesh

    block = trimesh.creation.box([0.03, 0.03, 0.04]).difference(_cyl(0.01, 0.06, sections=96))
    holes = fit_ring_holes(block.vertices, block.faces, np.ones(len(block.faces), dtype=bool))
    assert len(holes) == 1 and abs(float(holes[0]["axis"][2])) == pytest.approx(1.0)
    assert holes[0]["diameter_m"] == pytest.approx(0.02, abs=5e-4) and holes[0]["depth_m"] == pytest.approx(0.04)


def _painted_plate(folder):
    """A CAD plate (80 x 40 x 6 mm, a 10 mm hole 25 mm off its centre), subdivided so it can
    be painted: the ring within 12 mm of the hole's axis yellow, the rest blue; written as
    PLY with the tab family's file beside it (tests/data/families/tab.family.yaml)."""
    import shutil
    from pathlib import Path

    import trimesh

    m = trimesh.creation.box([0.08, 0.04, 0.006]).difference(_cyl(0.005, 0.02, at=(0.025, 0, 0)))
    for _ in range(3):
        m = m.subdivide()
    m = trimesh.Trimesh(m.vertices, m.faces, process=False)
    near = np.linalg.norm(m.vertices[:, :2] - [0.025, 0.0], axis=1) < 0.012
    rgba = np.where(near[:, None], [255, 255, 0, 255], [0, 0, 255, 255]).astype(np.uint8)
    m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=rgba)
    path = Path(folder) / "plate.ply"
    m.export(path)
    shutil.copy(Path(__file__).parent / "data" / "families" / "tab.family.yaml", Path(folder))
    return path


def test_a_family_that_is_only_a_file_beside_the_part_is_checked_by_its_rules(tmp_path, capsys):
    from funcbin.cli import main
    from funcbin.labels import check_part, load_part, taxonomy

    path = _painted_plate(tmp_path)
    part = load_part(path, family="tab")
    assert part.family == "tab" and taxonomy.categories("tab")[1]["name"] == "action"
    assert [r.name for r in part.regions] == ["face", "ring", "hole"]
    hole = part.region("hole").hole
    assert np.linalg.norm(hole.centre - [0.025, 0.0, 0.0]) < 5e-4 and hole.diameter_m == pytest.approx(0.01, abs=5e-4)
    assert not [f for f in check_part(part) if f.level == "error"], check_part(part)
    assert main(["parts", "check", str(path), "--family", "tab"]) == 0
    # the family's rules are the file's: asking for two holes makes the same part fail
    text = (tmp_path / "tab.family.yaml").read_text().replace("action: [1, 1]", "action: [2, 2]")
    (tmp_path / "two_holes.family.yaml").write_text(text.replace("name: tab", "name: two_holes"))
    findings = check_part(load_part(path, family="two_holes"))
    assert any("needs exactly 2 action region(s), found 1" in f.message for f in findings)


def test_a_bad_family_file_is_one_line_naming_the_key(tmp_path, capsys):
    from funcbin.cli import main

    path = _painted_plate(tmp_path)
    fam = tmp_path / "tab.family.yaml"
    fam.write_text(fam.read_text().replace("holes: [action]", "holes: [action]\nhole_count: 1"))
    assert main(["parts", "check", str(path), "--family", "tab"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "tab.family.yaml" in err and "unknown key 'hole_count'" in err
    assert main(["parts", "check", str(path), "--family", "gear"]) == 2
    assert "gear.family.yaml" in capsys.readouterr().err  # where a file for it would go
