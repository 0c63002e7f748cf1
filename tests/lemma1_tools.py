"""The noisy closed-loop step of the Lemma 1 rollout tests: the learned model plus noise strictly inside its
+-eps (the first half of the rollouts uniform, the second half bang-bang), then the card's state clip."""

from __future__ import annotations

import numpy as np


def noisy_model_step(model, S: np.ndarray, A: np.ndarray, rng: np.random.Generator, clip=None) -> np.ndarray:
    eps = model.eps * (1 - 1e-9)  # strictly inside F: the double rounding of f is far smaller
    half = len(S) // 2
    W = np.concatenate([rng.uniform(-1, 1, size=(half, S.shape[1])),
                        rng.choice([-1.0, 1.0], size=(len(S) - half, S.shape[1]))]) * eps
    S = model.predict(S, A) + W
    return S if clip is None else np.clip(S, *clip)
