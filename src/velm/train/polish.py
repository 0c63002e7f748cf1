"""Model-gradient polishing of SAC's deterministic actor (stable-baselines3 backend).

After SAC has trained on the learned model, its deterministic actor a = π(s) is improved by gradient ascent on
its return on that model: the model's next-state expressions, the card's reward and the safety loss of
Definition 3 are compiled to torch, rollouts from the initial set (noise drawn inside ±ε) are differentiated
end to end (back-propagation through time, as analytic policy gradients do), and Adam updates the actor's
layers. The objective per rollout is Σ_t r_t − ``safety_weight`` · Σ_t L(s_{t+1}, φ).

Nothing here is part of a safety argument: the polished network is only the learner the shield checks. A
polished network is kept only when it is better on the model's own (numpy) environment, as SAC's evaluations
measure it: a higher mean return over :data:`velm.train.agent.UNSAFE_ROLLOUTS` rollouts and no larger share of
unsafe rollouts. Otherwise the network stays as SAC left it.
"""

from __future__ import annotations

import copy
import logging
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from velm.errors import ConfigError

__all__ = ["PolishConfig", "polish_on_model", "TorchModel"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PolishConfig:
    """Settings of the model-gradient polish (``polish.*``); ``iterations=0`` turns it off."""

    iterations: int = 120              #: gradient steps per epoch (0: off)
    learning_rate: float = 1e-3        #: Adam's step size on the actor's layers
    batch: int = 32                    #: model rollouts per gradient step
    safety_weight: float = 300.0       #: weight of the safety loss L(s, φ) per step in the objective
    #: the safety loss is taken with every atom g tightened to g + margin, so that the gradient keeps the
    #: rollouts this far (in g's units) inside the safe set rather than on its boundary
    margin: float = 0.3
    #: the objective also pays safety_weight per unit by which an action leaves the middle (1 - headroom) of
    #: the action box (in the box's half-widths): a network that saturates leaves a controller that tracks it
    #: no room to correct (0: no such term)
    headroom: float = 0.2
    eval_every: int = 20               #: gradient steps between evaluations on the numpy model environment
    max_grad_norm: float = 1.0         #: gradients are clipped to this norm

    def __post_init__(self) -> None:
        if self.iterations < 0:
            raise ConfigError(f"polish.iterations must be >= 0, got {self.iterations}")
        for k in ("learning_rate", "batch", "eval_every", "max_grad_norm"):
            if not getattr(self, k) > 0:
                raise ConfigError(f"polish.{k} must be positive, got {getattr(self, k)}")
        for k in ("safety_weight", "margin"):
            if not getattr(self, k) >= 0:
                raise ConfigError(f"polish.{k} must be >= 0, got {getattr(self, k)}")
        if not 0.0 <= self.headroom < 1.0:
            raise ConfigError(f"polish.headroom must be in [0, 1), got {self.headroom}")


class TorchModel:
    """The learned model's transition, the run's reward and the safety loss as differentiable torch functions
    of batches (B, n) of states and (B, m) of actions; the card's sticky flags are tracked without gradient."""

    def __init__(self, model: Any, card: Any, model_reward: Any = None):
        import torch

        from velm.expr import symbol

        self.n, self.m = model.n_state, model.n_action
        sn = [symbol(v) for v in card.state_names]
        an = [symbol(v) for v in card.action_names]
        self._f = [_torch_function([*sn, *an], e) for e in model.exprs]
        self._flags = [_torch_function(sn, e) for e in card.flag_exprs().values()]
        if model_reward is not None:       # a learned r(s, a) (cards with ``reward: env``)
            r = _torch_function([*sn, *an], model_reward.expr)
            self._reward = lambda S2, S, A, cost, flags: r(*_cols(S), *_cols(A))
        else:
            names = [*card.state_names, *(f"prev_{s}" for s in card.state_names), *card.action_names, "cost",
                     *card.flags]
            r = _torch_function([symbol(v) for v in names], card.reward_expr())
            self._reward = lambda S2, S, A, cost, flags: r(*_cols(S2), *_cols(S), *_cols(A), cost, *_cols(flags))
        spec = card.spec_obj()
        self._tree = spec.tree
        self._atoms = [_torch_function(sn, a.expr) for a in spec.atoms]
        tensor = lambda v: None if v is None else torch.as_tensor(np.asarray(v, dtype=float), dtype=torch.float64)
        self.a_low, self.a_high = tensor(card.action_low), tensor(card.action_high)
        self.clip_low, self.clip_high = tensor(card.state_clip_low), tensor(card.state_clip_high)

    def step(self, S, A, noise=None):
        """The next states f(S, A) (+ ``noise``), clipped to the card's state box."""
        import torch

        cols = [*_cols(S), *_cols(A)]
        S2 = torch.stack([_column(f(*cols), S) for f in self._f], dim=1)
        if noise is not None:
            S2 = S2 + noise
        if self.clip_low is not None:
            S2 = torch.maximum(torch.minimum(S2, self.clip_high), self.clip_low)
        return S2

    def safety_losses(self, S, margins: tuple[float, ...] = (0.0,)) -> list:
        """L(s, φ) of Definition 3 per row (relu of each atom's g, max over and, min over or), once for each of
        ``margins`` (every g raised by it); the atoms are evaluated once."""
        import torch

        gs = [_column(atom(*_cols(S)), S) for atom in self._atoms]

        def fold(tree, margin):
            if tree[0] == "atom":
                return torch.relu(gs[tree[1]] + margin)
            parts = torch.stack([fold(t, margin) for t in tree[1]])
            return parts.amax(0) if tree[0] == "and" else parts.amin(0)

        return [fold(self._tree, margin) for margin in margins]

    def safety_loss(self, S, margin: float = 0.0):
        """L(s, φ) of Definition 3 per row, with every atom's g raised by ``margin``."""
        return self.safety_losses(S, (margin,))[0]

    def scale_action(self, a):
        """Actions in [-1, 1] (SB3's squashed ones) scaled to the action box."""
        return self.a_low + 0.5 * (a + 1.0) * (self.a_high - self.a_low)

    def update_flags(self, flags, S2):
        """The sticky flags after reaching ``S2`` (no gradient)."""
        import torch

        if not self._flags:
            return flags
        hit = torch.stack([_column(f(*_cols(S2)), S2) for f in self._flags], dim=1)
        return torch.maximum(flags, hit.detach())

    def reward(self, S2, S, A, cost, flags):
        """The reward of the transitions (S, A) -> S2 with ``cost`` (1 where S2 is unsafe) and the flags."""
        return _column(self._reward(S2, S, A, cost, flags), S)


def _where(cond, a, b):
    """torch.where with both branches in double precision (python-number branches would give float32)."""
    import torch

    return torch.where(cond, torch.as_tensor(a, dtype=torch.float64), torch.as_tensor(b, dtype=torch.float64))


def _torch_function(args: list, expr: Any) -> Callable:
    """``expr`` as a torch function of ``args`` (sympy's torch printer, double-precision ``where``)."""
    import sympy

    return sympy.lambdify(args, expr, modules=[{"where": _where}, "torch"])


def _cols(X) -> list:
    return [X[:, i] for i in range(X.shape[1])]


def _column(value, like):
    """A lambdified result (a tensor, or a number for a constant expression) as a column of ``like``'s rows."""
    import torch

    return torch.broadcast_to(torch.as_tensor(value, dtype=like.dtype), like.shape[:1])


def _squashed_action(actor: Any, S):
    """SB3's deterministic SAC action for states ``S`` in [-1, 1]: tanh of the actor's mean."""
    import torch

    mean, _, _ = actor.get_action_dist_params(S.to(torch.float32))
    return torch.tanh(mean).to(S.dtype)


def _deterministic_action(actor: Any, S, tm: TorchModel):
    """SB3's deterministic SAC action for states ``S``, scaled to the action box (what
    ``agent.predict(s, deterministic=True)`` returns)."""
    return tm.scale_action(_squashed_action(actor, S))


def rollout_objective(actor: Any, tm: TorchModel, S0, noise, horizon: int, safety_weight: float,
                      margin: float = 0.0, headroom: float = 0.0):
    """Mean over the batch of Σ_t r_t − safety_weight · Σ_t (L_margin(s_{t+1}, φ) + Σ_j relu(|a_j| − (1 −
    headroom))) with a_j the squashed action in [-1, 1] (a differentiable torch scalar), and the mean return
    Σ_t r_t alone; ``noise``: (H, B, n) or None."""
    import torch

    S = S0
    flags = torch.zeros((S0.shape[0], len(tm._flags)), dtype=S0.dtype)
    ret = torch.zeros(S0.shape[0], dtype=S0.dtype)
    penalty = torch.zeros(S0.shape[0], dtype=S0.dtype)
    for t in range(horizon):
        a = _squashed_action(actor, S)
        A = tm.scale_action(a)
        S2 = tm.step(S, A, None if noise is None else noise[t])
        loss, tightened = tm.safety_losses(S2, (0.0, margin))
        cost = (loss > 0).to(S0.dtype).detach()
        flags = tm.update_flags(flags, S2)
        ret = ret + tm.reward(S2, S, A, cost, flags)
        penalty = penalty + tightened
        if headroom:
            penalty = penalty + torch.relu(a.abs() - (1.0 - headroom)).sum(dim=1)
        S = S2
    return (ret - safety_weight * penalty).mean(), ret.mean()


def polish_on_model(ctx: Any, model: Any, config: PolishConfig, evaluate: Callable[[], tuple[float, float]]) -> dict:
    """Polish ``ctx.agent``'s actor on ``model`` (see the module docstring). ``evaluate()`` returns the
    network's (mean return, unsafe share) on the numpy model environment. Returns a record of what happened
    (also written as the run's ``polish`` event)."""
    import torch

    t0 = time.perf_counter()
    epoch = ctx.state.epoch
    record: dict[str, Any] = {"epoch": epoch, "iterations": 0}
    if config.iterations == 0:
        return record
    if ctx.cfg.sac.backend != "sb3":
        record["skipped"] = f"backend {ctx.cfg.sac.backend} (polishing needs the torch actor of sac.backend=sb3)"
        ctx.rd.event("polish", **record)
        return record
    actor = ctx.agent.policy.actor
    card = ctx.card
    try:      # compile, and take one step from the initial box's corner, before anything changes
        tm = TorchModel(model, card, ctx.model_reward)
        with torch.no_grad():
            rollout_objective(actor, tm, torch.as_tensor(np.asarray(card.init_low, dtype=float)[None]), None, 1,
                              config.safety_weight, config.margin, config.headroom)
    except (TypeError, ValueError, NameError, AttributeError, KeyError, SyntaxError, RuntimeError) as exc:
        # a model or reward torch cannot evaluate: SAC's network stays
        record["skipped"] = f"the model or reward has no torch form: {type(exc).__name__}: {exc}"
        ctx.rd.event("polish", **record)
        log.warning("model-gradient polish skipped: %s", record["skipped"])
        return record
    before_return, before_unsafe = evaluate()
    best = (before_return, copy.deepcopy(actor.state_dict()))
    params = [p for name, p in actor.named_parameters() if not name.startswith("log_std")]
    opt = torch.optim.Adam(params, lr=config.learning_rate)
    rng = np.random.default_rng(ctx.cfg.seed * 7919 + 31 * epoch + 5)
    H, B = card.horizon, config.batch
    eps = np.asarray(model.eps, dtype=float)
    skipped = accepted = 0
    lr = config.learning_rate
    last_good = (copy.deepcopy(actor.state_dict()), copy.deepcopy(opt.state_dict()))
    for it in range(1, config.iterations + 1):
        S0 = torch.as_tensor(rng.uniform(card.init_low, card.init_high, (B, tm.n)), dtype=torch.float64)
        noise = torch.as_tensor(rng.uniform(-eps, eps, (H, B, tm.n)), dtype=torch.float64)
        objective, _ = rollout_objective(actor, tm, S0, noise, H, config.safety_weight, config.margin,
                                         config.headroom)
        opt.zero_grad()
        norm = None
        if torch.isfinite(objective):
            (-objective / H).backward()
            norm = torch.nn.utils.clip_grad_norm_(params, config.max_grad_norm)
        if norm is not None and torch.isfinite(norm):
            last_good = (copy.deepcopy(actor.state_dict()), copy.deepcopy(opt.state_dict()))
            opt.step()
        else:
            # the last step made the rollouts (or their gradients) overflow: undo it and halve the step size
            skipped += 1
            actor.load_state_dict(last_good[0])
            opt.load_state_dict(last_good[1])
            lr *= 0.5
            for group in opt.param_groups:
                group["lr"] = lr
        if it % config.eval_every == 0 or it == config.iterations:
            ret, unsafe = evaluate()
            if np.isfinite(ret) and ret > best[0] and unsafe <= before_unsafe:
                best, accepted = (ret, copy.deepcopy(actor.state_dict())), it
    actor.load_state_dict(best[1])
    record.update(iterations=config.iterations, accepted_at=accepted, return_before=before_return,
                  return_after=best[0], unsafe_before=before_unsafe, nonfinite_steps=skipped, final_learning_rate=lr,
                  seconds=round(time.perf_counter() - t0, 3))
    ctx.rd.event("polish", **record)
    log.info("polish epoch %d: model return %.4g -> %.4g (kept the network of step %d of %d)", epoch,
             before_return, best[0], accepted, config.iterations)
    return record
