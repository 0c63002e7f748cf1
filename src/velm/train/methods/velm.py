"""Algorithm 1 of the paper: verified safe exploration.

Epoch 0 plays ``random_episodes`` real episodes with uniform random actions (counted). Each later epoch:

1. *model*: learn a symbolic model of the real data, again only when the data gathered since says the current
   one is invalid (or every epoch with ``relearn=always``);
2. *network*: train SAC on the learned-model environment;
3. *shield*: distil the policy into a time-varying linear controller and verify it on the model (Algorithm 3);
   a failed verification is logged, SAC trains another half epoch and the Taylor order is raised by one, up to
   ``verify_retries`` times;
4. *explore*: ``episodes_per_epoch`` real episodes through the shield built on the verified tubes (Algorithm 2
   with several tubes, :mod:`velm.shield.shield`): this epoch's controller and up to ``shield.max_tubes - 1``
   controllers of earlier epochs. Without a tube valid for the current model the epoch explores nothing: after
   epoch 0 the real environment is only driven through a shield verified on the current model.

Tubes follow the model: when a new model is learned, every kept tube is re-checked against it in one batched
call (:func:`velm.shield.tubes.recheck_tubes`) and the ones no longer inductive are dropped (event
``tube_dropped``). The epochs whose controllers are in the shield are kept in the checkpoint (``tube_epochs``,
files ``controllers/epoch_<e>.json``), and ``controllers/tubes_epoch_<e>.json`` names the tubes each epoch
explored with (the plots draw their union).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from velm import certificate
from velm.benchmarks import Transitions
from velm.errors import VerificationFailed
from velm.reach.options import ReachOptions
from velm.shield.shield import ShieldStats
from velm.train.agent import feed_replay, load_sac, model_env, polish, train_on_model, train_while_unsafe
from velm.train.episodes import random_episodes, run_episode
from velm.train.methods.base import Method
from velm.train.records import Verification

__all__ = ["Velm", "VelmState"]


@dataclass
class VelmState:
    """What Algorithm 1 keeps between epochs (besides the shared counters)."""

    model_index: int = -1               # models/model_<k>.json of the current model (-1: none yet)
    fitted_on: int = 0                  # transitions the current model was learned from
    verified_on_model: int = -1         # model index of the last verified controller (-1: none)
    tube_epochs: list = field(default_factory=list)   # epochs whose controllers are the shield's tubes, newest first
    order: int = ReachOptions.order     # Taylor-model order the next verification starts with
    # an epoch whose shielded episodes are under way: committed once its controller is chosen and after each
    # episode, so that a resumed run continues with the next episode (no finished episode lost or repeated)
    exploring: bool = False
    explore_from: int = 0               # index of the epoch's first shielded episode
    explore_to: int = 0                 # one past its last
    epoch_row: dict = field(default_factory=dict)      # the epoch's epochs.csv row so far
    shield_stats: dict = field(default_factory=dict)   # the epoch's shield counters so far


class Velm(Method):
    name = "velm"
    State = VelmState
    shielded = True

    def __init__(self, ctx):
        super().__init__(ctx)
        self.model: Any = None          # the current SymbolicModel
        self.verified: Any = None       # the controller verified on it (None: none yet, or the model changed)
        self.tubes: list = []           # the shield's tubes, all valid for self.model, newest first

    def initial_state(self) -> VelmState:
        return VelmState(order=self.ctx.cfg.distill.reach.order)

    # ------------------------------------------------------------------ the loop
    def run(self) -> None:
        ctx, cfg = self.ctx, self.ctx.cfg
        if ctx.state.epoch == 0:
            random_episodes(ctx, cfg.random_episodes, after_each=self.checkpoint)   # each one committed
            ctx.record_epoch({"note": "random actions", "verification": Verification.NOT_APPLICABLE,
                              "order": self.state.order})
            ctx.state.epoch = 1
            self.checkpoint()
        while ctx.state.episodes_done < cfg.real_episodes and ctx.state.epoch <= cfg.max_epochs:
            self.epoch()

    def epoch(self) -> None:
        st = self.state
        if not st.exploring:        # a resumed epoch whose shielded episodes are under way skips steps 1-3
            row = self.model_network_shield()
            if row["verification"] is Verification.NO_EXPLORATION:
                self.end_epoch(row)
                return
            self.start_exploring(row)
        row = dict(st.epoch_row)
        if self.tubes:
            self.shielded_episodes()
            stats = ShieldStats(**st.shield_stats)
            row["network_share"] = stats.network_share
            if row["verification"] == Verification.VERIFIED:
                row["note"] = f"intervention rate {stats.intervention_rate:.3f}"
        else:   # resumed, and the saved controller failed its re-check (see restore): explore no further
            row["note"] = "exploration stopped on resume: the saved controller failed its re-check"
        self.end_epoch(row)

    def model_network_shield(self) -> dict:
        """Steps 1-3 of an epoch; returns its epochs.csv row (``self.verified``: the controller to explore with)."""
        ctx, cfg, st, epoch = self.ctx, self.ctx.cfg, self.state, self.ctx.state.epoch
        # 1. model
        ctx.progress({"kind": "phase", "epoch": epoch, "phase": "model"})
        model_s, relearned = self.learn_model()
        if relearned:
            self.verified = None  # a controller is verified for one model only
            self.recheck_tubes("model_learned")
        # 2. network
        ctx.progress({"kind": "phase", "epoch": epoch, "phase": "network"})
        network_s = train_on_model(ctx, self.model, cfg.sac.steps_per_epoch)
        network_s += train_while_unsafe(ctx, self.model, cfg.unsafe_retrain)
        network_s += polish(ctx, self.model)
        # 3. shield: distil and verify, retrying with more training and a higher order
        shield_s, attempts, order = 0.0, 0, st.order
        while True:
            ctx.progress({"kind": "phase", "epoch": epoch, "phase": f"shield (order {order})"})
            t0 = time.perf_counter()
            result = self.distill(order)
            shield_s += time.perf_counter() - t0
            attempts += 1
            if result.verified:
                break
            ctx.rd.event("verification_failed", epoch=epoch, attempt=attempts, order=order, reason=result.reason)
            if attempts > cfg.verify_retries:
                break
            network_s += train_on_model(ctx, self.model, cfg.sac.steps_per_epoch // 2)
            order = min(order + 1, cfg.max_order)
        delta = self.model.delta
        row = {"model_seconds": model_s, "network_seconds": network_s, "shield_seconds": shield_s,
               "relearned": relearned, "eps_max": float(np.max(self.model.eps)), "delta_model": delta,
               "confidence": self.model.confidence,
               "theorem1_bound": (1.0 - delta) ** ctx.card.horizon if delta is not None else "",
               "order": order}
        if result.verified:
            st.order = order
            self.verified = result
            st.verified_on_model = st.model_index
            text = json.dumps(result.to_dict())
            ctx.rd.write_text(f"controllers/epoch_{epoch}.json", text)
            ctx.rd.write_text("controllers/latest.json", text)
            ctx.rd.write_text(f"certificates/epoch_{epoch}.json",
                              certificate.to_json(ctx.card, self.model, result, epoch))
            self.add_tube(result, epoch)
            row.update({"verification": Verification.VERIFIED, "verify_iterations": result.iterations,
                        "reach_calls": result.reach_calls, "imitation_loss": result.imitation_loss,
                        "start": result.start, "b0_widened": result.start_stats.get("widened", 0.0)})
        elif self.tubes:
            # every kept tube is inductive for the current model (re-checked whenever the model changed)
            row.update({"verification": Verification.REUSED, "verify_iterations": "", "start": "earlier tube",
                        "note": result.reason[:200]})
        else:
            row.update({"verification": Verification.NO_EXPLORATION, "note": result.reason[:200]})
            ctx.rd.event("no_exploration", epoch=epoch, reason=result.reason)
        if result.time_capped:
            row["note"] = f"distillation stopped by the wall-clock safety net; {row.get('note', '')}"[:240]
        row["tubes"] = len(self.tubes)
        row["looped"] = sum(v.wrap is not None for v in self.tubes)   # tubes usable at every time
        # tubes verified past the episode horizon (their boxes are admissible that many steps ahead of time)
        row["extended"] = sum(v.controller.horizon > ctx.card.horizon for v in self.tubes)
        return row

    # ------------------------------------------------------------------ the tubes
    def add_tube(self, verified, epoch: int) -> None:
        """This epoch's controller becomes the first tube; the oldest beyond ``shield.max_tubes`` are dropped."""
        st, cap = self.state, self.ctx.cfg.shield.max_tubes
        # an earlier tube with the same controller is replaced (its re-verified boxes are this tube's)
        keep = [k for k, v in enumerate(self.tubes) if not _same_controller(v, verified)]
        self.tubes = [verified, *(self.tubes[k] for k in keep)][:cap]
        st.tube_epochs = [epoch, *(st.tube_epochs[k] for k in keep)][:cap]

    def recheck_tubes(self, why: str) -> None:
        """Re-check every tube against ``self.model`` (one batched call) and drop those no longer valid."""
        from velm.shield.tubes import recheck_tubes

        ctx, st = self.ctx, self.state
        if not self.tubes:
            return
        res = recheck_tubes(self.tubes, self.model, ctx.card.spec_obj(), state_clip=self._state_clip())
        for k, reason in res.dropped:
            ctx.rd.event("tube_dropped", epoch=ctx.state.epoch, tube_epoch=st.tube_epochs[k], why=why,
                         reason=reason)
        ctx.rd.event("tubes_rechecked", epoch=ctx.state.epoch, why=why, kept=[st.tube_epochs[k] for k in
                                                                           res.kept_index],
                     dropped=[st.tube_epochs[k] for k, _ in res.dropped], reach_calls=res.reach_calls)
        self.tubes = res.kept
        st.tube_epochs = [st.tube_epochs[k] for k in res.kept_index]
        if why == "model_learned":   # each kept tube is a new claim, on the new model: its own certificate
            for e, tube in zip(st.tube_epochs, self.tubes):
                ctx.rd.write_text(f"certificates/epoch_{e}_on_model_{st.model_index}.json",
                                  certificate.to_json(ctx.card, self.model, tube, e))

    def start_exploring(self, row: dict) -> None:
        """Commit the epoch's steps 1-3: its row so far and the shielded episodes it will play."""
        ctx, st = self.ctx, self.state
        if self.tubes:   # which tubes this epoch explores with (the plots draw their union)
            ctx.rd.write_text(f"controllers/tubes_epoch_{ctx.state.epoch}.json",
                              json.dumps({"epochs": list(st.tube_epochs)}))
        st.exploring, st.epoch_row, st.shield_stats = True, row, {}
        st.explore_from = ctx.state.episodes_done
        st.explore_to = st.explore_from + min(ctx.cfg.episodes_per_epoch, ctx.budget_left)
        self.checkpoint()

    def end_epoch(self, row: dict) -> None:
        ctx, st = self.ctx, self.state
        ctx.record_epoch(row)
        st.exploring, st.epoch_row, st.shield_stats = False, {}, {}
        ctx.state.epoch += 1
        self.checkpoint()

    # ------------------------------------------------------------------ the steps
    def learn_model(self) -> tuple[float, bool]:
        """Step 1: (re-)learn the model when needed; returns (seconds, whether a new model was learned)."""
        from velm.model import learn, needs_relearn, validity

        ctx, cfg, st = self.ctx, self.ctx.cfg, self.state
        t0 = time.perf_counter()
        relearn = self.model is None or cfg.relearn == "always"
        if not relearn and len(ctx.data) > st.fitted_on:
            new = Transitions(*(getattr(ctx.data, f)[st.fitted_on:] for f in ctx.data.__dataclass_fields__))
            report = validity(self.model, new, ctx.card)
            relearn = needs_relearn(report, cfg.relearn_tolerance)
            ctx.rd.event("model_validity", epoch=ctx.state.epoch, **_jsonable(report))
        if relearn:
            seed = cfg.seed + ctx.state.epoch
            self.model = learn(ctx.data, ctx.card, backend=cfg.model_backend, seed=seed, config=cfg.model)
            self.model.meta["learned_from"] = f"{len(ctx.data)} real transitions"
            st.model_index += 1
            st.fitted_on = len(ctx.data)
            ctx.rd.write_text(f"models/model_{st.model_index}.json", self.model.to_json())
            reward = {}
            if ctx.card.env_reward:   # the environment's own reward: model episodes need it, learn it too
                from velm.model.reward import learn_reward

                ctx.model_reward = learn_reward(ctx.data, ctx.card, seed=seed)
                ctx.rd.write_text(f"models/reward_{st.model_index}.json",
                                  json.dumps(ctx.model_reward.to_dict(), indent=1))
                reward = {"reward": str(ctx.model_reward.expr), "reward_nrmse": ctx.model_reward.meta["nrmse_holdout"]}
            ctx.rd.event("model_learned", epoch=ctx.state.epoch, index=st.model_index, eps=self.model.eps,
                         delta=self.model.delta, confidence=self.model.confidence, equations=self.model.pretty(),
                         **reward)
        return time.perf_counter() - t0, relearn

    def distill(self, order: int):
        """Step 3: Algorithm 3 at Taylor order ``order``: a VerifiedController or a SynthesisFailure."""
        from velm.control.distill import Prior, approximate_card

        ctx = self.ctx
        base = ctx.cfg.distill
        config = replace(base, reach=replace(base.reach, order=order), seed=ctx.cfg.seed + ctx.state.epoch)
        # the kept tubes are valid for self.model (re-checked when it changed): extra anchors of the start
        priors = [Prior.of(v, e) for v, e in zip(self.tubes, self.state.tube_epochs)]
        return approximate_card(ctx.card, self.model, ctx.agent, config=config, priors=priors)

    def shielded_episodes(self) -> None:
        """Step 4: real episodes through the shield built on ``self.tubes``, from the next one not yet played
        to ``explore_to``; each episode, its trajectory (for the plots) and the shield's counters are committed."""
        from velm.shield import Shield
        from velm.shield.wrapper import ShieldedEnv

        ctx, cfg, st = self.ctx, self.ctx.cfg, self.state
        shield = Shield(self.model, self.tubes, ctx.agent, state_clip=self._state_clip(), horizon=ctx.card.horizon)
        if st.shield_stats:
            shield.stats = ShieldStats(**st.shield_stats)
        env = ShieldedEnv(ctx.env, shield)
        if cfg.stochastic_exploration:
            # explore with SAC's stochastic policy; the shield checks each sampled action
            def propose(s, t):
                a, _ = ctx.agent.predict(np.asarray(s, dtype=np.float32), deterministic=False)
                return np.asarray(a, dtype=float)
        else:
            def propose(s, t):
                return env.proposal()       # SAC's deterministic action
        traj = ctx.rd.path / "trajectories" / f"epoch_{ctx.state.epoch}.npz"
        saved: dict[str, np.ndarray] = {}
        if ctx.state.episodes_done > st.explore_from and traj.exists():
            with np.load(traj) as z:
                saved = {k: z[k] for k in z.files}
        while ctx.state.episodes_done < st.explore_to:
            e = ctx.state.episodes_done - st.explore_from
            flags: list[bool] = []
            ep = run_episode(env, propose, ctx.next_episode_seed(), ctx.state.episodes_done,
                             on_step=lambda s, a, s2, t, info: flags.append(info["intervened"]))
            ctx.record_episode(ep, "shielded")
            saved[f"states_{e:03d}"] = np.vstack([ep.transitions.states, ep.transitions.next_states[-1:]])
            saved[f"intervened_{e:03d}"] = np.array(flags, dtype=bool)
            if cfg.feed_real_to_sac:
                feed_replay(ctx, ep.transitions)
            for name in (f"epoch_{ctx.state.epoch}", "latest"):
                _save_npz(ctx.rd.path / "trajectories" / f"{name}.npz", saved)
            st.shield_stats = asdict(shield.stats)
            self.checkpoint(agent=cfg.feed_real_to_sac)   # the agent changes only when it is fed
        ctx.rd.event("shield_stats", epoch=ctx.state.epoch, **shield.stats.as_dict())

    def _state_clip(self):
        card = self.ctx.card
        return None if card.state_clip_low is None else (card.state_clip_low, card.state_clip_high)

    # ------------------------------------------------------------------ resume
    def restore(self) -> None:
        from velm.control.distill import VerifiedController
        from velm.model import SymbolicModel

        ctx, st = self.ctx, self.state
        if st.model_index >= 0:
            text = (ctx.rd.path / "models" / f"model_{st.model_index}.json").read_text()
            self.model = SymbolicModel.from_json(text)
            if ctx.card.env_reward:
                from velm.model.reward import LearnedReward

                ctx.model_reward = LearnedReward.from_dict(ctx.rd.read_json(f"models/reward_{st.model_index}.json"))
        env = model_env(ctx, self.model, ctx.cfg.sac.n_envs, ctx.cfg.seed) if self.model is not None else None
        ctx.agent = load_sac(ctx, env)
        if st.verified_on_model == st.model_index >= 0 and ctx.rd.exists("controllers/latest.json"):
            loaded = VerifiedController.load(ctx.rd.path / "controllers" / "latest.json")
            try:  # a controller from disk shields nothing until it is checked against the current model again
                self.verified = loaded.recheck(self.model, ctx.card.spec_obj(), state_clip=self._state_clip())
            except VerificationFailed as exc:
                ctx.rd.event("controller_recheck_failed", path="controllers/latest.json", reason=str(exc))
                st.verified_on_model = -1
        if self.model is not None and st.tube_epochs:
            # the tubes come back from their files unchecked: one batched re-check against the current model
            self.tubes = [VerifiedController.load(ctx.rd.path / "controllers" / f"epoch_{e}.json")
                          for e in st.tube_epochs]
            self.recheck_tubes("resume")


def _same_controller(a, b) -> bool:
    ca, cb = a.controller, b.controller
    return np.array_equal(ca.K, cb.K) and np.array_equal(ca.b, cb.b)


def _save_npz(path, arrays: dict) -> None:
    """``np.savez`` written atomically (a kill mid-write leaves the previous file)."""
    path.parent.mkdir(exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)


def _jsonable(obj: Any) -> dict:
    if hasattr(obj, "as_dict"):
        return obj.as_dict()
    if hasattr(obj, "__dataclass_fields__"):
        d = asdict(obj)
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()}
    return {"value": str(obj)}
