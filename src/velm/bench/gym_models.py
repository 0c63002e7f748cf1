"""Model learning on environments velm did not write (bench/gym_models.py): gymnasium's ``Pendulum-v1`` and
``MountainCarContinuous-v0``, whose true terms (``cos(th + dt*omega')``, ``cos(3*position)``) are not in the
sparse library.

Per environment and learner variant: a model is fitted on random-policy episodes, then tested on fresh
random-policy episodes (in distribution) and on episodes of a bang-bang energy-pumping policy (out of
distribution: states and state-action pairs the random data rarely or never visits). The share of test
transitions inside F = f + [-eps, eps] is counted with :func:`velm.model.validity`, as the shield counts it.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from types import SimpleNamespace
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import sympy

from velm.bench.model import expression_size
from velm.errors import ConfigError
from velm.model.config import LearnConfig, OperonConfig
from velm.model.data import on_clip_bound
from velm.model.learn import learn
from velm.model.metrics import nrmse
from velm.model.validity import needs_relearn, validity

__all__ = [
    "GymCase", "CASES", "VARIANTS", "COLUMNS", "gym_card", "variant_config", "expression_terms",
    "gym_model_rows", "format_rows", "format_expressions",
]

log = logging.getLogger(__name__)


def _pendulum_pump(s: np.ndarray, t: int) -> np.ndarray:
    """Full torque along the angular velocity (energy pumping): the pendulum swings up and spins."""
    return np.array([2.0 if s[2] >= 0 else -2.0])


def _car_pump(s: np.ndarray, t: int) -> np.ndarray:
    """Full force along the velocity: the car climbs both hills and reaches the goal."""
    return np.array([1.0 if s[1] >= 0 else -1.0])


@dataclass(frozen=True)
class GymCase:
    """A gymnasium environment as velm sees it: names of the observation and action components, and the
    out-of-distribution test policy ``(observation, t) -> action``. The state-clip box is the observation
    space's (rows whose successor sits on it are ``clip(f)``, not ``f``, and are left out)."""

    env_id: str
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    ood_policy: Callable[[np.ndarray, int], np.ndarray]


CASES: dict[str, GymCase] = {
    "Pendulum-v1": GymCase("Pendulum-v1", ("cos_th", "sin_th", "omega"), ("torque",), _pendulum_pump),
    "MountainCarContinuous-v0": GymCase("MountainCarContinuous-v0", ("position", "velocity"), ("force",), _car_pump),
}

#: learner variants: label -> (backend, LearnConfig); operon runs single-threaded (a shared 2-core machine)
VARIANTS: dict[str, Callable[[], tuple[str, LearnConfig]]] = {
    "sparse": lambda: ("sparse", LearnConfig()),
    "operon": lambda: ("operon", LearnConfig(operon=replace(OperonConfig(), n_threads=1))),
    "operon-medium": lambda: ("operon", LearnConfig(operon=replace(OperonConfig.medium_preset(), n_threads=1))),
}

#: the keys of every row (besides ``model``), in table order
COLUMNS = (
    "env", "variant", "backend", "learn_seed", "n_fit", "n_test_in", "n_test_out", "seconds", "nrmse_holdout",
    "nrmse_in", "nrmse_out", "eps", "delta_M", "inside_in", "inside_out", "outside_out_per_dim", "relearn_out",
    "worst_out_over_eps", "size", "terms",
)


def gym_card(env: Any, case: GymCase) -> SimpleNamespace:
    """The little :func:`velm.model.learn` needs: names and the state-clip box (the observation space's)."""
    space = env.observation_space
    return SimpleNamespace(
        state_names=case.state_names, action_names=case.action_names,
        state_clip_low=np.asarray(space.low, dtype=float), state_clip_high=np.asarray(space.high, dtype=float),
    )


def variant_config(variant: str, eps_floor: float | None = None) -> tuple[str, LearnConfig]:
    """The backend and the LearnConfig of a learner variant (see ``VARIANTS``); ``eps_floor`` replaces the
    default relative floor on eps when given."""
    if variant not in VARIANTS:
        raise ConfigError(f"unknown learner variant {variant!r}; choose from {sorted(VARIANTS)}")
    backend, cfg = VARIANTS[variant]()
    return backend, cfg if eps_floor is None else cfg.with_(eps_floor=eps_floor)


