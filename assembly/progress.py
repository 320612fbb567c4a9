"""Trial results written as they come, so a killed run resumes where it stopped.

``OUT/progress/jobs.jsonl``: a first line with the run's signature (resolved config,
mask source, dataset), then one line a finished pile ``{"rod", "trial", "rows"}``;
``OUT/progress/<rod>-<trial>.npz`` holds a pictured pile's images. ``--resume`` reads
them back (same signature only) and runs the piles that are missing; without it, a folder
holding finished piles is refused (as ``funcbin dataset`` refuses a dataset folder).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from funcbin.errors import UserError
from funcbin.io import atomic_write


class Progress:
    def __init__(self, out: Path, signature: dict, resume: bool):
        self.dir = Path(out) / "progress"
        self.file = self.dir / "jobs.jsonl"
        self.signature = json.loads(json.dumps(signature))  # as it reads back
        self.resume = resume

    def load(self, jobs: list) -> dict:
        """Finished piles of a resumed run: job -> (rows, images); {} for a fresh run, which
        refuses a folder holding finished piles (nothing in it touched) and otherwise clears
        the files a killed run left in progress/."""
        if self.dir.exists() and not self.dir.is_dir():
            raise UserError(f"{self.dir}: is a file, not a trials progress folder; "
                            "choose another --out")
        if self.file.exists() and not self.file.is_file():
            raise UserError(f"{self.file}: is not a file; choose another --out")
        if not self.resume:
            self._refuse_overwrite()
            if self.dir.is_dir():
                for f in self.dir.iterdir():
                    if not f.is_dir():
                        f.unlink()
            return {}
        if not self.file.is_file():
            raise UserError(f"--resume: {self.file} not found; drop --resume to start the "
                            "trials afresh")
        head, records = self._read()
        if head is None:
            raise UserError(f"{self.file}: unreadable; drop --resume to start afresh")
        if head != {"signature": self.signature}:
            raise UserError(f"{self.file}: these trials were run with another config, source or "
                            "dataset; resume with the same ones, or drop --resume")
        by_key = {(j.rod, j.trial): j for j in jobs}
        done = {}
        for rec in records:
            job = by_key.get((rec["rod"], rec["trial"]))
            if job is not None:
                done[job] = (rec["rows"], self._images(job))
        return done

    def _refuse_overwrite(self) -> None:
        """A run without --resume must not wipe finished piles nor write over another
        command's outputs: refuse a folder whose progress file holds any (one with no pile
        yet, or an unreadable first line, has nothing to lose), or that holds anything
        but a trials run."""
        out = self.dir.parent
        if not self.file.is_file():
            if out.is_dir() and any(out.iterdir()):  # a dataset's, a training run's, a home folder
                raise UserError(f"{out}: exists and holds no trials run (no progress/jobs.jsonl); "
                                "choose another --out (or empty the folder)")
            return
        head, records = self._read()
        if head is None or not records:
            return
        n = len(records)
        piles = f"{n} finished pile" + "s" * (n != 1)
        if head != {"signature": self.signature}:
            raise UserError(f"{out}: holds {piles} of trials with another config, "
                            "source or dataset; choose another --out (or delete the folder)")
        raise UserError(f"{out}: already holds {piles} of these trials; pass --resume "
                        "to continue, or another --out to start afresh")

    def _read(self) -> tuple[dict | None, list[dict]]:
        """(first line, finished-pile records) of the progress file; the first line None when
        it is unreadable. A cut or malformed line (a killed run's last) is skipped: that pile
        runs again."""
        lines = self.file.read_text(encoding="utf-8", errors="replace").splitlines()
        try:
            head = json.loads(lines[0])
        except (IndexError, ValueError):
            return None, []
        records = []
        for line in lines[1:]:
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if isinstance(rec, dict) and {"rod", "trial", "rows"} <= rec.keys():
                records.append(rec)
        return head, records

    def start(self) -> None:
        """Begin the file so each finished pile can be appended: the first line (a fresh run),
        or the lines ``load`` read back (a resumed one: a killed run's cut last line is dropped,
        so the next pile's line does not run on from it)."""
        lines = [json.dumps({"signature": self.signature})]
        if self.resume and self.file.is_file():
            lines += [json.dumps(r) for r in self._read()[1]]
        self.dir.mkdir(parents=True, exist_ok=True)
        atomic_write(self.file, lambda p: p.write_text("".join(x + "\n" for x in lines),
                                                       encoding="utf-8"))

    def add(self, job, rows: list[dict], images: dict) -> tuple[list[dict], dict]:
        """Append a finished pile; returns its rows as a resumed run reads them back, so a
        straight run and a resumed one write the same trials.csv."""
        if images:
            atomic_write(self._npz(job), lambda p: np.savez_compressed(p, **images_key(images)))
        line = json.dumps({"rod": job.rod, "trial": job.trial, "rows": rows}, default=_plain)
        with self.file.open("a", encoding="utf-8") as f:
            f.write(line + "\n")
            f.flush()
        return json.loads(line)["rows"], images

    def _npz(self, job) -> Path:
        return self.dir / f"{job.rod}-{job.trial}.npz"

    def _images(self, job) -> dict:
        p = self._npz(job)
        if not p.is_file():
            return {}
        with np.load(p) as z:
            return {k.replace("__", "/"): z[k] for k in z.files}


def images_key(images: dict) -> dict:
    """npz keys cannot hold '/': ``fc/grasp`` is stored as ``fc__grasp``."""
    return {k.replace("/", "__"): np.asarray(v) for k, v in images.items()}


def _plain(v):
    """numpy scalars and arrays in a row -> plain JSON values."""
    if isinstance(v, np.generic | np.ndarray):
        return v.tolist()
    raise TypeError(f"trial row value of type {type(v).__name__} is not JSON")
