"""``funcbin dataset audit``: re-check every written pile from its poses alone.

Each pose set of a scene (the settled pile and the pile after each picking step) is
loaded again into pybullet from scene.json and measured: parts below the floor (a mesh
vertex under z = -floor_tol), parts outside the bin that scene.json calls ``in_bin``
(origin outside the inner walls, or a mesh vertex inside a wall), the deepest part-part
interpenetration (``getClosestPoints``), and the re-draw rate from the scenes' records.
"""

from __future__ import annotations

import json
import logging
from collections import Counter
from pathlib import Path

import numpy as np

from funcbin.errors import UserError

log = logging.getLogger(__name__)


def _pose_set(sim, boxes, parts: list[dict], verts, obj, mass, cfg) -> tuple[int, int, int, float]:
    """One set of part poses in a fresh world: (parts below the floor, outside the bin,
    outside but written in the bin, the largest interpenetration in m)."""
    hx, hy = cfg.bin.inner_size_m[0] / 2, cfg.bin.inner_size_m[1] / 2
    tol_f, tol_w = cfg.physics.floor_tol_m, cfg.physics.wall_tol_m
    sim.reset()
    sim.add_boxes(boxes)
    bodies = []
    below = outside = outside_in = 0
    for rp in parts:
        T = np.asarray(rp["T_world_part"], dtype=np.float64)
        v = verts @ T[:3, :3].T + T[:3, 3]
        if v[:, 2].min() < -tol_f:
            below += 1
        below_top = v[:, 2] < cfg.bin.wall_height_m - tol_w
        out_v = np.maximum(np.abs(v[:, 0]) - hx, np.abs(v[:, 1]) - hy)
        is_out = (abs(T[0, 3]) > hx or abs(T[1, 3]) > hy
                  or out_v[below_top].max(initial=0.0) > tol_w
                  or v[:, 2].min() > cfg.bin.wall_height_m)
        outside += int(is_out)
        outside_in += int(is_out and rp["in_bin"])
        bodies.append(sim.add_part(obj, mass, T))
    sim.p.performCollisionDetection(physicsClientId=sim.client)
    pen, _ = sim.max_penetration(bodies)
    return below, outside, outside_in, pen


def audit(dataset_dir: str | Path, progress: bool = True) -> dict:
    """The audit report (plain values); ``ok`` is True when every check passes."""
    from funcbin.bars import progress_bar
    from funcbin.config import from_dict
    from funcbin.datagen import decompose, physics
    from funcbin.datagen.config import DatasetConfig, load_checked_part
    from funcbin.datagen.io import load_scene
    from funcbin.datagen.layout import scene_folders
    from funcbin.datagen.scene import bin_boxes

    root = Path(dataset_dir)
    cfg_path = root / "config.json"
    if not cfg_path.is_file() or not (root / "scenes").is_dir():
        raise UserError(f"{root}: not a funcbin dataset folder (no config.json or scenes/)")
    cfg = from_dict(DatasetConfig, json.loads(cfg_path.read_text(encoding="utf-8")), source=str(cfg_path))
    found = _integrity(root, cfg)
    damaged, missing = found["damaged"], found["missing"]
    scene_ids = sorted(i for i in scene_folders(root) if i not in damaged)
    boxes = bin_boxes(cfg.bin.inner_size_m, cfg.bin.wall_height_m, cfg.bin.wall_thickness_m,
                      cfg.bin.floor_thickness_m)
    tol_f, tol_w, tol_p = cfg.physics.floor_tol_m, cfg.physics.wall_tol_m, cfg.physics.penetration_tol_m
    assets = {}
    below, outside_in, outside, n_parts, n_states, n_frames = 0, 0, 0, 0, 0, 0
    pens: list[float] = []
    worst = {"penetration_m": 0.0, "scene": None}
    redraws, pick_stops, attempts = Counter(), Counter(), 0
    with physics.Sim(cfg.physics.sim) as sim:
        for i in progress_bar(scene_ids, unit="scene", disable=not progress, desc="audit"):
            sj = load_scene(root, i)
            rec = json.loads((root / "scenes" / f"{i:06d}" / "annotations.json").read_text(encoding="utf-8"))
            redraws.update(rec.get("redraws", {}))
            pick_stops.update(rec.get("pick_stops", {}))
            attempts += int(rec.get("attempts", 1))
            name = next((p for p in cfg.parts if load_checked_part(p).name == sj["part"]), None)
            if name is None:
                raise UserError(f"{root}: scene {i} is of part {sj['part']!r}, which the config does not list")
            if name not in assets:
                part = load_checked_part(name)
                obj = decompose.collision_obj(part, cfg.physics.cache_dir, method=cfg.physics.decomposition,
                                              sectors=cfg.physics.sectors)
                assets[name] = (part, obj, physics.mass_properties(part, cfg.physics.density_kg_m3))
            part, obj, mass = assets[name]
            verts = np.asarray(part.mesh.vertices, dtype=np.float64)
            n_frames += len(sj["frames"])
            states = {}
            for fr in sj["frames"]:
                states.setdefault(fr["pick_step"], fr["parts"])
            for parts in states.values():
                n_states += 1
                b_, o_, oi_, pen = _pose_set(sim, boxes, parts, verts, obj, mass, cfg)
                below, outside, outside_in, n_parts = below + b_, outside + o_, outside_in + oi_, n_parts + len(parts)
                pens.append(pen)
                if pen > worst["penetration_m"]:
                    worst = {"penetration_m": pen, "scene": i}
    n_scenes = len(scene_ids)
    pens_a = np.asarray(pens) if pens else np.zeros(1)
    report = {
        "dataset": str(root), "scenes": n_scenes, "frames": n_frames, "pose_sets": n_states,
        "parts_checked": n_parts,
        "parts_below_floor": below, "parts_outside_bin": outside,
        "parts_outside_bin_written_in_bin": outside_in,
        "max_interpenetration_mm": float(pens_a.max() * 1000),
        "p99_interpenetration_mm": float(np.percentile(pens_a, 99) * 1000),
        "worst_scene": worst["scene"],
        "tolerances_mm": {"floor": tol_f * 1000, "wall": tol_w * 1000, "interpenetration": tol_p * 1000},
        "attempts": attempts, "redraws": dict(sorted(redraws.items())),
        "redraw_rate": (sum(redraws.values()) / attempts) if attempts else 0.0,
        "pick_stops": dict(sorted(pick_stops.items())),
        "damaged_scenes": {str(i): why for i, why in sorted(damaged.items())},
        "missing_scenes": missing,
        "coco_problems": found["coco"],
    }
    report["ok"] = bool(below == 0 and outside_in == 0 and not damaged and not missing
                        and not found["coco"]
                        and report["max_interpenetration_mm"] <= tol_p * 1000 + 1e-9)
    return report


