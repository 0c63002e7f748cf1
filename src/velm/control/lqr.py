"""Discrete-time LQR of a symbolic model's linearisation (stabilising controllers for tests and benchmarks)."""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.linalg
import sympy

from velm.control.linear import TimeVaryingLinear
from velm.errors import ConfigError

__all__ = ["dlqr", "linearise", "trajectory_jacobians", "lqr_controller"]


def dlqr(A: Any, B: Any, Q: Any, R: Any) -> np.ndarray:
    """The gain K of u = -K x minimising sum x'Qx + u'Ru for x+ = Ax + Bu (discrete algebraic Riccati)."""
    A, B, Q, R = (np.atleast_2d(np.asarray(x, dtype=float)) for x in (A, B, Q, R))
    try:
        P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ConfigError(f"no stabilising LQR gain: the pair (A, B) is not stabilisable ({exc})") from exc
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


def linearise(model: Any, x_eq: Any, u_eq: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A = df/ds, B = df/da and f at (x_eq, u_eq) (sympy Jacobian, evaluated in double precision)."""
    syms = list(model.symbols)
    n = model.n_state
    x_eq = np.broadcast_to(np.asarray(x_eq, dtype=float), (n,))
    u_eq = np.broadcast_to(np.asarray(u_eq, dtype=float), (model.n_action,))
    subs = dict(zip(syms, [*x_eq, *u_eq]))
    F = sympy.Matrix(list(model.exprs))
    J = F.jacobian(sympy.Matrix(syms))
    Jn = np.array(J.subs(subs).evalf(), dtype=float)
    f0 = np.array(F.subs(subs).evalf(), dtype=float).ravel()
    return Jn[:, :n], Jn[:, n:], f0


def trajectory_jacobians(model: Any, states: Any, actions: Any, h: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """A_t = df/ds (T, n, n) and B_t = df/da (T, n, m) at (states[t], actions[t]) for all t at once, by central
    differences of ``model.predict`` with step ``h``; not sound, for choosing gains and coordinates only (what
    they give is verified by the caller). Non-finite entries are left to the caller."""
    S, U = np.asarray(states, dtype=float), np.asarray(actions, dtype=float)
    n, m = S.shape[-1], U.shape[-1]
    E, Em = np.eye(n) * h, np.eye(m) * h
    S1, U1 = S[:, None], U[:, None]
    with np.errstate(all="ignore"):
        A = (model.predict(S1 + E[None], U1) - model.predict(S1 - E[None], U1)) / (2 * h)
        B = (model.predict(S1, U1 + Em[None]) - model.predict(S1, U1 - Em[None])) / (2 * h)
    return np.transpose(A, (0, 2, 1)), np.transpose(B, (0, 2, 1))   # column j: the derivative along s_j / a_j


def lqr_controller(
    model: Any,
    x_eq: Any,
    u_eq: Any,
    horizon: int,
    Q: Any = None,
    R: Any = None,
    *,
    low: Any = -np.inf,
    high: Any = np.inf,
) -> TimeVaryingLinear:
    """A constant-gain controller u = u_eq - K (x - x_eq) from the LQR of the linearisation at (x_eq, u_eq).

    Returned as a TimeVaryingLinear with K_t = -K and bias b_t = u_eq + K x_eq, saturated to [low, high]."""
    A, Bm, _ = linearise(model, x_eq, u_eq)
    n, m = Bm.shape
    Q = np.eye(n) if Q is None else np.asarray(Q, dtype=float)
    R = np.eye(m) if R is None else np.asarray(R, dtype=float)
    Kg = dlqr(A, Bm, Q, R)
    x_eq = np.broadcast_to(np.asarray(x_eq, dtype=float), (n,))
    u_eq = np.broadcast_to(np.asarray(u_eq, dtype=float), (m,))
    bias = u_eq + Kg @ x_eq
    return TimeVaryingLinear.constant(-Kg, horizon, low, high, b=bias)
