"""The unshielded SAC baseline: stable-baselines3 SAC learns in the real environment, ``episodes_per_epoch``
recorded real episodes per epoch, until the budget is spent. If the real system diverges under its actions
(the network then produces NaN) the run stops with a reason and keeps its episodes."""

from __future__ import annotations

import logging
import time

from velm.train.agent import load_sac, new_sac
from velm.train.episodes import AgentEpisodeRecorder
from velm.train.methods.base import Method
from velm.train.records import Verification

__all__ = ["UnshieldedSAC"]

log = logging.getLogger(__name__)


class UnshieldedSAC(Method):
    name = "sac"

    def restore(self) -> None:
        self.ctx.agent = load_sac(self.ctx, self.ctx.env)

    def run(self) -> None:
        ctx, cfg, st = self.ctx, self.ctx.cfg, self.ctx.state
        while st.episodes_done < cfg.real_episodes and st.epoch < cfg.max_epochs and not st.stop_reason:
            self.epoch()

    def epoch(self) -> None:
        ctx, st = self.ctx, self.ctx.state
        if ctx.agent is None:
            ctx.agent = new_sac(ctx, ctx.env)
        n = min(ctx.cfg.episodes_per_epoch, ctx.budget_left)
        recorder = AgentEpisodeRecorder(ctx, n, phase="sac")
        t0 = time.perf_counter()
        note = "sac baseline"
        try:
            ctx.agent.learn(total_timesteps=n * ctx.card.horizon, reset_num_timesteps=False,
                            callback=recorder.callback())
        except ValueError as exc:  # torch refuses NaN parameters of the action distribution
            if "nan" not in str(exc).lower():
                raise
            st.stop_reason = (
                f"unshielded SAC diverged in the real {ctx.card.name} environment after {st.episodes_done} "
                "episodes: the network produced NaN, because the real states (and rewards) grew without bound "
                "under its actions; the run stopped there and its episodes are kept")
            log.warning("%s", st.stop_reason)
            ctx.rd.event("sac_diverged", epoch=st.epoch, episodes_done=st.episodes_done, reason=st.stop_reason)
            note = "stopped: SAC diverged"
        ctx.record_epoch({"network_seconds": time.perf_counter() - t0, "verification": Verification.UNSHIELDED,
                          "order": "", "note": note})
        st.epoch += 1
        self.checkpoint()
