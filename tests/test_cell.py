"""The cell file: one description of camera, gripper and bin that every stage reads."""

import json

import numpy as np
import pytest

from funcbin.cell import load_cell
from funcbin.errors import UserError

CELL = """camera: {fx: 600.0, fy: 601.0, cx: 319.5, cy: 239.5, width: 640, height: 480}
camera_height_m: 0.72
gripper: {opening_m: 0.11, finger_width_m: 0.03, finger_thickness_m: 0.012, finger_length_m: 0.05,
          palm_size_m: [0.14, 0.07, 0.09]}
bin: {inner_size_m: [0.5, 0.35], wall_height_m: 0.15}
part_density_kg_m3: 2700
"""


@pytest.fixture
def cell(tmp_path):
    p = tmp_path / "cell.yaml"
    p.write_text(CELL)
    return p


def test_every_stage_takes_the_cells_gripper_camera_and_bin(cell, tmp_path):
    from funcbin.assembly.config import load_trials_config
    from funcbin.datagen.config import load_config as dataset_config
    from funcbin.estimator.config import load_config as estimator_config

    c = load_cell(cell)
    # the camera in funcbin's convention (pixel centres at +0.5), as funcbin.frame reads any camera file
    assert np.allclose(c.camera["K"], [[600, 0, 320], [0, 601, 240], [0, 0, 1]])
    # the estimator: the cell's gripper over the YAML's, the YAML's other gripper keys kept
    y = tmp_path / "est.yaml"
    y.write_text("gripper: {opening_m: 0.05, insertion_depth_m: 0.03}\n")
    e = estimator_config(y, cell=c)
    assert (e.gripper.opening_m, e.gripper.finger_width_m, e.gripper.palm_width_m) == (0.11, 0.03, 0.14)
    assert e.gripper.insertion_depth_m == 0.03
    # the dataset renders for the cell's camera and bin
    d = dataset_config(None, cell=c)
    assert (d.camera.width, d.camera.height, d.camera.fx, d.camera.fy, d.camera.height_m) == (640, 480, 600, 601, 0.72)
    assert (d.camera.cx, d.camera.cy) == (320.0, 240.0)
    assert d.bin.inner_size_m == [0.5, 0.35] and d.bin.wall_height_m == 0.15
    # the trials simulate the cell's gripper and bin and estimate with its gripper
    t = load_trials_config(None, cell=c)
    assert (t.trial.gripper.stroke_m, t.trial.gripper.pad_width_m, list(t.trial.gripper.palm_size_m)) == \
        (0.11, 0.03, [0.14, 0.07, 0.09])
    assert t.pile.inner_size_m == [0.5, 0.35] and t.estimator_overrides["gripper"]["opening_m"] == 0.11
    # one material: the dataset's piles and the trials' parts and piles weigh the same
    assert d.physics.density_kg_m3 == t.trial.part_density_kg_m3 == t.pile.density_kg_m3 == 2700


def test_a_camera_file_beside_the_cell_is_read_relative_to_it(tmp_path):
    (tmp_path / "cam").mkdir()
    (tmp_path / "cam" / "camera_info.yaml").write_text(
        "image_width: 320\nimage_height: 240\ncamera_matrix: {rows: 3, cols: 3, data: [300, 0, 159.5, 0, 300, 119.5, 0, 0, 1]}\n")
    (tmp_path / "cell.yaml").write_text("camera: cam/camera_info.yaml\n")
    c = load_cell(tmp_path / "cell.yaml")
    assert (c.camera["width"], c.camera["height"]) == (320, 240) and c.camera["K"][0, 2] == 160.0
    assert c.gripper.opening_m == 0.085  # the 2F-85 when the cell does not say


@pytest.mark.parametrize("text, msg", [
    ("gripper: {opening: 0.1}\n", "unknown key gripper.opening"),
    ("gripper: {opening_m: 85}\n", "gripper.opening_m: 85"),
    ("camera: nowhere.yaml\n", "camera file not found"),
    ("camera: {fx: 600}\n", "camera: no intrinsics"),
    ("bin: {inner_size_m: [0.4]}\n", "bin.inner_size_m"),
    ("part_density_kg_m3: 7.8\n", "part_density_kg_m3: 7.8"),
])
def test_bad_cell_files_are_refused_with_the_key(tmp_path, text, msg):
    p = tmp_path / "cell.yaml"
    p.write_text(text)
    with pytest.raises(UserError, match=msg):
        load_cell(p)


def test_dataset_cli_renders_for_the_cells_camera(cell, tmp_path, capsys):
    from funcbin.cli import main

    # an unknown key is one line and exit 2 before anything is written
    bad = tmp_path / "bad.yaml"
    bad.write_text("lens: wide\n")
    assert main(["dataset", "--cell", str(bad), "--scenes", "1", "--out", str(tmp_path / "d")]) == 2
    assert "unknown key lens" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()
    one = tmp_path / "one.yaml"  # one frame of an empty bin: the cheapest dataset (0 scenes is refused)
    one.write_text("scenes: 1\nparts: [rod_A]\nparts_per_scene: [0, 0]\nviews_per_pile: 1\n"
                   "picking_steps: 0\nsplits: {train: 1.0}\n")
    assert main(["dataset", "--cell", str(cell), "--config", str(one), "--out", str(tmp_path / "d"),
                 "--no-progress"]) == 0
    cfg = json.loads((tmp_path / "d" / "config.json").read_text())
    assert cfg["camera"]["fx"] == 600.0 and cfg["bin"]["inner_size_m"] == [0.5, 0.35]
