"""``velm bench shield``: distil + verify + shield real episodes, per benchmark, with a fixed policy.

The fixed policy pi_NN is a heuristic, not a trained network: a gentle LQR gain (Q = I, R = r I with the
smallest r in 10, 100, 1000 whose action at the centre of the initial box is not saturated) of the learned
model linearised at a goal state (below), plus a bounded perturbation 5% * half-range * sin(W s) (W fixed,
seeded) so that pi_NN is nonlinear and not itself a linear controller (lalo: proportional control of x2
toward 2.5, perturbed the same way). Aggressive LQR gains (r = 0.1) on cartpole give a controller whose
flowpipe verifies but whose box-shaped inductive sets blow up, so the shield could not use it. The model is
learned by ``velm.model.learn`` (sparse backend) from 4 random real episodes, as the paper's artifact does
before its first shield.

The several-tubes columns shield the same episodes with more tubes on the same model: the controller above
first, then ``tubes - 1`` more distilled from the heuristic policy with other perturbation seeds and a 15 %
perturbation, those that verify. Their µs/step
columns are the per-step cost with every tube, for the heuristic pi_NN and for a uniformly random one (the
random one reaches the full search over all tubes on most steps).
"""

from __future__ import annotations

import logging
import time
from typing import Callable, Sequence

import numpy as np

from velm.errors import VelmError

__all__ = ["GOALS", "VARIANTS", "heuristic_policy", "adversarial_policy", "learned_model", "shielded_episodes",
           "bench_shield", "format_table", "PAPER_SHIELD_SECONDS"]

log = logging.getLogger(__name__)

#: goal state of the heuristic policy (LQR linearisation point); lalo uses its own rule
GOALS: dict[str, Sequence[float]] = {
    "pendulum": (0.0, 0.0),
    "acc": (-0.5, 0.0),
    "obstacle": (3.0, 3.0, 0.0, 0.0),
    "obstacle_mid": (3.0, 3.0, 0.0, 0.0),
    "road_2d": (3.0, 3.0, 0.0, 0.0),
    "car_racing": (3.0, 3.0, 0.0, 0.0),
    "cartpole": (0.0, 0.0, 0.0, 0.0),
    "cartpole_move": (0.0, 0.0, 0.0, 0.0),
    "cartpole_swing": (0.0, 0.0, 0.0, 0.0),
}

#: extra rows: a benchmark with card overrides (acc with 25x less lead-car noise, for comparison)
VARIANTS: dict[str, tuple[str, dict]] = {
    "acc_noise0.02": ("acc", {"noise": {"w": {"kind": "normal", "scale": 0.02}}}),
}

#: the paper's Table 2 "Shield" column (seconds for a whole run)
PAPER_SHIELD_SECONDS = {"pendulum": 17.1, "acc": 57.0, "obstacle": 33.3, "obstacle_mid": 436.5, "road_2d": 62.0,
                        "car_racing": 209.4, "cartpole": 176.8, "cartpole_move": 384.5, "cartpole_swing": 10.5,
                        "lalo": 808.1}


def heuristic_policy(card, model, perturbation: float = 0.05, seed: int = 0) -> Callable[[np.ndarray], np.ndarray]:
    """The fixed pi_NN of the benchmark (see the module docstring): batch of states -> actions."""
    low, high = np.asarray(card.action_low, float), np.asarray(card.action_high, float)
    half = (high - low) / 2
    rng = np.random.default_rng(seed)
    W = rng.normal(size=(len(low), model.n_state))
    if card.name == "lalo" or card.name not in GOALS:
        if card.name != "lalo":
            raise VelmError(f"no heuristic policy for benchmark {card.name!r}")

        def base(S):
            return (3.0 * (2.5 - S[:, 1]))[:, None]
    else:
        from velm.control.lqr import dlqr, linearise
        x_eq = np.asarray(GOALS[card.name], float)
        A, B, _ = linearise(model, x_eq, np.zeros(model.n_action))
        centre = (np.asarray(card.init_low, float) + np.asarray(card.init_high, float)) / 2
        for r in (10.0, 100.0, 1000.0):  # a gentle LQR whose action does not saturate at the start
            Kg = dlqr(A, B, np.eye(model.n_state), r * np.eye(model.n_action))
            if np.all(np.abs(Kg @ (centre - x_eq)) <= half):
                break

        def base(S):
            return -(S - x_eq) @ Kg.T

    def policy(S: np.ndarray) -> np.ndarray:
        S = np.atleast_2d(np.asarray(S, float))
        return np.clip(base(S) + perturbation * half * np.sin(S @ W.T), low, high)

    return policy


