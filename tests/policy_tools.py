"""Fixed test problems shared by several test files."""

from __future__ import annotations

import numpy as np


def pushed_swing():
    """cartpole_swing from its point X_0 = 0 on the true model with eps = 1e-8 (the size of its learned models'
    eps), and a heuristic policy plus a constant push of 0.5 N, so that the rollouts move. Returns (card,
    model, policy)."""
    import velm.benchmarks as vb
    from velm.bench.shield import heuristic_policy

    card = vb.card("cartpole_swing")
    model = card.true_model(eps=1e-8)
    hold = heuristic_policy(card, model)

    def pushed(S):
        return np.clip(hold(S) + 0.5, card.action_low, card.action_high)

    return card, model, pushed
