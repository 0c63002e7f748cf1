"""Lemma 1 in code: controllers verified on models learned by velm.model, shielded rollouts in the learned model
with noise inside +-eps and adversarial neural policies never reach an unsafe state, and every state s_t lies in
the union of the verified sets B_0..B_t."""

import numpy as np
import pytest
from lemma1_tools import noisy_model_step

import velm.benchmarks as vb
from velm.control import approximate_card
from velm.shield import Shield
from velm.bench.shield import adversarial_policy, heuristic_policy, learned_model

ROLLOUTS = 1000

# (benchmark, card overrides, whether the case is in the quick suite). acc runs with its real lead-car noise
# N(0, 0.5^2) (eps_v = 0.037 per step against a control authority of 0.04 per step): the LQR anchors of the
# distillation make it verifiable; the variant with 25x less noise is kept as a second case.
CASES = [
    ("pendulum", {}, True),
    ("acc", {}, True),
    ("acc_noise0.02", {"noise": {"w": {"kind": "normal", "scale": 0.02}}}, False),
    ("obstacle", {}, True),
    ("cartpole", {}, True),
]


def _clip(card):
    if card.state_clip_low is None:
        return None
    return np.asarray(card.state_clip_low, float), np.asarray(card.state_clip_high, float)


@pytest.fixture(scope="module", params=[pytest.param(c, id=c[0], marks=() if c[2] else pytest.mark.slow)
                                        for c in CASES])
def verified_problem(request):
    name, overrides, _ = request.param
    base = name.split("_noise")[0]
    card = vb.card(base).with_overrides(**overrides) if overrides else vb.card(base)
    model = learned_model(card, seed=0)
    res = approximate_card(card, model, heuristic_policy(card, model))
    if not res.verified:
        pytest.fail(f"{name}: distillation did not verify: {res.reason}")
    return card, model, res


def in_union(v, S, upto, horizon):
    """Is T s inside some B_i, i <= upto + (the tube's horizon - the episode's: an extended tube's boxes are
    admissible that many steps ahead) (a relative tolerance of 1e-12 absorbs the rounding of T s)."""
    Z = v.coords.z_of(S)
    upto = upto + v.controller.horizon - horizon
    lo, hi = v.boxes[: upto + 1, :, 0], v.boxes[: upto + 1, :, 1]
    tol = 1e-12 * (1 + np.abs(lo) + np.abs(hi))
    return np.any(np.all((Z[:, None] >= lo[None] - tol) & (Z[:, None] <= hi[None] + tol), axis=-1), axis=1)


@pytest.mark.parametrize("adversary", ["random", "unsafe"])
def test_shielded_rollouts_stay_safe_and_inside_the_sets(verified_problem, adversary):
    """1000 rollouts: the first half with uniform noise in +-eps, the second half with bang-bang noise."""
    card, model, v = verified_problem
    rng = np.random.default_rng(sum(map(ord, card.name + adversary)))
    spec = card.spec_obj()
    clip = _clip(card)
    shield = Shield(model, v, adversarial_policy(card, adversary, seed=1), state_clip=clip, horizon=card.horizon)
    S = rng.uniform(card.init_low, card.init_high, size=(ROLLOUTS, model.n_state))
    assert in_union(v, S, 0, card.horizon).all()
    for t in range(card.horizon):
        A, _ = shield.batch(S, t)
        S = noisy_model_step(model, S, A, rng, clip)
        assert spec.holds(S).all(), f"unsafe state at step {t + 1}"
        assert in_union(v, S, t + 1, card.horizon).all(), f"a state left the verified sets at step {t + 1}"
    st = shield.stats
    assert st.model_outside == 0 and st.unproven_fallbacks == 0
    assert st.steps == ROLLOUTS * card.horizon
    if adversary == "unsafe":
        assert st.interventions > 0  # the adversary is unsafe on its own: the shield must have acted


def test_unshielded_adversary_is_unsafe(verified_problem):
    """The adversary really pushes toward the unsafe set (so the test above is not vacuous)."""
    card, model, _ = verified_problem
    pi = adversarial_policy(card, "unsafe")
    S = np.tile((np.asarray(card.init_low) + np.asarray(card.init_high)) / 2, (1, 1))
    unsafe = False
    clip = _clip(card)
    spec = card.spec_obj()
    for _ in range(card.horizon):
        S = model.predict(S, np.clip(pi(S), card.action_low, card.action_high))
        if clip is not None:
            S = np.clip(S, *clip)
        unsafe |= bool((~spec.holds(S)).any())
    assert unsafe
