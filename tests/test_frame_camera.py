"""Camera files (funcbin.frame.read_camera): every format a cell's calibration comes in reads
to one K, and every broken file is one UserError naming the file and the key."""

import json

import numpy as np
import pytest

from funcbin.errors import UserError
from funcbin.frame import read_camera

K_CV = [[600.0, 0.0, 319.5], [0.0, 601.0, 239.5], [0.0, 0.0, 1.0]]  # OpenCV/ROS convention
K_FUNCBIN = [[600.0, 0.0, 320.0], [0.0, 601.0, 240.0], [0.0, 0.0, 1.0]]  # centres at +0.5
T = [[1.0, 0.0, 0.0, 0.1], [0.0, -1.0, 0.0, 0.2], [0.0, 0.0, -1.0, 0.7], [0.0, 0.0, 0.0, 1.0]]


def _filestorage(path, **values):
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in values.items():
        fs.write(k, np.asarray(v, np.float64) if isinstance(v, list) else v)
    fs.release()
    return path


def _good_files(tmp_path):
    flat = sum(K_CV, [])
    ros = tmp_path / "camera_info.yaml"  # camera_calibration's output
    ros.write_text(
        f"image_width: 640\nimage_height: 480\ncamera_name: cell\ncamera_matrix: {{rows: 3, "
        f"cols: 3, data: {flat}}}\ndistortion_model: plumb_bob\n"
        "distortion_coefficients: {rows: 1, cols: 5, data: [0, 0, 0, 0, 0]}\n"
        f"T_world_cam: {T}\n"
    )
    ros2 = tmp_path / "camera_info_ros2.yaml"  # `ros2 topic echo` of a sensor_msgs/CameraInfo
    ros2.write_text(
        "header: {stamp: {sec: 0, nanosec: 0}, frame_id: cam}\nheight: 480\nwidth: 640\n"
        f"distortion_model: plumb_bob\nd: [0.0, 0.0, 0.0, 0.0, 0.0]\nk: {flat}\n"
        "r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]\n"
        "p: [600.0, 0.0, 319.5, 0.0, 0.0, 601.0, 239.5, 0.0, 0.0, 0.0, 1.0, 0.0]\n"
    )
    ocv = _filestorage(
        tmp_path / "calib.yml", image_width=640, image_height=480, camera_matrix=K_CV, T_world_cam=T
    )
    ocv_json = _filestorage(
        tmp_path / "calib.json", image_width=640, image_height=480, camera_matrix=K_CV
    )
    plain = tmp_path / "plain.json"
    plain.write_text(
        json.dumps({"fx": 600, "fy": 601, "cx": 319.5, "cy": 239.5, "width": 640.0, "height": 480})
    )
    return [(ros, True), (ros2, False), (ocv, True), (ocv_json, False), (plain, False)]


def test_every_camera_format_reads_to_funcbins_K_size_and_pose(tmp_path):
    for path, has_pose in _good_files(tmp_path):
        cam = read_camera(path)
        assert np.allclose(cam["K"], K_FUNCBIN), path.name
        assert (cam["width"], cam["height"]) == (640, 480), path.name
        assert type(cam["width"]) is int and type(cam["height"]) is int, path.name
        if has_pose:
            assert np.allclose(cam["T_world_cam"], T), path.name
        else:
            assert cam["T_world_cam"] is None, path.name


FS = (
    "%YAML:1.0\n---\nimage_width: {w}\nimage_height: 480\ncamera_matrix: !!opencv-matrix\n"
    "   rows: {rows}\n   cols: 3\n   dt: d\n   data: [ {data} ]\n"
)
FS_OK = dict(w=640, rows=3, data="600., 0., 319.5, 0., 601., 239.5, 0., 0., 1.")
PLAIN = "fx: 600\nfy: 601\ncx: 319.5\ncy: 239.5\n"

