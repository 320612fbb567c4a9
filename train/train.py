"""Train Mask R-CNN on a funcbin dataset: one straight ``main`` (torchvision references style).

data -> model -> optimizer and schedule -> resume -> loop (train, evaluate, checkpoint).
Run alone or under ``torchrun`` (DDP from its environment variables; NCCL on CUDA,
gloo on CPU). Outputs in ``out``: ``config.json`` (resolved), ``last.pt`` (each epoch),
``best.pt`` (best val segm AP), ``metrics.jsonl`` (one line an epoch), ``curves.png``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from funcbin.config import from_dict, load_yaml, to_dict
from funcbin.errors import UserError
from funcbin.io import atomic_write, write_json, write_text
from funcbin.labels import taxonomy
from funcbin.train.curves import plot_curves
from funcbin.train.data import AugConfig, DepthCocoDataset, collate, open_split
from funcbin.train.model import ModelConfig, build_model

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "funcbin-checkpoint/1"


@dataclass
class DataConfig:
    task: str = "functions"  # functions | objects (whole parts, the estimator's object term) | joint (both)
    train_split: str = "train"
    val_split: str = "val"
    channels: str = "depth3"  # depth3 | normals
    batch_size: int = 2  # global: split over the processes of a DDP run
    workers: int = 0  # DataLoader worker processes per training process
    max_val_images: int = 0  # evaluate on the first N val images (0 = all)
    repeat: int = 1  # passes over the train split an epoch (tiny datasets: fewer evaluations)
    aug: AugConfig = field(default_factory=AugConfig)

    def __post_init__(self) -> None:
        if self.task not in ("functions", "objects", "joint"):
            raise ValueError(f"data.task: unknown {self.task!r}; choose functions, objects or joint")
        if self.batch_size < 1 or self.workers < 0 or self.max_val_images < 0 or self.repeat < 1:
            raise ValueError("data.batch_size: must be >= 1 (and workers, max_val_images >= 0)")


LOSSES = ("loss_classifier", "loss_box_reg", "loss_mask", "loss_objectness", "loss_rpn_box_reg")


@dataclass
class OptimConfig:
    name: str = "sgd"  # sgd | adamw
    lr: float = 0.02
    momentum: float = 0.9  # sgd only
    weight_decay: float = 1e-4
    warmup_steps: int = 100  # linear warm-up from lr * warmup_factor
    warmup_factor: float = 0.001
    schedule: str = "cosine"  # cosine | multistep | constant, over all steps of the run
    milestones: list[float] = field(default_factory=lambda: [0.67, 0.89])  # multistep: fractions of the run
    gamma: float = 0.1
    clip_grad_norm: float = 0.0  # 0 = no clipping
    # factor on each of torchvision's Mask R-CNN losses in the sum trained on (missing = 1)
    loss_weights: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.name not in ("sgd", "adamw"):
            raise ValueError(f"optim.name: unknown {self.name!r}; choose sgd or adamw")
        if self.schedule not in ("cosine", "multistep", "constant"):
            raise ValueError(f"optim.schedule: unknown {self.schedule!r}; choose cosine, multistep or constant")
        if not self.lr > 0:
            raise ValueError("optim.lr: must be > 0")
        if not isinstance(self.loss_weights, dict):
            raise ValueError("optim.loss_weights: give a mapping such as {loss_mask: 2.0}")
        for k, w in self.loss_weights.items():
            if k not in LOSSES:
                raise ValueError(f"optim.loss_weights: unknown loss {k!r}; choose from {', '.join(LOSSES)}")
            if isinstance(w, bool) or not isinstance(w, (int, float)) or w < 0:
                raise ValueError(f"optim.loss_weights.{k}: give a number >= 0, got {w!r}")


@dataclass
class TrainConfig:
    seed: int = 0
    epochs: int = 10
    device: str = "auto"  # auto | cpu | cuda
    amp: bool = True  # mixed precision on CUDA (ignored on CPU)
    family: str | None = None  # if set, the dataset's family must be this one
    eval_every: int = 1  # evaluate every N epochs (and after the last)
    keep_checkpoints: str = "last"  # last | all (also epoch_NNN.pt)
    cpu_threads: int = 0  # torch.set_num_threads when > 0 (1 beats 2 on cores other jobs share)
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.eval_every < 1:
            raise ValueError("epochs: must be >= 1 (and eval_every >= 1)")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"device: unknown {self.device!r}; choose auto, cpu or cuda")
        if self.keep_checkpoints not in ("last", "all"):
            raise ValueError("keep_checkpoints: choose last or all")
        if self.data.aug.crop is not None and self.model.resize_train:
            raise ValueError("data.aug.crop: set model.resize_train: false too, or the crop windows are "
                             "scaled back up to model.min_size")


def load_config(path: str | Path) -> TrainConfig:
    return from_dict(TrainConfig, load_yaml(path), source=str(path))


def lr_lambda(optim: OptimConfig, total_steps: int):
    """Multiplier of the base lr at a step: linear warm-up times the schedule."""

    def f(step: int) -> float:
        warm = 1.0
        if step < optim.warmup_steps:
            a = step / optim.warmup_steps
            warm = optim.warmup_factor * (1 - a) + a
        t = min(step / max(total_steps, 1), 1.0)
        if optim.schedule == "cosine":
            sched = 0.5 * (1 + math.cos(math.pi * t))
        elif optim.schedule == "multistep":
            sched = optim.gamma ** sum(t >= m for m in optim.milestones)
        else:
            sched = 1.0
        return warm * sched

    return f


def _epoch_seed(seed: int, epoch: int, rank: int) -> int:
    return int(np.random.SeedSequence([seed, epoch, rank]).generate_state(1)[0])


def _save(obj: dict, path: Path) -> None:
    import torch

    atomic_write(path, lambda p: torch.save(obj, p))


def load_checkpoint(path: str | Path) -> dict:
    """A checkpoint written by ``main`` (tensors and plain values only)."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: checkpoint not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise UserError(f"{path}: not a funcbin checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ckpt, dict) or "model" not in ckpt or "model_config" not in ckpt:
        raise UserError(f"{path}: not a funcbin checkpoint (no model / model_config)")
    return ckpt


