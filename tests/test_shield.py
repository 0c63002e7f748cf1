"""Algorithm 2 on hand-made inductive boxes (no reachability needed): decisions, recovery, statistics, batch."""

import numpy as np
import pytest

from velm.control import SynthesisFailure, TimeVaryingLinear, VerifiedController
from velm.errors import ConfigError, VerificationFailed
from velm.model import SymbolicModel
from velm.shield import Shield
from velm.spec import parse

H = 5
MODEL = SymbolicModel(["x"], ["u"], ["x/2 + u"], eps=0.1)
SPEC = parse("-1.5 <= x <= 1.5", ["x"])


def verified(boxes=None, box_loss=None):
    ctrl = TimeVaryingLinear(np.zeros((H, 1, 1)), np.zeros((H, 1)), [-1.0], [1.0])
    if boxes is None:
        boxes = np.array([[[-0.2, 0.2]]] + [[[-1.0, 1.0]]] * H)
    if box_loss is None:
        box_loss = np.zeros(H + 1)
    return VerifiedController(ctrl, np.asarray(boxes, float), np.asarray(box_loss, float), 0.0)


def test_safe_action_passes_and_unsafe_one_is_replaced():
    sh = Shield(MODEL, verified(), lambda S: np.full((len(S), 1), 0.1))
    a, hit = sh([0.0], 0)
    assert not hit and a[0] == pytest.approx(0.1)
    sh2 = Shield(MODEL, verified(), lambda S: np.ones((len(S), 1)))
    a, hit = sh2([0.5], 1)  # F = [1.15, 1.35]: in no box
    assert hit and a[0] == 0.0
    assert sh2.stats.interventions == 1 and sh2.stats.steps == 1 and sh2.stats.model_outside == 0
    assert sh2.stats.intervention_rate == 1.0


def test_target_boxes_are_limited_to_t_plus_one():
    boxes = np.array([[[-0.2, 0.2]], [[-1.0, 1.0]], [[-1.0, 1.0]], [[-2.0, 2.0]], [[-2.0, 2.0]], [[-2.0, 2.0]]])
    sh = Shield(MODEL, verified(boxes), None)
    # F(0.5, 1) = [1.15, 1.35] is only inside B_3..B_5
    assert sh.filter([0.5], 0, [1.0])[1]
    assert sh.filter([0.5], 1, [1.0])[1]
    assert not sh.filter([0.5], 2, [1.0])[1]


def test_box_with_positive_loss_is_never_a_target():
    boxes = np.array([[[-1.0, 1.0]]] * (H + 1))
    loss = np.zeros(H + 1)
    loss[1] = 0.3  # pretend B_1 violates the formula: only B_0 (t=0) could hold the image
    sh = Shield(MODEL, verified(boxes, loss), None)
    loss0 = loss.copy()
    loss0[0] = 0.5
    sh0 = Shield(MODEL, verified(boxes, loss0), None)
    assert not sh.filter([0.0], 0, [0.0])[1]      # F(0, 0) = [-0.1, 0.1] inside B_0
    assert sh0.filter([0.0], 0, [0.0])[1]         # B_0 and B_1 excluded: intervene


def test_fallback_uses_largest_box_index_up_to_t():
    K = np.zeros((H, 1, 1))
    b = np.arange(H, dtype=float)[:, None] / 10  # the action reveals which step's gain was used
    ctrl = TimeVaryingLinear(K, b, [-1.0], [1.0])
    boxes = np.array([[[-0.2, 0.2]], [[-1.0, 1.0]], [[-1.0, 1.0]], [[-1.0, 1.0]], [[-5.0, 5.0]], [[-5.0, 5.0]]])
    v = VerifiedController(ctrl, boxes, np.zeros(H + 1), 0.0)
    sh = Shield(MODEL, v, None)
    a, hit = sh.filter([0.9], 2, [1.0])   # F = [1.35, 1.55] fits no B_j, j <= 3
    assert hit and a[0] == pytest.approx(0.2)   # s in B_1, B_2 (and B_3, B_4 but those are > t)
    a, hit = sh.filter([0.0], 10, [1.0])  # past the horizon: i <= H-1 = 4, B_5 excluded; F in B_4 -> allowed
    assert not hit


def test_state_outside_every_box_is_counted_and_recovered():
    ctrl = TimeVaryingLinear(np.full((H, 1, 1), -0.5), np.zeros((H, 1)), [-1.0], [1.0])
    v = VerifiedController(ctrl, np.array([[[-0.2, 0.2]]] + [[[-1.0, 1.0]]] * H), np.zeros(H + 1), 0.0)
    sh = Shield(MODEL, v, lambda S: np.ones((len(S), 1)))
    a, hit = sh([3.0], 2)
    assert hit and sh.stats.model_outside == 1
    assert a[0] == -1.0  # pi_theta of the nearest box, saturated
    acts, hits = sh.batch(np.array([[3.0], [0.0]]), 2)
    assert hits.tolist() == [True, True] and sh.stats.model_outside == 2


