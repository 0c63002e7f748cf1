"""Adapters from user policies to batch functions, and vectorised rollouts in a symbolic model."""

from __future__ import annotations

import sys
from typing import Any, Callable

import numpy as np

from velm.errors import ConfigError

__all__ = ["BatchPolicy", "as_batch_policy", "rollout"]

BatchPolicy = Callable[[np.ndarray], np.ndarray]


def as_batch_policy(policy: Any, n_action: int) -> BatchPolicy:
    """A function mapping states (B, n) to actions (B, m) from a callable, a torch module or an SB3 model.

    SB3 models and policies (anything with ``predict(obs, deterministic=...)``) are queried deterministically;
    other torch modules are run without gradients in float32; plain callables are called with the (B, n) array.
    """
    if callable(getattr(policy, "predict", None)):
        # SB3 algorithms and SB3 policy modules: predict() is deterministic on request and un-scales actions
        def sb3(S: np.ndarray) -> np.ndarray:
            a, _ = policy.predict(np.asarray(S, dtype=np.float32), deterministic=True)
            return np.asarray(a, dtype=float).reshape(len(S), n_action)
        return sb3
    torch = sys.modules.get("torch")  # a torch module can only exist if torch was imported (import is slow)
    if torch is not None and isinstance(policy, torch.nn.Module):
        def module(S: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                out = policy(torch.as_tensor(np.asarray(S), dtype=torch.float32))
            return out.detach().cpu().numpy().astype(float).reshape(len(S), n_action)
        return module
    if callable(policy):
        def plain(S: np.ndarray) -> np.ndarray:
            return np.asarray(policy(np.asarray(S, dtype=float)), dtype=float).reshape(len(S), n_action)
        return plain
    raise ConfigError(f"a policy must be callable, a torch module or an SB3 model, got {type(policy).__name__}")


def rollout(
    model,
    act: Callable[[np.ndarray, int], np.ndarray],
    S0: np.ndarray,
    horizon: int,
    low: np.ndarray,
    high: np.ndarray,
    noise: np.ndarray | None = None,
    state_clip: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Roll ``act(S, t)`` out in the model from the states S0 (..., n).

    ``noise`` (horizon, ..., n) is added to f(s, a) at each step (pass values inside ±eps to stay in F).
    Returns states (horizon+1, ..., n) and the clipped actions (horizon, ..., m).
    """
    S = np.asarray(S0, dtype=float)
    states = np.empty((horizon + 1,) + S.shape)
    actions = np.empty((horizon,) + S.shape[:-1] + (model.n_action,))
    states[0] = S
    for t in range(horizon):
        A = np.clip(act(S, t), low, high)
        S = model.predict(S, A)
        if noise is not None:
            S = S + noise[t]
        if state_clip is not None:
            S = np.clip(S, state_clip[0], state_clip[1])
        # a diverging model rollout must not poison the losses with nan/inf
        S = np.clip(np.nan_to_num(S, nan=0.0, posinf=1e6, neginf=-1e6), -1e6, 1e6)
        actions[t] = A
        states[t + 1] = S
    return states, actions