def adversarial_policy(card, kind: str, seed: int = 0) -> Callable[[np.ndarray], np.ndarray]:
    """An adversarial pi_NN: ``"random"`` (uniform actions) or ``"unsafe"`` (bang-bang toward the unsafe set)."""
    low, high = np.asarray(card.action_low, float), np.asarray(card.action_high, float)
    rng = np.random.default_rng(seed)
    if kind == "random":
        return lambda S: rng.uniform(low, high, size=(len(S), len(low)))
    if kind != "unsafe":
        raise VelmError(f"unknown adversary {kind!r}: use 'random' or 'unsafe'")
    name = card.name

    def push(S: np.ndarray) -> np.ndarray:
        S = np.atleast_2d(S)
        if name == "pendulum":       # away from upright
            a = np.where(S[:, :1] >= 0, high, low)
        elif name == "acc":          # accelerate into the lead car
            a = np.broadcast_to(high, (len(S), 1))
        elif name in ("obstacle", "obstacle_mid", "car_racing"):
            centre = np.array([0.5, 2.5]) if name == "obstacle" else np.array([1.5, 1.5])
            a = np.where(centre - S[:, :2] - 0.5 * S[:, 2:4] >= 0, high, low)  # damped: settles inside
        elif name == "road_2d":      # outward
            a = np.where(S[:, :2] >= 0, high, low)
        elif name.startswith("cartpole"):  # tip the pole further (F < 0 raises theta)
            a = np.where(S[:, 2:3] >= 0, low, high)
        else:
            a = np.broadcast_to(low, (len(S), len(low)))
        return np.array(a, dtype=float)

    return push


def learned_model(card, seed: int = 0, episodes: int = 4, backend: str = "sparse"):
    """The model velm.model.learn fits to ``episodes`` random real episodes."""
    import velm
    from velm.benchmarks import collect
    from velm.model import learn
    env = velm.make(card)
    tr = collect(env, episodes, seed=seed)
    return learn(tr, card, backend=backend, seed=seed)


def shielded_episodes(card, shield, episodes: int, seed: int = 0) -> dict:
    """Run ``episodes`` real episodes through the shield; count unsafe steps (info['unsafe']).

    pi_NN is evaluated outside the shield (``shield.filter``), so the shield's timing excludes the policy."""
    import velm
    env = velm.make(card)
    unsafe = 0
    returns = []
    policy = shield.policy
    for ep in range(episodes):
        s, _ = env.reset(seed=seed + ep)
        total = 0.0
        for t in range(card.horizon):
            a, _ = shield.filter(s, t, policy(np.asarray(s, float)[None])[0])
            s, r, term, trunc, info = env.step(a)
            total += float(r)
            unsafe += int(bool(info["unsafe"]))
            if term or trunc:
                break
        returns.append(total)
    return {"unsafe_steps": unsafe, "mean_return": float(np.mean(returns))}


def extra_tubes(card, model, count: int, seed: int = 0, **distill_overrides) -> list:
    """Up to ``count`` more controllers verified on ``model`` (see the module docstring), those that verify."""
    from velm.control.distill import approximate_card

    out = []
    for k in range(count):
        pi = heuristic_policy(card, model, perturbation=0.15, seed=seed + 1 + k)
        res = approximate_card(card, model, pi, seed=seed, **distill_overrides)
        if res.verified:
            out.append(res)
    return out


