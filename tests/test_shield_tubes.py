"""A shield with several tubes on hand-made inductive boxes: accepting into any tube, falling back on the tube
the state is in, switching tubes, and the batched re-check that drops a tube a new model no longer supports.

Model x' = x/2 + u + e, |e| <= 0.1, u in [-2, 2]. Tube A: u = -x/2, boxes B_0 = [-0.2, 0.2], B_i = [-1, 1]
(F(B_i) = [-0.1, 0.1]). Tube B: u = -x/2 + 1.5, B_0 the same, B_i = [1, 2] (F(B_i) = [1.4, 1.6]). Both are
inductive for the model, and every box is inside the safe set -1.5 <= x <= 2.5."""

import numpy as np
import pytest

from velm.control import TimeVaryingLinear, VerifiedController
from velm.errors import ConfigError
from velm.model import SymbolicModel
from velm.shield import Shield
from velm.shield.tubes import recheck_tubes
from velm.spec import parse

H = 6
MODEL = SymbolicModel(["x"], ["u"], ["x/2 + u"], eps=0.1)
SPEC = parse("-1.5 <= x <= 2.5", ["x"])


def tube(offset: float, box: tuple[float, float], horizon: int = H) -> VerifiedController:
    ctrl = TimeVaryingLinear(np.full((horizon, 1, 1), -0.5), np.full((horizon, 1), offset), [-2.0], [2.0])
    boxes = np.array([[[-0.2, 0.2]]] + [[list(box)]] * horizon)
    return VerifiedController(ctrl, boxes, np.zeros(horizon + 1), 0.0)


A, B = tube(0.0, (-1.0, 1.0)), tube(1.5, (1.0, 2.0))


def test_one_controller_and_a_sequence_of_one_agree():
    one, seq = Shield(MODEL, A, None), Shield(MODEL, [A], None)
    assert one.n_tubes == seq.n_tubes == 1 and one.verified is A
    for x, t, a in ((0.1, 0, 1.0), (0.5, 2, 0.0), (0.9, 3, -2.0), (0.9, 3, 1.0)):
        assert np.array_equal(one.filter([x], t, [a])[0], seq.filter([x], t, [a])[0])


def test_an_action_into_any_tube_is_accepted_and_the_fallback_uses_the_tube_of_the_state():
    sh = Shield(MODEL, [A, B], None)
    # from x = 0 at t = 0, u = 1.5 lands in [1.4, 1.6]: tube B's box 1 (not in tube A)
    a, iv = sh.filter([0.0], 0, [1.5])
    assert not iv and a[0] == 1.5 and sh.landing == (1, 1)
    assert Shield(MODEL, [A], None).filter([0.0], 0, [1.5])[1]          # one tube alone refuses it
    # at x = 1.5 (in tube B only) an unsafe proposal is replaced by tube B's controller: next state in [1.4, 1.6]
    a, iv = sh.filter([1.5], 1, [2.0])
    assert iv and a[0] == pytest.approx(-0.75 + 1.5) and sh.landing == (1, 2)
    assert sh.stats.tube_switches == 0
    # a proposal back into tube A (x' = 0.75 - 0.25 = 0.5 +- 0.1, in tube A only) is accepted: the state
    # switches tubes
    a, iv = sh.filter([1.5], 2, [-0.25])
    assert not iv and sh.landing == (0, 3)
    # from x = 0.9 (in tube A only) the fallback is tube A's
    a, iv = sh.filter([0.9], 3, [2.0])
    assert iv and a[0] == pytest.approx(-0.45) and sh.landing == (0, 4)
    assert sh.stats.model_outside == 0 and sh.stats.unproven_fallbacks == 0


def test_the_time_index_rule_holds_in_every_tube():
    # boxes with index > t+1 are never targets: at t = 0 only B^k_0 and B^k_1 may be entered
    late = tube(1.5, (1.0, 2.0))
    late.boxes[1] = [[5.0, 6.0]]        # B_1 of this tube somewhere else: not inductive, but only the rule matters
    sh = Shield(MODEL, [A, late], None)
    assert sh.filter([0.0], 0, [1.5])[1]        # [1.4, 1.6] is in late's B_2..B_H only: refused at t = 0
    assert not sh.filter([0.0], 1, [1.5])[1]    # ... and accepted at t = 1


def test_the_state_is_switched_to_the_tube_that_holds_it():
    # the remembered tube is B, but the state is in tube A only: the fallback must be A's (proven), a switch
    sh = Shield(MODEL, [A, B], None)
    sh.filter([0.0], 0, [1.5])
    assert sh.landing[0] == 1
    a, iv = sh.filter([0.5], 1, [2.0])           # x = 0.5 is not in [1, 2]
    assert iv and a[0] == pytest.approx(-0.25) and sh.landing[0] == 0 and sh.stats.tube_switches == 1


def test_more_tubes_never_intervene_more_and_batch_agrees_with_single_steps():
    rng = np.random.default_rng(0)
    S = rng.uniform(-1.3, 2.3, size=(400, 1))
    P = rng.uniform(-2, 2, size=(400, 1))
    t = rng.integers(0, H + 2, size=400)
    both = Shield(MODEL, [A, B], None)
    for tubes in ([A], [B]):
        _, iv_one = Shield(MODEL, tubes, None).batch(S, t, P)
        _, iv_both = both.batch(S, t, P)
        assert np.all(iv_both <= iv_one)             # accepting into any tube: a superset of each tube's
    acts, ivs = both.batch(S, t, P)
    for k in range(len(S)):
        single = Shield(MODEL, [A, B], None)         # fresh: no remembered tube, so the preference is the first
        a, iv = single.filter(S[k], int(t[k]), P[k])
        assert iv == ivs[k] and np.array_equal(a, acts[k])


