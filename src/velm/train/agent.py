"""The SAC agent's lifecycle (stable-baselines3's, or sbx-rl's JAX SAC with ``sac.backend=sbx``): create, save
and load it with its replay buffer, log into the run directory, train it on a learned model with early stopping,
and feed it real transitions."""

from __future__ import annotations

import copy
import io
import os
import time
from typing import Any

import numpy as np

from velm.benchmarks import Transitions
from velm.errors import ConfigError
from velm.train.config import SAC_BACKENDS

__all__ = ["EarlyStopping", "sac_class", "sac_kwargs", "new_sac", "load_sac", "sac_bytes", "AGENT_FILES",
           "model_env", "train_on_model", "model_check_seed", "return_on_model", "unsafe_share_on_model", "polish",
           "train_while_unsafe", "feed_replay"]

_AGENT_FILE = "checkpoint/sac.zip"
_REPLAY_FILE = "checkpoint/replay.pkl"
#: the checkpoint's files of the agent (written by :func:`sac_bytes`' caller, read by :func:`load_sac`)
AGENT_FILES = (_AGENT_FILE, _REPLAY_FILE)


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


def sac_class(backend: str):
    """The SAC class of ``backend`` (:data:`velm.train.config.SAC_BACKENDS`): stable-baselines3's (torch) or
    sbx-rl's (JAX, the ``jax`` extra; it runs on the CPU with one XLA thread unless ``XLA_FLAGS`` or
    ``JAX_PLATFORMS`` say otherwise before JAX is first imported)."""
    if backend == "sb3":
        from stable_baselines3 import SAC

        return SAC
    if backend != "sbx":
        raise ConfigError(f"unknown SAC backend {backend!r}; backends: {', '.join(SAC_BACKENDS)}")
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
    try:
        from sbx import SAC
    except ImportError as exc:
        raise ConfigError(f"sac.backend=sbx needs sbx-rl (JAX): pip install 'velm[jax]' ({exc})") from exc
    return SAC


def sac_kwargs(s, seed: int) -> dict:
    """The SAC constructor's keyword arguments for the settings ``s`` (a :class:`SACConfig`) and ``seed``."""
    return dict(learning_rate=s.learning_rate, buffer_size=s.buffer_size, batch_size=s.batch_size,
                use_sde=s.use_sde, gamma=s.gamma, learning_starts=s.learning_starts, train_freq=s.train_freq,
                gradient_steps=s.gradient_steps, policy_kwargs={"net_arch": list(s.net_arch)},
                seed=seed, device="cpu", verbose=0)


def _attach_logger(ctx, agent) -> None:
    """SB3 logs into the run directory (one folder per process session), never into a temporary folder; with
    TensorBoard on (``cfg.tensorboard``) into the run's TensorBoard folder, next to the safety scalars."""
    from stable_baselines3.common.logger import configure

    if ctx.tb is not None:
        ctx.tb.attach(agent)
        return

    # one folder per process that trains the agent (the first run, then each resume)
    k = 0
    while (ctx.rd.path / "sac_log" / f"process_{k}").exists():
        k += 1
    agent.set_logger(configure(str(ctx.rd.path / "sac_log" / f"process_{k}"), ["csv"]))


def new_sac(ctx, env: Any):
    """A fresh SAC agent on ``env`` with the run's settings and seed, logging into the run directory."""
    agent = sac_class(ctx.cfg.sac.backend)("MlpPolicy", env, **sac_kwargs(ctx.cfg.sac, ctx.cfg.seed))
    _attach_logger(ctx, agent)
    return agent


class _Capture(io.BytesIO):
    """A buffer stable-baselines3 can write into and close (its savers close the file they are given)."""

    def close(self) -> None:
        pass


def sac_bytes(agent: Any) -> dict[str, bytes]:
    """The checkpoint files of ``agent``: the agent (with its optimisers) and its replay buffer."""
    zipped, replay = _Capture(), _Capture()
    agent.save(zipped)
    agent.save_replay_buffer(replay)
    return {_AGENT_FILE: zipped.getvalue(), _REPLAY_FILE: replay.getvalue()}


