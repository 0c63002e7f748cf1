"""Extended tubes: a tube verified E steps past the episode horizon H is admissible E steps ahead of time.

Hand-made one-state model x' = x + u + e, |e| <= 0.05, u in [-1, 1], safe set -1 <= x <= 3, episode horizon
H = 6. The open-loop tube u = 0.25 from B_0 = [-0.1, 0.1] has the boxes B_i = 0.25 i + [-r_i, r_i],
r_i = 0.1 + 0.05 i (plus 1e-6 i, so that F(B_i, 0.25) lies inside B_{i+1} with room for rounding). Held for
more steps, B_7, B_8, B_9 stay safe (B_9 = [1.7, 2.8]) and B_10 = [1.9, 3.1] does not: the tube extends by
exactly 3 steps.
- ``extend_tube`` finds those 3 boxes (to rounding) and the extended family is inductive;
- the time rule: at time t an extended tube's box B_j is a target for j <= t + 1 + 3, a plain tube's for
  j <= t + 1;
- Lemma 1 with an extended tube beside a plain one: 1000 shielded rollouts with noise in +-eps and adversarial
  proposals keep every state safe and inside some B^k_i with i <= t + E_k; the same shield told a shorter
  episode (a mutation: a slack the tube does not have) lets states leave every box and the safe set.
"""

import numpy as np
import pytest

from velm.control import TimeVaryingLinear, VerifiedController
from velm.control.inductive import check_inductive, extend_tube
from velm.model import SymbolicModel
from velm.shield import Shield
from velm.spec import parse

H = 6
EXTRA = 3
DRIFT = SymbolicModel(["x"], ["u"], ["x + u"], eps=0.05)
SPEC = parse("-1 <= x <= 3", ["x"])


def drift_boxes(steps: int) -> np.ndarray:
    i = np.arange(steps + 1)
    r = 0.1 + (0.05 + 1e-6) * i
    return np.stack([0.25 * i - r, 0.25 * i + r], axis=-1)[:, None, :]


def drift_tube(horizon: int) -> VerifiedController:
    ctrl = TimeVaryingLinear(np.zeros((horizon, 1, 1)), np.full((horizon, 1), 0.25), [-1.0], [1.0])
    return VerifiedController(ctrl, drift_boxes(horizon), np.zeros(horizon + 1), 0.0)


def centre_tube() -> VerifiedController:
    """u = -x/2: x' = x/2 + e, the boxes [-0.3, 0.3] after B_0 = [-0.1, 0.1] (F(B_i) = [-0.2, 0.2])."""
    ctrl = TimeVaryingLinear(np.full((H, 1, 1), -0.5), np.zeros((H, 1)), [-1.0], [1.0])
    boxes = np.array([[[-0.1, 0.1]]] + [[[-0.3, 0.3]]] * H)
    return VerifiedController(ctrl, boxes, np.zeros(H + 1), 0.0)


PLAIN, LONG = drift_tube(H), drift_tube(H + EXTRA)


def test_extend_tube_adds_the_safe_boxes_and_stops_before_the_unsafe_one():
    plain = PLAIN
    more, loss = extend_tube(DRIFT, plain.controller_z, plain.boxes, SPEC, steps=10)
    k = np.arange(1, 11)
    r = plain.boxes[H, 0, 1] - 0.25 * H + 0.05 * k          # the exact images of B_H under u = 0.25
    exact = np.stack([0.25 * (H + k) - r, 0.25 * (H + k) + r], axis=-1)[:, None, :]
    assert len(more) == EXTRA and np.all(loss == 0.0)
    assert np.all(more[..., 0] <= exact[:EXTRA, ..., 0]) and np.all(more[..., 1] >= exact[:EXTRA, ..., 1])
    assert np.allclose(more, exact[:EXTRA], atol=1e-5)
    assert len(extend_tube(DRIFT, plain.controller_z, plain.boxes, SPEC, steps=2)[0]) == 2
    assert len(extend_tube(DRIFT, plain.controller_z, plain.boxes, SPEC, steps=0)[0]) == 0
    tighter = parse("-1 <= x <= 2.55", ["x"])         # B_8 = [1.5, 2.5] is the last safe one
    assert len(extend_tube(DRIFT, plain.controller_z, plain.boxes, tighter, steps=10)[0]) == 2
    ctrl = TimeVaryingLinear(np.zeros((H + EXTRA, 1, 1)), np.full((H + EXTRA, 1), 0.25), [-1.0], [1.0])
    assert check_inductive(DRIFT, ctrl, np.concatenate([plain.boxes, more]))[0]


def test_an_extended_tube_is_admissible_its_extension_ahead_of_time():
    ext = Shield(DRIFT, LONG, None, horizon=H)
    plain = Shield(DRIFT, PLAIN, None)
    assert ext.H == H and ext.n_extended == 1 and plain.n_extended == 0
    # from x = 0 at t = 0, u = 1 lands in [0.95, 1.05]: inside B_4 = [0.7, 1.3] and B_5 = [0.9, 1.6]
    assert not ext.filter([0.0], 0, [1.0])[1] and ext.landing == (0, 4)       # 4 <= 0 + 1 + 3
    assert plain.filter([0.0], 0, [1.0])[1]                                    # 4 > 0 + 1
    # from x = 0.5, u = 1 lands in [1.45, 1.55]: in B_5 (and B_6) only, a target from t = 1 on
    assert Shield(DRIFT, LONG, None, horizon=H).filter([0.5], 0, [1.0])[1]
    assert not Shield(DRIFT, LONG, None, horizon=H).filter([0.5], 1, [1.0])[1]
    # without the episode horizon the shield takes the shortest tube's: no slack for a tube alone
    assert Shield(DRIFT, LONG, None).H == H + EXTRA and Shield(DRIFT, LONG, None).filter([0.0], 0, [1.0])[1]


