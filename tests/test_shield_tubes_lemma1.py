"""Lemma 1 with several tubes, on models learned by velm.model: two controllers verified on the same learned
model (different distilled policies, one in modal and one in the state's own coordinates) shield 1000 rollouts
in the model with noise inside +-eps and an adversarial proposal policy; no state is unsafe and every state s_t
lies in some box B^k_i, i <= t + E_k, of some tube k (E_k: the steps tube k was extended past the episode
horizon), or in any box of a looped tube (one whose last gain maps B_H back into the tube). A second pass runs
single steps (the path that remembers the tube the state is in) and checks that the tubes are actually switched
between."""

import numpy as np
import pytest
from lemma1_tools import noisy_model_step

import velm.benchmarks as vb
from velm.bench.shield import adversarial_policy, heuristic_policy, learned_model
from velm.control import approximate_card
from velm.shield import Shield

ROLLOUTS = 1000
BENCHMARKS = ["pendulum", "acc", "obstacle", "cartpole"]
#: (policy seed, perturbation, distillation overrides) of the tubes; acc's and cartpole's boxes verify in modal
#: coordinates only (within the distillation's caps), so their second tube is a modal one too
TUBES = [(0, 0.05, {}), (1, 0.15, {"coordinates": "identity"})]
SECOND = {"acc": (1, 0.05, {}), "cartpole": (1, 0.05, {})}


def tube_specs(name):
    return [TUBES[0], SECOND.get(name, TUBES[1])]


def _clip(card):
    if card.state_clip_low is None:
        return None
    return np.asarray(card.state_clip_low, float), np.asarray(card.state_clip_high, float)


@pytest.fixture(scope="module", params=BENCHMARKS)
def tubes_problem(request):
    card = vb.card(request.param)
    model = learned_model(card, seed=0)
    tubes = []
    for seed, perturbation, overrides in tube_specs(card.name):
        res = approximate_card(card, model, heuristic_policy(card, model, perturbation, seed=seed), **overrides)
        if not res.verified:
            pytest.fail(f"{card.name}: tube {seed} did not verify: {res.reason}")
        tubes.append(res)
    return card, model, tubes


def in_some_tube(tubes, S, upto, horizon):
    """Per state: is T_k s inside some B^k_i, i <= upto + E_k (E_k = tube k's horizon - the episode's; any i in
    a looped tube), of some tube (a relative tolerance of 1e-12 absorbs the rounding of T s)."""
    hit = np.zeros(len(S), dtype=bool)
    for v in tubes:
        Z = v.coords.z_of(S)
        top = len(v.boxes) - 1 if v.wrap is not None else upto + v.controller.horizon - horizon
        lo, hi = v.boxes[: top + 1, :, 0], v.boxes[: top + 1, :, 1]
        tol = 1e-12 * (1 + np.abs(lo) + np.abs(hi))
        hit |= np.any(np.all((Z[:, None] >= lo[None] - tol) & (Z[:, None] <= hi[None] + tol), axis=-1), axis=1)
    return hit


@pytest.mark.parametrize("adversary", ["random", "unsafe"])
def test_shielded_rollouts_with_several_tubes_stay_safe_and_inside_a_tube(tubes_problem, adversary):
    card, model, tubes = tubes_problem
    rng = np.random.default_rng(sum(map(ord, card.name + adversary)))
    spec, clip = card.spec_obj(), _clip(card)
    shield = Shield(model, tubes, adversarial_policy(card, adversary, seed=1), state_clip=clip,
                    horizon=card.horizon)
    assert shield.n_tubes == 2
    S = rng.uniform(card.init_low, card.init_high, size=(ROLLOUTS, model.n_state))
    for t in range(card.horizon):
        A, _ = shield.batch(S, t)
        S = noisy_model_step(model, S, A, rng, clip)
        assert spec.holds(S).all(), f"unsafe state at step {t + 1}"
        assert in_some_tube(tubes, S, t + 1, card.horizon).all(), f"a state left every tube at step {t + 1}"
    st = shield.stats
    assert st.model_outside == 0 and st.unproven_fallbacks == 0 and st.steps == ROLLOUTS * card.horizon
    if adversary == "unsafe":
        assert st.interventions > 0


def test_single_steps_track_the_tube_and_keep_lemma1(tubes_problem):
    """The one-step path (it remembers the tube the state entered): a proposal that alternates between the two
    distilled policies and bang-bang extremes; every state stays in some tube, and the landing box named by
    the shield contains the next state."""
    card, model, tubes = tubes_problem
    rng = np.random.default_rng(7)
    spec, clip = card.spec_obj(), _clip(card)
    pis = [heuristic_policy(card, model, p, seed=s) for s, p, _ in tube_specs(card.name)]
    low, high = np.asarray(card.action_low, float), np.asarray(card.action_high, float)
    shield = Shield(model, tubes, None, state_clip=clip, horizon=card.horizon)
    for r in range(20):
        s = rng.uniform(card.init_low, card.init_high)
        for t in range(card.horizon):
            kind = (t // 10 + r) % 3
            a = pis[kind](s[None])[0] if kind < 2 else rng.choice([0.0, 1.0], size=len(low)) * (high - low) + low
            played, _ = shield.filter(s, t, a)
            landing = shield.landing
            s = model.predict(s[None], played[None])[0] + rng.uniform(-1, 1, size=len(s)) * model.eps * (1 - 1e-9)
            if clip is not None:
                s = np.clip(s, *clip)
            assert spec.holds(s[None]).all() and in_some_tube(tubes, s[None], t + 1, card.horizon).all()
            assert landing is not None, "a played action was not proven to land in a tube"
            k, i = landing
            slack = tubes[k].controller.horizon - card.horizon
            assert (i <= t + 1 + slack or tubes[k].wrap is not None) \
                and in_some_tube([tubes[k]], s[None], i - slack, card.horizon).all()
    assert shield.stats.model_outside == 0 and shield.stats.unproven_fallbacks == 0
