"""Widened initial boxes (DistillConfig.widen): the verified controller's tube is swept from a B_0 larger than
X_0, so that a point X_0 still gives the shield room; the larger tube is inductive (independent re-check and
Monte-Carlo containment of noisy model rollouts from all of B_0), it contains X_0, and a shield on it accepts
proposals near the controller's that a tube from X_0 alone rejects."""

import numpy as np
import pytest

from velm.control import approximate_card
from velm.control.distill import DistillConfig
from velm.control.inductive import check_inductive
from velm.errors import ConfigError
from velm.shield import Shield

from lemma1_tools import noisy_model_step
from policy_tools import pushed_swing


@pytest.fixture(scope="module")
def swing():
    """cartpole_swing with a pushed heuristic (``policy_tools.pushed_swing``): its rollouts from the point X_0
    move, and the spread B_0 is widened by is that of the rollouts."""
    card, model, pi = pushed_swing()
    # the least-squares tube (no tracking start): a tube that follows the policy less is where widening matters
    wide = approximate_card(card, model, pi, tracking_r=())
    narrow = approximate_card(card, model, pi, widen=(), tracking_r=())
    assert wide.verified and narrow.verified
    return card, model, pi, wide, narrow


def test_b0_is_widened_and_contains_x0(swing):
    card, model, pi, wide, narrow = swing
    x0 = card.init_box
    assert wide.start_stats["widened"] > 0 and narrow.start_stats["widened"] == 0.0
    b0, n0 = wide.s_boxes[0], narrow.s_boxes[0]
    assert np.all(b0[:, 0] <= x0[:, 0]) and np.all(b0[:, 1] >= x0[:, 1])
    assert np.all(b0[:, 1] - b0[:, 0] > 1e3 * (n0[:, 1] - n0[:, 0] + 1e-12))
    # same controller over the horizon, only the sets differ (and how far past H each tube could be extended)
    H = card.horizon
    assert np.array_equal(wide.controller.K[:H], narrow.controller.K[:H])
    assert np.array_equal(wide.controller.b[:H], narrow.controller.b[:H])


def test_widened_tube_is_inductive(swing):
    card, model, pi, wide, narrow = swing
    opts = DistillConfig.for_benchmark(card.name).reach_kwargs(None)
    ok, bad = check_inductive(model, wide.controller_z, wide.boxes, opts, wide.coords)
    assert ok and bad.size == 0
    assert np.all(wide.box_loss[1:] == 0.0)


def test_the_recheck_catches_a_widened_b0_without_a_new_sweep(swing):
    """Mutation: the narrow tube with only B_0 replaced by the wide one is not inductive, and the check says so."""
    card, model, pi, wide, narrow = swing
    if not (wide.coords.identity and narrow.coords.identity):
        pytest.skip("the boxes of the two tubes live in different coordinates")
    boxes = narrow.boxes.copy()
    boxes[0] = wide.boxes[0]
    opts = DistillConfig.for_benchmark(card.name).reach_kwargs(None)
    ok, bad = check_inductive(model, narrow.controller_z, boxes, opts, narrow.coords)
    assert not ok and 0 in bad.tolist()


def test_noisy_rollouts_from_all_of_b0_stay_in_the_widened_tube(swing):
    """Monte-Carlo containment: 2000 states of B_0 (corners included), noise in +-eps (half at the corners), over
    all the tube's steps (past the problem's horizon when the tube was extended)."""
    card, model, pi, wide, narrow = swing
    rng = np.random.default_rng(0)
    coords = wide.coords
    zb0 = wide.boxes[0]
    Z = rng.uniform(zb0[:, 0], zb0[:, 1], size=(2000, card.n_state))
    Z[:16] = np.where(rng.integers(0, 2, size=(16, card.n_state)) == 1, zb0[:, 1], zb0[:, 0])
    T = coords.T
    S = Z if coords.identity else np.linalg.solve(T, Z.T).T
    for t in range(wide.controller.horizon):     # the boxes of an extended tube past H too
        Zt = S if coords.identity else S @ T.T
        box = wide.boxes[t]
        slack = 1e-9 * (1 + np.abs(box))     # the float inverse of T is not exact
        assert np.all(Zt >= box[:, 0] - slack[:, 0]) and np.all(Zt <= box[:, 1] + slack[:, 1]), t
        A = wide.controller(S, t)
        S = noisy_model_step(model, S, A, rng)
        assert np.all(card.spec_obj().holds(S)), t


def test_a_shield_on_the_widened_tube_accepts_nearby_proposals(swing):
    """Proposals = the controller's action + N(0, 0.01) noise: the tube from the point X_0 rejects nearly all of
    them, the widened one accepts most; neither plays an unsafe or unproven action."""
    card, model, pi, wide, narrow = swing
    rates = []
    for v in (wide, narrow):
        rng = np.random.default_rng(1)
        sh = Shield(model, v, spec=card.spec_obj())
        s = np.zeros(card.n_state)
        for t in range(card.horizon):
            proposal = v.controller(s[None], t)[0] + rng.normal(0.0, 1e-2, size=card.n_action)
            a, _ = sh.filter(s, t, proposal)
            s = noisy_model_step(model, s[None], a[None], rng)[0]
            assert card.spec_obj().holds(s[None])[0]
        assert sh.stats.unproven_fallbacks == 0 and sh.stats.model_outside == 0
        rates.append(sh.stats.intervention_rate)
    assert rates[0] < 0.2 < 0.8 < rates[1], rates


@pytest.mark.parametrize("bad", [(0.0,), (-0.1,), (float("inf"),), (float("nan"),)])
def test_widen_fractions_are_validated(bad):
    with pytest.raises(ConfigError, match="widen"):
        DistillConfig(widen=bad)
