"""A COCO file streamed once without loading it: each image's and annotation's byte span.

``scan`` reads the file a few MiB at a time and returns the top-level records' spans (the
index in ``train/coco_index.py`` keeps them); records are checked as ``funcbin.coco.check``
checks a loaded file, with the same messages.
"""

from __future__ import annotations

import json
import re
from array import array
from pathlib import Path

import numpy as np

from funcbin.errors import UserError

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


def scan(f, path: Path) -> tuple[_Records, _Records, list]:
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


def unique_ids(ids: np.ndarray, what: str, path: Path) -> None:
    ids = np.sort(ids)
    if len(ids) and bool((ids[1:] == ids[:-1]).any()):
        raise UserError(f"{path}: {what} ids are not unique; regenerate the dataset")


def spans(r: _Records) -> np.ndarray:
    """(n, 2) int64 first byte and length of each record."""
    off, length = np.frombuffer(r.off, np.int64), np.frombuffer(r.len, np.int64)
    return np.stack([off, length], 1).reshape(-1, 2)
