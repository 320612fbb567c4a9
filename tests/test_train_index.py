"""train/coco_index: a split's annotations indexed, not loaded, give the very samples the
whole-file pycocotools path gave; the sidecar index is reused only for the file it was made
from; a damaged COCO file is refused as ``read_coco`` refuses it."""

from __future__ import annotations

import json
import pickle
import shutil

import numpy as np
import pytest
import torch

from funcbin.datagen.io import annotation_file, read_coco
from funcbin.errors import UserError
from funcbin.io import write_text
from funcbin.train import coco_index, coco_stream
from funcbin.train.coco_index import open_index, sidecar
from funcbin.train.data import AugConfig, DepthCocoDataset, _load_coco, open_split

pytestmark = pytest.mark.usefixtures("one_torch_thread")


class OldDataset(DepthCocoDataset):
    """The loader as it was before the index: a pycocotools COCO of the whole file."""

    def __init__(self, split, coco, **kw):
        super().__init__(split, **kw)
        self.coco = coco

    def load(self, image_id):
        from funcbin.depth import read_depth_png

        coco = self.coco
        info = coco.imgs[image_id]
        depth_m = read_depth_png(self.split.root / info["file_name"], "")
        anns = [a for a in coco.imgToAnns.get(image_id, []) if not a.get("iscrowd", 0)]
        h, w = depth_m.shape
        if anns:
            masks = np.stack([coco.annToMask(a) for a in anns]).astype(np.uint8)
        else:
            masks = np.zeros((0, h, w), np.uint8)
        return depth_m, masks, anns


def _old_coco(root, task, split, categories):
    from funcbin.coco import merge_joint

    if task != "joint":
        return _load_coco(read_coco(annotation_file(root, task, split)))
    ob = annotation_file(root, "objects", split)
    fn = read_coco(annotation_file(root, "functions", split))
    return _load_coco(merge_joint(fn, read_coco(ob), categories, ob))


def _same_samples(new: DepthCocoDataset, old: DepthCocoDataset) -> int:
    assert new.ids == old.ids and len(new) == len(old)
    n = 0
    for i in range(len(new)):
        (a, ta), (b, tb) = new[i], old[i]
        assert torch.equal(a, b)
        assert ta.keys() == tb.keys() and ta["image_id"] == tb["image_id"]
        for k in ("boxes", "labels", "masks", "iscrowd", "area"):
            assert ta[k].dtype == tb[k].dtype and torch.equal(ta[k], tb[k]), k
        n += len(ta["labels"])
    return n


@pytest.mark.parametrize("task", ["functions", "objects", "joint"])
def test_every_sample_of_the_tiny_dataset_equals_the_whole_file_path(tiny_dataset, tmp_path, task):
    root = shutil.copytree(tiny_dataset, tmp_path / "ds")  # the index writes sidecars
    for split_name in ("train", "val", "test"):
        split = open_split(root, task, split_name)
        old = _old_coco(root, task, split_name, split.categories)
        assert split.image_ids == sorted(old.getImgIds())
        assert split.coco.imgs == old.imgs and split.coco.anns == old.anns
        assert split.coco.imgToAnns == old.imgToAnns and split.coco.cats == old.cats
        crop = AugConfig(crop=[64, 96], crop_on_parts=0.5, dropout=0.1)
        for aug, repeat in ((None, 1), (crop, 2)):
            kw = dict(channels="depth3", aug=aug, seed=5, repeat=repeat)
            new_ds, old_ds = DepthCocoDataset(split, **kw), OldDataset(split, old, **kw)
            new_ds.set_epoch(3)
            old_ds.set_epoch(3)
            assert _same_samples(new_ds, old_ds) > 0
    # a second open reads the sidecar and gives the same
    again = open_split(root, task, "train")
    assert sidecar(again.ann_file).is_file()
    first = DepthCocoDataset(open_split(tiny_dataset, task, "train"))
    assert _same_samples(DepthCocoDataset(again), first) > 0


def test_the_sidecar_is_reused_for_its_file_only(syn, tmp_path, monkeypatch):
    root = shutil.copytree(syn, tmp_path / "ds")
    path = annotation_file(root, "functions", "train")
    first = open_index(path)
    assert sidecar(path).is_file()

    def no_build(*a):
        raise AssertionError("built again")

    with monkeypatch.context() as m:  # the same file: read from the sidecar, not parsed
        m.setattr(coco_index.CocoIndex, "build", no_build)
        again = open_index(path)
    assert np.array_equal(again.ids, first.ids) and again.categories == first.categories
    assert [again.annotations(i) for i in again.ids] == [first.annotations(i) for i in first.ids]
    # the file rewritten (one image's annotations gone): the index follows it
    data = json.loads(path.read_text())
    gone = data["images"][0]["id"]
    data["annotations"] = [a for a in data["annotations"] if a["image_id"] != gone]
    write_text(path, json.dumps(data))  # replaced, as finalize replaces it: the open index reads on
    assert first.annotations(gone) and open_index(path).annotations(gone) == []
    # a sidecar that does not read (cut short) is built again, not trusted or fatal
    sidecar(path).write_bytes(sidecar(path).read_bytes()[:100])
    assert open_index(path).annotations(gone) == []
    assert json.loads(path.read_text())["images"] == open_index(path).dataset()["images"]


def test_a_folder_that_cannot_be_written_gets_no_sidecar_and_still_trains(syn, tmp_path,
                                                                          monkeypatch):
    root = shutil.copytree(syn, tmp_path / "ds")

    def refuse(*a, **k):
        raise PermissionError("read-only file system")

    monkeypatch.setattr(coco_index, "atomic_write", refuse)
    split = open_split(root, "functions", "train")
    img, t = DepthCocoDataset(split)[0]
    assert len(t["labels"]) > 0 and img.shape[0] == 3
    ann = root / "annotations"
    assert not list(ann.glob("*.npz")) and not list(ann.glob(".*"))


