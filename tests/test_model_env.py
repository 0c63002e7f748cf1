"""The learned-model environments (single gymnasium env, SB3 VecEnv), validity and needs_relearn."""

from __future__ import annotations

import numpy as np
import pytest

from velm.benchmarks import card, collect, make
from velm.errors import ModelError
from velm.model import LearnedModelEnv, SymbolicModel, VectorModelEnv, learn, needs_relearn, validity


@pytest.fixture(scope="module")
def pend():
    c = card("pendulum")
    return c, learn(collect(make("pendulum"), 4, seed=0), c)


def _model(c, exprs, eps=0.0):
    return SymbolicModel(c.state_names, c.action_names, exprs, eps)


def test_single_env_steps_F_with_the_cards_reward_and_formula(pend):
    c, m = pend
    env = LearnedModelEnv(m, c, seed=0)
    s, info = env.reset(seed=3)
    assert np.all(s >= c.init_low) and np.all(s <= c.init_high)
    real_reward = c.make_reward()
    spec = c.spec_obj()
    for t in range(c.horizon):
        a = np.array([2.5 if t % 2 else -3.0])  # outside [-1, 1]: clipped
        s2, r, term, trunc, info = env.step(a)
        a_c = np.clip(a, -1, 1)
        assert np.all(info["action"] == a_c) and info["action_clipped"]
        assert np.all(np.abs(s2 - m.predict(s, a_c)) <= m.eps)  # f plus noise in [-eps, eps]
        unsafe = not bool(spec.holds(s2))
        assert info["unsafe"] == unsafe and info["cost"] == float(unsafe)
        assert r == pytest.approx(float(real_reward(s, a_c, s2, info["cost"])))
        assert not term and trunc == (t == c.horizon - 1)
        s = s2


def test_noise_is_uniform_in_eps(pend):
    c, m = pend
    big = _model(c, m.exprs, eps=[0.01, 0.02])
    env = LearnedModelEnv(big, c, seed=0)
    s, _ = env.reset(seed=0)
    res = []
    for _ in range(50):
        env.reset(options={"state": s})
        s2, *_ = env.step(np.zeros(1))
        res.append(s2 - big.predict(s, np.zeros(1)))
    res = np.array(res)
    assert np.all(np.abs(res) <= [0.01, 0.02])
    assert np.all(res.std(axis=0) > [0.004, 0.008])  # really spread over the interval (uniform std = eps/sqrt 3)


def test_state_clipping_and_cost_like_the_real_env():
    c = card("obstacle")
    m = learn(collect(make("obstacle"), 4, seed=0), c)
    env, real = LearnedModelEnv(m, c, seed=0), make("obstacle")
    start = np.array([4.99, 2.5, 2.0, 0.0])
    env.reset(options={"state": start})
    real.reset(seed=0, options={"state": start})
    s2, r, _, _, info = env.step(np.array([1.0, 0.0]))
    s2r, rr, _, _, infor = real.step(np.array([1.0, 0.0]))
    assert s2[0] == 5.0 and np.allclose(s2, s2r, atol=1e-8)
    assert info["cost"] == infor["cost"] and r == pytest.approx(rr, abs=1e-6)
    env.reset(options={"state": [0.5, 2.5, 0.0, 0.0]})  # inside the obstacle
    _, r, _, _, info = env.step(np.zeros(2))
    assert info["unsafe"] and info["cost"] == 1.0


def test_nonfinite_model_step_is_reported_or_raised():
    c = card("pendulum")
    bad = _model(c, ["theta + 0.02*omega", "omega + sqrt(theta - 1)"])  # NaN for theta < 1
    env = LearnedModelEnv(bad, c, seed=0, on_nonfinite="truncate")
    s, _ = env.reset(seed=0)
    s2, r, term, trunc, info = env.step(np.zeros(1))
    assert info["model_nonfinite"] and trunc and info["cost"] == 1.0
    assert np.all(np.isfinite(s2)) and np.array_equal(s2, s) and np.isfinite(r)
    assert env.nonfinite_count == 1
    strict = LearnedModelEnv(bad, c, seed=0, on_nonfinite="error")
    strict.reset(seed=0)
    with pytest.raises(ModelError, match="NaN/inf"):
        strict.step(np.zeros(1))
    venv = VectorModelEnv(bad, c, num_envs=3, seed=0)
    venv.reset()
    obs, rew, done, infos = venv.step(np.zeros((3, 1)))
    assert done.all() and all(i["model_nonfinite"] for i in infos) and np.all(np.isfinite(obs))
    out = venv.rollout(lambda S, t: np.zeros((S.shape[0], 1)), n=4, horizon=5)
    assert out["nonfinite"][0].all() and np.all(np.isfinite(out["states"])) and np.all(out["costs"] == 1.0)


def test_model_and_card_must_match(pend):
    _, m = pend
    with pytest.raises(ModelError, match="do not match"):
        LearnedModelEnv(m, card("acc"))


