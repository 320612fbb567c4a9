"""The trials as one straight-line function: config -> jobs -> pool -> files."""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

from funcbin.assembly import report
from funcbin.assembly.config import load_trials_config
from funcbin.assembly.progress import Progress
from funcbin.assembly.run import Job, Source, dataset_jobs, pile_jobs, run_all
from funcbin.config import to_dict
from funcbin.errors import UserError
from funcbin.io import atomic_write, write_json, write_text

log = logging.getLogger(__name__)


def _joint(model: str) -> bool:
    """``model`` gives whole-part masks itself (``task: joint``)."""
    from funcbin import infer
    from funcbin.estimator.sources import joint

    return joint(infer.load(model))


def trials(config: str | Path | None, out: str | Path, model: str | None = None,
           objects_model: str | None = None, dataset: str | Path | None = None,
           workers: int | None = None, trials_per_rod: int | None = None,
           seed: int | None = None, resume: bool = False, cell=None) -> dict:
    """Run the trials of ``config`` and write ``out``/{tables.md, trials.csv, trials.png,
    rates.png, config.json}, each pile's results into ``out``/progress/ as it finishes (``resume``:
    run only the piles missing there). ``model`` None means oracle masks. Returns ``{"rows", "text", "means"}``."""
    from funcbin.cell import load_cell

    cfg = load_trials_config(config, cell=load_cell(cell) if isinstance(cell, str | Path) else cell)
    over = {k: v for k, v in (("trials_per_rod", trials_per_rod), ("seed", seed)) if v is not None}
    if over:
        cfg = dataclasses.replace(cfg, **over)
    if model is not None and not Path(model).is_file():
        raise UserError(f"{model}: model file not found (--model takes a model.pt or checkpoint)")
    source = Source("oracle" if model is None else "model", model, objects_model)
    if model is not None and objects_model is None and not _joint(model):
        need = [m for m in cfg.methods if m in ("baseline", "fc_or", "or")]
        if need:
            log.warning("no --objects-model: methods %s need object masks and are skipped", ", ".join(need))
            cfg = dataclasses.replace(cfg, methods=[m for m in cfg.methods if m not in need])
            if not cfg.methods:
                raise UserError("--model without --objects-model leaves no method; add 'fc' to methods")
    jobs: list[Job] = dataset_jobs(cfg, dataset) if dataset else pile_jobs(cfg)
    out = Path(out)
    resolved = {"config": to_dict(cfg), "source": dataclasses.asdict(source),
                "dataset": str(dataset) if dataset else None}
    progress = Progress(out, resolved, resume)
    done = progress.load(jobs)
    if done:
        log.info("--resume: %d of %d piles already run in %s", len(done), len(jobs), out)
    progress.start()
    t0 = time.time()
    rows, pictures = run_all(cfg, source, jobs, workers or cfg.workers, done=done, on_result=progress.add)
    wall = time.time() - t0
    src = "oracle masks" if model is None else f"model {model}"
    piles = f"dataset {dataset}" if dataset else "piles settled from the seed"
    header = (f"# Trials: {len(rows)} ({cfg.trials_per_rod} per rod per method), {src}, {piles}, "
              f"seed {cfg.seed}"
              + (f", up to {cfg.retries} retries after a failure noticed in the bin" if cfg.retries else ""))
    text = report.markdown(rows, cfg.rods, cfg.methods, header)
    pic = report.picture(pictures, rows, cfg.methods)
    write_text(out / "trials.csv", report.csv_text(rows))
    if pic is not None:
        import cv2

        atomic_write(out / "trials.png", lambda p: cv2.imwrite(str(p), pic))
    else:
        (out / "trials.png").unlink(missing_ok=True)  # no stale picture of an older run
    if not report.rate_plot(rows, cfg.rods, cfg.methods, out / "rates.png"):
        (out / "rates.png").unlink(missing_ok=True)
    write_json(out / "config.json", resolved)
    write_text(out / "tables.md", text)
    means = {m: report.mean_rate(rows, cfg.rods, m) for m in cfg.methods}
    first = {m: report.mean_rate(rows, cfg.rods, m, first=True) for m in cfg.methods}
    log.info("%d trials in %.0f s -> %s", len(rows), wall, out)
    return {"rows": rows, "text": text, "means": means, "first_attempt": first}
