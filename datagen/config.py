"""Dataset configuration: YAML (configs/datasets/*.yaml) -> dataclasses.

Every key has a default, so an empty file is a valid config (the built-in default).
Unknown keys, wrong types and out-of-range values are UserErrors naming the file and the
key (funcbin.config.from_dict); ``validate`` adds the checks that need the parts and the
camera geometry (a part that fails ``labels.check_part``, a camera that does not see the
bin's floor).
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from funcbin.datagen.physics import SettleParams, SimParams
from funcbin.datagen.sensor import SensorConfig
from funcbin.errors import UserError

BUILTIN_PARTS = ("rod_A", "rod_B", "rod_C", "rod_D")
MAX_FRAMES_PER_SCENE = 100  # image id = scene * 100 + frame + 1
SPLIT_NAMES = ("train", "val", "test")  # what train, evaluate and estimate read; others: extra_splits


@dataclass
class BinConfig:
    inner_size_m: list[float] = field(default_factory=lambda: [0.40, 0.30])
    wall_height_m: float = 0.12
    wall_thickness_m: float = 0.05
    floor_thickness_m: float = 0.05

    def __post_init__(self):
        if len(self.inner_size_m) != 2 or min(self.inner_size_m) <= 0:
            raise ValueError("bin.inner_size_m: two positive numbers [x, y] in metres")
        for k in ("wall_height_m", "wall_thickness_m", "floor_thickness_m"):
            if getattr(self, k) <= 0:
                raise ValueError(f"bin.{k}: must be > 0 metres")
        if self.wall_thickness_m < 0.02 or self.floor_thickness_m < 0.02:
            raise ValueError("bin.wall_thickness_m/floor_thickness_m: below 2 cm parts tunnel at "
                             "240 Hz; use >= 0.05")


@dataclass
class DropConfig:
    """Where and how parts start: each at a random place over the inner floor (shrunk by
    ``margin_m``), with a uniformly random rotation (``orientation: uniform``) or a random
    yaw and a tilt up to ``max_tilt_deg`` (``orientation: flat``), as low as it can start
    without touching parts already placed (``gap_m`` apart); dropped in ``waves`` groups,
    each settled before the next."""

    margin_m: float = 0.005
    orientation: str = "flat"
    max_tilt_deg: float = 45.0
    gap_m: float = 0.002
    waves: int = 1

    def __post_init__(self):
        if self.orientation not in ("uniform", "flat"):
            raise ValueError("drop.orientation: 'uniform' or 'flat'")
        if not 0 <= self.max_tilt_deg <= 90:
            raise ValueError("drop.max_tilt_deg: 0..90 degrees")
        if self.margin_m < 0 or self.gap_m < 0:
            raise ValueError("drop.margin_m/gap_m: must be >= 0 metres")
        if self.waves < 1:
            raise ValueError("drop.waves: must be >= 1")


@dataclass
class PhysicsConfig:
    sim: SimParams = field(default_factory=SimParams)
    settle: SettleParams = field(default_factory=SettleParams)
    density_kg_m3: float = 7800.0
    decomposition: str = "auto"
    sectors: int = 8
    cache_dir: str = ".cache/funcbin/collision"
    penetration_tol_m: float = 0.002
    floor_tol_m: float = 0.002
    wall_tol_m: float = 0.002
    max_attempts: int = 20

    def __post_init__(self):
        if self.density_kg_m3 <= 0:
            raise ValueError("physics.density_kg_m3: must be > 0")
        if self.decomposition not in ("auto", "regions", "coacd"):
            raise ValueError("physics.decomposition: 'auto', 'regions' or 'coacd'")
        if self.sectors < 5:
            raise ValueError("physics.sectors: must be >= 5 (fewer leaves rings too thin at the cuts)")
        if self.max_attempts < 1:
            raise ValueError("physics.max_attempts: must be >= 1")
        for k in ("penetration_tol_m", "floor_tol_m", "wall_tol_m"):
            if getattr(self, k) < 0:
                raise ValueError(f"physics.{k}: must be >= 0")


MAX_CAMERA_PX = 4096 * 3072


@dataclass
class CameraConfig:
    """A pinhole camera (OpenCV frame) above the bin looking at ``target_m``.

    ``cx``/``cy`` default to the image centre. Each view jitters the eye by up to
    ``jitter_m`` on each axis and the target by up to ``target_jitter_m`` in x, y.
    """

    width: int = 640
    height: int = 480
    fx: float = 615.0
    fy: float = 615.0
    cx: float | None = None
    cy: float | None = None
    height_m: float = 0.70
    target_m: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    jitter_m: float = 0.05
    target_jitter_m: float = 0.03

    def __post_init__(self):
        if self.width < 8 or self.height < 8:
            raise ValueError("camera.width/height: at least 8 pixels")
        if self.width * self.height > MAX_CAMERA_PX:
            raise ValueError(f"camera.width/height: {self.width} x {self.height} is over {MAX_CAMERA_PX:,} "
                             "pixels (depth cameras give at most 4096 x 3072); give the camera's own size")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError("camera.fx/fy: must be > 0 pixels")
        if self.height_m <= 0:
            raise ValueError("camera.height_m: must be > 0 (metres above the floor)")
        if len(self.target_m) != 3:
            raise ValueError("camera.target_m: three numbers [x, y, z]")
        if self.jitter_m < 0 or self.target_jitter_m < 0:
            raise ValueError("camera.jitter_m/target_jitter_m: must be >= 0")

    def K(self) -> np.ndarray:
        cx = self.width / 2 if self.cx is None else self.cx
        cy = self.height / 2 if self.cy is None else self.cy
        return np.array([[self.fx, 0.0, cx], [0.0, self.fy, cy], [0.0, 0.0, 1.0]])


@dataclass
class EncodingConfig:
    """Depth range of the paper's 8-bit normalisation (eq. 1), metres from the camera."""

    p_min_m: float = 0.45
    p_max_m: float = 0.80

    def __post_init__(self):
        if not 0 < self.p_min_m < self.p_max_m:
            raise ValueError("encoding: need 0 < p_min_m < p_max_m (metres)")


