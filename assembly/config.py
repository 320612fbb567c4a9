"""Trials configuration (configs/trials/*.yaml) -> dataclasses.

Top-level keys: ``seed``, ``trials_per_rod``, ``rods``, ``methods``, ``estimator``
(path of an estimator YAML or null for its defaults), ``pile``, ``camera``, ``trial``
(physics and motion, :class:`assembly.trial.TrialConfig`), ``snapshots``, ``workers``,
``retries``, ``second_look``. The dataclass defaults are configs/trials/default.yaml's
(tests/test_stage_defaults.py holds them equal): a key a YAML leaves out means the shipped run.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from funcbin.assembly.trial import TrialConfig
from funcbin.config import from_dict, load_yaml
from funcbin.datagen.sensor import SensorConfig

# the paper's comparisons: Table 1 (baseline vs ours) and Table 2 (eq. 2 ablation)
METHOD_PRESETS: dict[str, dict] = {
    "baseline": {"method": "baseline"},  # object recognition + Graspability + hole detection
    "fc_or": {"method": "function", "weights": {"w1": 1.0, "w2": 5.0, "w3": 1.0}},  # ours
    "fc": {"method": "function", "weights": {"w1": 1.0, "w2": 5.0, "w3": 0.0}},
    "or": {"method": "function", "weights": {"w1": 0.0, "w2": 0.0, "w3": 1.0}},
    "gt": {},  # no estimator: true G and A of a flat, unoccluded rod (assembly.groundtruth)
}


@dataclass
class PileConfig:
    """Piles the trials settle themselves when no dataset is given (datagen physics)."""

    parts_min: int = 6
    parts_max: int = 10
    drop_height_m: float = 0.05  # lowest drop height above the floor
    drop_spacing_m: float = 0.03  # each next part starts this much higher
    margin_m: float = 0.04  # keep drop centres this far inside the walls
    max_settle_steps: int = 1500
    inner_size_m: list[float] = field(default_factory=lambda: [0.4, 0.3])
    wall_height_m: float = 0.12
    wall_thickness_m: float = 0.05
    density_kg_m3: float = 1240.0

    def __post_init__(self):
        if not 1 <= self.parts_min <= self.parts_max:
            raise ValueError(f"pile.parts_min/parts_max: need 1 <= min <= max, got {self.parts_min}, {self.parts_max}")
        if len(self.inner_size_m) != 2 or min(self.inner_size_m) <= 0:
            raise ValueError("pile.inner_size_m: two positive sizes [x, y]")

    @property
    def bin(self) -> dict:
        return {"inner_size_m": list(self.inner_size_m), "wall_height_m": self.wall_height_m,
                "wall_thickness_m": self.wall_thickness_m}


@dataclass
class CameraConfig:
    """A camera straight above the bin centre, looking down (own piles only)."""

    width: int = 640
    height: int = 480
    fx_px: float = 580.0
    height_m: float = 0.75  # camera centre above the floor

    def __post_init__(self):
        if self.width < 16 or self.height < 16 or self.fx_px <= 0 or self.height_m <= 0.2:
            raise ValueError("camera: width/height >= 16, fx_px > 0, height_m > 0.2")


@dataclass
class TrialsConfig:
    seed: int = 0
    trials_per_rod: int = 3
    rods: list[str] = field(default_factory=lambda: ["rod_A", "rod_B", "rod_C", "rod_D"])
    methods: list[str] = field(default_factory=lambda: ["baseline", "fc_or", "fc", "or"])
    parts_dir: str = ""  # folder of <rod>.ply parts; empty = the built-in parts
    cache_dir: str = ".cache/funcbin/hulls"
    estimator: str | None = None  # estimator YAML; the method presets override its method/weights
    estimator_overrides: dict = field(default_factory=dict)  # top-level estimator keys, merged
    pile: PileConfig = field(default_factory=PileConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    # the cell camera's depth error (datagen's sensor model; off = exact depth), then whole
    # millimetres: the depth the robot's estimator and model receive on the piles it images
    sensor: SensorConfig = field(default_factory=SensorConfig)
    trial: TrialConfig = field(default_factory=TrialConfig)
    snapshots: int = 4  # trials pictured (the first of each rod, then more)
    workers: int = 2
    # further attempts on the same pile after a failure the robot notices with the parts
    # still in the bin (protective stop or blocked approach, fingers closed on nothing, a
    # lift the wrist weighs as more than the part): it backs out, re-images the pile and
    # takes the best candidate it has not tried
    retries: int = 2
    # once the part is lifted clear, the fixed camera images it in the grip and the method
    # measures A again (assembly.trial.run_trial's look): A carried as measured, not as
    # predicted from the image before the grasp
    second_look: bool = True

    def __post_init__(self):
        if self.trials_per_rod < 1:
            raise ValueError(f"trials_per_rod: must be >= 1, got {self.trials_per_rod}")
        unknown = [m for m in self.methods if m not in METHOD_PRESETS]
        if unknown or not self.methods:
            raise ValueError(f"methods: {unknown or 'empty'}; choose from {', '.join(METHOD_PRESETS)}")
        if not self.rods:
            raise ValueError("rods: at least one part name (e.g. rod_A)")
        if self.workers < 1:
            raise ValueError("workers: must be >= 1")
        if self.retries < 0:
            raise ValueError(f"retries: must be >= 0, got {self.retries}")


def load_trials_config(path: str | Path | None, cell=None) -> TrialsConfig:
    """Trials config from YAML ``path`` (defaults when None); ``cell`` (funcbin.cell.Cell)
    sets the simulated gripper and the estimator's over it."""
    from funcbin.config import deep_merge

    data = load_yaml(path) if path is not None else {}
    if cell is not None:
        data = deep_merge(data, cell.trials_overrides())
    return from_dict(TrialsConfig, data, source=str(path) if path else "trials config")