def _dist_env() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0"))


def main(cfg: TrainConfig, dataset: str | Path, out: str | Path, resume: bool = False,
         show_progress: bool = True) -> dict:
    """Train per ``cfg`` on ``dataset``, writing to ``out``. Returns the last epoch's record."""
    import torch

    out = Path(out)
    rank, world, local_rank = _dist_env()
    if cfg.cpu_threads > 0:
        torch.set_num_threads(cfg.cpu_threads)
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise UserError("device: cuda asked for but torch sees no CUDA device; use --device cpu")
    use_cuda = cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available())
    device = torch.device(f"cuda:{local_rank}" if use_cuda else "cpu")
    if cfg.data.batch_size % world:
        raise UserError(f"data.batch_size: {cfg.data.batch_size} does not split over {world} processes")
    per_rank = cfg.data.batch_size // world

    # data
    train_split = open_split(dataset, cfg.data.task, cfg.data.train_split)
    val_split = open_split(dataset, cfg.data.task, cfg.data.val_split)
    if cfg.family is not None and train_split.family != cfg.family:
        raise UserError(f"family: config expects {cfg.family!r}, dataset {dataset} holds {train_split.family!r}")
    if val_split.categories != train_split.categories:
        raise UserError(f"{val_split.ann_file}: categories differ from {train_split.ann_file}")
    categories = train_split.categories
    train_ds = DepthCocoDataset(train_split, cfg.data.channels, cfg.data.aug, seed=cfg.seed, repeat=cfg.data.repeat)
    val_ids = val_split.image_ids[: cfg.data.max_val_images or None]
    val_ds = DepthCocoDataset(val_split, cfg.data.channels, None, seed=cfg.seed, image_ids=val_ids)
    ckpt_path = out / "last.pt"
    ckpt = None
    if ckpt_path.exists() and not resume:
        raise UserError(f"{out}: holds a training run (last.pt); pass --resume to continue it or choose another --out")
    if resume and not ckpt_path.exists():
        raise UserError(f"--resume: {out} holds no last.pt to continue; drop --resume to start a new run "
                        "there, or give the run folder that holds it")
    if resume:
        ckpt = load_checkpoint(ckpt_path)
        if ckpt.get("categories") != categories:
            raise UserError(f"{ckpt_path}: the model was trained on categories "
                            f"{[c['name'] for c in ckpt.get('categories') or []]}, dataset {dataset} has "
                            f"{[c['name'] for c in categories]}; use a matching dataset or a new --out")
        # a checkpoint older than a ModelConfig field holds that field's default
        if from_dict(ModelConfig, dict(ckpt["model_config"])).to_dict() != cfg.model.to_dict():
            raise UserError(f"{ckpt_path}: model config differs from the one given; resume with the run's config "
                            f"({out / 'config.json'})")

    with _process_group(world, use_cuda, device):
        return _train(cfg, dataset, out, resume, ckpt, device, rank, world, per_rank,
                      train_ds, val_ds, categories, show_progress)


