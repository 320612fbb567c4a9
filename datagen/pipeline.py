"""Dataset generation: scene i of a dataset depends only on (seed, i).

One scene = one settled pile of one part type; frames = ``views_per_pile`` jittered
camera views of the pile, then of the pile after each picking step (the top part taken
away and the rest settled again). Attempt j of scene i draws from
``default_rng([seed, i, j])``; an attempt whose pile has a part below the floor, out of
the bin, interpenetrating another beyond tolerance, or still moving is drawn again and
its reason counted.

A scene folder is written under a temporary name and renamed, so it is whole or
absent; ``--resume`` skips whole folders. Each folder keeps its COCO records
(``annotations.json``), so the COCO files are assembled from the folders alone
(``finalize``): shards merged, resumed runs and straight runs give the same bytes.

Shards may share one ``--out``: each writes only its own scenes, ``config.json`` is checked
and written under the folder's lock, a second run of the same shard is refused while the
first runs, and whichever shard finds every scene complete finalizes (under the lock).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import shutil
import time
from collections import Counter
from pathlib import Path

from funcbin.datagen.config import (
    DatasetConfig,
    load_checked_part,
)
from funcbin.datagen.finalize import finalize
from funcbin.datagen.generator import Generator, SceneResult, write_scene
from funcbin.datagen.layout import (
    RUN_CONFIG,
    complete_scenes,
    config_dict,
    scene_folders,
)
from funcbin.errors import UserError
from funcbin.io import write_json
from funcbin.outputs import exclusive
from funcbin.procs import die_with_parent

log = logging.getLogger(__name__)

_WORKER: dict = {}  # a worker process's Generator and output folder


def _worker_init(cfg: DatasetConfig, source: str, out_dir: str, log_level: int,
                 parent_pid: int | None = None):
    """A pool worker's (``parent_pid``: the run's) or the serial run's (None) set-up."""
    if parent_pid is not None:
        die_with_parent(parent_pid)  # first: a killed run must not leave workers writing scenes
    logging.getLogger().setLevel(log_level)
    _WORKER["gen"] = Generator(cfg, source)
    _WORKER["out"] = Path(out_dir)


def _worker_scene(i: int) -> SceneResult:
    gen: Generator = _WORKER["gen"]
    scene_json, records, files, result = gen.scene(i)
    t = time.perf_counter()
    write_scene(_WORKER["out"], i, scene_json, records, files)
    result.times["write"] = result.times.get("write", 0.0) + time.perf_counter() - t
    result.pid, result.rss_mb = os.getpid(), _rss_mb()
    return result


def _rss_mb() -> float:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def parse_shard(text: str | None) -> tuple[int, int]:
    """``K/N`` (or None: from SLURM_ARRAY_TASK_ID/SLURM_ARRAY_TASK_COUNT or
    JOB_COMPLETION_INDEX/FUNCBIN_SHARD_COUNT; else 0/1)."""
    if text is None:
        env = os.environ
        if "SLURM_ARRAY_TASK_ID" in env and "SLURM_ARRAY_TASK_COUNT" in env:
            k = int(env["SLURM_ARRAY_TASK_ID"]) - int(env.get("SLURM_ARRAY_TASK_MIN", "0"))
            text = f"{k}/{env['SLURM_ARRAY_TASK_COUNT']}"
        elif "JOB_COMPLETION_INDEX" in env:
            n = env.get("FUNCBIN_SHARD_COUNT")
            if n is None:
                raise UserError("JOB_COMPLETION_INDEX is set: also set FUNCBIN_SHARD_COUNT to the job's completions")
            text = f"{env['JOB_COMPLETION_INDEX']}/{n}"
        else:
            return 0, 1
    try:
        k, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise UserError(f"--shard {text!r}: expected K/N, e.g. 0/4") from None
    if not 0 <= k < n:
        raise UserError(f"--shard {text}: need 0 <= K < N")
    return k, n