def _restore_jax_keys(agent: Any, path: Any) -> None:
    """sbx's ``load`` re-seeds the algorithm's JAX key from the seed: put back the saved keys (the algorithm's
    and its policy's), so that a resumed run continues the uninterrupted run's random streams."""
    from stable_baselines3.common.save_util import load_from_zip_file

    data = load_from_zip_file(path, device="cpu")[0]
    agent.key = data["key"]
    agent.policy.key, agent.policy.noise_key = data["policy"].key, data["policy"].noise_key


def load_sac(ctx, env: Any):
    """The checkpointed agent attached to ``env`` (None when the checkpoint holds none)."""
    if not ctx.rd.exists(_AGENT_FILE):
        return None
    backend = ctx.cfg.sac.backend
    agent = sac_class(backend).load(ctx.rd.path / _AGENT_FILE, env=env, device="cpu")
    if backend == "sbx":
        _restore_jax_keys(agent, ctx.rd.path / _AGENT_FILE)
    if ctx.rd.exists(_REPLAY_FILE):
        agent.load_replay_buffer(ctx.rd.path / _REPLAY_FILE)
    _attach_logger(ctx, agent)
    return agent


def _networks(agent: Any, backend: str) -> Any:
    """A copy of ``agent``'s actor and critics (with their optimiser states), for :func:`_put_back`."""
    if backend == "sbx":
        return agent.policy.actor_state, agent.policy.qf_state   # JAX train states are immutable
    return copy.deepcopy(agent.policy.state_dict())


def _put_back(agent: Any, backend: str, saved: Any) -> None:
    """Restore the networks :func:`_networks` copied."""
    if backend == "sbx":
        agent.policy.actor_state, agent.policy.qf_state = saved
    else:
        agent.policy.load_state_dict(saved)


def model_env(ctx, model: Any, n_envs: int, seed: int):
    """The vectorised learned-model environment (F = f plus noise in +-eps) of the run's card, with the learned
    reward when the card's reward is the environment's own (``ctx.model_reward``)."""
    from velm.model import VectorModelEnv

    return VectorModelEnv(model, ctx.card, num_envs=n_envs, seed=seed, reward_fn=ctx.model_reward)


def train_on_model(ctx, model: Any, steps: int) -> float:
    """Train ``ctx.agent`` (created on first use) on the learned model for up to ``steps`` model steps, with
    early stopping on the model's deterministic evaluation return; with ``sac.keep_best`` the agent ends with
    the networks of its best evaluation in this call. Returns the seconds spent."""
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import VecMonitor

    t0 = time.perf_counter()
    s, epoch = ctx.cfg.sac, ctx.state.epoch
    env = model_env(ctx, model, s.n_envs, ctx.cfg.seed + 7919 * epoch)
    if ctx.agent is None:
        ctx.agent = new_sac(ctx, env)
    else:
        ctx.agent.set_env(env)
    eval_env = VecMonitor(model_env(ctx, model, 1, 10_007 + ctx.cfg.seed))
    stopper, done = EarlyStopping(s.patience), 0
    best_networks, best_steps = None, 0
    while done < steps:
        chunk = min(s.eval_every, steps - done)
        ctx.agent.learn(total_timesteps=chunk, reset_num_timesteps=False, progress_bar=False)
        done += chunk
        mean, _ = evaluate_policy(ctx.agent, eval_env, n_eval_episodes=s.eval_episodes, deterministic=True)
        ctx.rd.event("sac_eval", epoch=epoch, steps=done, mean_return=float(mean))
        ctx.progress({"kind": "sac", "epoch": epoch, "steps": done, "of": steps, "return": float(mean)})
        stop = stopper.update(float(mean))
        if s.keep_best and stopper.stale == 0 and stopper.best is not None:
            best_networks, best_steps = _networks(ctx.agent, s.backend), done
        if stop:
            ctx.rd.event("sac_early_stop", epoch=epoch, steps=done, best=stopper.best)
            break
    if best_networks is not None and best_steps != done:
        _put_back(ctx.agent, s.backend, best_networks)
        ctx.rd.event("sac_best_kept", epoch=epoch, steps=best_steps, best=stopper.best, trained=done)
    return time.perf_counter() - t0