# (file name, text, what the message must name besides the file)
BAD = [
    ("k_words.yaml", "k: [a, b, c, d, e, f, g, h, i]\nwidth: 640\nheight: 480\n", "k must hold 9"),
    ("k_string.yaml", "k: '600 0 319.5 0 601 239.5 0 0 1'\n", "k must hold 9"),
    ("k_eight.yaml", "k: [600, 0, 319.5, 0, 601, 239.5, 0, 0]\n", "k must hold 9"),
    ("fx_word.yaml", "fx: fast\nfy: 601\ncx: 319.5\ncy: 239.5\n", "fx: 'fast'"),
    ("fx_list.yaml", "fx: 600\nfy: 601\ncx: [1, 2]\ncy: 239.5\n", "cx: "),
    ("fx_nan.yaml", "fx: .nan\nfy: 601\ncx: 319.5\ncy: 239.5\n", "fx: "),
    (
        "fx_neg.yaml",
        "fx: -600\nfy: 601\ncx: 319.5\ncy: 239.5\n",
        "fx, fy: fx and fy must be positive",
    ),
    ("K_ragged.yaml", "K: [[600, 0, 319.5], [0, 601], [0, 0, 1, 0]]\n", "K must hold 9"),
    ("K_inf.json", '{"K": [[600, 0, Infinity], [0, 601, 239.5], [0, 0, 1]]}', "K: holds NaN"),
    ("K_row.yaml", "K: [[600, 0, 319.5], [0, 601, 239.5], [0, 0, 0]]\n", "K: the last row"),
    (
        "K_rows.yaml",
        "camera_matrix: {rows: 2, cols: 3, data: [600, 0, 319.5, 0, 601, 239.5]}\n",
        "camera_matrix: rows 2",
    ),
    ("width_word.yaml", PLAIN + "width: wide\nheight: 480\n", "width: 'wide'"),
    ("width_neg.yaml", PLAIN + "width: -640\nheight: 480\n", "width: -640"),
    ("height_zero.yaml", PLAIN + "width: 640\nheight: 0\n", "height: 0"),
    ("width_frac.yaml", PLAIN + "width: 640.5\nheight: 480\n", "width: 640.5"),
    ("width_bool.yaml", PLAIN + "width: true\nheight: 480\n", "width: True"),
    ("width_huge.yaml", PLAIN + "width: 100000000000000000000\nheight: 480\n", "width: 1000"),
    ("width_alone.yaml", PLAIN + "width: 640\n", "height: missing"),
    ("too_many_px.yaml", PLAIN + "width: 8000\nheight: 8000\n", "width, height: 8000 x 8000"),
    ("T_word.yaml", PLAIN + "T_world_cam: identity\n", "T_world_cam must hold 16"),
    (
        "T_nan.yaml",
        PLAIN + f"T_world_cam: {T[:3] + [[0, 0, '.nan', 1]]}\n".replace("'", ""),
        "T_world_cam: holds NaN",
    ),
    (
        "T_inf.json",
        json.dumps(
            {
                "fx": 600,
                "fy": 601,
                "cx": 319.5,
                "cy": 239.5,
                "T_world_cam": [[float("inf")] + r[1:] for r in T],
            }
        ),
        "T_world_cam: holds NaN",
    ),
    ("T_3x4.yaml", PLAIN + f"T_world_cam: {T[:3]}\n", "T_world_cam must hold 16"),
    (
        "T_scaled.yaml",
        PLAIN + f"T_world_cam: {(2 * np.array(T)).tolist()}\n",
        "T_world_cam must be a 4 x 4 rigid",
    ),
    ("fs_truncated.yml", FS.format(**FS_OK)[:150], "FileStorage file (line"),
    (
        "fs_rows.yml",
        FS.format(**{**FS_OK, "rows": 2}),
        "camera_matrix: not a readable opencv-matrix",
    ),
    (
        "fs_words.yml",
        FS.format(**{**FS_OK, "data": "600., 0., abc, 0., 601., 239.5, 0., 0., 1."}),
        "camera_matrix: not a readable opencv-matrix",
    ),
    ("fs_width.yml", FS.format(**{**FS_OK, "w": "wide"}), "image_width: 'wide'"),
    ("nested.json", "[" * 100000 + "]" * 100000, "not valid JSON"),
    ("list.yaml", "- 600\n- 601\n", "a camera file is a mapping"),
    ("empty.yaml", "", "a camera file is a mapping"),
]


@pytest.mark.parametrize("name, text, key", BAD, ids=[b[0] for b in BAD])
def test_a_broken_camera_file_is_one_line_naming_the_file_and_the_key(tmp_path, name, text, key):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(UserError) as e:
        read_camera(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and key in msg, msg
    assert "\n" not in msg and len(msg) < 300, msg


def test_the_cli_refuses_a_broken_camera_in_one_line_before_loading_a_model(
    tmp_path, monkeypatch, capsys
):
    pytest.importorskip("fastapi")
    pytest.importorskip("uvicorn")
    from funcbin.api import Estimator
    from funcbin.cli import main

    def no_load(*a, **k):
        raise AssertionError("the model was loaded before the camera was checked")

    monkeypatch.setattr(Estimator, "load", no_load)
    bad = tmp_path / "bad.yaml"
    bad.write_text(PLAIN + "T_world_cam: identity\n")
    assert main(["serve", "--model", str(tmp_path / "model.pt"), "--camera", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(bad) in err and "T_world_cam" in err, err
