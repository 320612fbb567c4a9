"""Trial results written as they come, so a killed run resumes where it stopped.

``OUT/progress/jobs.jsonl``: a first line with the run's signature (resolved config,
mask source, dataset), then one line a finished pile ``{"rod", "trial", "rows"}``;
``OUT/progress/<rod>-<trial>.npz`` holds a pictured pile's images. ``--resume`` reads
them back (same signature only) and runs the piles that are missing.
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
        """Finished piles of a resumed run: job -> (rows, images); {} for a fresh run."""
        if not self.resume:
            if self.dir.is_dir():
                for f in self.dir.iterdir():
                    f.unlink()
            return {}
        if not self.file.is_file():
            raise UserError(f"--resume: {self.file} not found; drop --resume to start the trials afresh")
        lines = self.file.read_text(encoding="utf-8").splitlines()
        try:
            head = json.loads(lines[0])
        except (IndexError, ValueError):
            raise UserError(f"{self.file}: unreadable; drop --resume to start afresh") from None
        if head != {"signature": self.signature}:
            raise UserError(f"{self.file}: these trials were run with another config, source or "
                            "dataset; resume with the same ones, or drop --resume")
        by_key = {(j.rod, j.trial): j for j in jobs}
        done = {}
        for line in lines[1:]:
            try:
                rec = json.loads(line)
            except ValueError:
                break  # the last line of a killed run may be cut: that pile runs again
            job = by_key.get((rec["rod"], rec["trial"]))
            if job is not None:
                done[job] = (rec["rows"], self._images(job))
        return done

    def start(self) -> None:
        """Begin the file (a fresh run) so each finished pile can be appended."""
        if not (self.resume and self.file.is_file()):
            self.dir.mkdir(parents=True, exist_ok=True)
            atomic_write(self.file, lambda p: p.write_text(
                json.dumps({"signature": self.signature}) + "\n", encoding="utf-8"))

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