def test_a_dataset_pickled_to_a_spawned_worker_reads_the_same(syn):
    ds = DepthCocoDataset(open_split(syn, "functions", "train"))
    copy = pickle.loads(pickle.dumps(ds))
    (a, ta), (b, tb) = ds[1], copy[1]
    assert torch.equal(a, b) and torch.equal(ta["masks"], tb["masks"])


def _write(path, data, **kw) -> None:
    path.write_text(json.dumps(data, **kw), encoding="utf-8")


def test_records_across_chunk_edges_whitespace_and_utf8_read_as_json_reads_them(tmp_path,
                                                                                 monkeypatch):
    monkeypatch.setattr(coco_stream, "CHUNK", 97)  # every record crosses a chunk edge
    images = [{"id": i, "file_name": f"scènes/ü{i}.png", "height": 4, "width": 4}
              for i in (3, 1, 2)]
    anns = [{"id": 10 + j, "image_id": [1, 3, 1, 2][j % 4], "category_id": 1,
             "note": "},{ ] [ \\\" é", "segmentation": {"counts": "0" * (j * 7), "size": [4, 4]}}
            for j in range(40)]
    data = {"info": {"x": [1, {"y": 2}]}, "images": images, "annotations": anns,
            "categories": [{"id": 1, "name": "ä"}]}
    for kw in ({"indent": 2}, {"separators": (",", ":")}, {"ensure_ascii": False}):
        p = tmp_path / "c.json"
        _write(p, data, **kw)
        index = open_index(p)
        assert index.ids.tolist() == [1, 2, 3]
        assert index.file_names == sorted(im["file_name"] for im in images)
        assert index.categories == data["categories"]
        for i in (1, 2, 3):
            assert index.image(i) == next(im for im in images if im["id"] == i)
            assert index.annotations(i) == [a for a in anns if a["image_id"] == i]
        assert index.file_annotations() == anns
        sidecar(p).unlink()


BAD = {
    "truncated": (None, "not readable COCO JSON"),
    "a list": ([], "not readable COCO JSON (the top level is not a mapping"),
    "no annotations": ({"images": [], "categories": []}, "without a 'annotations' list"),
    "annotation without segmentation": ("segmentation", "annotations[1] has no 'segmentation'"),
    "image without file_name": ("file_name", "images[0] has no 'file_name'"),
    "duplicate annotation id": ("dup", "annotations ids are not unique"),
    "dangling image id": ("dangling", "annotation 2 has image_id 99, which is not among its"),
    "string id": ("string id", "ids must be 64-bit integers"),
    "huge id": ("huge id", "has image_id 36893488147419103232; ids must be 64-bit integers"),
    "extra data": ("extra", "extra data after the top-level mapping"),
}


def _bad(case: str, good: dict):
    what = BAD[case][0]
    data = json.loads(json.dumps(good))
    if what == "segmentation":
        del data["annotations"][1]["segmentation"]
    elif what == "file_name":
        del data["images"][0]["file_name"]
    elif what == "dup":
        data["annotations"][1]["id"] = data["annotations"][0]["id"]
    elif what == "dangling":
        data["annotations"][1]["image_id"] = 99
    elif what == "string id":
        data["images"][0]["id"] = "1"
    elif what == "huge id":
        data["annotations"][2]["image_id"] = 2**65
    elif not isinstance(what, str):
        return what
    return data


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_damaged_coco_file_is_one_user_error_naming_it(tmp_path, case):
    good = {"images": [{"id": 1, "file_name": "a.png"}, {"id": 2, "file_name": "b.png"}],
            "annotations": [{"id": k, "image_id": 1 + k % 2, "category_id": 1,
                             "segmentation": {"counts": "x", "size": [1, 1]}} for k in (1, 2, 3)],
            "categories": [{"id": 1, "name": "c"}]}
    p = tmp_path / "c.json"
    data = _bad(case, good)
    text = json.dumps(good)[:-30] if data is None else json.dumps(data)
    p.write_text(text + (' {"x": 1}' if case == "extra data" else ""))
    with pytest.raises(UserError) as e:
        open_index(p)
    assert str(e.value).startswith(f"{p}: ") and BAD[case][1] in str(e.value)
    assert not sidecar(p).exists()
    # as read_coco says it, where it reads one
    if case not in ("string id", "huge id", "a list", "extra data"):
        with pytest.raises(UserError) as old:
            read_coco(p)
        assert BAD[case][1].split(" (")[0] in str(old.value)


def test_the_scene_folders_checked_are_those_of_the_file_names():
    from pathlib import Path

    from funcbin.datagen.io import _parents

    names = ["scenes/000001/f00.depth.png", "scenes/000001/f01.depth.png", "scenes//000002/f.png",
             "x.png", "/x.png", "a/b/", "a/b/.", "a/../c.png", "./scenes/000004/f.png",
             "scenes/000005/./f.png"]
    assert _parents(names) == {Path(f).parent for f in names}
    assert Path("scenes/000002") in _parents(names)


def test_bytes_that_are_not_utf8_are_refused_at_open(tmp_path):
    p = tmp_path / "c.json"
    good = {"images": [{"id": 1, "file_name": "a.png"}], "categories": [{"id": 1, "name": "c"}],
            "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "segmentation": "NOTE"}]}
    p.write_bytes(json.dumps(good).encode().replace(b"NOTE", b"\xff\xfe"))
    with pytest.raises(UserError, match="not UTF-8"):
        open_index(p)
    with pytest.raises(UserError, match="not readable COCO JSON"):
        read_coco(p)
