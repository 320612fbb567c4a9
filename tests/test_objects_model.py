"""The objects (whole-part) model: trains and exports like the function model, and its
masks feed the estimator's object term (w3 = 1) and the "without function" baseline."""

import json

import pytest

from funcbin.cli import main

# a few dozen steps leave the tiny models' mask probabilities low: they cut at 0.3 (exported
# in model.json, so the estimator and the service use the same cut)
MASK_CUT = 0.3
TINY_MODEL = {"arch": "resnet18_fpn_tiny", "min_size": 120, "max_size": 160,
              "anchor_sizes": [8, 16, 32, 64, 128], "rpn_batch_size_per_image": 64,
              "box_batch_size_per_image": 64}


def _train(tiny_dataset, out, task: str):
    import torch

    from funcbin.train.data import AugConfig
    from funcbin.train.model import ModelConfig
    from funcbin.train.train import DataConfig, OptimConfig, TrainConfig
    from funcbin.train.train import main as train

    torch.set_num_threads(1)
    cfg = TrainConfig(seed=0, epochs=4, device="cpu", amp=False, eval_every=4,
                      model=ModelConfig(**TINY_MODEL, mask_threshold=MASK_CUT),
                      data=DataConfig(task=task, batch_size=2, repeat=8, val_split="train", max_val_images=2,
                                      aug=AugConfig(hflip=0.0, vflip=0.0, rot90=0.0)),
                      optim=OptimConfig(name="adamw", lr=0.002, warmup_steps=5, clip_grad_norm=10.0))
    return train(cfg, tiny_dataset, out, show_progress=False)


@pytest.fixture(scope="module")
def models(tiny_dataset, tmp_path_factory):
    d = tmp_path_factory.mktemp("models")
    for task in ("functions", "objects"):
        _train(tiny_dataset, d / task, task)
        assert main(["export", "--checkpoint", str(d / task / "last.pt"), "--out", str(d / f"{task}.pt"),
                     "--dataset", str(tiny_dataset), "--samples", "1"]) == 0
    return d / "functions.pt", d / "objects.pt"


def test_objects_model_exports_whole_part_categories(models, tiny_dataset):
    from funcbin import infer
    from funcbin.datagen.io import load_frame
    from funcbin.estimator.sources import model_objects

    meta = json.loads(models[1].with_suffix(".json").read_text())
    assert meta["task"] == "objects" and meta["mask_threshold"] == MASK_CUT
    assert [c["name"] for c in meta["categories"]] == ["connecting_rod"]
    # its detections become the estimator's object masks: frame-sized, scored, above min_score
    fr = load_frame(tiny_dataset, 0, 0)
    objs = model_objects(infer.load(str(models[1])), fr["depth_m"], None, 0.3)
    assert objs and all(o["mask"].shape == fr["depth_m"].shape and o["score"] >= 0.3 for o in objs)


def test_estimate_eval_runs_w3_and_the_baseline_on_model_masks(models, tiny_dataset, tmp_path, capsys):
    fn, ob = models
    cfg = tmp_path / "e.yaml"
    cfg.write_text("weights: {w3: 1.0}\nmin_score: 0.3\n")
    rc = main(["estimate-eval", "--model", str(fn), "--objects-model", str(ob), "--dataset", str(tiny_dataset),
               "--split", "train", "--limit", "2", "--config", str(cfg), "--out", str(tmp_path / "ev")])
    assert rc == 0
    res = json.loads((tmp_path / "ev.json").read_text())
    rows = res["rows"]
    assert set(rows) == {"function", "baseline"} and all(len(r) == 2 for r in rows.values())
    # both ran on the models' masks (a tiny model's: estimates or their reasons, never "no
    # object masks"); what they score on a real model is in README's figures
    for r in rows["baseline"] + rows["function"]:
        assert r["metrics"] is not None or ("needs object masks" not in r["error"] and r["error"]), r


@pytest.fixture(scope="module")
def joint_model(tiny_dataset, tmp_path_factory):
    d = tmp_path_factory.mktemp("joint")
    _train(tiny_dataset, d / "joint", "joint")
    assert main(["export", "--checkpoint", str(d / "joint" / "last.pt"), "--out", str(d / "joint.pt"),
                 "--dataset", str(tiny_dataset), "--samples", "1"]) == 0
    return d / "joint.pt"


