"""Earlier controllers as anchors of the start (velm.control.distill.Prior): when neither the fit of the network
nor an LQR anchor verifies, a controller verified in an earlier epoch on the same model (a shield tube) and its
blends with the fit are candidates too; whatever is returned is verified afresh (independent re-check), and a
malformed prior is a clear error."""

from types import SimpleNamespace

import numpy as np
import pytest

import velm.benchmarks as vb
from velm.bench.shield import heuristic_policy
from velm.control import approximate_card
from velm.control.distill import DistillConfig, Prior
from velm.errors import ConfigError
from velm.train.methods.velm import Velm

#: no LQR or constant-action anchors and no switched starts: only the fit, the search and the priors remain
NO_ANCHORS = {"anchor_r": (), "constant_anchors": False, "switch_fractions": (), "max_iters": 2}


@pytest.fixture(scope="module")
def pendulum():
    card = vb.card("pendulum")
    model = card.true_model(eps=1e-6)
    good = heuristic_policy(card, model)
    base = approximate_card(card, model, good)
    assert base.verified

    def push(S):      # full torque one way: the pendulum falls out of the safe angles
        return np.full((len(S), 1), float(card.action_high[0]))

    return card, model, base, push


def test_a_start_that_fails_everywhere_verifies_from_an_earlier_controller(pendulum):
    card, model, base, push = pendulum
    alone = approximate_card(card, model, push, **NO_ANCHORS)
    assert not alone.verified
    res = approximate_card(card, model, push, priors=[Prior.of(base, 3)], **NO_ANCHORS)
    assert res.verified
    assert "earlier controller of epoch 3" in res.start
    assert res.start.startswith(("earlier controller", "blend"))
    # verified afresh on its own boxes: the independent re-check passes, every box after B_0 is safe
    checked = res.recheck(model, card.spec_obj())
    assert np.all(checked.box_loss[1:] == 0.0)
    # a blend toward the network is kept only when it imitates the network at least as well as the prior
    prior_only = approximate_card(card, model, push, priors=[Prior.of(base, 3)],
                                  **{**NO_ANCHORS, "blend_ws": (1.0,)})
    assert prior_only.verified and res.imitation_loss <= prior_only.imitation_loss


def test_priors_are_ignored_without_anchors_and_checked_when_given(pendulum):
    card, model, base, push = pendulum
    off = approximate_card(card, model, push, priors=[Prior.of(base, 1)], **{**NO_ANCHORS, "anchors": False})
    assert not off.verified
    H = card.horizon
    assert base.controller.horizon > H     # an extended tube: a prior longer than H is taken by its first H steps
    bad = Prior(base.controller.K[:H - 1], base.controller.b[:H - 1], 1, base.coords)
    with pytest.raises(ConfigError, match="prior controller"):
        approximate_card(card, model, push, priors=[bad])
    nan = Prior(np.full_like(base.controller.K, np.nan), base.controller.b, 1, base.coords)
    with pytest.raises(ConfigError, match="finite"):
        approximate_card(card, model, push, priors=[nan])


def test_a_new_tube_with_an_earlier_controller_replaces_that_tube(pendulum):
    card, model, base, push = pendulum
    other = approximate_card(card, model, heuristic_policy(card, model), widen=())
    assert other.verified and np.array_equal(other.controller.K, base.controller.K)
    velm = Velm.__new__(Velm)
    velm.ctx = SimpleNamespace(cfg=SimpleNamespace(shield=SimpleNamespace(max_tubes=3)))
    velm.state = SimpleNamespace(tube_epochs=[])
    velm.tubes = []
    velm.add_tube(base, 1)
    velm.add_tube(other, 2)     # the same controller: replaces the tube of epoch 1
    assert velm.state.tube_epochs == [2] and velm.tubes == [other]
    assert DistillConfig().anchors
