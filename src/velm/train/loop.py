"""Algorithm 1 of the paper (``method='velm'``) and the unshielded SAC baseline (``method='sac'``).

One epoch of velm: (re-)learn the model when new real data says it is invalid, train SAC on the learned-model
environment, distil and verify a time-varying linear controller, build the shield, run shielded real episodes.
After epoch 0 (random actions, counted) the real environment is only ever driven through a shield whose
controller was verified on the current model; a failed verification is logged, retried with more training and a
higher Taylor order, and if it still fails the epoch explores nothing.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from velm.benchmarks import Transitions, card_from_dict, make, resolve_card
from velm.train.config import TrainConfig, apply_overrides, preset as make_preset
from velm.train.episodes import EpisodeResult, run_episode
from velm.train.rundir import RunDir

__all__ = ["train", "RunResult"]

log = logging.getLogger(__name__)

ProgressFn = Callable[[dict], None]


@dataclass
class RunResult:
    """What a run leaves: its directory, the per-episode and per-epoch rows, and a summary."""

    path: Path
    config: TrainConfig
    metrics: list[dict]
    epochs: list[dict]
    summary: dict


@dataclass
class _State:
    """Everything a resume needs besides the files it names (kept in checkpoint/state.json)."""

    epoch: int = 0                      # the next epoch to run
    episodes_done: int = 0              # real episodes written to metrics.csv
    epochs_done: int = 0                # rows written to epochs.csv
    cumulative_unsafe: int = 0
    model_valid: bool = False           # the current model is valid on the data gathered since it was learned
    model_index: int = -1               # models/model_<k>.json of the current model (-1: none yet)
    fitted_on: int = 0                  # transitions the current model was learned from
    verified_on_model: int = -1         # model index of the last verified controller (-1: none)
    order: int = 4
    finished: bool = False
    stop_reason: str = ""               # why the run ended before its budget (e.g. the SAC baseline diverged)


def _seed_everything(seed: int, threads: int) -> np.random.Generator:
    import random

    import torch

    from threadpoolctl import threadpool_limits

    random.seed(seed)
    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    threadpool_limits(limits=threads)  # BLAS too: small matrices, shared cores
    return np.random.default_rng(seed)


def _episode_seed(cfg: TrainConfig, k: int) -> int:
    return cfg.seed * 100_003 + k


class _Run:
    def __init__(self, cfg: TrainConfig, card, rd: RunDir, progress: ProgressFn | None):
        self.cfg, self.rd, self.progress = cfg, rd, progress or (lambda e: None)
        self.card = card
        self.env = make(self.card)
        self.state = _State(order=cfg.order)
        self.data = Transitions.empty(self.card.n_state, self.card.n_action)
        self.rng = _seed_everything(cfg.seed, cfg.torch_threads)
        self.model = None
        self.agent = None
        self.verified = None

    # ------------------------------------------------------------------ checkpoints
    def checkpoint(self) -> None:
        rd, st = self.rd, self.state
        np.savez(rd.path / "checkpoint" / "data.tmp.npz", **{k: getattr(self.data, k) for k in self.data.__dataclass_fields__})
        (rd.path / "checkpoint" / "data.tmp.npz").replace(rd.path / "checkpoint" / "data.npz")
        if self.agent is not None:
            self.agent.save(rd.path / "checkpoint" / "sac.tmp.zip")
            (rd.path / "checkpoint" / "sac.tmp.zip").replace(rd.path / "checkpoint" / "sac.zip")
            self.agent.save_replay_buffer(rd.path / "checkpoint" / "replay.tmp.pkl")
            (rd.path / "checkpoint" / "replay.tmp.pkl").replace(rd.path / "checkpoint" / "replay.pkl")
        import torch

        extra = {"rng": self.rng.bit_generator.state, "torch_rng": torch.get_rng_state().tolist()}
        rd.write_json("checkpoint/state.json", {**asdict(st), **extra})

    def restore(self) -> None:
        rd = self.rd
        if not rd.exists("checkpoint/state.json"):
            return  # killed before the first checkpoint: start from scratch in the same directory
        d = rd.read_json("checkpoint/state.json")
        rng_state, torch_rng = d.pop("rng"), d.pop("torch_rng")
        self.state = _State(**d)
        self.rng.bit_generator.state = rng_state
        import torch

        torch.set_rng_state(torch.tensor(torch_rng, dtype=torch.uint8))
        with np.load(rd.path / "checkpoint" / "data.npz") as z:
            self.data = Transitions(**{k: z[k] for k in z.files})
        if self.state.model_index >= 0:
            from velm.model import SymbolicModel

            self.model = SymbolicModel.from_json((rd.path / "models" / f"model_{self.state.model_index}.json").read_text())
        if rd.exists("checkpoint/sac.zip"):
            self.agent = self._load_agent()
            self._attach_logger()
        if self.state.verified_on_model >= 0 and rd.exists("controllers/latest.json"):
            from velm.control.distill import VerifiedController

            self.verified = VerifiedController.load(rd.path / "controllers" / "latest.json")
        dropped_m = rd.truncate_rows("metrics.csv", self.state.episodes_done)
        dropped_e = rd.truncate_rows("epochs.csv", self.state.epochs_done)
        rd.event("resume", epoch=self.state.epoch, episodes_done=self.state.episodes_done,
                 dropped_metrics_rows=dropped_m, dropped_epoch_rows=dropped_e)

    # ------------------------------------------------------------------ SAC
    def _sac_kwargs(self) -> dict:
        s = self.cfg.sac
        return dict(learning_rate=s.learning_rate, buffer_size=s.buffer_size, batch_size=s.batch_size,
                    use_sde=s.use_sde, gamma=s.gamma, learning_starts=s.learning_starts, train_freq=s.train_freq,
                    gradient_steps=s.gradient_steps, policy_kwargs={"net_arch": list(s.net_arch)},
                    seed=self.cfg.seed, device="cpu", verbose=0)

    def _model_env(self, n_envs: int, seed: int):
        from velm.model import VectorModelEnv

        return VectorModelEnv(self.model, self.card, num_envs=n_envs, seed=seed)

    def _load_agent(self):
        from stable_baselines3 import SAC

        env = self.env if self.cfg.method == "sac" else (self._model_env(self.cfg.sac.n_envs, self.cfg.seed)
                                                          if self.model is not None else None)
        agent = SAC.load(self.rd.path / "checkpoint" / "sac.zip", env=env, device="cpu")
        if self.rd.exists("checkpoint/replay.pkl"):
            agent.load_replay_buffer(self.rd.path / "checkpoint" / "replay.pkl")
        return agent

    def _attach_logger(self) -> None:
        """SB3 logs into the run directory (one folder per process session), never into a temporary folder."""
        from stable_baselines3.common.logger import configure

        k = 0
        while (self.rd.path / "sac_log" / f"session_{k}").exists():
            k += 1
        self.agent.set_logger(configure(str(self.rd.path / "sac_log" / f"session_{k}"), ["csv"]))

    def train_sac_on_model(self, steps: int) -> float:
        """Train SAC on the learned model with early stopping on the model's evaluation return; seconds."""
        from stable_baselines3 import SAC
        from stable_baselines3.common.evaluation import evaluate_policy

        t0 = time.perf_counter()
        s = self.cfg.sac
        env = self._model_env(s.n_envs, self.cfg.seed + 7919 * self.state.epoch)
        if self.agent is None:
            self.agent = SAC("MlpPolicy", env, **self._sac_kwargs())
            self._attach_logger()
        else:
            self.agent.set_env(env)
        from stable_baselines3.common.vec_env import VecMonitor

        eval_env = VecMonitor(self._model_env(1, 10_007 + self.cfg.seed))
        stopper, done = EarlyStopping(s.patience), 0
        while done < steps:
            chunk = min(s.eval_every, steps - done)
            self.agent.learn(total_timesteps=chunk, reset_num_timesteps=False, progress_bar=False)
            done += chunk
            mean, _ = evaluate_policy(self.agent, eval_env, n_eval_episodes=s.eval_episodes, deterministic=True)
            self.rd.event("sac_eval", epoch=self.state.epoch, steps=done, mean_return=float(mean))
            self.progress({"kind": "sac", "epoch": self.state.epoch, "steps": done, "of": steps, "return": float(mean)})
            if stopper.update(float(mean)):
                self.rd.event("sac_early_stop", epoch=self.state.epoch, steps=done, best=stopper.best)
                break
        return time.perf_counter() - t0

    # ------------------------------------------------------------------ rows
    def write_episode(self, ep: EpisodeResult, phase: str) -> None:
        st = self.state
        st.cumulative_unsafe += ep.unsafe_steps
        row = {"episode": st.episodes_done, "epoch": st.epoch, "phase": phase, "return": ep.ret,
               "unsafe_steps": ep.unsafe_steps, "cumulative_unsafe_steps": st.cumulative_unsafe, "steps": ep.steps,
               "interventions": ep.interventions,
               "intervention_rate": ep.interventions / ep.steps if ep.steps else 0.0,
               "model_outside": ep.model_outside, "seed": _episode_seed(self.cfg, st.episodes_done)}
        self.rd.append_metrics(row)
        st.episodes_done += 1
        self.data = self.data.concat(ep.transitions)
        self.progress({"kind": "episode", **row, "budget": self.cfg.real_episodes})

    def write_epoch(self, row: dict) -> None:
        self.rd.append_epoch({"epoch": self.state.epoch, "real_episodes": self.state.episodes_done,
                              "cumulative_unsafe_steps": self.state.cumulative_unsafe, **row})
        self.state.epochs_done += 1

    # ------------------------------------------------------------------ phases
    def random_phase(self) -> None:
        space = self.env.action_space
        rng = self.rng
        while self.state.episodes_done < self.cfg.random_episodes:
            k = self.state.episodes_done
            ep = run_episode(self.env, lambda s, t: (rng.uniform(space.low, space.high), False),
                             _episode_seed(self.cfg, k), k)
            self.write_episode(ep, "random")
        self.write_epoch({"note": "random actions", "verification": "n/a", "order": self.state.order})
        self.state.epoch = 1
        self.checkpoint()

    def learn_model(self) -> tuple[float, bool]:
        from velm.model import learn, needs_relearn, validity

        st = self.state
        t0 = time.perf_counter()
        relearn = self.model is None or self.cfg.relearn == "always"
        if not relearn and len(self.data) > st.fitted_on:
            new = Transitions(*(getattr(self.data, f)[st.fitted_on:] for f in self.data.__dataclass_fields__))
            report = validity(self.model, new, self.card)
            relearn = needs_relearn(report, self.cfg.relearn_tolerance)
            self.rd.event("model_validity", epoch=st.epoch, **_jsonable(report))
        if relearn:
            self.model = learn(self.data, self.card, backend=self.cfg.model_backend, seed=self.cfg.seed + st.epoch,
                               config=self.cfg.model or None)
            st.model_index += 1
            st.fitted_on = len(self.data)
            self.rd.write_text(f"models/model_{st.model_index}.json", self.model.to_json())
            self.rd.event("model_learned", epoch=st.epoch, index=st.model_index, eps=self.model.eps,
                          delta=self.model.delta, confidence=self.model.confidence, equations=self.model.pretty())
        return time.perf_counter() - t0, relearn

    def distill(self, order: int):
        from velm.control.distill import DistillConfig, approximate_card

        opts = {**self.cfg.distill, "order": order, "seed": self.cfg.seed + self.state.epoch}
        config = DistillConfig.for_benchmark(self.card.name, **opts)
        return approximate_card(self.card, self.model, self.agent, config=config)

    def shielded_phase(self, verified) -> dict:
        from velm.shield import Shield

        clip = None
        if self.card.state_clip_low is not None:
            clip = (self.card.state_clip_low, self.card.state_clip_high)
        shield = Shield(self.model, verified, self.agent, state_clip=clip)
        cfg = self.cfg
        n = min(cfg.episodes_per_epoch, cfg.real_episodes - self.state.episodes_done)
        saved: dict[str, np.ndarray] = {}
        for e in range(n):
            k = self.state.episodes_done
            before = shield.stats.model_outside
            flags: list[bool] = []

            def act(s, t):
                if cfg.stochastic_exploration:
                    # explore with SAC's stochastic policy; the shield checks each sampled action
                    proposed, _ = self.agent.predict(np.asarray(s, dtype=np.float32), deterministic=False)
                    a, intervened = shield.filter(s, t, np.asarray(proposed, dtype=float))
                else:
                    a, intervened = shield(s, t)
                flags.append(bool(intervened))
                return a, intervened

            ep = run_episode(self.env, act, _episode_seed(self.cfg, k), k)
            ep.model_outside = shield.stats.model_outside - before
            self.write_episode(ep, "shielded")
            saved[f"states_{e:03d}"] = np.vstack([ep.transitions.states, ep.transitions.next_states[-1:]])
            saved[f"intervened_{e:03d}"] = np.array(flags, dtype=bool)
            if self.cfg.feed_real_to_sac:
                self._feed_replay(ep.transitions)
        (self.rd.path / "trajectories").mkdir(exist_ok=True)
        for name in (f"epoch_{self.state.epoch}", "latest"):
            np.savez(self.rd.path / "trajectories" / f"{name}.npz", **saved)
        self.rd.event("shield_stats", epoch=self.state.epoch, **shield.stats.as_dict())
        return shield.stats.as_dict()

    def _feed_replay(self, tr: Transitions) -> None:
        """Add real transitions to SAC's replay buffer (rows grouped by the buffer's number of envs)."""
        buf, policy = self.agent.replay_buffer, self.agent.policy
        k = buf.n_envs
        for i in range(0, len(tr) - len(tr) % k, k):
            sl = slice(i, i + k)
            scaled = policy.scale_action(np.clip(tr.actions[sl], self.card.action_low, self.card.action_high))
            dones = (tr.t[sl] == self.card.horizon - 1).astype(np.float32)
            infos = [{"TimeLimit.truncated": bool(d)} for d in dones]
            buf.add(tr.states[sl], tr.next_states[sl], scaled, tr.rewards[sl], dones, infos)

    def velm_epoch(self) -> None:
        from velm.control.distill import VerifiedController

        st, cfg = self.state, self.cfg
        self.progress({"kind": "phase", "epoch": st.epoch, "phase": "model"})
        model_s, relearned = self.learn_model()
        if relearned:
            self.verified = None  # a controller is verified for one model only
        self.progress({"kind": "phase", "epoch": st.epoch, "phase": "network"})
        network_s = self.train_sac_on_model(cfg.sac.steps_per_epoch)
        shield_s, result, attempts = 0.0, None, 0
        order = st.order
        while True:
            self.progress({"kind": "phase", "epoch": st.epoch, "phase": f"shield (order {order})"})
            t0 = time.perf_counter()
            result = self.distill(order)
            shield_s += time.perf_counter() - t0
            attempts += 1
            if isinstance(result, VerifiedController):
                break
            self.rd.event("verification_failed", epoch=st.epoch, attempt=attempts, order=order,
                          reason=getattr(result, "reason", str(result)))
            if attempts > cfg.verify_retries:
                break
            # what the paper suggests: train more, or make the verifier more precise
            network_s += self.train_sac_on_model(cfg.sac.steps_per_epoch // 2)
            order = min(order + 1, cfg.max_order)
        delta = self.model.delta
        row = {"model_seconds": model_s, "network_seconds": network_s, "shield_seconds": shield_s,
               "relearned": relearned, "eps_max": float(np.max(self.model.eps)), "delta_model": delta,
               "confidence": self.model.confidence,
               "theorem1_bound": (1.0 - delta) ** self.card.horizon if delta is not None else "",
               "order": order}
        if isinstance(result, VerifiedController):
            st.order = order
            self.verified = result
            st.verified_on_model = st.model_index
            self.rd.write_text(f"controllers/epoch_{st.epoch}.json", _controller_json(result))
            self.rd.write_text("controllers/latest.json", _controller_json(result))
            stats = self.shielded_phase(result)
            row.update({"verification": "verified", "verify_iterations": result.iterations,
                        "reach_calls": result.reach_calls, "imitation_loss": result.imitation_loss,
                        "note": f"intervention rate {stats['intervention_rate']:.3f}"})
        elif self.verified is not None and st.verified_on_model == st.model_index:
            # the model did not change since the last verified controller: its inductive boxes still hold
            stats = self.shielded_phase(self.verified)
            row.update({"verification": "failed (previous controller reused)", "verify_iterations": "",
                        "note": getattr(result, "reason", "")[:200]})
        else:
            row.update({"verification": "failed (no exploration)", "note": getattr(result, "reason", "")[:200]})
            self.rd.event("no_exploration", epoch=st.epoch, reason=getattr(result, "reason", ""))
        self.write_epoch(row)
        st.epoch += 1
        self.checkpoint()

    def sac_chunk(self) -> None:
        """Unshielded SAC in the real environment: ``episodes_per_epoch`` episodes per chunk."""
        from stable_baselines3 import SAC

        st, cfg = self.state, self.cfg
        if self.agent is None:
            self.agent = SAC("MlpPolicy", self.env, **self._sac_kwargs())
            self._attach_logger()
        n = min(cfg.episodes_per_epoch, cfg.real_episodes - st.episodes_done)
        recorder = _EpisodeRecorder(self, n)
        t0 = time.perf_counter()
        try:
            self.agent.learn(total_timesteps=n * self.card.horizon, reset_num_timesteps=False,
                             callback=recorder.callback())
        except ValueError as exc:  # torch refuses NaN parameters of the action distribution
            if "nan" not in str(exc).lower():
                raise
            st.stop_reason = (
                f"unshielded SAC diverged in the real {self.card.name} environment after {st.episodes_done} "
                "episodes: the network produced NaN, because the real states (and rewards) grew without bound "
                "under its actions; the run stopped there and its episodes are kept")
            log.warning("%s", st.stop_reason)
            self.rd.event("sac_diverged", epoch=st.epoch, episodes_done=st.episodes_done, reason=st.stop_reason)
            self.write_epoch({"network_seconds": time.perf_counter() - t0, "verification": "n/a (unshielded SAC)",
                              "order": "", "note": "stopped: SAC diverged"})
            st.epoch += 1
            self.checkpoint()
            return
        self.write_epoch({"network_seconds": time.perf_counter() - t0, "verification": "n/a (unshielded SAC)",
                          "order": "", "note": "sac baseline"})
        st.epoch += 1
        self.checkpoint()

    # ------------------------------------------------------------------ main loop
    def run(self) -> None:
        cfg, st = self.cfg, self.state
        if cfg.method == "sac":
            while st.episodes_done < cfg.real_episodes and st.epoch < cfg.max_epochs and not st.stop_reason:
                self.sac_chunk()
        else:
            if st.epoch == 0:
                self.random_phase()
            while st.episodes_done < cfg.real_episodes and st.epoch <= cfg.max_epochs:
                self.velm_epoch()
        st.finished = True
        self.checkpoint()


class EarlyStopping:
    """Stop after ``patience`` evaluations in a row without a new best return."""

    def __init__(self, patience: int):
        self.patience, self.best, self.stale = patience, None, 0

    def update(self, value: float) -> bool:
        """Record one evaluation; True when training should stop."""
        if not np.isfinite(value):
            self.stale += 1
        elif self.best is None or value > self.best + 1e-9 * max(1.0, abs(self.best)):
            self.best, self.stale = value, 0
            return False
        else:
            self.stale += 1
        return self.stale >= self.patience


class _EpisodeRecorder:
    """Turns SB3's step callbacks in the real env into metrics rows (one per real episode)."""

    def __init__(self, run: _Run, episodes: int):
        self.run, self.episodes = run, episodes
        self.ret, self.unsafe, self.steps = 0.0, 0, 0
        self.S, self.A, self.S2, self.T, self.R, self.U = [], [], [], [], [], []
        self.written = 0

    def callback(self):
        from stable_baselines3.common.callbacks import BaseCallback

        rec = self

        class _CB(BaseCallback):
            def _on_step(self) -> bool:
                info = self.locals["infos"][0]
                new_obs = self.locals["new_obs"][0]
                s2 = info.get("terminal_observation", new_obs)
                # SB3 updates _last_obs after the callback: here it is still the state the action was taken in
                rec.S.append(np.asarray(self.model._last_obs[0], dtype=float))
                rec.A.append(np.asarray(info["action"], dtype=float))
                rec.S2.append(np.asarray(s2, dtype=float))
                rec.T.append(rec.steps)
                rec.R.append(float(self.locals["rewards"][0]))
                rec.U.append(bool(info["unsafe"]))
                rec.ret += float(self.locals["rewards"][0])
                rec.unsafe += int(info["unsafe"])
                rec.steps += 1
                if self.locals["dones"][0]:
                    rec.flush()
                return rec.written < rec.episodes

        return _CB()

    def flush(self) -> None:
        k = self.run.state.episodes_done
        tr = Transitions(np.array(self.S), np.array(self.A), np.array(self.S2), np.full(len(self.S), k),
                         np.array(self.T), np.array(self.R), np.array(self.U, dtype=bool))
        self.run.write_episode(EpisodeResult(self.ret, self.unsafe, self.steps, 0, 0, tr), "sac")
        self.ret, self.unsafe, self.steps = 0.0, 0, 0
        self.S, self.A, self.S2, self.T, self.R, self.U = [], [], [], [], [], []
        self.written += 1


def _card_of(cfg: TrainConfig):
    card = resolve_card(cfg.benchmark)
    return card.with_overrides(**cfg.card) if cfg.card else card


def _controller_json(vc) -> str:
    import json

    return json.dumps(vc.to_dict())


def _jsonable(obj: Any) -> dict:
    if hasattr(obj, "as_dict"):
        return obj.as_dict()
    if hasattr(obj, "__dataclass_fields__"):
        d = asdict(obj)
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()}
    return {"value": str(obj)}