@contextlib.contextmanager
def _process_group(world: int, use_cuda: bool, device):
    """DDP process group from torchrun's environment (NCCL on CUDA, gloo on CPU)."""
    import torch
    import torch.distributed as dist

    owned = world > 1 and not dist.is_initialized()
    if owned:
        if use_cuda:
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if use_cuda else "gloo")
    try:
        yield
    finally:
        if owned:
            dist.destroy_process_group()


def _train(cfg, dataset, out, resume, ckpt, device, rank, world, per_rank, train_ds, val_ds,
           categories, show_progress) -> dict:
    """The loop of ``main`` once inputs are checked and the process group is up."""
    import torch
    import torch.distributed as dist
    from torch.utils.data import DataLoader
    from torch.utils.data.distributed import DistributedSampler

    from funcbin.train.engine import evaluate, train_one_epoch

    torch.manual_seed(cfg.seed)
    sampler = DistributedSampler(train_ds, num_replicas=world, rank=rank, shuffle=True, seed=cfg.seed)
    loader = DataLoader(train_ds, batch_size=per_rank, sampler=sampler, num_workers=cfg.data.workers,
                        collate_fn=collate, pin_memory=device.type == "cuda",
                        generator=torch.Generator().manual_seed(cfg.seed), persistent_workers=False)
    val_loader = DataLoader(val_ds, batch_size=max(per_rank, 1), shuffle=False, num_workers=cfg.data.workers,
                            collate_fn=collate)
    model, net, optimizer, scheduler, scaler, amp = _model_and_optimizer(cfg, len(categories) + 1, device, world,
                                                                         cfg.epochs * len(loader))
    ddp = world > 1

    start_epoch, step, history, best = _resume_state(ckpt, model, optimizer, scheduler, scaler, out)
    if start_epoch >= cfg.epochs:
        log.info("%s: already trained for %d epochs", out, start_epoch)
        return history[-1] if history else {}

    tb = None
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "config.json", {"train_config": to_dict(cfg), "dataset": str(dataset),
                                         "family": train_ds.split.family, "categories": categories, "world_size": world})
        try:
            from torch.utils.tensorboard import SummaryWriter

            tb = SummaryWriter(str(out / "tb"))
        except ImportError:
            log.debug("tensorboard not installed; curves only in curves.png")

    record: dict = {}
    for epoch in range(start_epoch, cfg.epochs):
        # every epoch's randomness from (seed, epoch, rank): a resumed run replays it exactly
        torch.manual_seed(_epoch_seed(cfg.seed, epoch, rank))
        sampler.set_epoch(epoch)
        train_ds.set_epoch(epoch)
        stats = train_one_epoch(net, optimizer, scheduler, loader, device, epoch + 1, scaler=scaler, amp=amp,
                                clip_grad_norm=cfg.optim.clip_grad_norm, show_progress=show_progress and rank == 0,
                                loss_weights=cfg.optim.loss_weights)
        step += stats["steps"]
        if ddp:  # the logged loss: mean over processes
            t = torch.tensor([stats["loss"]], dtype=torch.float64, device=device)
            dist.all_reduce(t)
            stats["loss"] = float(t) / world
        record = {"epoch": epoch + 1, "step": step, "lr": optimizer.param_groups[0]["lr"], "train": stats}
        last = epoch + 1 == cfg.epochs
        if rank == 0:
            if (epoch + 1) % cfg.eval_every == 0 or last:
                record["val"] = evaluate(model, val_loader, val_ds.split, device, show_progress,
                                         cfg.model.mask_threshold)
            history.append(record)
            seg = (record.get("val") or {}).get("segm", {}).get("AP")
            is_best = seg is not None and seg > best
            best = max(best, seg) if seg is not None else best
            ck = _checkpoint(model, optimizer, scheduler, scaler, cfg, train_ds.split, categories, record,
                             best, history)
            _save(ck, out / "last.pt")
            if cfg.keep_checkpoints == "all":
                _save(ck, out / f"epoch_{epoch + 1:03d}.pt")
            if is_best:
                _save(ck, out / "best.pt")
            write_text(out / "metrics.jsonl", "".join(json.dumps(h, sort_keys=True) + "\n" for h in history))
            plot_curves(history, out / "curves.png")
            _log_epoch(tb, record, cfg.epochs)
        if ddp:
            dist.barrier()
    if tb is not None:
        tb.close()
    return record


