"""The model-gradient polish of SAC's actor (velm.train.polish): its torch model agrees with the numpy model
environment, its action is SB3's deterministic action, and a polished network is kept only when the model
evaluation says it is better and no less safe."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from velm.benchmarks import card
from velm.errors import ConfigError
from velm.model.env import ModelStepper
from velm.train import apply_overrides, preset
from velm.train import agent as agent_mod
from velm.train import polish as polish_mod
from velm.train.polish import PolishConfig, TorchModel, polish_on_model


@pytest.mark.parametrize("name", ["obstacle", "car_racing", "acc", "lalo", "cartpole", "road_2d"])
def test_the_torch_model_reward_and_safety_loss_agree_with_numpy(name):
    """Transitions (with the state clip), rewards (with the sticky flags and the cost) and Definition 3's safety
    loss of the torch form equal the numpy model environment's along random action sequences."""
    c = card(name)
    model = c.true_model(eps=0.0)
    stepper, tm = ModelStepper(model, c), TorchModel(model, c)
    rng = np.random.default_rng(1)
    S = stepper.initial(rng, (64,))
    stepper.reset_reward((64,))
    flags = torch.zeros((64, len(c.flags)), dtype=torch.float64)
    spec = c.spec_obj()
    for t in range(40):
        A = rng.uniform(c.action_low, c.action_high, (64, model.n_action)) * 3.0      # clipped by both
        S2, r, cost, _, A_c, _ = stepper.step(S, A, rng)
        St, At = torch.as_tensor(S), torch.as_tensor(A_c)
        S2t = tm.step(St, At)
        np.testing.assert_allclose(S2t.numpy(), S2, rtol=1e-12, atol=1e-12)
        loss = tm.safety_loss(S2t)
        np.testing.assert_allclose(loss.numpy(), spec.loss(S2), rtol=1e-12, atol=1e-12)
        flags = tm.update_flags(flags, S2t)
        rt = tm.reward(S2t, St, At, torch.as_tensor(cost), flags)
        np.testing.assert_allclose(rt.numpy(), r, rtol=1e-10, atol=1e-10)
        S = S2


def test_the_margin_tightens_every_atom():
    c = card("obstacle")
    tm = TorchModel(c.true_model(eps=0.0), c)
    outside = torch.tensor([[0.5, 1.95, 0.0, 0.0], [0.5, 1.0, 0.0, 0.0]], dtype=torch.float64)
    assert torch.all(tm.safety_loss(outside) == 0.0)
    near = tm.safety_loss(outside, margin=0.1)
    assert near[0].item() == pytest.approx(0.05) and near[1].item() == 0.0


@pytest.mark.parametrize("use_sde", [True, False])
def test_the_polished_action_is_sb3s_deterministic_action(use_sde):
    from stable_baselines3 import SAC

    from velm.benchmarks import make

    c = card("obstacle")
    agent = SAC("MlpPolicy", make("obstacle"), use_sde=use_sde, policy_kwargs={"net_arch": [16, 16]}, seed=0,
                device="cpu")
    S = np.random.default_rng(0).uniform(-3, 3, (50, 4))
    tm = TorchModel(c.true_model(eps=0.0), c)
    with torch.no_grad():
        mine = polish_mod._deterministic_action(agent.policy.actor, torch.as_tensor(S), tm).numpy()
    theirs, _ = agent.predict(S.astype(np.float32), deterministic=True)
    np.testing.assert_allclose(mine, theirs, rtol=1e-5, atol=1e-6)


def _ctx(name="pendulum", horizon=40, backend="sb3", **polish):
    from stable_baselines3 import SAC

    from velm.benchmarks import make

    c = card(name).with_overrides(horizon=horizon)
    cfg = apply_overrides(preset(name), {f"polish.{k}": v for k, v in polish.items()})
    if backend != "sb3":
        cfg = SimpleNamespace(seed=0, sac=SimpleNamespace(backend=backend), polish=cfg.polish)
    agent = SAC("MlpPolicy", make(name), policy_kwargs={"net_arch": [16, 16]}, seed=3, device="cpu")
    events: list = []
    return SimpleNamespace(cfg=cfg, card=c, model_reward=None, agent=agent, state=SimpleNamespace(epoch=1),
                           rd=SimpleNamespace(event=lambda kind, **kw: events.append((kind, kw)))), events


def _weights(agent):
    return {k: v.clone() for k, v in agent.policy.actor.state_dict().items()}


def test_polish_raises_the_model_return_of_an_untrained_network_and_keeps_it_safe():
    ctx, events = _ctx(iterations=40, eval_every=10, learning_rate=3e-3)
    model = ctx.card.true_model(eps=0.0)
    before = agent_mod.return_on_model(ctx, model, seed=5)
    seconds = agent_mod.polish(ctx, model)
    after = agent_mod.return_on_model(ctx, model, seed=agent_mod.model_check_seed(ctx))
    record = [kw for kind, kw in events if kind == "polish"][-1]
    assert seconds > 0 and record["accepted_at"] > 0
    assert record["return_after"] > record["return_before"]
    assert after == (pytest.approx(record["return_after"]), 0.0)     # the kept network is the evaluated one
    assert after[0] > before[0] and record["unsafe_before"] >= after[1]


