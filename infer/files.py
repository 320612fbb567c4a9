"""Recognising and reading model files: funcbin TorchScript bundles and training checkpoints.

Everything here is light (no training code): a robot cell loading ``model.pt`` goes
through this module only. Bad files become one-line ``UserError``s.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import warnings
import zipfile
from pathlib import Path

from funcbin.errors import UserError

log = logging.getLogger(__name__)

FORMAT = "funcbin-model/1"  # what ``funcbin export`` stamps into model.pt and model.json
CHECKPOINT_KEYS = ("model", "model_config", "family", "input")


@contextlib.contextmanager
def quiet_torchscript():
    """Silence TorchScript's deprecation notices (script / save / load) in this block only."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r".*torch\.jit.*deprecated.*")
        warnings.filterwarnings("ignore", message=r".*TorchScript.*deprecated.*")
        warnings.filterwarnings("ignore", message=r"RCNN always returns")
        yield


def sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def kind_of(path: str | Path) -> str:
    """``"torchscript"`` for a TorchScript archive, else ``"checkpoint"`` (checked on reading)."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: no such file; give a model.pt from 'funcbin export' or a training checkpoint")
    if not path.is_file():
        raise UserError(f"{path}: is not a file; give a model.pt from 'funcbin export' or a training checkpoint")
    if zipfile.is_zipfile(path):
        try:
            with zipfile.ZipFile(path) as z:
                names = z.namelist()
        except (zipfile.BadZipFile, OSError):
            names = []
        if any(n.endswith("/constants.pkl") or "/code/" in n for n in names):
            return "torchscript"
    return "checkpoint"


def read_checkpoint(path: str | Path) -> dict:
    """A training checkpoint (CONTRACTS.md "Model"), its keys checked; else UserError."""
    import torch

    path = Path(path)
    if kind_of(path) != "checkpoint":
        raise UserError(f"{path}: is a TorchScript file, not a training checkpoint; give the checkpoint .pt that 'funcbin train' wrote")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle, zip and torch errors all mean "not a checkpoint"
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:120]
        raise UserError(f"{path}: not a readable PyTorch checkpoint ({first}); give a checkpoint from 'funcbin train'") from None
    if not isinstance(ckpt, dict):
        raise UserError(f"{path}: holds a {type(ckpt).__name__}, not a funcbin checkpoint dict; give a checkpoint from 'funcbin train'")
    if ckpt and all(isinstance(v, torch.Tensor) for v in ckpt.values()):
        raise UserError(
            f"{path}: is a bare state dict (weights only); give the full checkpoint from 'funcbin train' "
            "(it names model_config, family and input encoding)"
        )
    missing = [k for k in CHECKPOINT_KEYS if k not in ckpt]
    if missing:
        raise UserError(f"{path}: not a funcbin checkpoint (no {', '.join(missing)}); give a checkpoint from 'funcbin train'")
    inp = ckpt["input"]
    if not isinstance(inp, dict) or inp.get("encoding") != "depth_u8":
        raise UserError(f"{path}: input.encoding must be 'depth_u8' (got {inp.get('encoding') if isinstance(inp, dict) else inp!r})")
    try:
        p_min, p_max = float(inp["p_min_m"]), float(inp["p_max_m"])
    except (KeyError, TypeError, ValueError):
        raise UserError(f"{path}: input needs numeric p_min_m and p_max_m (metres)") from None
    if not 0 <= p_min < p_max:
        raise UserError(f"{path}: input: need 0 <= p_min_m < p_max_m, got {p_min}, {p_max}")
    if inp.get("channels", "depth3") not in ("depth3", "normals"):
        raise UserError(f"{path}: input.channels must be 'depth3' or 'normals', got {inp.get('channels')!r}")
    return ckpt


def load_torchscript(path: str | Path, device: str = "cpu"):
    """``torch.jit.load`` a funcbin bundle (importing torchvision first for its ops)."""
    import torch
    import torchvision  # noqa: F401 -- registers torchvision::nms and roi_align for the scripted model

    path = Path(path)
    try:
        with quiet_torchscript():
            module = torch.jit.load(str(path), map_location=device)
    except Exception as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:120]
        raise UserError(f"{path}: cannot load this TorchScript file ({first}); re-export it with 'funcbin export'") from None
    if getattr(module, "funcbin_format", None) != FORMAT or not hasattr(module, "predict_batch") or not hasattr(module, "meta"):
        raise UserError(
            f"{path}: a TorchScript file of another model (no {FORMAT} marker); export a funcbin model with 'funcbin export'"
        )
    try:
        meta = json.loads(module.meta)
    except (TypeError, ValueError):
        raise UserError(f"{path}: its embedded metadata is unreadable; re-export it with 'funcbin export'") from None
    from funcbin.labels import taxonomy

    taxonomy.register_family_defs(meta.get("family_defs"), str(path))  # a family that is not built in
    module.eval()
    return module, meta