def prepare_out(out_dir: Path, cfg: DatasetConfig, resume: bool, shard: tuple[int, int] = (0, 1)) -> None:
    """Create ``out_dir`` and its ``config.json``, or check it belongs to this config.

    Without ``resume`` a folder of this config is refused when it already holds scenes of
    this shard (a straight run: when it holds the dataset at all); other shards' scenes are
    expected there, so shards may share one folder.
    """
    cfg_path = out_dir / RUN_CONFIG
    with _folder_lock(out_dir):
        if cfg_path.is_file():
            if not _same_config(cfg_path, cfg):
                raise UserError(f"{out_dir}: holds a dataset of another config; use a new --out "
                                "(or delete the folder)")
            k, n = shard
            mine = [i for i in scene_folders(out_dir) if i % n == k]
            if not resume and n == 1:
                raise UserError(f"{out_dir}: already holds a dataset; pass --resume to finish "
                                "it or choose a new --out")
            if not resume and mine:
                raise UserError(f"{out_dir}: already holds {len(mine)} scenes of shard {k}/{n}; "
                                "pass --resume to finish that shard or choose a new --out")
        elif any(out_dir.iterdir()):
            raise UserError(f"{out_dir}: exists and is not a funcbin dataset folder; choose a new --out")
        write_json(cfg_path, config_dict(cfg))
        (out_dir / "scenes").mkdir(exist_ok=True)


def _same_config(cfg_path: Path, cfg: DatasetConfig) -> bool:
    """Whether the folder's config.json is ``cfg`` (keys added since it was written count as
    their defaults)."""
    from funcbin.config import from_dict

    try:
        old = from_dict(DatasetConfig, json.loads(cfg_path.read_text(encoding="utf-8")), str(cfg_path))
    except (UserError, ValueError):
        return False
    return config_dict(old) == config_dict(cfg)


