"""Accuracy measures of a learned model (used by learn, the tests and the benchmark)."""

from __future__ import annotations

import numpy as np

__all__ = ["nrmse", "open_loop_error"]


def nrmse(pred_next: np.ndarray, true_next: np.ndarray) -> np.ndarray:
    """Per dimension: RMSE of the next-state prediction divided by the standard deviation of the true next
    state (over the same rows). A dimension whose next state is constant is divided by 1 instead."""
    pred_next = np.asarray(pred_next, dtype=float)
    true_next = np.asarray(true_next, dtype=float)
    rmse = np.sqrt(np.mean((pred_next - true_next) ** 2, axis=0))
    std = np.std(true_next, axis=0)
    return rmse / np.where(std > 0, std, 1.0)


def open_loop_error(model, states: np.ndarray, actions: np.ndarray, steps: int) -> np.ndarray:
    """Max-over-time absolute error per dimension of an open-loop rollout of ``model.predict`` from
    ``states[0]`` under the recorded ``actions`` against the recorded ``states`` (one episode, in order).

    ``states`` has shape (T + 1, n) (the visited states, s_0 .. s_T) and ``actions`` (T, m); the first
    ``steps`` steps are used. Returns an (n,) array; inf where the rollout went non-finite."""
    T = min(steps, actions.shape[0], states.shape[0] - 1)
    s = np.asarray(states[0], dtype=float)
    err = np.zeros(states.shape[1])
    for t in range(T):
        s = model.predict(s, actions[t])
        if not np.all(np.isfinite(s)):
            return np.full(states.shape[1], np.inf)
        err = np.maximum(err, np.abs(s - states[t + 1]))
    return err