def test_a_joint_model_gives_function_and_whole_part_masks_from_one_pass(joint_model, tiny_dataset):
    from funcbin import infer
    from funcbin.datagen.io import load_frame
    from funcbin.estimator.sources import joint, model_masks, model_objects, objects_source
    from funcbin.labels import taxonomy

    meta = json.loads(joint_model.with_suffix(".json").read_text())
    assert meta["task"] == "joint"
    assert meta["categories"] == taxonomy.joint_categories("connecting_rod")
    assert [c["name"] for c in meta["categories"]][-1] == "connecting_rod"
    pred = infer.load(str(joint_model))
    assert joint(pred) and objects_source(pred, None) is pred

    calls = []

    class Counting:  # the loaded model, counting its forward passes
        categories, mask_threshold = pred.categories, pred.mask_threshold

        def __call__(self, depth, score_threshold=0.0):
            calls.append(1)
            return pred(depth, score_threshold=score_threshold)

    fr = load_frame(tiny_dataset, 0, 0)
    c = Counting()
    raw = pred(fr["depth_m"], score_threshold=0.05)
    fn, ob = model_masks(c, fr["depth_m"], None, 0.05), model_objects(c, fr["depth_m"], None, 0.05)
    assert len(calls) == 1, "the functions and the objects of one frame took two passes"
    # every detection goes to exactly one reader, by its category's kind
    n_obj = sum(int(lab) == 6 for lab in raw["labels"])
    assert len(ob) == n_obj and len(fn) == len(raw["labels"]) - n_obj
    assert all(m["category"] != "connecting_rod" for m in fn)


def test_estimate_eval_with_a_joint_model_alone_runs_w3_and_the_baseline(joint_model, tiny_dataset, tmp_path):
    cfg = tmp_path / "e.yaml"
    cfg.write_text("weights: {w3: 1.0}\nmin_score: 0.05\n")
    rc = main(["estimate-eval", "--model", str(joint_model), "--dataset", str(tiny_dataset),
               "--split", "train", "--limit", "2", "--config", str(cfg), "--out", str(tmp_path / "ev")])
    assert rc == 0
    rows = json.loads((tmp_path / "ev.json").read_text())["rows"]
    for r in rows["baseline"] + rows["function"]:
        assert r["metrics"] is not None or ("needs object masks" not in r["error"] and r["error"]), r
    # its COCO evaluation scores both kinds of category against both annotation files
    assert main(["evaluate", "--model", str(joint_model), "--dataset", str(tiny_dataset), "--split", "train",
                 "--json", str(tmp_path / "coco.json")]) == 0
    per_cat = json.loads((tmp_path / "coco.json").read_text())["segm"]["per_category"]
    gt = {n: json.loads((tiny_dataset / f"annotations/{t}_train.json").read_text())["annotations"]
          for n, t in (("connecting_rod", "objects"), ("grasping", "functions"))}
    assert per_cat["connecting_rod"]["gt"] == len(gt["connecting_rod"])
    assert per_cat["grasping"]["gt"] == sum(a["category_id"] == 1 and not a.get("iscrowd") for a in gt["grasping"])


# ------------------------------------------------------------------ a real camera frame