def bench_shield(names: Sequence[str] | None = None, episodes: int = 100, seed: int = 0, tubes: int = 3,
                 **distill_overrides) -> list[dict]:
    """One row per benchmark: distil+verify seconds, reach calls, iterations, imitation loss, intervention rate
    and unsafe steps over real shielded episodes, shield microseconds per step (pi_NN excluded), and the
    intervention rate / unsafe steps when the same sets shield a uniformly random pi_NN; with ``tubes`` > 1
    the same for a shield holding several tubes (see the module docstring)."""
    import velm.benchmarks as vb
    from velm.control.distill import approximate_card
    from velm.bench.cases import benchmark_case
    from velm.reach.engine import reach
    from velm.shield.shield import Shield
    warm = benchmark_case("pendulum")  # load the compiled reachability kernels before any timing
    reach(warm.model, warm.controller, warm.init_box, 2, spec=warm.spec)
    rows = []
    for name in names or vb.names():
        if name in VARIANTS:
            base, overrides = VARIANTS[name]
            card = vb.card(base).with_overrides(**overrides)
        else:
            card = vb.card(name)
        t0 = time.perf_counter()
        model = learned_model(card, seed=seed)
        model_s = time.perf_counter() - t0
        pi = heuristic_policy(card, model, seed=seed)
        res = approximate_card(card, model, pi, seed=seed, **distill_overrides)
        row = {"benchmark": name, "model_s": model_s, "verified": bool(res.verified),
               "distill_s": res.seconds, "target_s": PAPER_SHIELD_SECONDS.get(card.name, np.nan) / 20,
               "reach_calls": res.reach_calls, "iterations": res.iterations}
        if res.verified:
            clip = None
            if card.state_clip_low is not None:
                clip = (np.asarray(card.state_clip_low, float), np.asarray(card.state_clip_high, float))
            shield = Shield(model, res, pi, state_clip=clip, horizon=card.horizon)
            ep = shielded_episodes(card, shield, episodes, seed=seed + 1000)
            st = shield.stats
            # the same verified sets shielding a uniformly random pi_NN (an adversary)
            rnd = Shield(model, res, adversarial_policy(card, "random", seed=seed), state_clip=clip,
                         horizon=card.horizon)
            ep_r = shielded_episodes(card, rnd, episodes, seed=seed + 2000)
            row.update(random_intervention_rate=rnd.stats.intervention_rate,
                       random_unsafe_steps=ep_r["unsafe_steps"], random_model_outside=rnd.stats.model_outside)
            row.update(imitation=res.imitation_loss, intervention_rate=st.intervention_rate,
                       unsafe_steps=ep["unsafe_steps"], model_outside=st.model_outside,
                       unproven_fallbacks=st.unproven_fallbacks + rnd.stats.unproven_fallbacks,
                       shield_us=1e6 * st.mean_step_seconds, shield_cpu_us=1e6 * st.mean_step_cpu_seconds,
                       mean_return=ep["mean_return"])
            row.update(_several_tubes(card, model, res, pi, clip, episodes, seed, tubes, distill_overrides))
        else:
            row.update(random_intervention_rate=np.nan, random_unsafe_steps=-1, random_model_outside=-1)
            row.update(imitation=np.nan, intervention_rate=np.nan, unsafe_steps=-1, model_outside=-1,
                       unproven_fallbacks=-1,
                       shield_us=np.nan, shield_cpu_us=np.nan, mean_return=np.nan, reason=res.reason, tubes=0)
        log.info("%s", row)
        rows.append(row)
    return rows