#: deterministic model rollouts that decide whether the network is unsafe on the model
UNSAFE_ROLLOUTS = 20


def model_check_seed(ctx) -> int:
    """The seed of the epoch's model checks (:func:`return_on_model` in the retraining and the polish)."""
    return 104_729 + ctx.cfg.seed + 7919 * ctx.state.epoch


def return_on_model(ctx, model: Any, seed: int) -> tuple[float, float]:
    """The mean return of :data:`UNSAFE_ROLLOUTS` deterministic rollouts of ``ctx.agent`` on the learned model
    (initial states from the card's initial set, noise inside +-eps) and the share of them with a step outside
    the safety formula (a non-finite state counts as unsafe)."""
    env = model_env(ctx, model, 1, seed)
    out = env.rollout(lambda S, t: ctx.agent.predict(S, deterministic=True)[0], n=UNSAFE_ROLLOUTS,
                      rng=np.random.default_rng(seed))
    return float(out["rewards"].sum(axis=0).mean()), float(np.mean(out["costs"].max(axis=0) > 0.0))


def unsafe_share_on_model(ctx, model: Any, seed: int) -> float:
    """The unsafe share of :func:`return_on_model`."""
    return return_on_model(ctx, model, seed)[1]


def polish(ctx, model: Any) -> float:
    """Polish ``ctx.agent``'s actor by gradients through ``model`` (:mod:`velm.train.polish`, ``cfg.polish``);
    kept only when its model return rises and its unsafe share does not. Returns the seconds spent."""
    from velm.train.polish import polish_on_model

    t0 = time.perf_counter()
    seed = model_check_seed(ctx)
    polish_on_model(ctx, model, ctx.cfg.polish, lambda: return_on_model(ctx, model, seed))
    return time.perf_counter() - t0


def train_while_unsafe(ctx, model: Any, times: int) -> float:
    """While ``ctx.agent``'s deterministic model rollouts leave the safe set, train it again on the model
    (half an epoch's steps, :func:`train_on_model`) at most ``times`` times; the networks with the smaller
    unsafe share are kept (ties: the newer). Events ``network_unsafe_on_model`` per check that found it
    unsafe. Returns the seconds spent training."""
    s, epoch = ctx.cfg.sac, ctx.state.epoch
    seconds = 0.0
    seed = model_check_seed(ctx)
    share = unsafe_share_on_model(ctx, model, seed)
    for attempt in range(times):
        if share == 0.0:
            break
        ctx.rd.event("network_unsafe_on_model", epoch=epoch, attempt=attempt + 1, unsafe_share=share)
        before = _networks(ctx.agent, s.backend)
        seconds += train_on_model(ctx, model, max(s.steps_per_epoch // 2, 1))
        after = unsafe_share_on_model(ctx, model, seed)
        if after > share:
            _put_back(ctx.agent, s.backend, before)
            ctx.rd.event("network_safer_before", epoch=epoch, attempt=attempt + 1, unsafe_share=share,
                         retrained_share=after)
        else:
            share = after
    return seconds


def feed_replay(ctx, tr: Transitions) -> None:
    """Add real transitions to SAC's replay buffer (rows grouped by the buffer's number of envs)."""
    buf, policy = ctx.agent.replay_buffer, ctx.agent.policy
    k = buf.n_envs
    card = ctx.card
    for i in range(0, len(tr) - len(tr) % k, k):
        sl = slice(i, i + k)
        scaled = policy.scale_action(np.clip(tr.actions[sl], card.action_low, card.action_high))
        dones = (tr.t[sl] == card.horizon - 1).astype(np.float32)
        infos = [{"TimeLimit.truncated": bool(d)} for d in dones]
        buf.add(tr.states[sl], tr.next_states[sl], scaled, tr.rewards[sl], dones, infos)