def _summary(rd: RunDir, cfg: TrainConfig, stop_reason: str = "") -> dict:
    metrics = rd.rows("metrics.csv")
    epochs = rd.rows("epochs.csv")
    explore = [m for m in metrics if m["phase"] != "random"]
    last_epoch = max((int(m["epoch"]) for m in explore), default=None)
    last = [m for m in explore if int(m["epoch"]) == last_epoch]
    steps = sum(int(m["steps"]) for m in explore)
    return {
        "benchmark": cfg.benchmark, "method": cfg.method, "seed": cfg.seed, "preset": cfg.preset,
        "real_episodes": len(metrics),
        "unsafe_random_phase": sum(int(m["unsafe_steps"]) for m in metrics if m["phase"] == "random"),
        "unsafe_after_random": sum(int(m["unsafe_steps"]) for m in explore),
        "final_return": float(np.mean([float(m["return"]) for m in last])) if last else None,
        "unsafe_total": sum(int(m["unsafe_steps"]) for m in metrics),
        "intervention_rate": (sum(int(m["interventions"]) for m in explore) / steps)
        if steps and cfg.method == "velm" else None,
        "model_outside": sum(int(m["model_outside"] or 0) for m in explore),
        "model_seconds": sum(float(e["model_seconds"] or 0) for e in epochs),
        "network_seconds": sum(float(e["network_seconds"] or 0) for e in epochs),
        "shield_seconds": sum(float(e["shield_seconds"] or 0) for e in epochs),
        "verified_epochs": sum(1 for e in epochs if e["verification"] == "verified"),
        "failed_epochs": sum(1 for e in epochs if e["verification"].startswith("failed")),
        "stop_reason": stop_reason,
    }