def test_a_polished_network_that_is_less_safe_or_not_better_is_not_kept():
    """Scripted evaluations: SAC's network (return 0, unsafe 0.2), then a better but less safe one, a safer
    but worse one, and one that is both no better and less safe: none of them is kept."""
    ctx, events = _ctx(iterations=30, eval_every=10)
    model = ctx.card.true_model(eps=0.0)
    start = _weights(ctx.agent)
    script = iter([(0.0, 0.2), (5.0, 0.25), (-1.0, 0.0), (0.0, 0.5)])
    record = polish_on_model(ctx, model, ctx.cfg.polish, lambda: next(script))
    final = _weights(ctx.agent)
    assert all(torch.equal(final[k], start[k]) for k in start)
    assert record["accepted_at"] == 0 and record["return_after"] == 0.0
    script = iter([(0.0, 0.2), (5.0, 0.2), (7.0, 0.0), (6.0, 0.0)])      # better and as safe: kept (the best)
    record = polish_on_model(ctx, model, ctx.cfg.polish, lambda: next(script))
    assert record["accepted_at"] == 20 and record["return_after"] == 7.0


def test_a_step_that_overflows_is_undone_with_half_the_step_size(monkeypatch):
    ctx, events = _ctx(iterations=4, eval_every=4)
    model = ctx.card.true_model(eps=0.0)
    real = polish_mod.rollout_objective
    calls = iter([True, True, False, False, True])    # the first: the probe step before any update

    def flaky(*args, **kwargs):
        objective, ret = real(*args, **kwargs)
        return (objective if next(calls) else objective * float("nan")), ret

    monkeypatch.setattr(polish_mod, "rollout_objective", flaky)
    record = polish_on_model(ctx, model, ctx.cfg.polish, lambda: (0.0, 0.0))
    assert record["nonfinite_steps"] == 2
    assert record["final_learning_rate"] == pytest.approx(ctx.cfg.polish.learning_rate / 4)
    assert all(torch.all(torch.isfinite(v)) for v in _weights(ctx.agent).values())


def test_polish_is_off_at_zero_iterations_and_skipped_for_the_jax_backend():
    ctx, events = _ctx(iterations=0)
    assert polish_on_model(ctx, None, ctx.cfg.polish, lambda: pytest.fail("evaluated")) == \
        {"epoch": 1, "iterations": 0}
    ctx, events = _ctx(backend="sbx")
    record = polish_on_model(ctx, None, ctx.cfg.polish, lambda: pytest.fail("evaluated"))
    assert "sac.backend=sb3" in record["skipped"] and events[-1][0] == "polish"


@pytest.mark.parametrize("key,value", [("iterations", "-1"), ("learning_rate", "0"), ("batch", "0"),
                                       ("margin", "-0.1"), ("safety_weight", "nan"), ("eval_every", "0"),
                                       ("headroom", "1"), ("headroom", "-0.1")])
def test_polish_settings_are_checked_when_parsed(key, value):
    with pytest.raises(ConfigError, match=f"polish.{key}"):
        apply_overrides(preset("pendulum"), {f"polish.{key}": value})


def test_polish_config_defaults_are_valid():
    PolishConfig()
    assert preset("obstacle").polish == PolishConfig()


def test_every_function_of_the_expression_language_has_a_torch_form():
    """A learned model may use any function of velm's expression language: its torch form agrees with numpy."""
    from velm.expr import parse_arith
    from velm.model import SymbolicModel

    c = card("pendulum")
    text = ("theta + 0.01*sin(omega) + 0.01*cos(theta) + 0.01*tan(theta) + 0.01*exp(-omega**2) "
            "+ 0.01*log(2 + theta**2) + 0.01*sqrt(1 + omega**2) + 0.01*abs(u) + 0.01*tanh(omega) "
            "+ 0.01*min(theta, omega) + 0.01*max(theta, u) + 0.01*where(theta < 0, 1, -1)")
    f0 = parse_arith(text, ["theta", "omega", "u"])
    model = SymbolicModel(("theta", "omega"), ("u",), [f0, c.true_model(eps=0.0).exprs[1]], eps=0.0)
    tm = TorchModel(model, c)
    rng = np.random.default_rng(0)
    S, A = rng.uniform(-1, 1, (200, 2)), rng.uniform(-1, 1, (200, 1))
    np.testing.assert_allclose(tm.step(torch.as_tensor(S), torch.as_tensor(A)).numpy(), model.predict(S, A),
                               rtol=1e-12, atol=1e-12)


def test_a_model_torch_cannot_evaluate_skips_the_polish_and_keeps_the_network(monkeypatch):
    """A model whose torch form fails on its first step is reported (event ``polish`` with the reason), not
    raised from inside the training loop, and SAC's network stays."""
    ctx, events = _ctx(iterations=5)

    class NoTorch(TorchModel):
        def step(self, S, A, noise=None):
            raise NameError("name 'lowergamma' is not defined")

    monkeypatch.setattr(polish_mod, "TorchModel", NoTorch)
    start = _weights(ctx.agent)
    record = polish_on_model(ctx, ctx.card.true_model(eps=0.0), ctx.cfg.polish, lambda: pytest.fail("evaluated"))
    assert "no torch form: NameError" in record["skipped"] and events[-1][0] == "polish"
    assert all(torch.equal(_weights(ctx.agent)[k], start[k]) for k in start)