def _camera_files(tmp_path, K, w, h):
    """The frame's intrinsics as ROS camera_info, OpenCV FileStorage and plain JSON (all in
    the OpenCV convention: pixel centres at integers)."""
    import cv2
    import numpy as np

    Kc = np.array(K, dtype=np.float64)
    Kc[0, 2] -= 0.5
    Kc[1, 2] -= 0.5
    ros = tmp_path / "camera_info.yaml"
    ros.write_text(f"image_width: {w}\nimage_height: {h}\ncamera_name: cell\n"
                   f"camera_matrix: {{rows: 3, cols: 3, data: {Kc.ravel().tolist()}}}\n"
                   "distortion_model: plumb_bob\ndistortion_coefficients: {rows: 1, cols: 5, data: [0, 0, 0, 0, 0]}\n")
    ocv = tmp_path / "calib.yml"
    fs = cv2.FileStorage(str(ocv), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", w)
    fs.write("image_height", h)
    fs.write("camera_matrix", Kc)
    fs.release()
    plain = tmp_path / "plain.json"
    plain.write_text(json.dumps({"fx": Kc[0, 0], "fy": Kc[1, 1], "cx": Kc[0, 2], "cy": Kc[1, 2],
                                 "width": w, "height": h}))
    return ros, ocv, plain


class GroundTruthModel:
    """Stands in for an exported model on one frame: returns that frame's ground-truth
    regions (or whole parts) as detections, whatever depth it is given. The frame path's
    tests are about reading depth and cameras, not about a model's quality."""

    mask_threshold = 0.5

    def __init__(self, dataset, scene, frame, objects: bool):
        from funcbin.estimator.sources import OracleMasks
        from funcbin.labels import taxonomy

        masks, objs = OracleMasks(dataset)(scene, frame)
        self.categories = (taxonomy.object_categories(["connecting_rod"]) if objects
                           else taxonomy.categories("connecting_rod"))
        ids = {c["name"]: c["id"] for c in self.categories}
        items = objs if objects else masks
        self.det = {"labels": [1 if objects else ids[m["category"]] for m in items],
                    "scores": [0.99] * len(items), "masks": [m["mask"].astype("float32") for m in items]}

    def __call__(self, depth, score_threshold=0.0):
        return self.det


def _frame_setup(tiny_dataset):
    from funcbin.api import Estimator
    from funcbin.datagen.io import load_frame
    from funcbin.estimator.config import load_config

    man = json.loads((tiny_dataset / "dataset.json").read_text())
    scene = man["splits"]["train"][0]
    fr = load_frame(tiny_dataset, scene, 0)
    est = Estimator(GroundTruthModel(tiny_dataset, scene, 0, False), GroundTruthModel(tiny_dataset, scene, 0, True),
                    load_config(None, weights={"w3": 1.0}))
    return man, scene, fr, est


def test_a_camera_frame_gives_the_estimate_the_dataset_path_gives(tiny_dataset, tmp_path):
    import cv2
    import numpy as np

    from funcbin.depth import encode_u8
    from funcbin.estimator.estimate import estimate
    from funcbin.estimator.sources import model_masks, model_objects

    man, scene, fr, est = _frame_setup(tiny_dataset)
    h, w = fr["depth_m"].shape

    ref = estimate(fr["depth_m"], fr["K"], model_masks(est.predictor, fr["depth_m"], None, 0.5), est.cfg,
                   fr["T_world_cam"], objects=model_objects(est.objects_predictor, fr["depth_m"], None, 0.5),
                   mask_source="model")["candidates"]
    assert ref, "ground-truth masks gave no estimate on this frame"
    png = tmp_path / "frame.png"
    cv2.imwrite(str(png), cv2.imread(str(tiny_dataset / f"scenes/{scene:06d}/f00.depth.png"), -1))
    np.save(tmp_path / "frame.npy", fr["depth_m"])
    cv2.imwrite(str(tmp_path / "frame.tiff"), fr["depth_m"].astype(np.float32))
    lo, hi = man["encoding"]["p_min_m"], man["encoding"]["p_max_m"]
    cv2.imwrite(str(tmp_path / "eq1.png"), encode_u8(fr["depth_m"], lo, hi))
    cams = _camera_files(tmp_path, fr["K"], w, h)
    cases = [(png, cams[0], {}, 1e-3), (tmp_path / "frame.npy", cams[1], {}, 1e-3),
             (tmp_path / "frame.tiff", cams[2], {}, 1e-3),
             # eq. 1's 8-bit steps are (p_max - p_min) / 255 = 1.4 mm of depth
             (tmp_path / "eq1.png", cams[0], {"encoding": "eq1", "u8_range_m": (lo, hi)}, 3e-3)]
    for depth, cam, opts, tol in cases:
        got = est(depth, cam, top=3, **opts)["candidates"]
        assert 1 <= len(got) <= 3, depth
        for key in ("G", "A"):
            d = np.linalg.norm(np.subtract(got[0][key]["position_cam"], ref[0][key]["position_cam"]))
            assert d <= tol, (depth.name, key, d)


def test_estimate_depth_cli_writes_the_ranked_candidates(models, tiny_dataset, tmp_path, capsys):
    import cv2

    from funcbin.datagen.io import load_frame

    fn, ob = models
    fr = load_frame(tiny_dataset, 0, 0)
    h, w = fr["depth_m"].shape
    png = tmp_path / "cam0.png"
    cv2.imwrite(str(png), cv2.imread(str(tiny_dataset / "scenes/000000/f00.depth.png"), -1))
    ros = _camera_files(tmp_path, fr["K"], w, h)[0]
    out = tmp_path / "o"
    assert main(["estimate", "--model", str(fn), "--objects-model", str(ob), "--depth", str(png),
                 "--camera", str(ros), "--top", "2", "--out", str(out)]) == 0
    res = json.loads((out / "cam0.estimate.json").read_text())
    assert (out / "cam0.estimate.png").is_file()
    assert len(res["candidates"]) <= 2 and (res["candidates"] or res["reason"])
    assert res["source"] == {"depth": str(png), "camera": str(ros)}
    # the cell file's camera (a path relative to the cell file) stands in for --camera
    (tmp_path / "cell.yaml").write_text(f"camera: {ros.name}\n")
    assert main(["estimate", "--model", str(fn), "--objects-model", str(ob), "--depth", str(png),
                 "--cell", str(tmp_path / "cell.yaml"), "--top", "2", "--out", str(tmp_path / "oc")]) == 0
    assert json.loads((tmp_path / "oc" / "cam0.estimate.json").read_text())["candidates"] == res["candidates"]
    # a frame and a camera of different sizes: one line, exit 2
    (tmp_path / "small.yaml").write_text("fx: 100\nfy: 100\ncx: 40\ncy: 30\nwidth: 80\nheight: 60\n")
    assert main(["estimate", "--model", str(fn), "--depth", str(png), "--camera", str(tmp_path / "small.yaml"),
                 "--out", str(tmp_path / "o2")]) == 2
    assert "the camera file says 80 x 60" in capsys.readouterr().err


def test_ambiguous_or_wrong_frames_are_refused_with_the_fix(tmp_path):
    import cv2
    import numpy as np

    from funcbin.errors import UserError
    from funcbin.frame import check_frame, read_camera, read_depth

    d = np.full((48, 64), 0.7, np.float32)
    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((48, 64, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "u8.png"), np.full((48, 64), 100, np.uint8))
    np.save(tmp_path / "mm.npy", d * 1000)
    cases = [(tmp_path / "rgb.png", "3 channels"), (tmp_path / "u8.png", "8-bit depth is ambiguous"),
             (tmp_path / "mm.npy", "look like millimetres")]
    for path, why in cases:
        with pytest.raises(UserError, match=why):
            read_depth(path)
    (tmp_path / "c.yaml").write_text("fx: 500\nfy: 500\ncx: 319.5\ncy: 239.5\nwidth: 640\nheight: 480\n")
    cam = read_camera(tmp_path / "c.yaml")
    assert cam["K"][0, 2] == 320.0 and cam["K"][1, 2] == 240.0  # OpenCV centres -> funcbin's
    with pytest.raises(UserError, match="64 x 48 px, but the camera file says 640 x 480"):
        check_frame(d, cam)
    (tmp_path / "n.yaml").write_text("width: 640\n")
    with pytest.raises(UserError, match="no intrinsics"):
        read_camera(tmp_path / "n.yaml")


# ------------------------------------------------------------------ the service


@pytest.fixture(scope="module")
def server(tiny_dataset):
    """``funcbin serve``'s app on a real socket (uvicorn in a thread), stopped after."""
    import socket
    import threading
    import time

    uvicorn = pytest.importorskip("uvicorn")
    from funcbin.serve import make_app

    _, scene, fr, est = _frame_setup(tiny_dataset)
    h, w = fr["depth_m"].shape
    cam = {"K": fr["K"], "width": w, "height": h, "T_world_cam": fr["T_world_cam"]}
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    srv = uvicorn.Server(uvicorn.Config(make_app(est, cam, max_bytes=64 << 10), host="127.0.0.1", port=port,
                                        log_level="warning"))
    t = threading.Thread(target=srv.run, daemon=True)
    t.start()
    deadline = time.time() + 30
    while not srv.started and time.time() < deadline:
        time.sleep(0.05)
    assert srv.started
    yield f"http://127.0.0.1:{port}", est, cam, tiny_dataset / f"scenes/{scene:06d}/f00.depth.png"
    srv.should_exit = True
    t.join(timeout=10)


def _post(url: str, data: bytes):
    import urllib.error
    import urllib.request

    req = urllib.request.Request(url, data=data, method="POST", headers={"Content-Type": "application/octet-stream"})
    try:
        with urllib.request.urlopen(req, timeout=120) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def test_the_service_answers_what_the_api_answers_also_for_two_at_once(server):
    import urllib.request
    from concurrent.futures import ThreadPoolExecutor

    url, est, cam, png = server
    with urllib.request.urlopen(url + "/health", timeout=10) as r:
        assert r.status == 200 and json.loads(r.read())["objects_model"] is True
    with urllib.request.urlopen(url + "/openapi.json", timeout=10) as r:
        assert "/estimate" in json.loads(r.read())["paths"]
    want = json.loads(json.dumps(est(png, cam, top=3)))  # as JSON carries it
    assert want["candidates"], "nothing to compare on this frame"
    data = png.read_bytes()
    with ThreadPoolExecutor(2) as ex:
        answers = list(ex.map(lambda _: _post(url + "/estimate?top=3", data), range(2)))
    for status, body in answers:
        assert status == 200 and body["candidates"] == want["candidates"]


def test_the_service_refuses_a_bad_or_oversized_upload_with_the_cli_message(server):
    import cv2
    import numpy as np

    url = server[0]
    ok, rgb = cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))
    status, body = _post(url + "/estimate", rgb.tobytes())
    assert status == 400 and "3 channels; a depth frame has one" in body["error"]
    status, body = _post(url + "/estimate", b"not an image")
    assert status == 400 and "not a PNG, TIFF or .npy" in body["error"]
    # over the 64 KiB limit the fixture sets; small enough that the loopback socket takes the
    # whole body before the server answers (a bigger one races the early 413: broken pipe)
    status, _ = _post(url + "/estimate", b"\0" * (100 << 10))
    assert status == 413