def expression_terms(model) -> list[int]:
    """Per dimension: summands of the fitted increment ``f_i - s_i`` after distributing products over sums
    (a rational fit counts its numerator's summands)."""
    out = []
    for e, s in zip(model.exprs, model.symbols):
        g = sympy.expand_mul(e - s, deep=False)
        out.append(0 if g == 0 else len(sympy.Add.make_args(g)))
    return out


def _usable(tr: Any, card: Any) -> np.ndarray:
    """Rows that :func:`velm.model.validity` checks: finite, successor not on the state-clip box."""
    ok = (np.all(np.isfinite(tr.states), axis=1) & np.all(np.isfinite(tr.actions), axis=1)
          & np.all(np.isfinite(tr.next_states), axis=1))
    return ok & ~on_clip_bound(tr.next_states, card.state_clip_low, card.state_clip_high)


def _test(model, tr: Any, card: Any) -> dict[str, Any]:
    idx = np.flatnonzero(_usable(tr, card))
    S, A, S2 = tr.states[idx], tr.actions[idx], tr.next_states[idx]
    report = validity(model, tr, card)
    pred = model.predict(S, A)
    residual = np.abs(S2 - pred)
    return {
        "n": report.n, "nrmse": [float(x) for x in nrmse(pred, S2)],
        "inside": 1.0 - report.fraction, "relearn": bool(needs_relearn(report)),
        "outside_per_dim": [int(x) for x in report.outside_per_dim],
        "worst_over_eps": float(np.max(residual.max(axis=0) / model.eps)) if len(idx) else float("nan"),
    }


def gym_model_rows(
    env_ids: Iterable[str] = tuple(CASES),
    variants: Sequence[str] = ("sparse", "operon"),
    fit_episodes: int = 10,
    test_episodes: int = 5,
    seed: int = 0,
    eps_floor: float | None = None,
    repeats: int = 1,
) -> list[dict[str, Any]]:
    """Learn a model per environment and variant from ``fit_episodes`` random-policy episodes (seeds
    ``seed`` ...) and test it on ``test_episodes`` fresh random-policy episodes (seeds ``seed + 1000`` ...,
    in distribution) and as many episodes of the case's pumping policy (seeds ``seed + 2000`` ..., out of
    distribution). ``eps_floor`` overrides ``LearnConfig.eps_floor`` for every variant. Each variant is
    learned ``repeats`` times on the same data, with ``learn(seed=seed + k)`` (another fit/held-out split and,
    for operon, another GP seed): operon is time-bound, so its result also varies with the machine's load.

    Each row has the keys ``COLUMNS`` and ``model``: ``nrmse_*`` per dimension (held-out part of the fitting
    data, from ``model.meta``; in- and out-of-distribution test rows), ``eps`` per dimension, ``delta_M``,
    ``inside_*`` (share of usable test transitions inside F in every dimension), ``outside_out_per_dim``
    (out-of-distribution transitions outside F, counted per dimension), ``relearn_out``
    (:func:`velm.model.needs_relearn` on the out-of-distribution report), ``worst_out_over_eps`` (largest
    out-of-distribution residual divided by eps, over dimensions), ``seconds`` (fit, bound included),
    ``size`` (expression nodes) and ``terms`` (per dimension, :func:`expression_terms`).
    """
    import gymnasium as gym

    from velm.benchmarks import collect

    rows = []
    env_ids = list(env_ids)
    unknown = [e for e in env_ids if e not in CASES] + [v for v in variants if v not in VARIANTS]
    if unknown:
        raise ConfigError(f"unknown environment(s) or learner variant(s) {unknown}; environments: "
                          f"{sorted(CASES)}, variants: {sorted(VARIANTS)}")
    for env_id in env_ids:
        case = CASES[env_id]
        env = gym.make(env_id)
        card = gym_card(env, case)
        fit = collect(env, fit_episodes, seed=seed)
        test_in = collect(env, test_episodes, seed=seed + 1000)
        test_out = collect(env, test_episodes, seed=seed + 2000, policy=case.ood_policy)
        env.close()
        for variant in variants:
            backend, cfg = variant_config(variant, eps_floor)
            for k in range(repeats):
                rows.append(_row(env_id, variant, backend, cfg, seed + k, fit, test_in, test_out, card))
    return rows


