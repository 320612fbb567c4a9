"""funcbin parts make | check | show: exit codes and one-line messages naming the file."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from funcbin.cli import main

PARTS_DIR = Path(__file__).resolve().parents[1] / "labels" / "parts"


def test_check_builtins_exit_0(capsys):
    files = [str(p) for p in sorted(PARTS_DIR.glob("*.ply"))]
    assert len(files) == 6  # rods A-D, the bolt, the plate
    assert main(["parts", "check", *files]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 6 and all(": ok: " in line for line in out)


def test_check_bad_inputs_exit_2_one_line_each(tmp_path, capsys):
    (tmp_path / "notmesh.ply").write_text("hello\n")
    trimesh.creation.box(extents=(0.1, 0.05, 0.02)).export(tmp_path / "plain.ply")
    rod = trimesh.load(PARTS_DIR / "rod_A.ply", process=False)
    trimesh.Trimesh(rod.vertices * 1000, rod.faces, vertex_colors=rod.visual.vertex_colors, process=False).export(tmp_path / "mm.ply")
    cols = np.array(rod.visual.vertex_colors)
    cols[:3, :3] = (128, 128, 128)
    trimesh.Trimesh(rod.vertices, rod.faces, vertex_colors=cols, process=False).export(tmp_path / "grey.ply")
    shutil.copy(PARTS_DIR / "rod_A.ply", tmp_path / "mismatch.ply")
    shutil.copy(PARTS_DIR / "bolt.labels.json", tmp_path / "mismatch.labels.json")
    files = ["missing.ply", "notmesh.ply", "plain.ply", "mm.ply", "grey.ply", "mismatch.ply"]
    for name in files:
        capsys.readouterr()
        assert main(["parts", "check", str(tmp_path / name)]) == 2, name
        err = [line for line in capsys.readouterr().err.splitlines() if ": error: " in line]
        assert len(err) == 1 and err[0].startswith(f"{tmp_path / name}: error: "), (name, err)
    capsys.readouterr()
    main(["parts", "check", str(tmp_path / "grey.ply")])
    assert "(128, 128, 128) x3" in capsys.readouterr().err
    main(["parts", "check", str(tmp_path / "mm.ply")])
    assert "looks like millimetres: scale by 0.001" in capsys.readouterr().err


def test_check_with_family_option(tmp_path, capsys):
    bolt = trimesh.load(PARTS_DIR / "bolt.ply", process=False)
    bolt.export(tmp_path / "b.ply")  # no sidecar: read from colours
    assert main(["parts", "check", str(tmp_path / "b.ply")]) == 0
    assert main(["parts", "check", "--family", "connecting_rod", str(tmp_path / "b.ply")]) == 2
    err = capsys.readouterr().err
    assert "needs exactly 1 action_assist_big_end region(s), found 0" in err
    # a sidecar's family wins; asking for another is an error, not silently ignored
    assert main(["parts", "check", "--family", "connecting_rod", str(PARTS_DIR / "bolt.ply")]) == 2
    assert "says family 'bolt' but 'connecting_rod' was asked for" in capsys.readouterr().err


def test_make_and_show(tmp_path, capsys):
    assert main(["parts", "make", "--out", str(tmp_path / "parts")]) == 0
    assert sorted(p.name for p in (tmp_path / "parts").iterdir()) == sorted(p.name for p in PARTS_DIR.iterdir() if not p.name.startswith("."))
    png = tmp_path / "rod.png"
    assert main(["parts", "show", str(tmp_path / "parts" / "rod_B.ply"), "--out", str(png), "--size", "150"]) == 0
    import cv2

    img = cv2.imread(str(png))
    assert img is not None and img.shape[1] == 4 * 150
    # the function colours are in the picture
    px = img.reshape(-1, 3).astype(int)  # BGR
    blue = ((px[:, 0] > 120) & (px[:, 1] < 40) & (px[:, 2] < 40)).sum()
    yellow = ((px[:, 0] < 60) & (px[:, 1] > 120) & (px[:, 2] > 120)).sum()
    assert blue > 100 and yellow > 100
    assert main(["parts", "show", str(tmp_path / "none.ply")]) == 2


def test_a_repaint_under_a_stale_sidecar_is_refused_then_relabel_keeps_the_meta(tmp_path, capsys):
    import json

    from funcbin import labels
    from funcbin.errors import UserError
    from funcbin.labels import taxonomy
    from funcbin.labels.partio import palette_colors

    part = labels.load_part(PARTS_DIR / "rod_A.ply")
    side = tmp_path / "rod.labels.json"
    shutil.copy(PARTS_DIR / "rod_A.labels.json", side)
    before = side.read_bytes()
    # the small-end ring repainted as bar, the vertex count unchanged
    vf = part.vertex_function.copy()
    ring = part.vertex_region == part.region("small_end_ring").id
    vf[ring] = taxonomy.function_id("grasping")
    trimesh.Trimesh(part.mesh.vertices, part.mesh.faces, vertex_colors=palette_colors(vf),
                    process=False).export(tmp_path / "rod.ply")
    with pytest.raises(UserError, match=rf"{int(ring.sum())} vertices of rod\.ply are painted another function"):
        labels.load_part(tmp_path / "rod.ply")
    assert side.read_bytes() == before  # the refusal keeps the sidecar as it was
    assert main(["parts", "relabel", str(tmp_path / "rod.ply")]) == 0
    back = labels.load_part(tmp_path / "rod.ply")
    assert np.array_equal(back.vertex_function, vf)
    old = json.loads(before)
    assert (back.name, back.family, back.meta) == (old["name"], old["family"], old["meta"])
