"""Constant-action anchors (DistillConfig.constant_anchors): open-loop candidates a_t = c, checked like every
other candidate; on lalo, whose initial box lies in the unsafe box, a network that pushes the wrong way has
neither a verifiable fit nor a verifiable LQR anchor, and a constant push the other way verifies."""

import numpy as np
import pytest

import velm.benchmarks as vb
from velm.control import approximate_card
from velm.control.anchors import anchor_label, constant_anchors
from velm.control.inductive import check_inductive
from velm.control.distill import DistillConfig


def test_constant_anchors_are_the_centre_and_each_bound():
    K, b, infos = constant_anchors(np.array([-1.0, 0.0]), np.array([1.0, np.inf]), horizon=3, n_state=2)
    assert K.shape == (3, 3, 2, 2) and not K.any()
    assert [i["constant"] for i in infos] == [[0.0, 0.0], [-1.0, 0.0], [1.0, 0.0]]   # action 1: no finite high
    assert np.all(b[2] == [1.0, 0.0])
    assert anchor_label(infos[1]) == "constant action [-1 0]"


@pytest.fixture(scope="module")
def lalo():
    card = vb.card("lalo")
    return card, card.true_model(eps=1e-8)


def test_lalo_with_a_network_that_pushes_the_wrong_way_verifies_a_constant_push(lalo):
    card, model = lalo

    def wrong_way(S):
        return np.full((len(S), 1), -10.0)

    without = approximate_card(card, model, wrong_way, constant_anchors=False, max_iters=1)
    assert not without.verified
    res = approximate_card(card, model, wrong_way, max_iters=1)
    assert res.verified and res.start.endswith("constant action [10]")
    # its tube is inductive and safe after B_0 (the initial box itself is unsafe on lalo)
    opts = DistillConfig.for_benchmark("lalo").reach_kwargs(None)
    ok, bad = check_inductive(model, res.controller_z, res.boxes, opts, res.coords)
    assert ok and bad.size == 0 and np.all(res.box_loss[1:] == 0.0)
    # Monte-Carlo: noisy runs of the controller from the initial box stay in the boxes and are safe
    rng = np.random.default_rng(0)
    S = rng.uniform(card.init_low, card.init_high, size=(300, 7))
    for t in range(card.horizon):
        A = np.clip(S @ res.controller.K[t].T + res.controller.b[t], card.action_low, card.action_high)
        S = model.predict(S, A) + rng.uniform(-1, 1, S.shape) * model.eps
        Z = S @ res.coords.T.T
        box = res.boxes[t + 1]
        assert np.all((Z >= box[:, 0]) & (Z <= box[:, 1]))
        assert np.all(card.spec_obj().holds(S))


def test_constant_anchors_are_only_a_last_resort():
    """Where a closed-loop anchor verifies, no constant action is chosen, even one that imitates a saturating
    network as well (pendulum: u = 0 keeps |theta| <= 0.4 over the horizon from its small initial box)."""
    card = vb.card("pendulum")
    model = card.true_model(eps=1e-6)

    def push(S):
        return np.full((len(S), 1), 1.0)

    res = approximate_card(card, model, push, max_iters=1)
    assert res.verified and "constant" not in res.start, res.start
    only = approximate_card(card, model, push, anchor_r=(), switch_fractions=(), max_iters=1)
    assert only.verified and "constant action [0]" in only.start