def test_batch_agrees_with_single_steps_for_tubes_of_different_horizons():
    rng = np.random.default_rng(0)
    S = rng.uniform(-0.5, 3.0, size=(400, 1))
    P = rng.uniform(-1, 1, size=(400, 1))
    t = rng.integers(0, H, size=400)
    tubes = [centre_tube(), LONG]
    acts, ivs = Shield(DRIFT, tubes, None, horizon=H).batch(S, t, P)
    for k in range(len(S)):
        single = Shield(DRIFT, tubes, None, horizon=H)      # fresh: no remembered tube, the first is preferred
        a, iv = single.filter(S[k], int(t[k]), P[k])
        assert iv == ivs[k] and np.array_equal(a, acts[k]), k


def rollouts(shield: Shield, steps: int, seed: int = 0, n: int = 1000):
    """n shielded rollouts of ``steps`` steps from B_0 with noise in +-eps (half uniform, half bang-bang) and a
    proposal that mostly pushes forward; returns the states (steps + 1, n)."""
    rng = np.random.default_rng(seed)
    X = np.empty((steps + 1, n))
    X[0] = rng.uniform(-0.1, 0.1, size=n)
    for t in range(steps):
        proposal = rng.choice([1.0, 1.0, 0.6, 0.25, -1.0], size=(n, 1))
        A, _ = shield.batch(X[t][:, None], t, proposal)
        e = np.where(np.arange(n) < n // 2, rng.uniform(-1, 1, size=n), rng.choice([-1.0, 1.0], size=n))
        X[t + 1] = X[t] + A[:, 0] + 0.05 * (1 - 1e-9) * e
    return X


def in_tubes(tubes, x: np.ndarray, t: int) -> np.ndarray:
    """Per state: inside some B^k_i with i <= t + E_k (E_k: tube k's horizon - H)."""
    hit = np.zeros(len(x), dtype=bool)
    for v in tubes:
        top = min(t + v.controller.horizon - H, v.controller.horizon)
        lo, hi = v.boxes[:top + 1, 0, 0], v.boxes[:top + 1, 0, 1]
        hit |= np.any((x[:, None] >= lo[None] - 1e-12) & (x[:, None] <= hi[None] + 1e-12), axis=1)
    return hit


def test_lemma1_with_an_extended_tube_beside_a_plain_one():
    tubes = [centre_tube(), LONG]
    shield = Shield(DRIFT, tubes, None, horizon=H)
    X = rollouts(shield, H)
    for t in range(H + 1):
        assert SPEC.holds(X[t][:, None]).all(), f"unsafe state at step {t}"
        assert in_tubes(tubes, X[t], t).all(), f"a state left every tube at step {t}"
    st = shield.stats
    assert st.model_outside == 0 and st.unproven_fallbacks == 0 and 0 < st.interventions < st.steps
    # the extension was used: some state s_t was only in boxes of the extended tube with an index above t
    lo, hi = LONG.boxes[:, 0, 0], LONG.boxes[:, 0, 1]
    used = False
    for t in range(1, H + 1):
        inside = (X[t][:, None] >= lo[None]) & (X[t][:, None] <= hi[None])          # (n, H + EXTRA + 1)
        used |= bool((inside.any(axis=1) & ~inside[:, :t + 1].any(axis=1)).any())
    assert used


@pytest.mark.parametrize("claimed_episode", [H - 2, H - 3])
def test_a_slack_the_tube_does_not_have_breaks_lemma1(claimed_episode):
    """Mutation: the shield is told a shorter episode than the one run, so it admits boxes too far ahead; the
    fallback then runs out of boxes before the episode ends and states leave the tube and the safe set."""
    shield = Shield(DRIFT, [LONG], None, horizon=claimed_episode)
    X = rollouts(shield, H)
    outside = [~in_tubes([LONG], X[t], t) for t in range(H + 1)]
    unsafe = [~SPEC.holds(X[t][:, None]) for t in range(H + 1)]
    assert shield.stats.model_outside > 0 or any(u.any() for u in unsafe)
    assert any(o.any() for o in outside)


def test_the_distillation_extends_a_verified_tube_and_the_shield_uses_it():
    import velm.benchmarks as vb
    from velm.bench.shield import heuristic_policy
    from velm.control import approximate_card

    card = vb.card("pendulum")
    model = card.true_model(eps=1e-4)
    pi = heuristic_policy(card, model)
    ext = approximate_card(card, model, pi)
    flat = approximate_card(card, model, pi, extension=0.0)
    assert ext.verified and flat.verified and flat.controller.horizon == card.horizon
    E = ext.controller.horizon - card.horizon
    assert E == ext.start_stats["extension"] > 0 and len(ext.boxes) == card.horizon + E + 1
    # the first H steps are the same controller and the same boxes; the extension holds the last gain
    assert np.array_equal(ext.controller.K[:card.horizon], flat.controller.K)
    assert np.array_equal(ext.boxes[:card.horizon + 1], flat.boxes)
    assert np.all(ext.controller.K[card.horizon:] == flat.controller.K[-1])
    # the extended family is inductive and safe for the model: the re-check a file goes through agrees
    again = ext.recheck(model, card.spec_obj())
    assert again.controller.horizon == card.horizon + E and np.all(again.box_loss[1:] == 0.0)
    shield = Shield(model, ext, None, horizon=card.horizon)
    assert shield.n_extended == 1 and shield._tubes[0].target_limit(0) == min(1 + E, card.horizon + E) + 1