def _row(env_id: str, variant: str, backend: str, cfg: LearnConfig, learn_seed: int, fit: Any, test_in: Any,
         test_out: Any, card: Any) -> dict[str, Any]:
    """Learn one model and test it (a row of :func:`gym_model_rows`)."""
    t0 = time.perf_counter()
    m = learn(fit, card, backend=backend, seed=learn_seed, config=cfg)
    seconds = time.perf_counter() - t0
    tin, tout = _test(m, test_in, card), _test(m, test_out, card)
    row = {
        "env": env_id, "variant": variant, "backend": backend, "learn_seed": learn_seed, "n_fit": len(fit),
        "n_test_in": tin["n"], "n_test_out": tout["n"], "seconds": seconds,
        "nrmse_holdout": [float(x) for x in m.meta["nrmse_holdout"]],
        "nrmse_in": tin["nrmse"], "nrmse_out": tout["nrmse"],
        "eps": [float(x) for x in m.eps], "delta_M": float(m.delta),
        "inside_in": tin["inside"], "inside_out": tout["inside"],
        "outside_out_per_dim": tout["outside_per_dim"], "relearn_out": tout["relearn"],
        "worst_out_over_eps": tout["worst_over_eps"],
        "size": expression_size(m), "terms": expression_terms(m), "model": m,
    }
    log.info("%s/%s seed %d: %.1fs, inside F in %.3f out %.3f", env_id, variant, learn_seed, seconds,
             tin["inside"], tout["inside"])
    return row


def _fmt(values: Sequence[float]) -> str:
    return " ".join(f"{v:.1e}" for v in values)


def _table(head: Sequence[str], body: Sequence[Sequence[str]], markdown: bool) -> str:
    if markdown:
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        return "\n".join(lines + ["| " + " | ".join(b) + " |" for b in body])
    widths = [max(len(x) for x in col) for col in zip(head, *body)]
    return "\n".join("  ".join(x.ljust(w) for x, w in zip(row, widths)) for row in [head, *body])


def format_rows(rows: Sequence[dict[str, Any]], markdown: bool = True) -> str:
    """Two tables: accuracy (NRMSE, N, seconds, size) and the bound (eps, delta_M, share inside F)."""
    short = {"Pendulum-v1": "Pendulum", "MountainCarContinuous-v0": "MountainCarC"}
    head1 = ["env", "learner", "seed", "N fit", "fit s", "held-out NRMSE per dim", "test NRMSE in", "test NRMSE out",
             "size", "terms per dim"]
    body1 = [
        [short.get(r["env"], r["env"]), r["variant"], str(r["learn_seed"]), str(r["n_fit"]), f"{r['seconds']:.1f}",
         _fmt(r["nrmse_holdout"]), _fmt(r["nrmse_in"]), _fmt(r["nrmse_out"]), str(r["size"]),
         " ".join(str(t) for t in r["terms"])]
        for r in rows
    ]
    head2 = ["env", "learner", "seed", "eps per dim", "delta_M", "N test in/out", "inside F in", "inside F out",
             "outside out per dim", "worst out / eps", "relearn out"]
    body2 = [
        [short.get(r["env"], r["env"]), r["variant"], str(r["learn_seed"]), _fmt(r["eps"]), f"{r['delta_M']:.4f}",
         f"{r['n_test_in']}/{r['n_test_out']}", f"{100 * r['inside_in']:.1f} %", f"{100 * r['inside_out']:.1f} %",
         " ".join(str(k) for k in r["outside_out_per_dim"]), f"{r['worst_out_over_eps']:.1f}",
         "yes" if r["relearn_out"] else "no"]
        for r in rows
    ]
    return _table(head1, body1, markdown) + "\n\n" + _table(head2, body2, markdown)


def format_expressions(rows: Sequence[dict[str, Any]], width: int = 200) -> str:
    """Each learned model's equations (``model.pretty()``), every line cut to ``width`` characters."""
    out = []
    for r in rows:
        out.append(f"{r['env']} / {r['variant']} (seed {r['learn_seed']}):")
        for line in r["model"].pretty().splitlines():
            eq, sep, eps = line.rpartition("  ± ") if "  ± " in line else (line, "", "")
            if len(eq) > width:
                eq = eq[:width] + f" ... ({len(eq)} chars)"
            out.append("  " + eq + sep + eps)
    return "\n".join(out)