@dataclass
class DatasetConfig:
    parts: list[str] = field(default_factory=lambda: list(BUILTIN_PARTS))
    parts_per_scene: list[int] = field(default_factory=lambda: [10, 15])
    scenes: int = 100
    seed: int = 0
    views_per_pile: int = 4  # as configs/datasets/default.yaml: the built-in default is that file
    picking_steps: int = 1
    splits: dict = field(default_factory=lambda: {"train": 0.8, "val": 0.1, "test": 0.1})
    extra_splits: list[str] = field(default_factory=list)  # split names besides train/val/test
    min_visible_px: int = 100
    torchvision_compatible: bool = False
    bin: BinConfig = field(default_factory=BinConfig)
    drop: DropConfig = field(default_factory=DropConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    encoding: EncodingConfig = field(default_factory=EncodingConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)

    def __post_init__(self):
        if not self.parts:
            raise ValueError("parts: list at least one part file (or a built-in: rod_A..rod_D)")
        if len(self.parts_per_scene) != 2 or self.parts_per_scene[0] < 0 \
                or self.parts_per_scene[1] < self.parts_per_scene[0]:
            raise ValueError("parts_per_scene: [min, max] with 0 <= min <= max")
        if self.parts_per_scene[1] > 200:
            raise ValueError("parts_per_scene: at most 200 parts a scene")
        if self.scenes < 1:
            raise ValueError(f"scenes: {self.scenes}: a dataset needs at least 1 scene")
        if self.seed < 0:
            raise ValueError("seed: must be >= 0")
        if self.views_per_pile < 1:
            raise ValueError("views_per_pile: must be >= 1")
        if self.picking_steps < 0:
            raise ValueError("picking_steps: must be >= 0")
        if self.views_per_pile * (self.picking_steps + 1) > MAX_FRAMES_PER_SCENE:
            raise ValueError(f"views_per_pile * (picking_steps + 1): at most {MAX_FRAMES_PER_SCENE} "
                             "frames a scene")
        if self.min_visible_px < 0:
            raise ValueError("min_visible_px: must be >= 0")
        self._check_splits()

    def _check_splits(self) -> None:
        if not isinstance(self.splits, dict) or not self.splits:
            raise ValueError("splits: a mapping of split name -> fraction, e.g. {train: 0.8, val: 0.2}")
        for name in self.extra_splits:
            if not name.isidentifier() or name in SPLIT_NAMES:
                raise ValueError(f"extra_splits: {name!r}: a plain word other than train, val, test")
            if name not in self.splits:
                raise ValueError(f"extra_splits: {name!r} is not in splits; give it a fraction there "
                                 "or drop it")
        for name, frac in self.splits.items():
            if not isinstance(name, str) or not name.isidentifier():
                raise ValueError(f"splits.{name}: split names must be plain words")
            if name not in SPLIT_NAMES and name not in self.extra_splits:
                close = difflib.get_close_matches(name, SPLIT_NAMES, n=1, cutoff=0.4)
                fix = f"did you mean {close[0]!r}? " if close else ""
                raise ValueError(f"splits.{name}: not a split name (train, val, test); {fix}a split of "
                                 f"another name must also be listed in extra_splits: [{name}]")
            if isinstance(frac, bool) or not isinstance(frac, (int, float)) or frac < 0:
                raise ValueError(f"splits.{name}: must be a fraction >= 0")
        if not math.isclose(sum(self.splits.values()), 1.0, abs_tol=1e-6):
            raise ValueError(f"splits: fractions must sum to 1 (they sum to {sum(self.splits.values()):g})")


def resolve_part_path(name: str, source: str | Path | None = None) -> Path:
    """A part entry -> file: a built-in name (rod_A), a path as given, or relative to
    the config file's folder."""
    from funcbin import labels

    builtin = Path(labels.__file__).parent / "parts" / f"{name}.ply"
    if "/" not in name and not name.endswith((".ply", ".obj", ".glb", ".stl", ".off")) and builtin.is_file():
        return builtin
    p = Path(name)
    if p.is_file():
        return p
    if source is not None and not p.is_absolute():
        q = Path(source).parent / p
        if q.is_file():
            return q
    raise UserError(f"{source or 'config'}: parts: part file {name!r} not found; give a path or a "
                    f"built-in name ({', '.join(BUILTIN_PARTS)}, bolt)")


def part_file_label(path: Path) -> str:
    """How scene.json names a part file: relative to the repository for built-ins
    (``labels/parts/rod_A.ply``), else the path as resolved."""
    from funcbin import labels

    root = Path(labels.__file__).resolve().parent.parent
    try:
        return Path(path).resolve().relative_to(root).as_posix()
    except ValueError:
        return Path(path).resolve().as_posix()


def load_config(path: str | Path | None, overrides: dict | None = None, cell=None) -> DatasetConfig:
    """Read and validate a dataset config (None: the built-in defaults); ``cell``
    (funcbin.cell.Cell) sets its camera and bin over it, ``overrides`` top-level keys."""
    from funcbin.config import deep_merge, from_dict, load_yaml

    data = load_yaml(path) if path is not None else {}
    if cell is not None:
        data = deep_merge(data, cell.dataset_overrides())
    data.update(overrides or {})
    source = str(path) if path is not None else "config"
    cfg = from_dict(DatasetConfig, data, source=source)
    validate(cfg, source)
    # built-in names stay names; other entries become absolute paths, so the resolved
    # config (written beside the dataset) reads the same parts from anywhere
    cfg.parts = [p if p in BUILTIN_PARTS or p == "bolt" else str(resolve_part_path(p, source).resolve())
                 for p in cfg.parts]
    return cfg


def validate(cfg: DatasetConfig, source: str = "config") -> None:
    """Checks that need geometry: parts exist and pass labels.check_part; the camera sees
    the bin's inner floor; the depth range covers the floor."""
    from funcbin.datagen import scene

    for name in cfg.parts:
        _fits_the_bin(load_checked_part(name, source), cfg, source)
    K = cfg.camera.K()
    corners = scene.inner_floor_corners(cfg.bin.inner_size_m)
    floor_z = 0.0
    for T in camera_pose_extremes(cfg):  # the nominal pose, then the jitter's extremes
        pc = (corners - T[:3, 3]) @ T[:3, :3]
        if np.any(pc[:, 2] <= 0):
            raise UserError(f"{source}: camera: the bin floor is behind the camera; raise camera.height_m")
        uv = pc[:, :2] / pc[:, 2:3] * (K[0, 0], K[1, 1]) + (K[0, 2], K[1, 2])
        if np.any(uv < 0) or np.any(uv[:, 0] > cfg.camera.width) or np.any(uv[:, 1] > cfg.camera.height):
            raise UserError(f"{source}: camera: the bin's inner floor corners fall outside the "
                            f"{cfg.camera.width}x{cfg.camera.height} image (at u,v "
                            f"{np.round(uv).astype(int).tolist()}, camera at "
                            f"{np.round(T[:3, 3], 3).tolist()}); raise camera.height_m, lower fx/fy "
                            "or the jitter")
        floor_z = max(floor_z, float(pc[:, 2].max()))
    if floor_z > cfg.encoding.p_max_m:
        raise UserError(f"{source}: encoding.p_max_m: {cfg.encoding.p_max_m} m is nearer than the "
                        f"bin floor ({floor_z:.3f} m from the camera); raise it")


def _fits_the_bin(part, cfg: DatasetConfig, source: str) -> None:
    """Refuse, before any physics, a part that cannot lie flat in the bin's inner floor, or
    a pile whose parts' convex hulls fill more than half the bin up to its wall top."""
    ext = np.sort(np.ptp(np.asarray(part.mesh.vertices, dtype=np.float64), axis=0))[::-1]
    inner = sorted((float(x) for x in cfg.bin.inner_size_m), reverse=True)
    if ext[0] > inner[0] or ext[1] > inner[1]:
        raise UserError(f"{source}: parts: {part.name} is {ext[0] * 1000:.0f} x {ext[1] * 1000:.0f} mm, more "
                        f"than the bin's inner floor bin.inner_size_m {cfg.bin.inner_size_m}: give a bigger bin "
                        "or a smaller part")
    hull = float(part.mesh.convex_hull.volume)
    room = inner[0] * inner[1] * float(cfg.bin.wall_height_m)
    n = int(cfg.parts_per_scene[1])
    if n * hull > 0.5 * room:
        raise UserError(f"{source}: parts_per_scene: {n} of {part.name} ({n * hull * 1e3:.2f} l of convex hulls) "
                        f"cannot settle in the bin ({room * 1e3:.2f} l up to its wall top, half of it usable): "
                        f"fewer parts (at most {int(0.5 * room / hull)}) or a bigger bin")


_PART_CACHE: dict[str, object] = {}


def load_checked_part(name: str, source: str = "config"):
    """labels.load_part of a config entry, refusing a part with check_part errors."""
    from funcbin import labels

    path = resolve_part_path(name, source)
    key = str(path.resolve())
    if key in _PART_CACHE:
        return _PART_CACHE[key]
    try:
        part = labels.load_part(path)
    except UserError as e:
        raise UserError(f"{source}: parts: {e}") from None
    errors = [f for f in labels.check_part(part) if f.level == "error"]
    if errors:
        raise UserError(f"{source}: parts: {path} fails `funcbin parts check`: {errors[0].message}")
    _PART_CACHE[key] = part
    return part


def camera_pose_extremes(cfg: DatasetConfig) -> list[np.ndarray]:
    """The nominal camera pose and the 16 poses at the corners of its jitter."""
    from funcbin.datagen.scene import look_at

    c = cfg.camera
    t = np.asarray(c.target_m, dtype=np.float64)
    out = [nominal_camera_pose(cfg)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            for tx in (-1, 1):
                for ty in (-1, 1):
                    eye = t + (sx * c.jitter_m, sy * c.jitter_m, c.height_m - c.jitter_m)
                    out.append(look_at(eye, t + (tx * c.target_jitter_m, ty * c.target_jitter_m, 0.0)))
    return out


def nominal_camera_pose(cfg: DatasetConfig) -> np.ndarray:
    """T_world_cam of the un-jittered camera: above the target, looking straight down."""
    from funcbin.datagen.scene import look_at

    t = np.asarray(cfg.camera.target_m, dtype=np.float64)
    return look_at(t + (0.0, 0.0, cfg.camera.height_m), t)