def _several_tubes(card, model, first, pi, clip, episodes: int, seed: int, tubes: int, overrides: dict) -> dict:
    """The several-tubes columns of one row (NaN with ``tubes`` <= 1)."""
    from velm.shield.shield import Shield

    if tubes <= 1:
        return {"tubes": 1, "tubes_intervention_rate": np.nan, "tubes_unsafe_steps": -1,
                "tubes_shield_us": np.nan, "tubes_shield_cpu_us": np.nan, "tubes_random_us": np.nan,
                "tubes_random_cpu_us": np.nan}
    all_tubes = [first, *extra_tubes(card, model, tubes - 1, seed, **overrides)]
    shield = Shield(model, all_tubes, pi, state_clip=clip, horizon=card.horizon)
    ep = shielded_episodes(card, shield, episodes, seed=seed + 1000)
    rnd = Shield(model, all_tubes, adversarial_policy(card, "random", seed=seed), state_clip=clip,
                 horizon=card.horizon)
    ep_r = shielded_episodes(card, rnd, episodes, seed=seed + 2000)
    st = shield.stats
    return {"tubes": len(all_tubes), "tubes_intervention_rate": st.intervention_rate,
            "tubes_unsafe_steps": ep["unsafe_steps"] + ep_r["unsafe_steps"],
            "tubes_shield_us": 1e6 * st.mean_step_seconds, "tubes_shield_cpu_us": 1e6 * st.mean_step_cpu_seconds,
            "tubes_random_us": 1e6 * rnd.stats.mean_step_seconds,
            "tubes_random_cpu_us": 1e6 * rnd.stats.mean_step_cpu_seconds,
            "tubes_unproven": st.unproven_fallbacks + rnd.stats.unproven_fallbacks,
            "tubes_model_outside": st.model_outside + rnd.stats.model_outside}


COLUMNS = [("benchmark", "benchmark", "{}"), ("verified", "verified", "{}"),
           ("distill_s", "distil+verify s", "{:.2f}"),
           ("target_s", "target s (1/20 paper)", "{:.2f}"), ("reach_calls", "reach calls", "{}"),
           ("iterations", "iterations", "{}"), ("imitation", "imitation loss", "{:.3g}"),
           ("intervention_rate", "intervention rate", "{:.3f}"), ("unsafe_steps", "unsafe steps", "{}"),
           ("model_outside", "outside-model events", "{}"),
           ("unproven_fallbacks", "unproven fallbacks (both π_NN)", "{}"),
           ("shield_us", "shield µs/step (wall)", "{:.0f}"),
           ("shield_cpu_us", "shield µs/step (CPU)", "{:.0f}"),
           ("random_intervention_rate", "random π_NN: intervention rate", "{:.3f}"),
           ("random_unsafe_steps", "random π_NN: unsafe steps", "{}"),
           ("random_model_outside", "random π_NN: outside-model events", "{}"),
           ("tubes", "tubes", "{}"), ("tubes_intervention_rate", "all tubes: intervention rate", "{:.3f}"),
           ("tubes_unsafe_steps", "all tubes: unsafe steps (both π_NN)", "{}"),
           ("tubes_shield_us", "all tubes: shield µs/step (wall)", "{:.0f}"),
           ("tubes_shield_cpu_us", "all tubes: shield µs/step (CPU)", "{:.0f}"),
           ("tubes_random_us", "all tubes, random π_NN: shield µs/step (wall)", "{:.0f}"),
           ("tubes_random_cpu_us", "all tubes, random π_NN: shield µs/step (CPU)", "{:.0f}")]


def format_table(rows: list[dict]) -> str:
    """The rows of :func:`bench_shield` as a markdown table (without the several-tubes columns when no row has
    more than one tube)."""
    several = any(int(r.get("tubes") or 0) > 1 for r in rows)
    columns = [c for c in COLUMNS if several or not c[0].startswith("tubes")]
    head = "| " + " | ".join(c[1] for c in columns) + " |"
    sep = "|" + "|".join("---" for _ in columns) + "|"
    lines = [head, sep]
    for r in rows:
        cells = []
        for key, _, fmt in columns:
            v = r.get(key)
            try:
                cells.append(fmt.format(v))
            except (TypeError, ValueError):
                cells.append(str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
