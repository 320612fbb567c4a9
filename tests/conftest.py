import pytest


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="run tests marked slow")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


# -- shared datasets (datagen) ----------------------------------------------------------
TINY_DATASET_CONFIG = {
    "scenes": 4,
    "seed": 7,
    "parts_per_scene": [3, 5],
    "views_per_pile": 2,
    "picking_steps": 1,
    "splits": {"train": 0.5, "val": 0.25, "test": 0.25},
    "min_visible_px": 20,
    "camera": {"width": 160, "height": 120, "fx": 153.75, "fy": 153.75},
}


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """A finished dataset folder (4 scenes of rods A-D, 3-5 rods each, 4 frames a scene,
    160x120 depth, splits train/val/test 2/1/1 scenes), made once per test session.

    Read it with ``datagen.io.load_frame(path, scene, frame)`` and the COCO files under
    ``path / "annotations"``; do not modify it (copy it first).
    """
    from funcbin.datagen.config import load_config
    from funcbin.datagen.pipeline import generate

    root = tmp_path_factory.mktemp("tiny_dataset")
    cfg = load_config(None, {**TINY_DATASET_CONFIG, "physics": {"cache_dir": str(root / "cache")}})
    out = root / "dataset"
    generate(cfg, out, workers=1, progress=False)
    return out


# -- train ------------------------------------------------------------------------------
@pytest.fixture
def one_torch_thread():
    """One intra-op torch thread for the test: on 2 shared cores one is several times
    faster than two fighting."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def syn(tmp_path_factory):
    """A small synthetic training dataset (train.synthetic: 4 train, 2 val, 1 empty frame)."""
    from funcbin.train.synthetic import write_dataset

    return write_dataset(tmp_path_factory.mktemp("syn") / "ds", n_train=4, n_val=2, n_empty=1)


# -- assembly ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def rod(tmp_path_factory):
    """Rod A lying flat on the floor of an empty bin: (part, TrialScene, T_world_part, top z)."""
    import numpy as np

    from funcbin.assembly.trial import TrialScene
    from funcbin.datagen.decompose import collision_obj
    from funcbin.labels import load_part

    part = load_part("labels/parts/rod_A.ply")
    obj = collision_obj(part, tmp_path_factory.mktemp("hulls"))
    lo, hi = np.asarray(part.mesh.bounds)
    T = np.eye(4)
    T[2, 3] = -lo[2] + 2e-4  # flat on the floor
    bin_spec = {"inner_size_m": [0.4, 0.3], "wall_height_m": 0.12, "wall_thickness_m": 0.05}  # test_assembly.BIN
    scene = TrialScene(part, str(obj), [(1, T)], bin_spec)
    top = float(hi[2] - lo[2])  # world z of the rod's top face
    return part, scene, T, top