@contextlib.contextmanager
def _folder_lock(out_dir: Path):
    """Hold ``out_dir``'s lock (made if missing), waiting for it: shards starting or
    finishing together into one folder take turns at config.json and finalize."""
    out_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(out_dir, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


@contextlib.contextmanager
def _shard_lock(out_dir: Path, shard: tuple[int, int]):
    """Refuse a second run of this shard into ``out_dir`` while one runs (it would remove
    the first's temporary folders and write the same scenes); held for the whole run."""
    k, n = shard
    d = out_dir / f".running-shard-{k}-of-{n}"
    with contextlib.ExitStack() as stack:
        try:
            stack.enter_context(exclusive(d, "--out"))
        except UserError:
            raise UserError(f"--out {out_dir}: another run is generating shard {k}/{n} into it; wait "
                            "for it to finish (or stop it, then --resume)") from None
        try:
            yield
        finally:
            stack.close()
            with contextlib.suppress(OSError):
                d.rmdir()  # a killed run's (exclusive removes only a folder it made)


def _remove_leftovers(out_dir: Path, shard: tuple[int, int]) -> None:
    """Remove the temporary scene folders of this shard's scenes (a killed run's); other
    shards' are theirs."""
    k, n = shard
    for p in (out_dir / "scenes").iterdir():
        parts = p.name.split("-")
        if p.name.startswith(".tmp-") and len(parts) >= 3 and parts[1].isdigit() and int(parts[1]) % n == k:
            shutil.rmtree(p, ignore_errors=True)


def generate(cfg: DatasetConfig, out_dir: str | Path, workers: int = 1, shard: tuple[int, int] = (0, 1),
             resume: bool = False, source: str = "config", progress: bool = True,
             ray: str | None = None, verify: bool = False) -> dict:
    """Generate the scenes of ``shard`` into ``out_dir``; finalize when all are there.

    ``resume`` keeps the finished scenes there, trusted by their files.sha256 record (nothing
    hashed); with ``verify`` every one is hashed and those that do not match are made again.

    ``ray``: None, scenes in this process or a pool of ``workers``; else one Ray task per
    scene (datagen/ray_backend.py) on a local Ray ("") or the cluster at that address.
    Returns a summary: scenes written, this shard's scenes already there (skipped), frames,
    redraws by reason, timings, whether the dataset was finalized.
    """
    if ray is None:
        return _generate_shard(cfg, Path(out_dir), workers, shard, resume, source, progress, None,
                               verify)
    from funcbin.datagen import ray_backend

    with ray_backend.connected(ray):  # before --out is touched: a failed connect leaves nothing
        return _generate_shard(cfg, Path(out_dir), 1, shard, resume, source, progress, ray, verify)


def _generate_shard(cfg: DatasetConfig, out_dir: Path, workers: int, shard: tuple[int, int],
                    resume: bool, source: str, progress: bool, ray: str | None,
                    verify: bool = False) -> dict:
    k, n = shard
    prepare_out(out_dir, cfg, resume, shard)
    with _shard_lock(out_dir, shard):
        _remove_leftovers(out_dir, shard)
        mine = [i for i in range(cfg.scenes) if i % n == k]
        done = complete_scenes(out_dir, verify=verify)
        todo = [i for i in mine if i not in done]
        # decompositions once, before the workers start (they find them in the cache)
        prepare_collision_objs(cfg, source)
        summary = _run_scenes(cfg, source, out_dir, todo, workers, progress, ray is not None)
        summary["skipped"] = len(mine) - len(todo)
    summary["finalized"] = False
    with _folder_lock(out_dir):  # shards finishing together take turns (same bytes either way)
        if complete_scenes(out_dir) >= set(range(cfg.scenes)):
            finalize(out_dir, cfg)
            summary["finalized"] = True
    return summary


def _run_scenes(cfg: DatasetConfig, source: str, out_dir: Path, todo: list[int], workers: int,
                progress: bool, ray: bool = False) -> dict:
    """Generate and write scenes ``todo`` (serially, in a pool of ``workers``, or as Ray tasks
    on the cluster connected to)."""
    from funcbin.bars import progress_bar

    summary = {"written": 0, "frames": 0, "redraws": Counter(), "times": Counter(), "rss_mb": {}}
    t0 = time.perf_counter()
    bar = progress_bar(total=len(todo), unit="scene", disable=not progress or not todo, desc="dataset")

    def take(res: SceneResult):
        summary["written"] += 1
        summary["frames"] += res.frames
        summary["redraws"].update(res.redraws)
        summary["times"].update(res.times)
        first = summary["rss_mb"].setdefault(res.pid, [res.rss_mb, res.rss_mb, res.rss_mb])
        first[1], first[2] = res.rss_mb, max(first[2], res.rss_mb)  # [first, last, max]
        el = time.perf_counter() - t0
        bar.set_postfix_str(f"{summary['frames'] / max(el, 1e-9):.2f} frames/s", refresh=False)
        bar.update(1)

    try:
        if ray:
            from funcbin.datagen import ray_backend

            with contextlib.closing(ray_backend.scenes(cfg, source, out_dir, todo,
                                                       logging.getLogger().level)) as results:
                for res in results:
                    take(res)
        elif workers <= 1 or len(todo) <= 1:
            _worker_init(cfg, source, str(out_dir), logging.getLogger().level)
            try:
                for i in todo:
                    take(_worker_scene(i))
            finally:
                _WORKER.pop("gen").close()
        else:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_worker_init,
                          initargs=(cfg, source, str(out_dir), logging.getLogger().level, os.getpid()),
                          maxtasksperchild=None) as pool:
                for res in pool.imap_unordered(_worker_scene, todo, chunksize=1):
                    take(res)
    finally:
        bar.close()
    summary["elapsed_s"] = time.perf_counter() - t0
    return summary


def prepare_collision_objs(cfg: DatasetConfig, source: str) -> None:
    """Compute (cache) every part's collision OBJ in this process."""
    from funcbin.datagen import decompose

    for name in dict.fromkeys(cfg.parts):
        decompose.collision_obj(load_checked_part(name, source), cfg.physics.cache_dir,
                                method=cfg.physics.decomposition, sectors=cfg.physics.sectors)