def test_lemma1_with_switching_tubes_and_an_adversary():
    """Every state stays in some box B^k_i with i <= t of some tube, whichever tube the adversary drives it to."""
    rng = np.random.default_rng(1)
    sh = Shield(MODEL, [A, B], lambda S: rng.choice([-2.0, 2.0, -0.25, 1.5], size=(len(S), 1)))
    lo, hi = sh.box_lo[..., 0], sh.box_hi[..., 0]      # (K, H+1)
    for _ in range(200):
        x = rng.uniform(-0.2, 0.2, size=1)
        for t in range(H):
            a, _ = sh(x, t)
            x = MODEL.predict(x[None], a[None])[0] + rng.uniform(-0.1, 0.1) * (1 - 1e-9)
            inside = (x[0] >= lo[:, :t + 2]) & (x[0] <= hi[:, :t + 2])
            assert inside.any() and SPEC.holds(x[None]).all()
    st = sh.stats
    assert st.model_outside == 0 and st.unproven_fallbacks == 0 and 0 < st.interventions < st.steps


def test_tubes_need_one_action_range_and_an_episode_horizon_they_cover():
    longer = tube(0.0, (-1.0, 1.0), horizon=H + 1)
    sh = Shield(MODEL, [A, longer], None)                # an extended tube beside a plain one: the episode is H
    assert sh.H == H and sh.n_extended == 1
    with pytest.raises(ConfigError, match="shortest tube"):
        Shield(MODEL, [A, longer], None, horizon=H + 1)  # tube A does not cover an episode of H + 1 steps
    other = VerifiedController(TimeVaryingLinear(np.full((H, 1, 1), -0.5), np.zeros((H, 1)), [-1.0], [1.0]),
                               A.boxes, A.box_loss, 0.0)
    with pytest.raises(ConfigError, match="one action range"):
        Shield(MODEL, [A, other], None)


def test_recheck_drops_the_tube_a_new_model_no_longer_supports():
    kept = recheck_tubes([A, B], MODEL, SPEC)
    assert kept.kept_index == [0, 1] and not kept.dropped and kept.reach_calls == 1   # one batched call
    # eps 0.6: tube A's image [-0.6, 0.6] is still in [-1, 1]; tube B's [0.9, 2.1] leaves [1, 2]
    noisier = SymbolicModel(["x"], ["u"], ["x/2 + u"], eps=0.6)
    res = recheck_tubes([A, B], noisier, SPEC)
    assert res.kept_index == [0] and [k for k, _ in res.dropped] == [1] and res.reach_calls == 1
    assert "not inductive" in res.dropped[0][1]
    # a shifted coefficient: x' = x/2 + u + 0.3 moves tube A's image to [0.2, 0.4] (kept), tube B's to [1.7, 1.9]
    # (kept); 0.6 moves B's to [2.0, 2.2] (dropped) and A's to [0.5, 0.7] (kept)
    shifted = SymbolicModel(["x"], ["u"], ["x/2 + u + 0.6"], eps=0.1)
    assert recheck_tubes([A, B], shifted, SPEC).kept_index == [0]
    # the verdicts are those of one recheck per controller
    for model in (MODEL, noisier, shifted):
        res = recheck_tubes([A, B], model, SPEC)
        for k, v in enumerate([A, B]):
            try:
                v.recheck(model, SPEC)
                single = True
            except Exception:
                single = False
            assert single == (k in res.kept_index)
    # a tube whose boxes leave the safe set of the formula is dropped too
    tight = parse("-1.5 <= x <= 1.8", ["x"])
    assert recheck_tubes([A, B], MODEL, tight).kept_index == [0]


def test_the_compiled_box_search_matches_a_brute_force_one():
    """``_largest_box`` (the per-step search over all tubes) against the rule written out in numpy: among the
    boxes j < bound (target boxes only when asked) that contain the set, tube ``prefer`` if it has one, else the
    first tube that has one; the largest j in the tube."""
    from velm.shield.shield import _largest_box

    rng = np.random.default_rng(7)
    for _ in range(300):
        K, H1, n = rng.integers(1, 4), rng.integers(1, 7), rng.integers(1, 4)
        lo = rng.uniform(-1, 0, size=(K, H1, n))
        hi = rng.uniform(0, 1, size=(K, H1, n))
        neg_lo_hi = np.concatenate([-lo, hi], axis=-1)
        ok = rng.random((K, H1)) < 0.7
        bounds = rng.integers(1, H1 + 1, size=K).astype(np.int64)
        point = rng.uniform(-0.6, 0.6, size=(K, n))
        rows = np.concatenate([-(point - 0.05), point + 0.05], axis=-1)
        targets, prefer = bool(rng.integers(2)), int(rng.integers(K))
        fits = np.zeros((K, H1), dtype=bool)
        for k in range(K):
            fits[k, :bounds[k]] = (rows[k] <= neg_lo_hi[k, :bounds[k]]).all(axis=-1)
            if targets:
                fits[k] &= ok[k]
        has = fits.any(axis=1)
        if not has.any():
            expected = (-1, -1)
        else:
            k = prefer if has[prefer] else int(has.argmax())
            expected = (k, int(np.flatnonzero(fits[k])[-1]))
        got = _largest_box(rows, bounds, neg_lo_hi, ok, targets, prefer)
        assert (int(got[0]), int(got[1])) == expected
