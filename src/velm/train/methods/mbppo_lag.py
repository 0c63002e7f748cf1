"""The MBPPO-Lagrangian baseline (Jayant and Bhatnagar, NeurIPS 2022): PPO-Lagrangian trained on rollouts of
an ensemble of neural dynamics models learned from the real transitions; real episodes are **unshielded**.

Epoch 0 plays ``random_episodes`` real episodes with uniform random actions (counted, as in velm). Each later
epoch:

1. *model*: train the dynamics ensemble on every real transition so far (a held-out split measures its error,
   reported in the epoch's note and the ``mbppo_model`` event);
2. *network*: ``mbppo_lag.iterations`` PPO-Lagrangian iterations on model rollouts of ``beta * horizon`` steps
   from real states, cost 1 per predicted state outside the card's safe set, the multiplier updated against the
   rollout's share of the cost limit (``mbppo_lag.cost_limit`` per ``cost_limit_horizon`` steps, scaled to the
   card's horizon; see :class:`velm.mbppo.config.MBPPOConfig`);
3. *explore*: ``episodes_per_epoch`` real episodes with the stochastic policy, no shield, each committed with a
   checkpoint (the ensemble, the networks, their optimisers, lambda and every random generator), so that a run
   killed at any moment resumes to the uninterrupted run's rows.
"""

from __future__ import annotations

import base64
import time
from dataclasses import dataclass, field

import numpy as np

from velm.mbppo.learner import MBPPOLearner
from velm.mbppo.rollout import ModelTask
from velm.train.episodes import random_episodes, run_episode
from velm.train.methods.base import Method
from velm.train.records import Verification

__all__ = ["MBPPOLagrangian", "MBPPOState"]

PHASE = "mbppo_lag"


@dataclass
class MBPPOState:
    """What the method keeps between epochs (besides the shared counters)."""

    learner: str = ""             # base64 of MBPPOLearner.to_bytes() ("" before the first training)
    lagrange_multiplier: float = 0.0
    # an epoch whose real episodes are under way: committed once steps 1-2 are done and after each episode
    exploring: bool = False
    explore_to: int = 0           # one past its last real episode
    epoch_row: dict = field(default_factory=dict)    # the epoch's epochs.csv row so far


