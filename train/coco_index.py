"""A COCO annotation file indexed, not loaded: records read from disk when a sample needs them.

``CocoIndex.build`` streams the file once (``coco_stream.scan``, a few MiB at a time) and keeps, per
image sorted by id, the byte span of its record and of each of its annotations, in file
order: numpy arrays, ~20 bytes an annotation, shared by DataLoader workers after a fork.
Records are parsed again (``os.pread`` + ``json.loads``) when a sample is loaded, so they are
the very dicts ``json.load`` of the whole file gives. The file is checked as
``funcbin.coco.check`` checks a loaded one, with the same messages.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
import zipfile
from pathlib import Path

import numpy as np

from funcbin.errors import UserError
from funcbin.io import atomic_write
from funcbin.train.coco_stream import scan, spans, unique_ids

log = logging.getLogger(__name__)

FORMAT = "funcbin-coco-index/1"
_STAMP_BYTES = 1 << 16


class CocoIndex:
    """One COCO file's images (sorted by id) and, per image, its annotations in file order.

    ``ids`` (n,) int64 image ids; ``categories`` the file's list; ``file_names`` the images'
    (sorted, unique); ``ann_pos`` (m,) each annotation's place in the file's list, rows
    grouped by image. ``image(i)`` / ``annotations(i)`` read the records of image id ``i``
    from the file (opened once: a forked DataLoader worker shares it, ``pread`` keeps no
    offset; a spawned one opens it again).
    """

    def __init__(self, path: Path, fd: int | None, arrays: dict[str, np.ndarray], meta: dict):
        self.path, self._fd = Path(path), fd
        self.ids = arrays["ids"]
        self._img_span = arrays["img_span"]  # (n, 2) first byte, length
        self._first = arrays["first"]  # (n + 1,) image k's annotations: rows first[k]:first[k + 1]
        self._ann_span = arrays["ann_span"]  # (m, 2) first byte, length
        self.ann_pos = arrays["ann_pos"]
        self.categories = meta["categories"]
        self.file_names = meta["file_names"]
        self.max_annotation_id = int(meta["max_annotation_id"])

    def arrays(self) -> dict[str, np.ndarray]:
        return {"ids": self.ids, "img_span": self._img_span, "first": self._first,
                "ann_span": self._ann_span, "ann_pos": self.ann_pos}

    def meta(self) -> dict:
        return {"categories": self.categories, "file_names": self.file_names,
                "max_annotation_id": self.max_annotation_id}

    @classmethod
    def build(cls, path: Path, fd: int) -> CocoIndex:
        """Stream and check the file ``path``, open as ``fd`` (a UserError names it and what is
        wrong)."""
        from funcbin import coco

        with os.fdopen(os.dup(fd), "rb") as f:
            images, anns, categories = scan(f, path)
        coco.check({"images": [], "annotations": [], "categories": categories}, path)
        img_ids = np.frombuffer(images.id, np.int64)
        unique_ids(img_ids, "images", path)
        ann_ids = np.frombuffer(anns.id, np.int64)
        unique_ids(ann_ids, "annotations", path)
        order = np.argsort(img_ids, kind="stable")
        ids = img_ids[order]
        ann_img = np.frombuffer(anns.image_id, np.int64)
        k = np.minimum(np.searchsorted(ids, ann_img), max(len(ids) - 1, 0))
        bad = np.flatnonzero(ids[k] != ann_img) if len(ids) else np.arange(len(ann_img))
        if len(bad):
            j = int(bad[0])
            raise UserError(f"{path}: annotation {int(ann_ids[j])} has image_id "
                            f"{int(ann_img[j])!r}, which is not among its images; "
                            "regenerate the dataset")
        by_image = np.argsort(k, kind="stable")  # file order within an image, as pycocotools' index
        arrays = {
            "ids": ids, "img_span": spans(images)[order],
            "first": np.searchsorted(k[by_image], np.arange(len(ids) + 1)).astype(np.int64),
            "ann_span": spans(anns)[by_image], "ann_pos": by_image.astype(np.int64),
        }
        meta = {"categories": categories, "file_names": sorted(images.file_names),
                "max_annotation_id": int(ann_ids.max(initial=0))}
        return cls(path, fd, arrays, meta)

    # -- reading records
    def __getstate__(self) -> dict:
        return {**self.__dict__, "_fd": None}

    def __del__(self) -> None:
        if getattr(self, "_fd", None) is not None:
            os.close(self._fd)

    def _read(self, start: int, length: int) -> dict:
        if self._fd is None:
            self._fd = os.open(self.path, os.O_RDONLY)
        raw = os.pread(self._fd, int(length), int(start))
        try:
            return json.loads(raw)
        except ValueError as e:
            raise UserError(f"{self.path}: the record at byte {start} does not read ({e}); was "
                            "the file changed in place since it was opened? start again") from None

    def _row(self, image_id: int) -> int:
        k = int(np.searchsorted(self.ids, image_id))
        if k >= len(self.ids) or self.ids[k] != image_id:
            raise KeyError(image_id)
        return k

    def image(self, image_id: int) -> dict:
        return self._read(*self._img_span[self._row(image_id)])

    def annotation_rows(self, image_id: int) -> range:
        k = self._row(image_id)
        return range(int(self._first[k]), int(self._first[k + 1]))

    def annotation(self, row: int) -> dict:
        return self._read(*self._ann_span[row])

    def annotations(self, image_id: int) -> list[dict]:
        """The annotations of ``image_id`` in file order (pycocotools' ``imgToAnns[image_id]``)."""
        return [self.annotation(r) for r in self.annotation_rows(image_id)]

    def file_annotations(self) -> list[dict]:
        """Every annotation, in the file's order."""
        return [self.annotation(r) for r in np.argsort(self.ann_pos, kind="stable")]

    def dataset(self) -> dict:
        """The file's images (sorted by id), annotations and categories as ``json.load`` gives
        them: what ``pycocotools.coco.COCO`` needs for evaluation."""
        return {"images": [self.image(i) for i in self.ids.tolist()],
                "annotations": self.file_annotations(),
                "categories": [dict(c) for c in self.categories]}


# -- the sidecar: an index made once, reused while its COCO file stays the same
def sidecar(path: Path) -> Path:
    """``annotations/functions_train.json`` -> ``annotations/functions_train.index.npz``."""
    return path.with_name(f"{path.stem}.index.npz")


def _stamp(fd: int) -> dict:
    """What tells one file from another: size, modification time, a hash of its ends."""
    st = os.fstat(fd)
    ends = os.pread(fd, _STAMP_BYTES, 0)
    ends += os.pread(fd, _STAMP_BYTES, max(0, st.st_size - _STAMP_BYTES))
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns,
            "sha256_ends": hashlib.sha256(ends).hexdigest()}


