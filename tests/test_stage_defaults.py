"""A stage's code defaults are its shipped default.yaml: a key a user's YAML leaves out (or a
config built in code) means what the default run does."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import yaml

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_trials_code_defaults_are_the_shipped_default_yaml():
    from funcbin.assembly.config import TrialsConfig, load_trials_config

    shipped = load_trials_config(CONFIGS / "trials" / "default.yaml")
    assert dataclasses.asdict(shipped) == dataclasses.asdict(TrialsConfig())


def _keys(d: dict, prefix: str = "") -> set[str]:
    out = set()
    for k, v in d.items():
        out.add(prefix + k)
        if isinstance(v, dict) and v:
            out |= _keys(v, f"{prefix}{k}.")
    return out


def test_estimator_code_defaults_are_the_shipped_default_yaml_which_lists_every_key():
    from funcbin.estimator.config import EstimatorConfig, load_config

    path = CONFIGS / "estimator" / "default.yaml"
    code = dataclasses.asdict(EstimatorConfig())
    assert dataclasses.asdict(load_config(path)) == code
    # its header says "every key with its default": a key added in code is added there too
    assert _keys(yaml.safe_load(path.read_text())) == _keys(code)
