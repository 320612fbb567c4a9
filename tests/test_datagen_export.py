"""`funcbin dataset export`: COCO, YOLO and BOP layouts that stock tools read unchanged."""

import json

import numpy as np
import pytest

from funcbin.cli import main


@pytest.fixture(scope="module")
def exports(tiny_dataset, tmp_path_factory):
    d = tmp_path_factory.mktemp("exports")
    for fmt in ("coco", "yolo", "bop"):
        assert main(["dataset", "export", str(tiny_dataset), "--format", fmt, "--out", str(d / fmt),
                     "--no-progress"]) == 0
    return d


def _native(tiny_dataset, task, split):
    return json.loads((tiny_dataset / "annotations" / f"{task}_{split}.json").read_text())


def test_coco_export_reads_through_frpyobjects_and_the_stock_image_loaders(exports, tiny_dataset):
    import cv2
    from PIL import Image
    from pycocotools import mask as mask_utils

    from funcbin.depth import encode_u8, read_depth_png

    man = json.loads((tiny_dataset / "dataset.json").read_text())
    lo, hi = man["encoding"]["p_min_m"], man["encoding"]["p_max_m"]
    out = exports / "coco"
    for split in ("train", "val", "test"):
        for task, stem in (("functions", "instances"), ("objects", "objects")):
            native = _native(tiny_dataset, task, split)
            got = json.loads((out / "annotations" / f"{stem}_{split}.json").read_text())
            assert len(got["annotations"]) == len(native["annotations"]) > 0
            for a, b in zip(got["annotations"], native["annotations"], strict=True):
                im = next(i for i in got["images"] if i["id"] == a["image_id"])
                # torchvision references' ConvertCocoPolysToMask: frPyObjects, then decode
                m = mask_utils.decode(mask_utils.frPyObjects(a["segmentation"], im["height"], im["width"]))
                assert np.array_equal(m, mask_utils.decode(b["segmentation"]))
                assert (a["part_id"], a.get("region")) == (b["part_id"], b.get("region"))
        native = _native(tiny_dataset, "functions", split)
        got = json.loads((out / "annotations" / f"instances_{split}.json").read_text())
        for im, src in zip(got["images"], native["images"], strict=True):
            want = encode_u8(read_depth_png(tiny_dataset / src["file_name"], ""), lo, hi)
            path = out / "images" / split / im["file_name"]
            assert np.array_equal(np.asarray(Image.open(path).convert("RGB")), np.repeat(want[:, :, None], 3, 2))
            assert np.array_equal(cv2.imread(str(path)), np.repeat(want[:, :, None], 3, 2))
            assert (out / im["depth_file"]).read_bytes() == (tiny_dataset / src["file_name"]).read_bytes()
    # the torchvision reference's fixed names lead to the same files
    assert (out / "train2017").resolve() == (out / "images" / "train").resolve()
    assert (out / "annotations" / "instances_val2017.json").read_bytes() == \
        (out / "annotations" / "instances_val.json").read_bytes()


def test_yolo_polygons_fill_back_to_the_masks_rings_with_their_holes(exports, tiny_dataset):
    import cv2
    from pycocotools import mask as mask_utils

    out = exports / "yolo"
    assert "names:" in (out / "data.yaml").read_text()
    ious, holes = [], 0
    for split in ("train", "val"):
        native = _native(tiny_dataset, "functions", split)
        for im in native["images"]:
            from funcbin.datagen.export import image_name

            lines = (out / "labels" / split / image_name(im["file_name"]).replace(".png", ".txt")).read_text().splitlines()
            anns = [a for a in native["annotations"] if a["image_id"] == im["id"] and not a.get("iscrowd")]
            assert len(lines) == len(anns)
            for a, line in zip(anns, lines, strict=True):
                cls, *xy = line.split()
                assert int(cls) == a["category_id"] - 1
                poly = np.array(xy, float).reshape(-1, 2) * (im["width"], im["height"])
                m = np.zeros((im["height"], im["width"]), np.uint8)
                cv2.fillPoly(m, [np.rint(poly).astype(np.int32)], 1)  # what a YOLO trainer does
                g = mask_utils.decode(a["segmentation"]).astype(bool)
                m = m.astype(bool)
                n_out, _ = cv2.findContours(g.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
                n_all, _ = cv2.findContours(g.astype(np.uint8), cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
                assert not (g & ~m).any(), "a region pixel was lost"
                if len(n_out) == 1:  # one piece (a ring with its hole, a bar): the fill is the mask
                    ious.append((m & g).sum() / (m | g).sum())
                    holes += len(n_all) > 1
    assert holes > 10, "too few rings with a visible hole to check"
    assert min(ious) >= 0.95, min(ious)


def test_bop_poses_reproject_the_models_onto_the_instance_maps(exports, tiny_dataset):
    import cv2
    import trimesh

    out = exports / "bop"
    info = json.loads((out / "models" / "models_info.json").read_text())
    models = {int(k): trimesh.load(out / "models" / f"obj_{int(k):06d}.ply", process=False) for k in info}
    for k, m in models.items():
        labels = json.loads((out / "models" / f"obj_{k:06d}.functions.json").read_text())
        assert len(labels["vertex_function"]) == len(m.vertices)
        assert abs(info[str(k)]["size_x"] - np.ptp(m.vertices[:, 0])) < 1e-3  # mm, as the ascii PLY writes them
    cam = json.loads((out / "camera.json").read_text())
    checked = 0
    for scene_dir in sorted((out / "train").iterdir()):
        gt = json.loads((scene_dir / "scene_gt.json").read_text())
        cams = json.loads((scene_dir / "scene_camera.json").read_text())
        for f, objs in gt.items():
            K = np.array(cams[f]["cam_K"]).reshape(3, 3)
            depth = cv2.imread(str(scene_dir / "depth" / f"{int(f):06d}.png"), cv2.IMREAD_UNCHANGED) * cams[f]["depth_scale"]
            for g, o in enumerate(objs):
                visib = cv2.imread(str(scene_dir / "mask_visib" / f"{int(f):06d}_{g:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
                if visib.sum() < 150:
                    continue
                p = models[o["obj_id"]].vertices @ np.array(o["cam_R_m2c"]).reshape(3, 3).T + o["cam_t_m2c"]
                uv = p @ K.T
                u, v = np.rint(uv[:, 0] / uv[:, 2]).astype(int), np.rint(uv[:, 1] / uv[:, 2]).astype(int)
                ok = (u >= 0) & (u < cam["width"]) & (v >= 0) & (v < cam["height"])
                u, v, z = u[ok], v[ok], p[ok, 2]
                seen = np.abs(depth[v, u] - z) < 2.0  # mm: the vertex is the surface the camera saw
                assert seen.sum() > 20
                # mesh vertices lie on the part's edges, which at 160 x 120 px round to either
                # side of the silhouette: one pixel of slack
                near = cv2.dilate(visib.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
                assert near[v[seen], u[seen]].mean() > 0.9, (scene_dir.name, f, g)
                checked += 1
    assert checked > 10


def test_export_refuses_a_used_folder_and_leaves_nothing_half_written(exports, tiny_dataset, tmp_path, capsys):
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "x").write_text("keep")
    assert main(["dataset", "export", str(tiny_dataset), "--format", "coco", "--out", str(busy)]) == 2
    assert "exists and is not empty" in capsys.readouterr().err
    assert main(["dataset", "export", str(tmp_path), "--format", "yolo", "--out", str(tmp_path / "y")]) == 2
    assert "not a funcbin dataset" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["busy"]