def _load(side: Path, path: Path, fd: int, stamp: dict) -> CocoIndex | None:
    """The index in ``side`` if it was made from the file ``fd`` is, else None."""
    try:
        with np.load(side, allow_pickle=False) as z:
            meta = json.loads(z["meta"].tobytes())
            if meta.get("format") != FORMAT or meta.get("source") != stamp:
                return None
            arrays = {k: z[k] for k in ("ids", "img_span", "first", "ann_span", "ann_pos")}
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        log.info("%s: unreadable (%s); building the index again", side, e)
        return None
    n, m = len(arrays["ids"]), len(arrays["ann_pos"])
    first = arrays["first"]
    if (arrays["img_span"].shape != (n, 2) or arrays["ann_span"].shape != (m, 2)
            or first.shape != (n + 1,) or first[0] != 0 or first[-1] != m):
        log.info("%s: inconsistent; building the index again", side)
        return None
    return CocoIndex(path, fd, arrays, meta)


def open_index(path: str | Path) -> CocoIndex:
    """The checked index of the COCO file ``path``: from its sidecar (:func:`sidecar`) when
    that was made from this very file, else built by streaming the file and written there for
    the next open (a folder that cannot be written to gets none: each open builds it again)."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError as e:
        raise UserError(f"{path}: not readable COCO JSON ({e}); regenerate the dataset") from None
    index = None  # once made, it owns fd
    try:
        stamp, side = _stamp(fd), sidecar(path)
        index = _load(side, path, fd, stamp)
        if index is None:
            t0 = time.perf_counter()
            index = CocoIndex.build(path, fd)
            log.info("%s: indexed %d images in %.1f s", path, len(index.ids),
                     time.perf_counter() - t0)
            meta = json.dumps({"format": FORMAT, "source": stamp, **index.meta()}).encode("utf-8")
            arrays = {"meta": np.frombuffer(meta, np.uint8), **index.arrays()}
            try:
                atomic_write(side, lambda p: np.savez(p, **arrays))
            except OSError as e:
                log.info("%s: not written (%s); the next open indexes %s again", side, e, path.name)
    except BaseException:
        if index is None:
            os.close(fd)
        raise
    return index
