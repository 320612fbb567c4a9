import pytest


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="run tests marked slow")


# the modules whose tests run contact physics or train a network: their results differ between
# CPUs of one kind, so `make test-jitter` runs them under FUNCBIN_SIM_JITTER (funcbin/jitter.py)
PHYSICS = {"test_assembly", "test_assembly_motion", "test_assembly_trials", "test_datagen_sim",
           "test_datagen_pipeline"}
TRAINING = {"test_train", "test_objects_model", "test_family_file"}


def pytest_collection_modifyitems(config, items):
    skip = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1]
        if module in PHYSICS:
            item.add_marker(pytest.mark.physics)
        if module in TRAINING:
            item.add_marker(pytest.mark.training)
        if "slow" in item.keywords and not config.getoption("--runslow"):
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


# --- the infer tests' tiny model (test_infer*.py): one dataset, checkpoint and bundle a session
@pytest.fixture(scope="session")
def dataset(tmp_path_factory):
    """A dataset laid out as CONTRACTS.md says: scenes 1-6 train, 7-8 test (image ids 21, 22)."""
    import json

    import cv2
    from infer_data import FAMILY, P_MAX, P_MIN, _coco, _scene

    from funcbin.depth import m_to_mm
    from funcbin.labels import taxonomy

    root = tmp_path_factory.mktemp("ds")
    (root / "annotations").mkdir()
    for s in range(1, 9):
        (root / "scenes" / f"{s:06d}").mkdir(parents=True)
        cv2.imwrite(str(root / "scenes" / f"{s:06d}" / "f00.depth.png"), m_to_mm(_scene(s)[0]))
    splits = {"train": ([1, 2, 3, 4, 5, 6], [1, 2, 3, 4, 5, 6]), "test": ([21, 22], [7, 8])}
    for split, (ids, scenes) in splits.items():
        (root / "annotations" / f"functions_{split}.json").write_text(json.dumps(_coco(ids, scenes, split)))
    (root / "dataset.json").write_text(json.dumps({"format": "funcbin-dataset/1", "categories": taxonomy.categories(FAMILY),
                                                   "encoding": {"p_min_m": P_MIN, "p_max_m": P_MAX}}))
    return root


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory):
    """A resnet18_fpn_tiny trained for a few steps, saved in the CONTRACTS.md checkpoint format."""
    import cv2
    import numpy as np
    import torch
    from infer_data import CFG, FAMILY, P_MAX, P_MIN, _input, _scene

    from funcbin.labels import taxonomy
    from funcbin.train.model import ModelConfig, build_model

    torch.manual_seed(0)
    cfg = ModelConfig(**CFG)
    model = build_model(cfg, taxonomy.num_classes(FAMILY))
    # a few small steps: enough to be a trained checkpoint, few enough that the heads
    # still keep detections above torchvision's 0.05 score floor
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.002, momentum=0.9)
    model.train()
    for step in range(3):
        images, targets = [], []
        for s in (step + 1,):
            d, masks = _scene(s)
            images.append(_input(d))
            ms = np.stack([m for _, m in masks])
            boxes = [[x, y, x + w, y + h] for x, y, w, h in (cv2.boundingRect(m) for m in ms)]
            targets.append({"boxes": torch.tensor(boxes, dtype=torch.float32),
                            "labels": torch.tensor([c for c, _ in masks]), "masks": torch.from_numpy(ms)})
        loss = sum(model(images, targets).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
    path = tmp_path_factory.mktemp("ckpt") / "last.pt"
    torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": {}, "epoch": 1,
                "step": 3, "model_config": cfg.to_dict(), "train_config": {"lr": 0.01, "epochs": 1},
                "categories": taxonomy.categories(FAMILY), "family": FAMILY,
                "input": {"encoding": "depth_u8", "p_min_m": P_MIN, "p_max_m": P_MAX, "channels": "depth3"},
                "metrics": {"segm_AP": 0.01, "loss": float(loss.detach())}}, path)
    return path


@pytest.fixture(scope="session")
def bundle(checkpoint, dataset):
    from funcbin.cli import main as cli

    out = checkpoint.parent / "export" / "model.pt"
    assert cli(["export", "--checkpoint", str(checkpoint), "--out", str(out), "--dataset", str(dataset),
                "--samples", "1"]) == 0
    return out
