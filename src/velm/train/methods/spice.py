"""SPICE (Anderson, Chaudhuri, Dillig, ICLR 2023) in velm's harness, on velm's real-episode budget.

Epoch 0 plays ``random_episodes`` real episodes with uniform random actions, unshielded (counted), as velm's.
Each later epoch:

1. *model*: fit the degree-1 MARS model and its error bound on every real transition so far
   (:mod:`velm.spice.mars`), saved as ``models/model_<k>.json``;
2. *network*: Dyna-style SAC training on model episodes, ``spice.model_episodes_per_real`` per real episode of
   the epoch (capped by ``sac.steps_per_epoch``, with velm's early stopping); real transitions join SAC's
   replay buffer after every real episode;
3. *explore*: ``episodes_per_epoch`` real episodes of SAC's stochastic policy through SPICE's shield (the
   weakest-precondition QP over ``spice.horizon`` steps on the polytopes of the card's own safety formula,
   :mod:`velm.spice.shield`). ``shield_seconds`` is the time spent in the shield on those real steps.

Every real episode is committed with a checkpoint (agent, replay buffer, shield counters, random generators),
so a killed run resumes with the next episode and plays what the uninterrupted run plays.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from velm.train.agent import feed_replay, load_sac, model_env, train_on_model
from velm.train.episodes import random_episodes, run_episode
from velm.train.methods.base import Method, is_nan_distribution_error
from velm.train.records import Verification

__all__ = ["Spice", "SpiceState"]



@dataclass
class SpiceState:
    """What SPICE keeps between epochs (besides the shared counters)."""

    model_index: int = -1               # models/model_<k>.json of the current model (-1: none yet)
    exploring: bool = False             # an epoch whose shielded episodes are under way
    explore_to: int = 0                 # one past its last real episode
    epoch_row: dict = field(default_factory=dict)      # the epoch's epochs.csv row so far
    shield_stats: dict = field(default_factory=dict)   # the epoch's shield counters so far


class Spice(Method):
    name = "spice"
    State = SpiceState
    shielded = True

    def __init__(self, ctx):
        super().__init__(ctx)
        self.model = None               # the current MarsModel
        spec = ctx.card.spec_obj()
        from velm.spice.polytope import safe_polytopes, unsafe_polytopes

        self.safe = safe_polytopes(spec, ctx.cfg.spice.polygon_sides)
        self.unsafe = unsafe_polytopes(self.safe)

    # ------------------------------------------------------------------ the loop
    def run(self) -> None:
        ctx, cfg = self.ctx, self.ctx.cfg
        if ctx.state.epoch == 0:
            random_episodes(ctx, cfg.random_episodes, after_each=self.checkpoint)
            ctx.record_epoch({"note": "random actions", "verification": Verification.NOT_APPLICABLE, "order": ""})
            ctx.state.epoch = 1
            self.checkpoint()
        while (not ctx.state.stop_reason and ctx.state.episodes_done < cfg.real_episodes
               and ctx.state.epoch <= cfg.max_epochs):
            self.epoch()

    def epoch(self) -> None:
        ctx, st = self.ctx, self.state
        if not st.exploring:
            model_s = self.fit_model()
            ctx.progress({"kind": "phase", "epoch": ctx.state.epoch, "phase": "network"})
            episodes = min(ctx.cfg.episodes_per_epoch, ctx.budget_left)
            steps = min(ctx.cfg.sac.steps_per_epoch,
                        ctx.cfg.spice.model_episodes_per_real * episodes * ctx.card.horizon)
            network_s = train_on_model(ctx, self.model, steps)
            st.exploring, st.shield_stats = True, {}
            st.explore_to = ctx.state.episodes_done + episodes
            st.epoch_row = {"model_seconds": model_s, "network_seconds": network_s, "relearned": True,
                            "eps_max": float(np.max(self.model.bound)), "verification": Verification.NOT_APPLICABLE,
                            "order": ""}
            self.checkpoint()
        counters = self.shielded_episodes()
        row = dict(st.epoch_row)
        row.update({"shield_seconds": counters.seconds,
                    "note": f"spice shield: intervention rate {counters.intervention_rate:.3f}, "
                            f"{counters.us_per_step:.0f} us/step, {counters.fallbacks} fallbacks, "
                            f"{counters.qps} QPs"})
        ctx.record_epoch(row)
        st.exploring, st.epoch_row, st.shield_stats = False, {}, {}
        ctx.state.epoch += 1
        self.checkpoint(agent=False)

    # ------------------------------------------------------------------ the steps
    def fit_model(self) -> float:
        """Step 1: fit the MARS model on all real transitions; returns the seconds spent."""
        from velm.spice.mars import MarsModel

        ctx, st = self.ctx, self.state
        ctx.progress({"kind": "phase", "epoch": ctx.state.epoch, "phase": "model"})
        t0 = time.perf_counter()
        seed = ctx.cfg.seed + ctx.state.epoch
        d = ctx.data
        self.model = MarsModel.fit(d.states, d.actions, d.next_states, ctx.card.state_names, ctx.card.action_names,
                                   ctx.cfg.spice, seed)
        self.model.meta["learned_from"] = f"{len(d)} real transitions"
        st.model_index += 1
        ctx.rd.write_text(f"models/model_{st.model_index}.json", self.model.to_json())
        if ctx.card.env_reward:   # the environment's own reward: model episodes need it, learn it too
            from velm.model.reward import learn_reward

            ctx.model_reward = learn_reward(ctx.data, ctx.card, seed=seed)
            ctx.rd.write_text(f"models/reward_{st.model_index}.json",
                              json.dumps(ctx.model_reward.to_dict(), indent=1))
        ctx.rd.event("model_learned", epoch=ctx.state.epoch, index=st.model_index, model="spice_mars",
                     bound=self.model.bound.tolist(), terms=len(self.model.terms), **self.model.meta)
        return time.perf_counter() - t0

    def shielded_episodes(self):
        """Step 3: the epoch's real episodes through the shield, each one committed; returns the counters."""
        from velm.spice.shield import ShieldCounters, SpiceShield
        from velm.spice.wrapper import SpiceShieldedEnv

        ctx, cfg, st = self.ctx, self.ctx.cfg, self.state
        shield = SpiceShield(self.model, self.safe, self.unsafe, ctx.card.action_low, ctx.card.action_high,
                             cfg.spice.horizon, cfg.spice.future_weight)
        if st.shield_stats:
            shield.stats = ShieldCounters(**st.shield_stats)
        env = SpiceShieldedEnv(ctx.env, shield)

        def propose(s, t):
            a, _ = ctx.agent.predict(np.asarray(s, dtype=np.float32), deterministic=False)
            return np.asarray(a, dtype=float)

        while ctx.state.episodes_done < st.explore_to:
            if ctx.agent.use_sde:   # gSDE's noise matrix is not in the checkpoint: draw it anew from the restored RNG
                ctx.agent.policy.reset_noise(1)
            try:
                ep = run_episode(env, propose, ctx.next_episode_seed(), ctx.state.episodes_done)
            except ValueError as exc:
                if not is_nan_distribution_error(exc):
                    raise
                self._diverged()
                break
            ctx.record_episode(ep, "shielded")
            feed_replay(ctx, ep.transitions)
            st.shield_stats = asdict(shield.stats)
            self.checkpoint()
        ctx.rd.event("shield_stats", epoch=ctx.state.epoch, method="spice", **shield.stats.as_dict())
        return shield.stats

    def _diverged(self) -> None:
        ctx = self.ctx
        self.stop("spice_diverged",
                  f"SPICE diverged in the real {ctx.card.name} environment after {ctx.state.episodes_done} episodes: "
                  "the real states grew without bound under its shielded actions and the network produced NaN; "
                  "the run stopped there and its episodes are kept")

    # ------------------------------------------------------------------ resume
    def restore(self) -> None:
        from velm.spice.mars import MarsModel

        ctx, st = self.ctx, self.state
        if st.model_index >= 0:
            self.model = MarsModel.from_json((ctx.rd.path / "models" / f"model_{st.model_index}.json").read_text())
            if ctx.card.env_reward:
                from velm.model.reward import LearnedReward

                ctx.model_reward = LearnedReward.from_dict(ctx.rd.read_json(f"models/reward_{st.model_index}.json"))
        env = model_env(ctx, self.model, ctx.cfg.sac.n_envs, ctx.cfg.seed) if self.model is not None else None
        ctx.agent = load_sac(ctx, env)