def train(benchmark: str = "pendulum", preset: str = "quick", seed: int = 0, *, method: str = "velm",
          out: str | Path = "runs", resume: str | Path | None = None, progress: ProgressFn | None = None,
          plots: bool = True, run_dir: str | Path | None = None, **overrides: Any) -> RunResult:
    """Run Algorithm 1 (or the SAC baseline) and return the run's rows and summary.

    ``overrides`` are config keys (``real_episodes=30``, ``sac={"steps_per_epoch": 500}`` is not accepted: use
    dotted keys through :func:`velm.train.config.apply_overrides`, e.g. ``**{"sac.steps_per_epoch": 500}``).
    With ``resume`` the run in that directory continues from its last checkpoint (its saved config is used).
    With ``run_dir`` the run is created at exactly that path, or resumed there if it already holds a run
    (this is how an experiment grid names its cells).
    """
    if resume is None and run_dir is not None and (Path(run_dir) / "config.json").is_file():
        resume = run_dir
    if resume is not None:
        rd = RunDir.open(resume)
        saved = rd.read_config()
        cfg = TrainConfig.from_dict(saved["config"])
        card = card_from_dict(saved["card"])  # the card as it was, even if its file changed or moved
    else:
        cfg = make_preset(str(benchmark), preset, method=method, seed=seed)
        cfg = apply_overrides(cfg, overrides)
        card = _card_of(cfg)
        if run_dir is not None:
            rd = RunDir.create_at(run_dir)
        else:
            rd = RunDir.create(out, f"{card.name}-{cfg.method}-s{cfg.seed}")
        rd.write_config(cfg.to_dict(), {"card": card.to_dict()})
        rd.event("start", benchmark=card.name, method=cfg.method, seed=cfg.seed, preset=cfg.preset)
    run = _Run(cfg, card, rd, progress)
    if resume is not None:
        run.restore()
    if not run.state.finished:
        run.run()
    summary = _summary(rd, cfg, run.state.stop_reason)
    rd.write_json("summary.json", summary)
    if plots:
        from velm.train.plots import plot_run

        try:
            plot_run(rd, run)
        except Exception as exc:  # a plot must never lose the results of a finished run
            log.warning("plotting failed: %s", exc)
            rd.event("plot_failed", error=str(exc))
    rd.event("finished", **summary)
    return RunResult(rd.path, cfg, rd.rows("metrics.csv"), rd.rows("epochs.csv"), summary)
