"""The robot cell in one file: camera, gripper and bin, read by every stage.

A user describes the cell once (``cell.yaml``) and hands it to ``funcbin estimate --cell``,
``serve --cell``, ``dataset --cell`` (render a dataset for that camera and bin) and
``trials --cell``; each stage takes from it what it needs and the cell's values win over
the stage config's for the same quantity::

    camera: camera_info.yaml        # a calibration file (funcbin.frame.read_camera), relative
                                    # to this file, or inline: {fx, fy, cx, cy, width, height}
                                    # (OpenCV convention) and optionally T_world_cam (4 x 4)
    camera_height_m: 0.70           # the dataset renderer's camera above the bin floor
    gripper:                        # parallel jaw, metres (a Robotiq 2F-85 by default)
      opening_m: 0.085              # pads fully open (the trials' stroke)
      finger_width_m: 0.022         # pad extent across the closing direction
      finger_thickness_m: 0.010     # finger extent along it
      finger_length_m: 0.040        # pads below the palm
      palm_size_m: [0.12, 0.06, 0.08]   # along the closing direction, across it, along the approach
    bin: {inner_size_m: [0.40, 0.30], wall_height_m: 0.12}
    part_density_kg_m3: 1240        # the parts' material (PLA 1240, steel 7800): the dataset's
                                    # piles and the trials' parts weigh the same
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from funcbin.errors import UserError


@dataclass
class CellGripper:
    opening_m: float = 0.085
    finger_width_m: float = 0.022
    finger_thickness_m: float = 0.010
    finger_length_m: float = 0.040
    palm_size_m: list[float] = field(default_factory=lambda: [0.12, 0.06, 0.08])

    def __post_init__(self):
        for k in ("opening_m", "finger_width_m", "finger_thickness_m", "finger_length_m"):
            v = getattr(self, k)
            if not 0 < v < 0.5:
                raise ValueError(f"gripper.{k}: {v} is not a size in metres (0 < value < 0.5)")
        if len(self.palm_size_m) != 3 or not all(0 < v < 1 for v in self.palm_size_m):
            raise ValueError("gripper.palm_size_m: three sizes in metres [closing, across, approach]")


@dataclass
class CellBin:
    inner_size_m: list[float] = field(default_factory=lambda: [0.40, 0.30])
    wall_height_m: float = 0.12

    def __post_init__(self):
        if len(self.inner_size_m) != 2 or not all(0.05 <= v <= 3 for v in self.inner_size_m):
            raise ValueError("bin.inner_size_m: [x, y] in metres, each 0.05 .. 3")
        if not 0.01 <= self.wall_height_m <= 1:
            raise ValueError(f"bin.wall_height_m: {self.wall_height_m} out of range [0.01, 1]")


@dataclass
class Cell:
    gripper: CellGripper = field(default_factory=CellGripper)
    bin: CellBin = field(default_factory=CellBin)
    camera_height_m: float | None = None
    camera: dict | None = None  # funcbin.frame.read_camera's dict, once loaded
    # the parts' material; None: each stage's own default (datagen 7800, trials 1240)
    part_density_kg_m3: float | None = None

    def __post_init__(self):
        if self.part_density_kg_m3 is not None and not 100 <= self.part_density_kg_m3 <= 25000:
            raise ValueError(f"part_density_kg_m3: {self.part_density_kg_m3} is not a density in kg/m^3 "
                             "(100 .. 25000; PLA 1240, aluminium 2700, steel 7800)")

    def estimator_overrides(self) -> dict:
        """Estimator config keys (funcbin.estimator.config.Gripper) this cell sets."""
        g = self.gripper
        return {"gripper": {"opening_m": g.opening_m, "finger_width_m": g.finger_width_m,
                            "finger_thickness_m": g.finger_thickness_m, "finger_length_m": g.finger_length_m,
                            "palm_width_m": g.palm_size_m[0], "palm_depth_m": g.palm_size_m[1],
                            "palm_height_m": g.palm_size_m[2]}}

    def dataset_overrides(self) -> dict:
        """Dataset config keys (funcbin.datagen.config) this cell sets: camera and bin."""
        out: dict = {"bin": {"inner_size_m": list(self.bin.inner_size_m), "wall_height_m": self.bin.wall_height_m}}
        cam: dict = {}
        if self.camera is not None:
            K = self.camera["K"]
            if self.camera.get("width") is None or self.camera.get("height") is None:
                raise UserError("cell camera: give width and height (the dataset renders images of that size)")
            cam.update(width=int(self.camera["width"]), height=int(self.camera["height"]), fx=float(K[0, 0]),
                       fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]))
        if self.camera_height_m is not None:
            cam["height_m"] = float(self.camera_height_m)
        if cam:
            out["camera"] = cam
        if self.part_density_kg_m3 is not None:
            out["physics"] = {"density_kg_m3": float(self.part_density_kg_m3)}
        return out

    def trials_overrides(self) -> dict:
        """Trials config keys (funcbin.assembly.config): the simulated gripper and bin, and the
        estimator's gripper through ``estimator_overrides``."""
        g = self.gripper
        out = {"trial": {"gripper": {"stroke_m": g.opening_m, "pad_width_m": g.finger_width_m,
                                     "pad_thickness_m": g.finger_thickness_m, "pad_length_m": g.finger_length_m,
                                     "palm_size_m": list(g.palm_size_m)}},
               "pile": {"inner_size_m": list(self.bin.inner_size_m), "wall_height_m": self.bin.wall_height_m},
               "estimator_overrides": self.estimator_overrides()}
        if self.part_density_kg_m3 is not None:
            out["trial"]["part_density_kg_m3"] = float(self.part_density_kg_m3)
            out["pile"]["density_kg_m3"] = float(self.part_density_kg_m3)
        return out


def load_cell(path: str | Path | None) -> Cell | None:
    """Read ``cell.yaml`` (None: no cell). Bad keys or values: one UserError naming them."""
    if path is None:
        return None
    from funcbin.config import from_dict, load_yaml
    from funcbin.frame import camera_from_mapping, read_camera

    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: cell file not found; write one (see funcbin/cell.py or the README)")
    data = load_yaml(path) or {}
    if not isinstance(data, dict):
        raise UserError(f"{path}: a cell file is a mapping (camera, gripper, bin)")
    cam = data.pop("camera", None)
    cell = from_dict(Cell, data, source=str(path))
    if isinstance(cam, str):
        cam_path = Path(cam) if Path(cam).is_absolute() else path.parent / cam
        cell.camera = read_camera(cam_path)
    elif isinstance(cam, dict):
        cell.camera = camera_from_mapping(cam, f"{path}: camera")
    elif cam is not None:
        raise UserError(f"{path}: camera: give a calibration file's path or fx, fy, cx, cy, width, height")
    return cell
