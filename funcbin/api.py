"""The Python API for a robot cell: load the models once, then call per frame.

    from funcbin import Estimator
    est = Estimator.load("runs/export/model.pt", objects_model="runs/export/objects.pt")
    result = est("frame.png", "camera_info.yaml", top=5)
    best = result["candidates"][0]          # G, A, their part, scores (estimator/ docs)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from funcbin.errors import UserError


class Estimator:
    """Function model (+ optional objects model) and estimator config, held between frames."""

    def __init__(self, predictor, objects_predictor, cfg):
        from funcbin.estimator.sources import objects_source

        objects_predictor = objects_source(predictor, objects_predictor)  # a joint model: itself
        if cfg.weights.w3 != 0 and objects_predictor is None:
            raise UserError("weights.w3: the object term needs an objects model; pass objects_model, "
                            "a joint model, or set weights.w3: 0")
        if cfg.method == "baseline" and objects_predictor is None:
            raise UserError("method baseline: needs an objects model (objects_model) or a joint model")
        self.predictor, self.objects_predictor, self.cfg = predictor, objects_predictor, cfg

    @classmethod
    def load(cls, model: str | Path, objects_model: str | Path | None = None,
             config: str | Path | None = None, device: str = "cpu", cell=None, **overrides) -> Estimator:
        """``model``: exported model.pt (or checkpoint); ``config``: estimator YAML (None:
        defaults, with w3 = 1 when an objects model or a joint model gives whole parts); ``cell``: a cell
        file or ``funcbin.cell.Cell`` (its gripper, and its camera when a call gives none);
        ``overrides``: top-level keys."""
        from funcbin import infer
        from funcbin.estimator.config import load_config
        from funcbin.estimator.sources import joint

        for p in (model, objects_model):
            if p is not None and not Path(p).is_file():
                raise UserError(f"{p}: model file not found; give an exported model.pt")
        pred = infer.load(str(model), device=device)
        opred = infer.load(str(objects_model), device=device) if objects_model else None
        if (opred is not None or joint(pred)) and config is None and "weights" not in overrides:
            overrides["weights"] = {"w3": 1.0}
        from funcbin.cell import Cell, load_cell

        cell = cell if isinstance(cell, Cell) or cell is None else load_cell(cell)
        est = cls(pred, opred, load_config(config, cell=cell, **overrides))
        est.camera = cell.camera if cell is not None else None
        return est

    camera = None  # the cell's camera (Estimator.load(cell=...)): used when a call gives none

    def __call__(self, depth, camera=None, top: int | None = None, **depth_options) -> dict:
        """``depth``: a file (``funcbin.frame.read_depth``) or an (H, W) array in metres;
        ``camera``: a file (``funcbin.frame.read_camera``) or a dict with ``K`` (funcbin
        convention) and optionally ``T_world_cam``, ``width``, ``height``. Returns the
        estimate: ``candidates`` ranked best first (at most ``top``), or none and a ``reason``."""
        from funcbin import frame
        from funcbin.estimator.estimate import estimate
        from funcbin.estimator.sources import model_masks, model_objects

        d = frame.read_depth(depth, **depth_options) if isinstance(depth, str | Path) else _metres(depth)
        if camera is None:
            if self.camera is None:
                raise UserError("camera: give the frame's camera (a file or {'K': K}) or load with a cell file")
            camera = self.camera
        cam = frame.read_camera(camera) if isinstance(camera, str | Path) else dict(camera)
        frame.check_frame(d, cam, str(depth) if isinstance(depth, str | Path) else "depth")
        cfg = self.cfg
        masks = model_masks(self.predictor, d, cfg.mask_threshold, cfg.min_score)
        objects = (model_objects(self.objects_predictor, d, cfg.mask_threshold, cfg.min_score)
                   if self.objects_predictor is not None else None)
        res = estimate(d, cam["K"], masks, cfg, cam.get("T_world_cam"), objects=objects, mask_source="model")
        if top is not None:
            res["candidates"] = res["candidates"][:top]
        return res


def _metres(depth) -> np.ndarray:
    from funcbin.frame import depth_from_array

    d = np.asarray(depth)
    if not np.issubdtype(d.dtype, np.floating):
        raise UserError(f"depth: give an (H, W) float array in metres (got {d.dtype}), or a file")
    return depth_from_array(d, "depth")
