"""The unshielded SAC baseline: stable-baselines3 SAC learns in the real environment, ``episodes_per_epoch``
recorded real episodes per epoch, until the budget is spent. If the real system diverges under its actions
(the network then produces NaN) the run stops with a reason and keeps its episodes.

Each real episode is one ``learn`` call from a reset with the episode's seed, and is committed with a checkpoint
(agent, optimisers, replay buffer, random generators): a run killed at any moment loses no finished episode,
repeats none, and its resumed run plays the same episodes as the uninterrupted one."""

from __future__ import annotations

import time
from dataclasses import dataclass

from velm.train.agent import load_sac, new_sac
from velm.train.episodes import agent_episode
from velm.train.methods.base import Method, is_nan_distribution_error
from velm.train.records import Verification

__all__ = ["UnshieldedSAC", "SacState"]


@dataclass
class SacState:
    """The epoch under way (its episodes are committed one at a time)."""

    in_epoch: bool = False      # an epoch whose episodes are under way
    epoch_to: int = 0           # one past its last real episode
    seconds: float = 0.0        # its learning time so far


class UnshieldedSAC(Method):
    name = "sac"
    State = SacState

    def restore(self) -> None:
        self.ctx.agent = load_sac(self.ctx, self.ctx.env)

    def run(self) -> None:
        ctx, cfg, st = self.ctx, self.ctx.cfg, self.ctx.state
        while not st.stop_reason and (self.state.in_epoch or
                                      (st.episodes_done < cfg.real_episodes and st.epoch < cfg.max_epochs)):
            self.epoch()

    def epoch(self) -> None:
        ctx, st, own = self.ctx, self.ctx.state, self.state
        if ctx.agent is None:
            ctx.agent = new_sac(ctx, ctx.env)
        if not own.in_epoch:
            own.in_epoch, own.seconds = True, 0.0
            own.epoch_to = st.episodes_done + min(ctx.cfg.episodes_per_epoch, ctx.budget_left)
        note = "sac baseline"
        while st.episodes_done < own.epoch_to:
            t0 = time.perf_counter()
            try:
                ep = agent_episode(ctx.agent, ctx.card.horizon, ctx.next_episode_seed(), st.episodes_done)
            except ValueError as exc:
                if not is_nan_distribution_error(exc):
                    raise
                own.seconds += time.perf_counter() - t0
                self._diverged()
                note = "stopped: SAC diverged"
                break
            own.seconds += time.perf_counter() - t0
            ctx.record_episode(ep, "sac")
            self.checkpoint()                 # each real episode committed with the agent that played it
        ctx.record_epoch({"network_seconds": own.seconds, "verification": Verification.UNSHIELDED,
                          "order": "", "note": note})
        st.epoch += 1
        own.in_epoch, own.epoch_to, own.seconds = False, 0, 0.0
        self.checkpoint(agent=False)          # the agent did not change since its last episode

    def _diverged(self) -> None:
        ctx = self.ctx
        self.stop("sac_diverged",
                  f"unshielded SAC diverged in the real {ctx.card.name} environment after {ctx.state.episodes_done} "
                  "episodes: the network produced NaN, because the real states (and rewards) grew without bound "
                  "under its actions; the run stopped there and its episodes are kept")