def _model_and_optimizer(cfg, num_classes: int, device, world: int, total_steps: int):
    """(model, the module trained (DDP-wrapped when world > 1), optimizer, schedule, AMP
    scaler or None, amp on)."""
    import torch

    from funcbin import jitter

    model = build_model(cfg.model, num_classes)
    jitter.weights(model)  # FUNCBIN_SIM_JITTER: another CPU's last bits, before any step
    model = model.to(device)
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    params = [p for p in model.parameters() if p.requires_grad]
    if cfg.optim.name == "sgd":
        optimizer = torch.optim.SGD(params, lr=cfg.optim.lr, momentum=cfg.optim.momentum,
                                    weight_decay=cfg.optim.weight_decay)
    else:
        optimizer = torch.optim.AdamW(params, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(cfg.optim, total_steps))
    amp = cfg.amp and device.type == "cuda"
    scaler = torch.amp.GradScaler("cuda") if amp else None
    return model, net, optimizer, scheduler, scaler, amp


def _resume_state(ckpt, model, optimizer, scheduler, scaler, out) -> tuple[int, int, list, float]:
    """(epochs done, steps done, metrics history, best val segm AP): a checkpoint's states
    loaded, or a fresh run's zeros."""
    if ckpt is None:
        return 0, 0, [], -1.0
    model.load_state_dict(ckpt["model"])
    optimizer.load_state_dict(ckpt["optimizer"])
    scheduler.load_state_dict(ckpt["scheduler"])
    if scaler is not None and ckpt.get("scaler"):
        scaler.load_state_dict(ckpt["scaler"])
    history = list(ckpt.get("metrics", {}).get("history", []))
    best = float(ckpt.get("metrics", {}).get("best_segm_AP", -1.0))
    log.info("resuming %s after epoch %d (step %d)", out, int(ckpt["epoch"]), int(ckpt["step"]))
    return int(ckpt["epoch"]), int(ckpt["step"]), history, best


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.3f}"


def _checkpoint(model, optimizer, scheduler, scaler, cfg, split, categories, record, best, history) -> dict:
    """What last.pt holds: the states to resume and what export and evaluation read."""
    return {
        "format": CHECKPOINT_FORMAT,
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "scaler": scaler.state_dict() if scaler is not None else {},
        "epoch": record["epoch"],
        "step": record["step"],
        "model_config": cfg.model.to_dict(),
        "train_config": to_dict(cfg),
        "categories": categories,
        "family": split.family,
        **({"family_defs": defs} if (defs := taxonomy.family_defs(split.family.split("+"))) else {}),
        "task": cfg.data.task,
        "input": {"encoding": "depth_u8", "p_min_m": split.p_min_m, "p_max_m": split.p_max_m,
                  "channels": cfg.data.channels},
        "metrics": {"last": record.get("val") or {}, "best_segm_AP": best, "history": history},
    }


def _log_epoch(tb, record: dict, epochs: int) -> None:
    """One log line an epoch, and the TensorBoard scalars when it is installed."""
    stats, v = record["train"], record.get("val") or {}
    if tb is not None:
        tb.add_scalar("train/loss", stats["loss"], record["epoch"])
        for iou in ("segm", "bbox"):
            if v:
                tb.add_scalar(f"val/{iou}_AP", v[iou]["AP"] or 0.0, record["epoch"])
    log.info("epoch %d/%d loss %.4f %.2f img/s data wait %.1f%% | val segm AP %s AP50 %s",
             record["epoch"], epochs, stats["loss"], stats["images_per_s"], 100 * stats["data_wait_share"],
             _fmt(v.get("segm", {}).get("AP")), _fmt(v.get("segm", {}).get("AP50")))
