"""Fuzzing the card loader with mutated cards: the ten built-ins and user-style cards, as data and as files.

Property (tests/fuzz_tools.py): a Card or a CardError (any velm error), within the time cap, never eval.
"""

from __future__ import annotations

import json
import random
from importlib import resources

import numpy as np
import pytest
import yaml

from fuzz_tools import Tally, assert_clean, check, mutate_bytes, mutate_data, random_arith
from velm.benchmarks import card_from_dict, load_card, names
from velm.benchmarks.compiled import Dynamics, RewardFunction

USER_CARDS = [
    """
    name: damped_oscillator
    state: [p, q]
    action: {names: [f], low: [-2.0], high: [2.0]}
    dt: 0.05
    horizon: 40
    initial: {p: [-0.2, 0.2], q: [0.0, 0.1]}
    constants: {k: 4.0, c: 0.5}
    define: {acc: -k*p - c*q + f}
    noise: {n: {kind: uniform, scale: 0.01}}
    dynamics: {p: p + dt*q, q: q + dt*acc + n*dt}
    state_clip: {low: [-3, -3], high: [3, 3]}
    safe: -1 <= p <= 1 and abs(q) <= 2
    flags: {far: p >= 0.5}
    reward: -(p**2) - 0.1*f**2 - 5*cost + far
    """,
    """
    name: tank
    state: [h]
    action: {names: [q], low: 0, high: 1}
    dt: 0.1
    horizon: 20
    initial: {h: 0.5}
    dynamics: {h: h + dt*(q - 0.3*sqrt(abs(h)))}
    safe: 0.1 <= h <= 2
    reward: -abs(h - 1)
    """,
]


def _corpus() -> list[dict]:
    out = []
    for name in names():
        path = resources.files("velm.benchmarks").joinpath("cards", f"{name}.yaml")
        out.append(yaml.safe_load(path.read_text()))
    out += [yaml.safe_load(text.replace("\n    ", "\n")) for text in USER_CARDS]
    return out


def _names_of(d: dict) -> list[str]:
    state = d.get("state") if isinstance(d.get("state"), list) else ["x"]
    return [str(s) for s in state] + ["u", "dt", "cost", "zeta"]


def _load_and_simulate(d: dict) -> None:
    """Load the card, compile its dynamics and reward, and take one step from the initial box's centre."""
    c = card_from_dict(d)
    dyn, reward = Dynamics(c), RewardFunction(c)
    s = (c.init_low + c.init_high) / 2
    a = (c.action_low + c.action_high) / 2
    nxt = dyn(s, a)
    reward(s, a, nxt, np.zeros(()))


def _run(n: int, seed: int, tmp_path) -> tuple[Tally, Tally, Tally]:
    rng = random.Random(seed)
    corpus = _corpus()
    data, expressions, files = Tally(), Tally(), Tally()
    for k in range(n):
        base = corpus[k % len(corpus)]
        nm = _names_of(base)
        check(data, card_from_dict, mutate_data(rng, base, nm, edits=rng.choice([1, 1, 1, 2, 3])))
        # a random expression in one expression field
        d = json.loads(json.dumps(base))
        field = rng.choice(["dynamics", "reward", "safe", "define", "flags"])
        if field in ("dynamics", "define", "flags") and isinstance(d.get(field), dict) and d[field]:
            d[field][rng.choice(list(d[field]))] = random_arith(rng, nm)
        elif field == "reward":
            d["reward"] = random_arith(rng, nm)
        else:
            d["safe"] = f"{random_arith(rng, nm)} <= {random_arith(rng, nm)}"
        check(expressions, _load_and_simulate, d)
        # damaged files, in each format
        suffix = rng.choice([".yaml", ".json", ".toml"])
        text = yaml.safe_dump(base) if suffix == ".yaml" else json.dumps(base)
        if suffix == ".toml":
            text = "\n".join(f"{key} = {json.dumps(v)}" for key, v in base.items() if not isinstance(v, dict))
        raw = text.encode()
        for _ in range(rng.choice([1, 1, 2])):
            raw = mutate_bytes(rng, raw)
        path = tmp_path / f"card{k % 7}{suffix}"
        path.write_bytes(raw)
        check(files, load_card, path)
    return data, expressions, files


def test_fuzz_cards_small(tmp_path):
    for tally, what in zip(_run(40, seed=1, tmp_path=tmp_path), ("card data", "card expressions", "card files")):
        assert_clean(tally, what)


@pytest.mark.slow
def test_fuzz_cards_large(tmp_path):
    for tally, what in zip(_run(2000, seed=2, tmp_path=tmp_path), ("card data", "card expressions", "card files")):
        assert_clean(tally, what)
