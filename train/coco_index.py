"""A COCO annotation file indexed, not loaded: records read from disk when a sample needs them.

``CocoIndex.build`` streams the file once (a few MiB in memory at a time) and keeps, per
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
import re
import time
import zipfile
from array import array
from pathlib import Path

import numpy as np

from funcbin.errors import UserError
from funcbin.io import atomic_write

log = logging.getLogger(__name__)

_WS = re.compile(r"[ \t\n\r]*")
_DECODE = json.JSONDecoder().raw_decode
_BOUNDARY = re.compile(r"\}[ \t\n\r]*,[ \t\n\r]*\{")
CHUNK = 1 << 22  # bytes read at a time
MAX_RECORD = 1 << 28  # one record larger than this is taken for a damaged file


class _Stream:
    """A JSON text read in chunks, values decoded one at a time with their byte spans.

    The bytes are decoded as latin-1, one character a byte, so a position is a byte offset;
    UTF-8 puts no ASCII byte inside a multi-byte character, so the structure reads right, and
    a value with non-ASCII bytes is decoded again from its bytes as UTF-8.
    """

    def __init__(self, f, path: Path):
        self.f, self.path = f, path
        self.buf, self.pos, self.base, self.eof = "", 0, 0, False

    def fail(self, why: str, at: int | None = None):
        at = self.base + self.pos if at is None else at
        raise UserError(f"{self.path}: not readable COCO JSON ({why} at byte {at}); "
                        "regenerate the dataset")

    def _more(self) -> None:
        data = self.f.read(CHUNK)
        if not data:
            self.eof = True
            return
        if self.pos > len(self.buf) // 2:  # drop what was read
            self.base += self.pos
            self.buf, self.pos = self.buf[self.pos:], 0
        self.buf += data.decode("latin-1")

    def peek(self) -> str:
        """The next character that is not white space ('' at the end of the file)."""
        while True:
            self.pos = _WS.match(self.buf, self.pos).end()
            if self.pos < len(self.buf):
                return self.buf[self.pos]
            if self.eof:
                return ""
            self._more()

    def expect(self, chars: str) -> str:
        c = self.peek()
        if not c or c not in chars:
            self.fail(f"expected one of {chars!r}, got {c or 'the end of the file'!r}")
        self.pos += 1
        return c

    def value(self) -> tuple[object, int, int]:
        """(value, first byte, end byte) of the JSON value at the cursor."""
        self.peek()
        while True:
            try:
                obj, end = _DECODE(self.buf, self.pos)
                if end < len(self.buf) or self.eof:  # a number may go on in the next chunk
                    break
            except json.JSONDecodeError as e:
                if self.eof or len(self.buf) - self.pos > MAX_RECORD:
                    self.fail(e.msg, self.base + e.pos)
            self._more()
        if not self.buf[self.pos:end].isascii():
            try:
                obj = json.loads(self.buf[self.pos:end].encode("latin-1"))
            except ValueError as e:
                self.fail(f"not UTF-8 ({e})")
        start, self.pos = self.base + self.pos, end
        return obj, start, self.base + end

    def items(self):
        """(value, first byte, end byte) of each element of the array at the cursor."""
        self.expect("[")
        if self.peek() == "]":
            self.pos += 1
            return
        while True:
            batch = self._batch()
            if not batch:
                rec, a, b = self.value()
                batch = [rec], [a], [b]
            yield batch
            if self.expect(",]") == "]":
                return

    def _batch(self) -> tuple[list, list[int], list[int]] | None:
        """The objects at the cursor up to ~CHUNK bytes, parsed by one ``json.loads``: a boundary
        between two objects of an array always reads ``}`` ``,`` ``{``, so where the text
        holds as many objects as such boundaries, those are all the boundaries there are.
        None where it cannot tell (a string holding one, a record longer than the buffer)."""
        if len(self.buf) - self.pos < CHUNK and not self.eof:
            self._more()
        if self.buf[self.pos] != "{":
            return None
        cuts = list(_BOUNDARY.finditer(self.buf, self.pos, min(len(self.buf), self.pos + CHUNK)))
        while len(cuts) >= 16:  # halved where the text runs past the end of the array
            last = cuts[-1].start() + 1
            text = self.buf[self.pos:last]
            try:
                if text.isascii():
                    recs = json.loads("[" + text + "]")
                else:  # the bytes as they are, read as UTF-8
                    recs = json.loads(b"[" + text.encode("latin-1") + b"]")
            except ValueError:
                cuts = cuts[: len(cuts) // 2]
                continue
            if len(recs) != len(cuts):
                return None
            b = self.base
            starts = [self.pos + b] + [m.end() - 1 + b for m in cuts[:-1]]
            self.pos = last
            return recs, starts, [m.start() + 1 + b for m in cuts]
        return None


class _Records:
    """What the index keeps of one list (images or annotations) while the file streams."""

    def __init__(self, what: str, keys: tuple[str, ...]):
        self.what, self.keys = what, keys
        self.id, self.image_id, self.off, self.len = array("q"), array("q"), array("q"), array("q")
        self.file_names: set[str] = set()

    def add(self, recs: list, starts: list[int], ends: list[int], path: Path) -> None:
        """Records parsed from the file, the bytes ``starts[j]:ends[j]`` each."""
        keys = set(self.keys)
        int_keys = ("id", "image_id") if self.what == "annotations" else ("id",)
        try:
            if not all(type(r) is dict and keys <= r.keys() for r in recs):
                raise TypeError
            # int64, else TypeError or OverflowError
            cols = [array("q", [r[k] for r in recs]) for k in int_keys]
        except (TypeError, OverflowError):
            self._refuse(recs, path)
        self.id.extend(cols[0])
        if self.what == "annotations":
            self.image_id.extend(cols[1])
        else:
            self.file_names.update(str(r["file_name"]) for r in recs)
        self.off.extend(starts)
        self.len.extend([e - a for a, e in zip(starts, ends, strict=True)])

    def _refuse(self, recs: list, path: Path):
        """The UserError for the first record of ``recs`` that lacks a key or an integer id."""
        for j, rec in enumerate(recs, start=len(self.id)):
            missing = [k for k in self.keys if not isinstance(rec, dict) or k not in rec]
            if missing:
                raise UserError(f"{path}: {self.what}[{j}] has no {missing[0]!r}; a COCO "
                                f"{self.what[:-1]} needs {', '.join(self.keys)} "
                                "(regenerate the dataset)")
            for k in ("id", "image_id") if self.what == "annotations" else ("id",):
                if not isinstance(rec[k], int) or not -(2**63) <= rec[k] < 2**63:
                    raise UserError(f"{path}: {self.what}[{j}] has {k} {rec[k]!r}; ids must be "
                                    "64-bit integers (regenerate the dataset)")
        raise AssertionError("no record to refuse")


def _scan(f, path: Path) -> tuple[_Records, _Records, list]:
    """Stream ``f`` (``path`` opened, binary): (images, annotations, categories), each record
    checked for its keys."""
    from funcbin.coco import ANNOTATION_KEYS, IMAGE_KEYS

    images, anns = _Records("images", IMAGE_KEYS), _Records("annotations", ANNOTATION_KEYS)
    lists: dict[str, object] = {}
    s = _Stream(f, path)
    if s.peek() != "{":
        s.fail("the top level is not a mapping" if s.peek() else "empty file")
    s.pos += 1
    while s.peek() != "}":
        key = s.value()[0]
        if not isinstance(key, str):
            s.fail("a key is not a string")
        s.expect(":")
        if key in lists:
            s.fail(f"key {key!r} given twice")
        if key in ("images", "annotations") and s.peek() == "[":
            recs = images if key == "images" else anns
            for batch in s.items():
                recs.add(*batch, path)
            lists[key] = recs
        else:
            lists[key] = s.value()[0]
        if s.peek() != "}":
            s.expect(",")
            if s.peek() == "}":
                s.fail("a comma before '}'")
    s.pos += 1
    if s.peek():
        s.fail("extra data after the top-level mapping")
    for key in ("images", "annotations", "categories"):
        if not isinstance(lists.get(key), _Records if key != "categories" else list):
            raise UserError(f"{path}: COCO file without a {key!r} list; regenerate the dataset")
    return images, anns, lists["categories"]


def _unique(ids: np.ndarray, what: str, path: Path) -> None:
    ids = np.sort(ids)
    if len(ids) and bool((ids[1:] == ids[:-1]).any()):
        raise UserError(f"{path}: {what} ids are not unique; regenerate the dataset")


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
            images, anns, categories = _scan(f, path)
        coco.check({"images": [], "annotations": [], "categories": categories}, path)
        img_ids = np.frombuffer(images.id, np.int64)
        _unique(img_ids, "images", path)
        ann_ids = np.frombuffer(anns.id, np.int64)
        _unique(ann_ids, "annotations", path)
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
            "ids": ids, "img_span": _spans(images)[order],
            "first": np.searchsorted(k[by_image], np.arange(len(ids) + 1)).astype(np.int64),
            "ann_span": _spans(anns)[by_image], "ann_pos": by_image.astype(np.int64),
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


def _spans(r: _Records) -> np.ndarray:
    """(n, 2) int64 first byte and length of each record."""
    off, length = np.frombuffer(r.off, np.int64), np.frombuffer(r.len, np.int64)
    return np.stack([off, length], 1).reshape(-1, 2)


# -- the sidecar: an index made once, reused while its COCO file stays the same
FORMAT = "funcbin-coco-index/1"
_STAMP_BYTES = 1 << 16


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