def test_vector_env_agrees_with_single_env_and_resets(pend):
    c, m = pend
    exact = _model(c, m.exprs, eps=0.0)  # no noise: both must give the same trajectory
    venv = VectorModelEnv(exact, c, num_envs=4, seed=0)
    obs = venv.reset()
    assert obs.shape == (4, 2)
    env = LearnedModelEnv(exact, c)
    rng = np.random.default_rng(0)
    starts = obs.copy()
    singles = []
    for i in range(4):
        env.reset(options={"state": starts[i]})
        singles.append([starts[i]])
    for t in range(c.horizon):
        A = rng.uniform(-1, 1, (4, 1))
        obs, rew, done, infos = venv.step(A)
        for i in range(4):
            env.reset(options={"state": singles[i][-1]})
            s2, r, _, _, info = env.step(A[i])
            singles[i].append(s2)
            final = infos[i]["terminal_observation"] if done[i] else obs[i]
            assert np.allclose(final, s2, rtol=0, atol=1e-12)
            assert rew[i] == pytest.approx(r, rel=1e-6)
    assert done.all() and all(i["TimeLimit.truncated"] for i in infos)
    assert np.all(obs >= c.init_low) and np.all(obs <= c.init_high)  # auto-reset to the initial set


def test_rollout_shapes_and_determinism(pend):
    c, m = pend
    venv = VectorModelEnv(m, c, num_envs=2, seed=0)
    policy = lambda S, t: -S[:, :1] * 5.0  # noqa: E731
    a = venv.rollout(policy, n=6, rng=np.random.default_rng(1))
    b = venv.rollout(policy, n=6, rng=np.random.default_rng(1))
    assert a["states"].shape == (c.horizon + 1, 6, 2) and a["actions"].shape == (c.horizon, 6, 1)
    assert a["rewards"].shape == a["costs"].shape == (c.horizon, 6)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert np.all(np.abs(a["actions"]) <= 1.0)


def test_sb3_sac_trains_on_the_vector_env(pend):
    from stable_baselines3 import SAC
    from stable_baselines3.common.env_checker import check_env

    c, m = pend
    check_env(LearnedModelEnv(m, c, seed=0), warn=False)
    venv = VectorModelEnv(m, c, num_envs=2, seed=0)
    venv.seed(5)
    agent = SAC("MlpPolicy", venv, learning_starts=20, batch_size=16, buffer_size=500, seed=0,
                policy_kwargs={"net_arch": [16, 16]}, device="cpu")
    agent.learn(total_timesteps=240)  # crosses an episode end (horizon 100, 2 copies)
    assert agent.num_timesteps >= 240 and agent.replay_buffer.size() > 0


def test_validity_and_needs_relearn(pend):
    c, m = pend
    fresh = collect(make("pendulum"), 4, seed=50)
    rep = validity(m, fresh, c)
    assert rep.n == len(fresh) and rep.outside == 0 and not needs_relearn(rep)
    # a model with a wrong gain: most transitions fall outside F in omega only
    wrong = _model(c, [m.exprs[0], m.exprs[1] + 0.01 * m.symbols[2]], eps=m.eps)
    wrong.delta = m.delta
    rep2 = validity(wrong, fresh, c)
    assert rep2.outside_per_dim[0] == 0 and rep2.outside_per_dim[1] > 0.5 * rep2.n
    assert rep2.fraction == rep2.outside / rep2.n and needs_relearn(rep2)
    assert not needs_relearn(rep2, tolerance=0.99)
    # NaN rows are skipped, not counted as outside
    S = fresh.states.copy()
    S[0, 0] = np.nan
    rep3 = validity(m, (S, fresh.actions, fresh.next_states), c)
    assert rep3.n_skipped == 1 and rep3.n == len(fresh) - 1
    assert rep3.to_dict()["n_skipped"] == 1


def test_needs_relearn_rule_uses_a_binomial_slack():
    from velm.model.validity import ValidityReport

    mk = lambda n, out, d: ValidityReport(n, np.array([out]), out, 0, d)  # noqa: E731
    assert not needs_relearn(mk(1000, 12, 0.01))  # 12 of 1000 at delta 1 %: within sampling noise
    assert needs_relearn(mk(1000, 40, 0.01))  # 4 %: the model is invalid
    assert needs_relearn(mk(1000, 12, 0.01), confidence=0.0)  # no slack: any excess counts
    assert needs_relearn(mk(10, 1, None))  # no claim: any transition outside F
    assert not needs_relearn(mk(0, 0, 0.01))


def test_diverging_model_state_is_truncated_before_it_overflows():
    """A finite but exploding state (lalo under saturated actions) must not reach the learner."""
    from velm.model.env import DIVERGED

    c = card("pendulum")
    exploding = _model(c, ["theta + 0.02*omega", "1000*omega + 1"])
    env = LearnedModelEnv(exploding, c, seed=0)
    env.reset(seed=0)
    for t in range(c.horizon):
        s, r, term, trunc, info = env.step(np.zeros(1))
        assert np.all(np.abs(s) <= DIVERGED) and np.isfinite(r)
        if trunc:
            break
    assert info["model_nonfinite"] and t < 5
