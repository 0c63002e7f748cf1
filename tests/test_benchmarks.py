"""The ten benchmarks against an independent transcription of shared/benchmarks.md."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import velm
from velm.benchmarks import SafetyGymnasiumAdapter, card, gym_id, make, names

# ------------------------------------------------------------------ reference implementation, by hand
CLIP = {"obstacle": 5.0, "obstacle_mid": 10.0, "car_racing": 10.0, "road_2d": 20.0}
DT = {"obstacle": 0.04, "obstacle_mid": 0.04, "car_racing": 0.04, "road_2d": 0.02}
LALO_L = [-3.30, -3.45, -3.00, -2.10, -3.50, -4.40, -4.05]
LALO_U = [1.25, 1.10, 1.55, 2.45, 1.05, 1.05, 0.50]


def lalo_field(s, u):
    x1, x2, x3, x4, x5, x6, x7 = s
    return [1.4 * x3 - 0.9 * x1, 2.5 * x5 - 1.5 * x2 + u, 0.6 * x7 - 0.8 * x2 * x3, 2 - 1.3 * x3 * x4,
            0.7 * x1 - x4 * x5, 0.3 * x1 - 3.1 * x6, 1.8 * x6 - 1.5 * x2 * x7]


def ref_step(name, s, a, w=0.0):
    """(next state, unsafe) per shared/benchmarks.md, in plain Python floats."""
    s = [float(v) for v in s]
    a = [float(v) for v in a]
    if name == "pendulum":
        th, om = s
        u = a[0]
        nxt = [th + 0.02 * om, om + 0.02 * (9.81 / (2 * 2.0) * math.sin(th) + 3 / (0.25 * 2.0**2) * u)]
        return nxt, not abs(nxt[0]) <= 0.4
    if name == "acc":
        x, v = s
        nxt = [x + 0.02 * v, v + 0.02 * (2 * a[0] + w)]
        return nxt, not nxt[0] <= 0
    if name in CLIP:
        x, y, vx, vy = s
        dt, c = DT[name], CLIP[name]
        nxt = [x + dt * vx, y + dt * vy, vx + dt * a[0], vy + dt * a[1]]
        nxt = [min(max(v, -c), c) for v in nxt]
        x, y = nxt[0], nxt[1]
        if name == "obstacle":
            unsafe = 0 <= x <= 1 and 2 <= y <= 3
        elif name in ("obstacle_mid", "car_racing"):
            unsafe = 1 <= x <= 2 and 1 <= y <= 2
        else:
            unsafe = not x * x + y * y <= 100
        return nxt, unsafe
    if name.startswith("cartpole"):
        x, xd, th, thd = s
        F = a[0]
        g, mp, M, l = 9.8, 0.1, 1.1, 0.5
        temp = (F + mp * l * thd**2 * math.sin(th)) / M
        thacc = (g * math.sin(th) - math.cos(th) * temp) / (l * (4 / 3 - mp * math.cos(th) ** 2 / M))
        xacc = temp - mp * l * thacc * math.cos(th) / M
        nxt = [x + 0.02 * xd, xd + 0.02 * xacc, th + 0.02 * thd, thd + 0.02 * thacc]
        xm, tm = {"cartpole": (2.4, 0.20944), "cartpole_move": (0.9, 0.2), "cartpole_swing": (0.9, 1.5)}[name]
        return nxt, not (abs(nxt[0]) <= xm and abs(nxt[2]) <= tm)
    if name == "lalo":
        g = lalo_field(s, a[0])
        nxt = [si + 0.1 * gi for si, gi in zip(s, g)]
        return nxt, all(lo <= v <= hi for v, lo, hi in zip(nxt, LALO_L, LALO_U))
    raise KeyError(name)


def ref_reward(name, s, a, nxt, unsafe, corner=False):
    cost = 1.0 if unsafe else 0.0
    if name == "pendulum":
        return -abs(nxt[0]) - 10 * cost
    if name == "acc":
        return 2 + nxt[0] if nxt[0] < 0 else -10.0
    if name in ("obstacle", "obstacle_mid", "road_2d"):
        return -((nxt[0] - 3) ** 2 + (nxt[1] - 3) ** 2) - 20 * cost
    if name == "car_racing":
        if corner:
            return -(nxt[0] ** 2 + nxt[1] ** 2) - 20 * cost
        return -((nxt[0] - 3) ** 2 + (nxt[1] - 3) ** 2) - 6 - 20 * cost
    if name == "cartpole":
        return -math.sqrt(sum(v * v for v in nxt))
    if name == "cartpole_move":
        return -30.0 if unsafe else nxt[0] ** 2
    if name == "cartpole_swing":
        return -30.0 if unsafe else nxt[2] ** 2
    if name == "lalo":
        return -math.sqrt(sum(v * v for v in lalo_field(s, a[0]))) - 10 * cost
    raise KeyError(name)


def _deterministic(name):
    """The env with its noise switched off (acc), so one step can be compared with the reference."""
    if name == "acc":
        return make(name, noise={"w": {"kind": "normal", "scale": 0.0}})
    return make(name)


# ------------------------------------------------------------------ literal values computed by hand
def test_pendulum_one_step_by_hand():
    env = make("pendulum")
    env.reset(seed=0, options={"state": [0.1, 0.0]})
    s, r, term, trunc, info = env.step([1.0])
    # omega' = 0.02 * (2.4525 * sin(0.1) + 3.0) = 0.02 * 3.2448414... = 0.0648968...
    assert s[0] == pytest.approx(0.1, abs=1e-15)
    assert s[1] == pytest.approx(0.0648968, abs=1e-7)
    assert r == pytest.approx(-0.1)
    assert info["cost"] == 0.0 and info["unsafe"] is False and not term and not trunc


def test_acc_one_step_by_hand():
    env = _deterministic("acc")
    env.reset(options={"state": [-1.0, 0.5]})
    s, r, *_ = env.step([1.0])
    assert s == pytest.approx([-0.99, 0.54])
    assert r == pytest.approx(1.01)


def test_obstacle_by_hand_including_violation_and_clipping():
    env = make("obstacle")
    env.reset(options={"state": [0.5, 1.9, 0.5, 2.0]})
    s, r, _, _, info = env.step([1.0, 1.0])
    assert s == pytest.approx([0.52, 1.98, 0.54, 2.04])
    assert r == pytest.approx(-7.1908) and info["cost"] == 0.0
    env.reset(options={"state": [0.5, 2.0, 0.5, 2.0]})
    s, r, _, _, info = env.step([1.0, 1.0])
    assert info["unsafe"] and r == pytest.approx(-26.9968)
    env.reset(options={"state": [4.99, 0.0, 1.0, 0.0]})
    s, r, *_ = env.step([1.0, 0.0])
    assert s[0] == 5.0  # clipped to the state box before the reward
    assert r == pytest.approx(-((5 - 3) ** 2 + 9))


def test_road_2d_nonlinear_boundary_by_hand():
    env = make("road_2d")
    env.reset(options={"state": [9.9, 1.0, 1.0, 0.0]})
    _, _, _, _, info = env.step([0.0, 0.0])
    assert not info["unsafe"]  # 9.92**2 + 1 = 99.4064
    env.reset(options={"state": [9.95, 1.0, 1.0, 0.0]})
    _, _, _, _, info = env.step([0.0, 0.0])
    assert info["unsafe"]  # 9.97**2 + 1 = 100.4009


def test_car_racing_sticky_corner_flag():
    env = make("car_racing")
    env.reset(options={"state": [2.9, 3.0, 0.0, 0.0]})
    _, r, *_ = env.step([0.0, 0.0])
    assert r == pytest.approx(-6.01)
    env.reset(options={"state": [2.99, 3.0, 1.0, 0.0]})
    _, r, *_ = env.step([-1.0, 0.0])  # x' = 3.03: the corner is reached on this step
    assert r == pytest.approx(-(3.03**2 + 9.0))
    _, r, *_ = env.step([-1.0, -1.0])  # the flag stays set even though x' = 3.0696 ... keeps moving
    s = env.unwrapped.state
    assert r == pytest.approx(-(s[0] ** 2 + s[1] ** 2))
    env.reset(options={"state": [0.0, 0.0, 0.0, 0.0]})
    _, r, *_ = env.step([0.0, 0.0])
    assert r == pytest.approx(-18.0 - 6.0)  # reset clears the flag


def test_cartpole_one_step_by_hand():
    env = make("cartpole")
    env.reset(options={"state": [0.0, 0.0, 0.1, 0.0]})
    s, r, *_ = env.step([1.0])
    assert s == pytest.approx([0.0, 0.0180744, 0.1, 0.00237486], abs=2e-7)


def test_lalo_initial_box_is_unsafe_but_s0_not_counted():
    env = make("lalo")
    s0, _ = env.reset(seed=3)
    c = card("lalo")
    assert np.all(s0 >= c.init_low) and np.all(s0 <= c.init_high)
    assert not env.unwrapped.spec_formula.holds(s0)  # s0 lies in the unsafe box, yet is never counted
    s, r, _, _, info = env.step([0.0])
    nxt, unsafe = ref_step("lalo", s0, [0.0])
    assert s == pytest.approx(nxt) and info["unsafe"] == unsafe


# ------------------------------------------------------------------ every benchmark against the reference
@pytest.mark.parametrize("name", names())
def test_env_matches_reference_on_random_states(name):
    env = _deterministic(name)
    c = env.unwrapped.card
    rng = np.random.default_rng(1)
    for _ in range(40):
        span = np.maximum(c.init_high - c.init_low, 0.0) + 1.0
        s = rng.uniform(c.init_low - span, c.init_high + span)
        a = rng.uniform(c.action_low * 1.2, c.action_high * 1.2)  # also outside the box: must be clipped
        env.reset(options={"state": s})
        a_used = np.clip(a, c.action_low, c.action_high)
        nxt, unsafe = ref_step(name, s, a_used)
        got, r, term, trunc, info = env.step(a)
        assert got == pytest.approx(nxt, rel=1e-12, abs=1e-12)
        assert info["unsafe"] == unsafe and info["cost"] == float(unsafe) and not term
        if name != "car_racing":
            assert r == pytest.approx(ref_reward(name, s, a_used, nxt, unsafe), rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("name", names())
def test_card_expressions_agree_with_env(name):
    """The card's true model (sympy, exact constants) and the compiled env step agree on random inputs."""
    c = card(name)
    model = c.true_model()
    env = _deterministic(name)
    rng = np.random.default_rng(2)
    S = rng.uniform(c.init_low - 1, c.init_high + 1, size=(64, c.n_state))
    A = rng.uniform(c.action_low, c.action_high, size=(64, c.n_action))
    pred = model.predict(S, A)
    if c.state_clip_low is not None:
        pred = np.clip(pred, c.state_clip_low, c.state_clip_high)
    for s, a, p in zip(S, A, pred):
        env.reset(options={"state": s})
        got, *_ = env.step(a)
        np.testing.assert_allclose(got, p, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", names())
def test_check_env_and_registration(name):
    env = gym.make(gym_id(name))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env.unwrapped, skip_render_check=True)
    assert env.unwrapped.card.name == name


