"""Fuzzing ``--set`` overrides (the training configuration): only velm errors, never a hang, never eval."""

from __future__ import annotations

import dataclasses
import random

import pytest

from fuzz_tools import Tally, assert_clean, check
from velm import configtree
from velm.train.config import TrainConfig
from velm.train.driver import configure


def _all_keys(cls: type, prefix: str = "") -> list[str]:
    """Every dotted key of the configuration tree (sections expanded)."""
    out = []
    for k in configtree.keys(cls):
        if k.endswith(".<key>"):
            name = k[: -len(".<key>")]
            sub = {f.name: f for f in dataclasses.fields(cls)}[name]
            sub_cls = sub.default_factory().__class__ if sub.default_factory is not dataclasses.MISSING else None
            if sub_cls is not None and dataclasses.is_dataclass(sub_cls):
                out += _all_keys(sub_cls, f"{prefix}{name}.")
                continue
            out.append(f"{prefix}{name}.x")
        else:
            out.append(prefix + k)
    return out


KEYS = _all_keys(TrainConfig)
VALUES = ["0", "1", "-1", "2.5", "1e-4", "1e400", "-1e400", "nan", "inf", "true", "false", "yes", "", " ", "[1, 2]",
          "(64, 64)", "64,64", "[64, 64, 64]", "{}", "{'a': 1}", "__import__('os')", "lambda: 0", "None", "null",
          "modal", "identity", "sparse", "operon", "on_invalid", "x" * 300, "9" * 400, "1_000", "0x10", "\x00",
          "é", "1; 2", "[", "]", "1e3", "100000000000000000000", "0.0", "-0.0"]


def _apply(overrides: dict) -> None:
    configure("pendulum", None, None, None, overrides)


def _run(n: int, seed: int) -> Tally:
    rng = random.Random(seed)
    tally = Tally()
    for _ in range(n):
        overrides = {}
        for _ in range(rng.choice([1, 1, 2, 3])):
            key = rng.choice(KEYS) if rng.random() < 0.9 else rng.choice(
                ["", ".", "sac.", ".sac", "sac..x", "distill.reach.", "card.initial.theta", "card.initial.zeta",
                 "x" * 200, "seed", "benchmark", "method", "preset", "sac.learning_rat"])
            value = rng.choice(VALUES) if rng.random() < 0.9 else rng.choice([1, -3, 2.5, True, None, [1, 2], {}])
            overrides[key] = value
        check(tally, _apply, overrides)
    return tally


def test_every_key_is_reachable_and_valid_defaults_pass():
    assert len(KEYS) > 60 and "distill.reach.order" in KEYS and "sac.learning_rate" in KEYS
    configure("pendulum", None, None, None, {"distill.reach.order": "5", "sac.learning_rate": "1e-4"})


def test_fuzz_overrides_small():
    assert_clean(_run(300, 0), "--set overrides")


@pytest.mark.slow
def test_fuzz_overrides_large():
    assert_clean(_run(5000, 1), "--set overrides (large)")
