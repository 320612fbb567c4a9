"""A family that exists only as a YAML file under tests/ goes through check, dataset, a tiny
training run, export and estimate -- no code names it; later stages know it from the
dataset and the bundle, not from the file."""

import json
import shutil
import subprocess
import sys

import pytest
from test_labels_cad import _painted_plate
from test_objects_model import TINY_MODEL

from funcbin.cli import main


@pytest.fixture(scope="module")
def plate_dataset(tmp_path_factory):
    from conftest import TINY_DATASET_CONFIG

    from funcbin.datagen.config import load_config
    from funcbin.datagen.pipeline import generate
    from funcbin.labels import load_part, save_part

    d = tmp_path_factory.mktemp("plate")
    (d / "painted").mkdir()
    part = load_part(_painted_plate(d / "painted"), family="tab")
    save_part(part, d / "plate.ply")  # the sidecar names the family
    shutil.copy(d / "painted" / "tab.family.yaml", d)  # and its file lies beside
    assert main(["parts", "check", str(d / "plate.ply")]) == 0
    cfg = load_config(None, {**TINY_DATASET_CONFIG, "scenes": 2, "parts_per_scene": [3, 4],
                             "splits": {"train": 0.5, "val": 0.0, "test": 0.5}, "parts": [str(d / "plate.ply")],
                             "physics": {"cache_dir": str(d / "cache")}})
    generate(cfg, d / "ds", workers=1, progress=False)
    return d / "ds"


def test_a_family_file_goes_through_dataset_training_export_and_estimate(plate_dataset, tmp_path):
    import torch

    from funcbin.train.data import AugConfig
    from funcbin.train.model import ModelConfig
    from funcbin.train.train import DataConfig, OptimConfig, TrainConfig
    from funcbin.train.train import main as train

    man = json.loads((plate_dataset / "dataset.json").read_text())
    assert man["family"] == "tab" and [c["name"] for c in man["categories"]] == ["grasping", "action", "action_assist"]
    assert man["family_defs"]["tab"]["holes"] == ["action"]  # the family travels with the dataset
    anns = json.loads((plate_dataset / "annotations" / "functions_train.json").read_text())["annotations"]
    assert {a["category_id"] for a in anns} >= {1, 3}  # faces and rings were drawn
    torch.set_num_threads(1)
    cfg = TrainConfig(seed=0, epochs=1, device="cpu", amp=False, model=ModelConfig(**TINY_MODEL, mask_threshold=0.3),
                      data=DataConfig(batch_size=2, repeat=2, val_split="train", max_val_images=1,
                                      aug=AugConfig(hflip=0.0, vflip=0.0, rot90=0.0)),
                      optim=OptimConfig(name="adamw", lr=0.002, warmup_steps=2, clip_grad_norm=10.0))
    train(cfg, plate_dataset, tmp_path / "run", show_progress=False)
    assert main(["export", "--checkpoint", str(tmp_path / "run" / "last.pt"), "--out", str(tmp_path / "plate.pt"),
                 "--samples", "1"]) == 0
    assert json.loads((tmp_path / "plate.json").read_text())["family_defs"]["tab"]["name"] == "tab"
    # a fresh process knows the family only from the bundle and the dataset
    scene = man["splits"]["test"][0]
    r = subprocess.run([sys.executable, "-m", "funcbin.cli", "estimate", "--model", str(tmp_path / "plate.pt"),
                        "--dataset", str(plate_dataset), "--scene", str(scene), "--out", str(tmp_path / "est")],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode in (0, 2), r.stderr[-1500:]
    assert "unknown family" not in r.stderr and "not in labels.taxonomy" not in r.stderr, r.stderr
    if r.returncode == 0:  # a candidate, or a frame without one and its reason
        est = json.loads(next((tmp_path / "est").glob("*.estimate.json")).read_text())
        assert est["masks"] == "model" and (est["candidates"] or est["reason"])
    else:  # a tiny model may see nothing: the one-line reason, not a crash
        assert len(r.stderr.strip().splitlines()) == 1 and "masks" in r.stderr, r.stderr