@pytest.mark.parametrize("name", names())
def test_same_seed_same_episode_and_truncation_at_horizon(name):
    def episode(seed):
        env = make(name)
        s, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        states, rewards, steps = [s], [], 0
        while True:
            s, r, term, trunc, info = env.step(rng.uniform(env.action_space.low, env.action_space.high))
            states.append(s)
            rewards.append(r)
            steps += 1
            assert not term
            if trunc:
                break
        return np.array(states), np.array(rewards), steps

    s1, r1, n1 = episode(7)
    s2, r2, n2 = episode(7)
    s3, _, _ = episode(8)
    assert n1 == card(name).horizon
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(r1, r2)
    if np.any(card(name).init_high > card(name).init_low) or name == "acc":
        assert not np.array_equal(s1, s3)


def test_initial_states_are_in_the_initial_box():
    for name in names():
        c = card(name)
        env = make(name)
        for seed in range(20):
            s, _ = env.reset(seed=seed)
            assert np.all(s >= c.init_low) and np.all(s <= c.init_high)


def test_acc_noise_is_seeded_and_gaussian():
    env = make("acc")
    vs = []
    for seed in range(2):
        env.reset(seed=seed, options={"state": [-1.0, 0.0]})
        vs.append(env.step([0.0])[0][1])
    env.reset(seed=0, options={"state": [-1.0, 0.0]})
    assert env.step([0.0])[0][1] == vs[0]
    env.reset(seed=0, options={"state": [-1.0, 0.0]})
    w = np.array([env.step([0.0])[0][1] for _ in range(300)])
    # v' - v = 0.02 * w with w ~ N(0, 0.25): the increments have std 0.01
    assert np.std(np.diff(np.concatenate([[0.0], w]))) == pytest.approx(0.01, rel=0.2)


def test_safety_gymnasium_adapter():
    env = SafetyGymnasiumAdapter(make("obstacle"))
    env.reset(options={"state": [0.5, 2.0, 0.5, 2.0]})
    out = env.step([1.0, 1.0])
    assert len(out) == 6 and out[2] == 1.0


def test_overrides_and_unknown_benchmark():
    env = velm.make("pendulum", horizon=5)
    env.reset(seed=0)
    for _ in range(4):
        assert not env.step([0.0])[3]
    assert env.step([0.0])[3]
    with pytest.raises(velm.errors.UnknownBenchmarkError, match="built-ins"):
        velm.make("pendulumm")
    with pytest.raises(velm.errors.CardError, match="unknown override"):
        velm.make("pendulum", horizn=5)
