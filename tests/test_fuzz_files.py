"""Fuzzing grid files, JSON model files and controller files: only velm errors, never eval, never a hang."""

from __future__ import annotations

import json
import random

import numpy as np
import pytest
import yaml

from fuzz_tools import Tally, assert_clean, check, mutate_bytes, mutate_data, mutate_text
from velm.control.linear import TimeVaryingLinear
from velm.experiments.grid import grid_from_dict, load_grid
from velm.model import SymbolicModel

GRIDS = [
    {"name": "g", "benchmarks": ["pendulum", "acc"], "seeds": [0, 1], "methods": ["velm", "sac"], "preset": "quick",
     "overrides": {"real_episodes": 6}, "per_benchmark": {"acc": {"horizon": 50}}, "workers": 2, "retries": 1},
    {"name": "small", "benchmarks": ["cartpole"], "seeds": [3], "backend": "local"},
]
MODELS = [
    SymbolicModel(["theta", "omega"], ["u"], ["theta + 0.02*omega", "omega + 0.02*(2.4525*sin(theta) + 3*u)"],
                  [1e-3, 2e-3], delta=0.01, confidence=0.99, meta={"backend": "sparse"}).to_dict(),
    SymbolicModel(["x"], ["a", "b"], ["where(x <= 0, x + a, x - b) + tanh(x)*min(a, b)"], 0.0).to_dict(),
]
CONTROLLERS = [
    TimeVaryingLinear(np.full((3, 1, 2), 0.5), np.zeros((3, 1)), [-1.0], [1.0]).to_dict(),
    TimeVaryingLinear(np.arange(8.0).reshape(2, 2, 2), np.ones((2, 2)), [-1.0, -2.0], [1.0, 2.0]).to_dict(),
]
NAMES = ["x", "theta", "u", "pendulum", "velm", "sac", "quick", "episodes"]


def _run(n: int, seed: int, tmp_path) -> dict[str, Tally]:
    rng = random.Random(seed)
    out = {k: Tally() for k in ("grid data", "grid files", "model files", "controller files")}
    for k in range(n):
        grid = GRIDS[k % len(GRIDS)]
        check(out["grid data"], grid_from_dict, mutate_data(rng, grid, NAMES, edits=rng.choice([1, 1, 1, 2, 3])))
        raw = yaml.safe_dump(grid).encode()
        for _ in range(rng.choice([1, 1, 2])):
            raw = mutate_bytes(rng, raw)
        path = tmp_path / f"grid{k % 5}.yaml"
        path.write_bytes(raw)
        check(out["grid files"], load_grid, path)

        model = MODELS[k % len(MODELS)]
        text = json.dumps(mutate_data(rng, model, NAMES, edits=rng.choice([1, 1, 1, 2, 3])))
        if k % 3 == 0:
            text = mutate_text(rng, text, NAMES)
        check(out["model files"], SymbolicModel.from_json, text)

        ctrl = CONTROLLERS[k % len(CONTROLLERS)]
        data = json.dumps(mutate_data(rng, ctrl, NAMES, edits=rng.randint(1, 2))).encode()
        if k % 3 == 0:
            data = mutate_bytes(rng, data)
        path = tmp_path / f"ctrl{k % 5}.json"
        path.write_bytes(data)
        check(out["controller files"], TimeVaryingLinear.load, path)
    return out


def test_fuzz_files_small(tmp_path):
    for what, tally in _run(40, seed=1, tmp_path=tmp_path).items():
        assert_clean(tally, what)


@pytest.mark.slow
def test_fuzz_files_large(tmp_path):
    for what, tally in _run(2000, seed=2, tmp_path=tmp_path).items():
        assert_clean(tally, what)
