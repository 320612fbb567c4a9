"""``funcbin dataset --ray [ADDRESS]``: one Ray task per scene, on a local or remote cluster.

Each task runs the pool workers' per-scene function (``pipeline._worker_scene``): the same
Generator, the same ``write_scene`` (temporary folder, then rename) into ``--out``, so a
scene's bytes do not depend on what ran it. The driver prepares ``--out``, submits the
tasks, counts the results and finalizes, as a pool run does. Every node must see ``--out``
(and the driver's working folder, against which relative part paths resolve) at the same
path: a shared filesystem. A Ray worker process keeps its Generator between tasks of one run.

A killed driver takes its tasks with it (Ray ends the tasks of a job whose driver is gone);
a scene being written then is left as a ``.tmp-*`` folder at most, which the next
``--resume`` run of that shard removes.

``ray`` is imported only here, inside functions.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import socket
import uuid
from collections.abc import Iterator
from pathlib import Path

from funcbin.datagen.config import DatasetConfig
from funcbin.datagen.generator import SceneResult
from funcbin.datagen.layout import RUN_CONFIG
from funcbin.errors import UserError

INSTALL = "pip install 'funcbin[ray]'"
_ENV_PREFIXES = ("FUNCBIN_",)  # settings a scene reads (cache root, sim jitter) travel to the tasks


def require_ray():
    """The ``ray`` module, or a UserError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise UserError(f"--ray: Ray is not installed; install it with {INSTALL}") from None
    return ray


@contextlib.contextmanager
def connected(address: str):
    """Connect to Ray for the run: ``address`` "" starts or joins a local Ray (RAY_ADDRESS
    is honoured), else ``ray.init(address=address)``. An already connected process keeps
    its connection (and it is left open); one made here is shut down at the end."""
    ray = require_ray()
    if ray.is_initialized():
        yield
        return
    if address:
        _probe(address, f"--ray {address}")
    elif os.environ.get("RAY_ADDRESS"):
        _probe(os.environ["RAY_ADDRESS"], f"--ray (RAY_ADDRESS={os.environ['RAY_ADDRESS']})")
    kwargs = {"include_dashboard": False} if not address else {}
    if not address:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # a dataset run reports nothing
    try:
        ray.init(address=address or None, **kwargs)
    except (ConnectionError, ValueError, RuntimeError, TimeoutError) as e:
        what = f"--ray {address}" if address else "--ray"
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UserError(f"{what}: cannot connect to Ray ({first}); start a cluster with "
                        "`ray start --head` or give its address (--ray HOST:6379)") from None
    try:
        yield
    finally:
        ray.shutdown()


def _probe(address: str, what: str) -> None:
    """Refuse a HOST:PORT (or ray://HOST:PORT) nothing listens on at once: Ray itself retries
    a dead address for minutes before it gives up."""
    m = re.fullmatch(r"(?:ray://)?\[?([^/\[\]]+?)\]?:(\d+)", address)
    if m is None:
        return  # "auto", "local", ...: Ray answers those quickly itself
    try:
        socket.create_connection((m[1], int(m[2])), timeout=10).close()
    except OSError as e:
        raise UserError(f"{what}: nothing answers there ({e.strerror or e}); start the "
                        "cluster with `ray start --head` or fix the address") from None


def scenes(cfg: DatasetConfig, source: str, out_dir: Path, todo: list[int],
           log_level: int) -> Iterator[SceneResult]:
    """Run scenes ``todo`` as Ray tasks (connected already); yield each result as it
    completes. At most a few tasks per cluster CPU wait at once, so a dataset of millions of
    scenes costs the driver little; leaving the loop early cancels the tasks not yet done."""
    ray = require_ray()
    task = ray.remote(num_cpus=1)(_scene_task)
    run = ray.put({"token": uuid.uuid4().hex, "cfg": cfg, "source": _absolute(source),
                   "out": str(Path(out_dir).resolve()), "cwd": os.getcwd(), "log_level": log_level,
                   "env": {k: v for k, v in os.environ.items() if k.startswith(_ENV_PREFIXES)}})
    cpus = int(ray.cluster_resources().get("CPU", 1))
    window = max(4 * cpus, 256)
    it = iter(todo)
    pending: dict = {}
    try:
        while True:
            for i in it:
                pending[task.remote(run, i)] = i
                if len(pending) >= window:
                    break
            if not pending:
                return
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                del pending[ref]
                yield _result(ray, ref)
    finally:
        for ref in pending:
            ray.cancel(ref)  # queued ones never start; a running one finishes its scene whole


def _result(ray, ref) -> SceneResult:
    """A task's SceneResult; a task's UserError as itself (one line, not Ray's traceback)."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as e:
        if isinstance(e.cause, UserError):
            raise e.cause from None
        raise


def _absolute(source: str) -> str:
    """The config's path made absolute (parts given relative to it resolve from any cwd);
    "config" (no file) as it is."""
    p = Path(source)
    return str(p.resolve()) if p.is_file() else source


def _scene_task(run: dict, i: int) -> SceneResult:
    """A Ray task: scene ``i`` of ``run``, generated and written as a pool worker does."""
    from funcbin.datagen import pipeline

    if pipeline._WORKER.get("run") != run["token"]:
        _enter(run)
    return pipeline._worker_scene(i)


def _enter(run: dict) -> None:
    """Set this Ray worker process up for ``run`` (once per process and run)."""
    from funcbin.datagen import pipeline

    out = Path(run["out"])
    if not (out / RUN_CONFIG).is_file():
        raise UserError(f"--out {out}: not seen from Ray node {socket.gethostname()}; with --ray "
                        "every node needs --out at the same path (a shared filesystem)")
    with contextlib.suppress(OSError):
        os.chdir(run["cwd"])  # relative part paths resolve as in the driver
    os.environ.update(run["env"])
    old = pipeline._WORKER.pop("gen", None)
    if old is not None:
        old.close()
    pipeline._worker_init(run["cfg"], run["source"], str(out), run["log_level"])
    pipeline._WORKER["run"] = run["token"]
    logging.getLogger(__name__).debug("ray worker %d set up for %s", os.getpid(), out)
