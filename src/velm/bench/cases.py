"""Reachability test cases from the benchmark cards: true dynamics, an LQR controller, Monte-Carlo runs.

Used by the reach tests and ``velm bench reach`` (bench/reach.py). The simulation is vectorised double
arithmetic: it can only falsify an enclosure, never prove one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.optimize

from velm.control.linear import TimeVaryingLinear
from velm.control.lqr import lqr_controller

__all__ = ["Case", "benchmark_case", "equilibrium", "sample_initial", "simulate"]


@dataclass
class Case:
    name: str
    model: Any
    controller: TimeVaryingLinear
    init_box: np.ndarray
    horizon: int
    state_clip: tuple[np.ndarray, np.ndarray] | None
    spec: Any


def equilibrium(model: Any, guess: np.ndarray, u_eq: np.ndarray) -> np.ndarray:
    """A fixed point of s -> f(s, u_eq) near ``guess`` (the guess itself when it already is one)."""
    guess = np.asarray(guess, dtype=float)
    u = np.asarray(u_eq, dtype=float)[None]

    def resid(x: np.ndarray) -> np.ndarray:
        return model.predict(x[None], u)[0] - x

    if np.max(np.abs(resid(guess))) < 1e-12:
        return guess
    x = scipy.optimize.fsolve(resid, guess, xtol=1e-13)
    return x


def benchmark_case(name: str, eps: float = 0.0, horizon: int | None = None, Q: Any = None, R: Any = None) -> Case:
    """The card's true dynamics (noise variables 0, model error ``eps``) with an LQR controller that
    stabilises the linearisation at the equilibrium nearest the initial box's centre."""
    from velm.benchmarks import card as get_card

    c = get_card(name)
    model = c.true_model(eps)
    H = c.horizon if horizon is None else horizon
    box = np.asarray(c.init_box, dtype=float)
    u_eq = np.zeros(model.n_action)
    x_eq = equilibrium(model, box.mean(axis=1), u_eq)
    ctrl = lqr_controller(model, x_eq, u_eq, H, Q=Q, R=R, low=c.action_low, high=c.action_high)
    clip = None
    if c.state_clip_low is not None:
        clip = (np.asarray(c.state_clip_low, dtype=float), np.asarray(c.state_clip_high, dtype=float))
    return Case(name, model, ctrl, box, H, clip, c.spec_obj())


def sample_initial(box: np.ndarray, n_points: int, rng: np.random.Generator) -> np.ndarray:
    """``n_points`` initial states: every vertex of the box (up to 2^7), face centres, then uniform samples."""
    box = np.asarray(box, dtype=float)
    n = box.shape[0]
    verts = np.array(np.meshgrid(*[box[i] for i in range(n)], indexing="ij")).reshape(n, -1).T
    centre = box.mean(axis=1)
    faces = []
    for i in range(n):
        for side in (0, 1):
            f = centre.copy()
            f[i] = box[i, side]
            faces.append(f)
    fixed = np.concatenate([verts, np.array(faces), centre[None]], axis=0)
    rest = max(0, n_points - len(fixed))
    uni = rng.uniform(box[:, 0], box[:, 1], size=(rest, n))
    return np.concatenate([fixed, uni], axis=0)[: max(n_points, len(fixed))]


def simulate(
    model: Any,
    controller: TimeVaryingLinear,
    S0: np.ndarray,
    horizon: int,
    *,
    noise: str = "none",
    state_clip: tuple[np.ndarray, np.ndarray] | None = None,
    rng: np.random.Generator | None = None,
    t0: int = 0,
) -> np.ndarray:
    """Trajectories (horizon + 1, P, n) of s' = f(s, ctrl(s, t)) + w with w per ``noise``: 'none',
    'random' (uniform in [-eps, eps]) or 'bang' (each component +eps or -eps at random)."""
    rng = np.random.default_rng(0) if rng is None else rng
    eps = np.asarray(model.eps, dtype=float)
    S = np.asarray(S0, dtype=float)
    out = np.empty((horizon + 1,) + S.shape)
    out[0] = S
    for t in range(horizon):
        S = model.predict(S, controller(S, t0 + t))
        if noise == "random":
            S = S + rng.uniform(-1.0, 1.0, size=S.shape) * eps
        elif noise == "bang":
            S = S + np.where(rng.random(S.shape) < 0.5, -1.0, 1.0) * eps
        elif noise != "none":
            raise ValueError(f"unknown noise kind {noise!r}")
        if state_clip is not None:
            S = np.clip(S, state_clip[0], state_clip[1])
        out[t + 1] = S
    return out