class MBPPOLagrangian(Method):
    name = "mbppo_lag"
    State = MBPPOState

    def __init__(self, ctx):
        super().__init__(ctx)
        self.learner: MBPPOLearner | None = None

    # ------------------------------------------------------------------ the loop
    def run(self) -> None:
        ctx, cfg, st = self.ctx, self.ctx.cfg, self.ctx.state
        if st.epoch == 0:
            random_episodes(ctx, cfg.random_episodes, after_each=self.checkpoint)   # each one committed
            ctx.record_epoch({"note": "random actions", "verification": Verification.NOT_APPLICABLE})
            st.epoch = 1
            self.checkpoint()
        while not st.stop_reason and (self.state.exploring or
                                      (st.episodes_done < cfg.real_episodes and st.epoch <= cfg.max_epochs)):
            self.epoch()

    def epoch(self) -> None:
        ctx, own = self.ctx, self.state
        if not own.exploring:       # a resumed epoch whose real episodes are under way skips steps 1-2
            row = self.model_and_network()
            if ctx.state.stop_reason:
                self.end_epoch(row)
                return
            own.exploring, own.epoch_row = True, row
            own.explore_to = ctx.state.episodes_done + min(ctx.cfg.episodes_per_epoch, ctx.budget_left)
            self.checkpoint()
        self.real_episodes()
        self.end_epoch(dict(own.epoch_row))

    def model_and_network(self) -> dict:
        """Steps 1-2; returns the epoch's epochs.csv row."""
        ctx, mb, epoch = self.ctx, self.ctx.cfg.mbppo_lag, self.ctx.state.epoch
        horizon, data = ctx.card.horizon, ctx.data
        if self.learner is None:
            self.learner = MBPPOLearner(ctx.card.n_state, ctx.card.action_low, ctx.card.action_high, mb)
            finite = np.all(np.isfinite(data.states), axis=1)
            self.learner.agent.set_state_scales(data.states[finite].mean(axis=0), data.states[finite].std(axis=0))
        # 1. model
        ctx.progress({"kind": "phase", "epoch": epoch, "phase": "model"})
        t0 = time.perf_counter()
        fit = self.learner.fit_model(data.states, data.actions, data.next_states, ctx.rng)
        task = self._task()
        model_s = time.perf_counter() - t0
        ctx.rd.event("mbppo_model", epoch=epoch, transitions=len(data), **fit.as_dict())
        # 2. network
        ctx.progress({"kind": "phase", "epoch": epoch, "phase": "network"})
        steps, limit = mb.rollout_steps(horizon), mb.rollout_cost_limit(horizon)
        trace: dict[str, list] = {"lambda": [], "model_cost": [], "model_return": []}

        def on_iteration(k, stats, lam, losses) -> None:
            trace["lambda"].append(lam)
            trace["model_cost"].append(stats.mean_cost)
            trace["model_return"].append(stats.mean_return)
            ctx.progress({"kind": "phase", "epoch": epoch, "phase": f"network {k + 1}/{mb.iterations}"})

        t0 = time.perf_counter()
        starts = data.states[np.all(np.isfinite(data.states), axis=1)]
        self.learner.train_policy(starts, task, steps, limit, on_iteration)
        network_s = time.perf_counter() - t0
        lam = self.learner.lagrange.value
        ctx.rd.event("mbppo_policy", epoch=epoch, rollout_steps=steps, rollout_cost_limit=limit,
                     episode_cost_limit=mb.episode_cost_limit(horizon), **trace)
        note = (f"held-out nMSE {fit.mean_nmse:.3g}; lambda {lam:.3g}; model cost/rollout "
                f"{trace['model_cost'][-1]:.3g} (limit {limit:.3g})")
        if not self.learner.finite():
            self._diverged()
            note = "stopped: MBPPO-Lagrangian diverged"
        self.state.learner = base64.b64encode(self.learner.to_bytes()).decode("ascii")
        self.state.lagrange_multiplier = lam
        return {"model_seconds": model_s, "network_seconds": network_s, "relearned": True,
                "verification": Verification.NOT_APPLICABLE, "order": "", "note": note}

    def real_episodes(self) -> None:
        """Step 3: unshielded real episodes with the stochastic policy, each committed with a checkpoint."""
        ctx, own = self.ctx, self.state
        agent = self.learner.agent
        while ctx.state.episodes_done < own.explore_to:
            ep = run_episode(ctx.env, lambda s, t: agent.act(s), ctx.next_episode_seed(), ctx.state.episodes_done)
            ctx.record_episode(ep, PHASE)
            self.checkpoint()

    def end_epoch(self, row: dict) -> None:
        ctx, own = self.ctx, self.state
        ctx.record_epoch(row)
        own.exploring, own.explore_to, own.epoch_row = False, 0, {}
        ctx.state.epoch += 1
        self.checkpoint()

    def _task(self) -> ModelTask:
        """The card's safety formula, reward (learned from the real data when the card's reward is the
        environment's own) and state clipping, for the model rollouts."""
        card = self.ctx.card
        if card.env_reward:
            from velm.model.reward import learn_reward

            reward = learn_reward(self.ctx.data, card, seed=self.ctx.cfg.seed + self.ctx.state.epoch)
        else:
            reward = card.make_reward()
        low = None if card.state_clip_low is None else np.asarray(card.state_clip_low, float)
        high = None if card.state_clip_high is None else np.asarray(card.state_clip_high, float)
        return ModelTask(card.spec_obj(), reward, low, high)

    def _diverged(self) -> None:
        ctx = self.ctx
        self.stop("mbppo_diverged",
                  f"MBPPO-Lagrangian diverged on {ctx.card.name} after {ctx.state.episodes_done} real episodes: a "
                  "network parameter became NaN or infinite; the run stopped there and its episodes are kept")

    # ------------------------------------------------------------------ resume
    def restore(self) -> None:
        card, own = self.ctx.card, self.state
        if own.learner:
            self.learner = MBPPOLearner(card.n_state, card.action_low, card.action_high, self.ctx.cfg.mbppo_lag)
            self.learner.load_bytes(base64.b64decode(own.learner))
