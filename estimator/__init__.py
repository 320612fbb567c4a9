"""estimator/: robot motion parameters G and A from function masks and depth (paper 4.2).

``estimator.estimate(depth_m, K, masks, cfg, T_world_cam=None, objects=None)`` returns
the estimate JSON of CONTRACTS.md; ``estimator.config.load_config(path)`` reads its
YAML. Importing this package loads numpy only (OpenCV and scipy load on first use).
"""

from funcbin.estimator.estimate import estimate  # noqa: F401  (the contract's entry point)

__all__ = ["estimate"]