def _integrity(root: Path, cfg) -> dict:
    """``integrity.problems``: damaged scene folders, the scenes ``dataset.json`` lists in its
    splits (else the config's ``scenes``) that are missing, and its splits' COCO files."""
    from funcbin.datagen.integrity import problems
    from funcbin.datagen.io import load_manifest

    man = load_manifest(root) if (root / "dataset.json").is_file() else None
    return problems(root, man, cfg.scenes)


def format_report(r: dict) -> str:
    red = ", ".join(f"{k} {v}" for k, v in r["redraws"].items()) or "none"
    stops = ", ".join(f"{k} {v}" for k, v in r["pick_stops"].items()) or "none"
    lines = [
        f"{r['dataset']}: {r['scenes']} scenes, {r['frames']} frames, {r['pose_sets']} pose sets, "
        f"{r['parts_checked']} parts checked",
        f"  parts below the floor (> {r['tolerances_mm']['floor']:g} mm): {r['parts_below_floor']}",
        f"  parts outside the bin: {r['parts_outside_bin']}; of them written as in the bin: "
        f"{r['parts_outside_bin_written_in_bin']}",
        f"  part-part interpenetration: max {r['max_interpenetration_mm']:.2f} mm, p99 "
        f"{r['p99_interpenetration_mm']:.2f} mm (tolerance {r['tolerances_mm']['interpenetration']:g} mm; "
        f"worst scene {r['worst_scene']})",
        f"  re-draws: {red} in {r['attempts']} attempts (rate {r['redraw_rate']:.3f}); "
        f"picking sequences cut short: {stops}",
        f"  damaged scenes: {_listing(r['damaged_scenes'])}; scenes missing: "
        f"{', '.join(map(str, r['missing_scenes'])) or 'none'}",
        f"  COCO files: {'; '.join(f'{p}: {w}' for p, w in r['coco_problems'].items()) or 'ok'}",
        f"  {'OK' if r['ok'] else 'FAILED'}",
    ]
    return "\n".join(lines)


def _listing(damaged: dict[str, str]) -> str:
    if not damaged:
        return "none"
    return "; ".join(f"{i} ({why})" for i, why in damaged.items()) + " (regenerate with --resume)"