def test_batch_agrees_with_single_steps():
    rng = np.random.default_rng(0)
    boxes = np.array([[[-0.2, 0.2]], [[-0.8, 0.9]], [[-1.0, 1.0]], [[-1.1, 1.2]], [[-1.3, 1.3]], [[-1.4, 1.4]]])
    ctrl = TimeVaryingLinear(rng.normal(size=(H, 1, 1)), rng.normal(size=(H, 1)), [-1.0], [1.0])
    v = VerifiedController(ctrl, boxes, np.zeros(H + 1), 0.0)
    pi = lambda S: np.sin(7 * S)  # noqa: E731
    single = Shield(MODEL, v, pi)
    many = Shield(MODEL, v, pi)
    S = rng.uniform(-2, 2, size=(300, 1))
    T = rng.integers(0, H + 2, size=300)
    acts, hits = many.batch(S, T)
    for k in range(300):
        a, hit = single(S[k], int(T[k]))
        assert hit == hits[k]
        assert a == pytest.approx(acts[k])
    assert single.stats.interventions == many.stats.interventions
    assert single.stats.model_outside == many.stats.model_outside
    assert single.stats.unproven_fallbacks == many.stats.unproven_fallbacks
    assert many.stats.steps == 300 and 0 < many.stats.intervention_rate < 1


def test_unverified_results_are_refused():
    fail = SynthesisFailure("could not verify", None, np.inf)
    assert not fail and not fail.verified
    with pytest.raises(VerificationFailed, match="could not verify"):
        Shield(MODEL, fail, None)
    with pytest.raises(ConfigError):
        Shield(MODEL, verified(), None)([0.0], 0)


def test_lemma1_on_toy_system_with_adversarial_policy():
    """Inductive boxes + Algorithm 2: every state stays in the union of B_0..B_t, whatever pi_NN does."""
    rng = np.random.default_rng(1)
    sh = Shield(MODEL, verified(), lambda S: rng.uniform(-1, 1, size=(len(S), 1)))
    S = rng.uniform(-0.2, 0.2, size=(500, 1))
    v = sh.verified
    for t in range(H):
        A, _ = sh.batch(S, t)
        S = MODEL.predict(S, A) + rng.choice([-1, 1], size=S.shape) * 0.1 * (1 - 1e-9)
        member = np.any(np.all((S[:, None] >= v.boxes[None, :t + 2, :, 0])
                               & (S[:, None] <= v.boxes[None, :t + 2, :, 1]), axis=-1), axis=1)
        assert member.all() and SPEC.holds(S).all()
    assert sh.stats.interventions > 0 and sh.stats.model_outside == 0


def test_verified_controller_round_trip(tmp_path):
    v = verified()
    v.save(tmp_path / "v.json")
    w = VerifiedController.load(tmp_path / "v.json")
    assert np.array_equal(w.boxes, v.boxes) and np.array_equal(w.controller.K, v.controller.K)
    assert w.verified and w.safety_loss == 0.0


def test_played_fallback_actions_are_checked_soundly():
    # inductive boxes (F(B_i, 0) = [-0.6, 0.6] inside B_{i+1}): every fallback is proven
    sh = Shield(MODEL, verified(), lambda S: np.ones((len(S), 1)))
    for t, x in enumerate([0.1, 0.9, 0.7, 0.3]):
        assert sh([x], t)[1]
    assert sh.batch(np.array([[0.5], [0.9], [0.0]]), 2)[1].all()
    assert sh.stats.interventions == 7 and sh.stats.unproven_fallbacks == 0
    # boxes that are NOT inductive for the controller (u = 0.9 pushes F(0.5, .) to [1.05, 1.25]): the played
    # fallback's image is outside every target box, and the shield says so
    ctrl = TimeVaryingLinear(np.zeros((H, 1, 1)), np.full((H, 1), 0.9), [-1.0], [1.0])
    bad = VerifiedController(ctrl, np.array([[[-0.2, 0.2]]] + [[[-1.0, 1.0]]] * H), np.zeros(H + 1), 0.0)
    sh2 = Shield(MODEL, bad, lambda S: np.ones((len(S), 1)))
    a, hit = sh2([0.5], 1)
    assert hit and a[0] == pytest.approx(0.9) and sh2.stats.unproven_fallbacks == 1
    _, hits = sh2.batch(np.array([[0.5], [-0.5]]), 1)   # a_NN at -0.5: F = [0.65, 0.85], let through
    assert hits.tolist() == [True, False] and sh2.stats.unproven_fallbacks == 2
