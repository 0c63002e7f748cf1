"""The learned-model environment M̂: steps F(s, a) = f(s, a) + U[-eps, eps] with the benchmark's reward (or a given
``reward_fn``, e.g. the learned reward of a problem card with ``reward: env``),
safety formula, initial set, horizon, action clipping and state clipping.

``LearnedModelEnv`` is a ``gymnasium.Env`` (one copy); ``VectorModelEnv`` steps many copies with one numpy
call per step and is a stable-baselines3 ``VecEnv``, so SB3's SAC can train on it directly (SB3 does not
accept gymnasium's vector API; its VecEnv is what its algorithms consume), and it offers
:meth:`VectorModelEnv.rollout` for the distillation rollouts. A model that produces NaN/inf (or a state beyond ``DIVERGED``) while
stepping never leaks it: with ``on_nonfinite="error"`` a :class:`~velm.errors.ModelError` is raised; with
``"truncate"`` (the default) the affected episode ends at once, its state stays at the last finite value,
the step counts as unsafe (cost 1), ``info["model_nonfinite"]`` is True and ``nonfinite_count`` grows.
"""

from __future__ import annotations

#: states beyond this magnitude count as diverged (handled like NaN/inf, see the module docstring)
DIVERGED = 1e6

import logging
from typing import Any, Callable

import gymnasium as gym
import numpy as np

from velm.errors import ConfigError, ModelError
from velm.model.symbolic import SymbolicModel

__all__ = ["LearnedModelEnv", "VectorModelEnv", "ModelStepper"]

log = logging.getLogger(__name__)

_MODES = ("truncate", "error")


class ModelStepper:
    """The batched transition of the learned model (shared by both environments). ``reward_fn``: the reward
    of model transitions (``reset(batch, mask)`` and ``reward_fn(prev_s, a, next_s, cost)``, e.g. a
    :class:`velm.model.reward.LearnedReward`); None: the card's reward (``card.make_reward()``)."""

    def __init__(self, model: SymbolicModel, card: Any, on_nonfinite: str = "truncate", reward_fn: Any = None):
        if tuple(model.state_names) != tuple(card.state_names) or tuple(model.action_names) != tuple(card.action_names):
            raise ModelError(
                f"model variables {model.state_names}/{model.action_names} do not match the benchmark's "
                f"{tuple(card.state_names)}/{tuple(card.action_names)}"
            )
        if on_nonfinite not in _MODES:
            raise ConfigError(f"on_nonfinite must be one of {_MODES}, got {on_nonfinite!r}")
        self.model = model
        self.card = card
        self.on_nonfinite = on_nonfinite
        self.spec = card.spec_obj()
        if reward_fn is None and getattr(card, "env_reward", False):
            raise ModelError("the card's reward is the environment's own (reward: env): give the model "
                             "environment a reward_fn (velm.model.reward.learn_reward)")
        self.reward_fn = card.make_reward() if reward_fn is None else reward_fn
        self.n = model.n_state
        self.m = model.n_action
        self.a_low = np.asarray(card.action_low, dtype=float)
        self.a_high = np.asarray(card.action_high, dtype=float)
        self.init_low = np.asarray(card.init_low, dtype=float)
        self.init_high = np.asarray(card.init_high, dtype=float)
        self.clip_low = None if card.state_clip_low is None else np.asarray(card.state_clip_low, dtype=float)
        self.clip_high = None if card.state_clip_high is None else np.asarray(card.state_clip_high, dtype=float)
        self.horizon = int(card.horizon)
        self.nonfinite_count = 0
        self._warned = False

    def initial(self, rng: np.random.Generator, batch: tuple[int, ...]) -> np.ndarray:
        return rng.uniform(self.init_low, self.init_high, size=batch + (self.n,))

    def reset_reward(self, batch: tuple[int, ...], mask: np.ndarray | None = None) -> None:
        """Start new episodes for the reward's per-episode flags (all of them, or the rows in ``mask``)."""
        self.reward_fn.reset(batch, mask)

    def step(self, S: np.ndarray, A: np.ndarray, rng: np.random.Generator):
        """(S2, reward, cost, unsafe, A_clipped, nonfinite) for a batch of states and actions."""
        A_raw = np.asarray(A, dtype=float).reshape(S.shape[:-1] + (self.m,))
        A_c = np.clip(A_raw, self.a_low, self.a_high)
        with np.errstate(all="ignore"):
            S2 = self.model.predict(S, A_c)
            if np.any(self.model.eps > 0):
                S2 = S2 + rng.uniform(-self.model.eps, self.model.eps, size=S2.shape)
        if self.clip_low is not None:
            S2 = np.clip(S2, self.clip_low, self.clip_high)
        # a state beyond DIVERGED (or a non-finite one) means the model left any region it was fitted on:
        # stepping on would feed overflowing states and rewards to the learner
        bad = ~np.all(np.isfinite(S2) & (np.abs(S2) <= DIVERGED), axis=-1)
        if bad.any():
            self.nonfinite_count += int(bad.sum())
            where = np.argwhere(bad)[0]
            msg = (
                f"the learned model produced NaN/inf or a state beyond {DIVERGED:g} at state {S[tuple(where)]} "
                f"with action {A_c[tuple(where)]}; "
                "the model leaves its valid region there (relearn with more data, or use on_nonfinite='truncate')"
            )
            if self.on_nonfinite == "error":
                raise ModelError(msg)
            (log.debug if self._warned else log.warning)(msg)
            self._warned = True
            S2 = np.where(bad[..., None], S, S2)
        unsafe = ~np.asarray(self.spec.holds(S2), dtype=bool) | bad
        cost = unsafe.astype(float)
        reward = self.reward_fn(S, A_c, S2, cost)
        return S2, reward, cost, unsafe, A_c, bad


def _obs_space(stepper: ModelStepper) -> gym.spaces.Box:
    n = stepper.n
    if stepper.clip_low is not None:
        return gym.spaces.Box(stepper.clip_low, stepper.clip_high, dtype=np.float64)
    return gym.spaces.Box(np.full(n, -np.inf), np.full(n, np.inf), dtype=np.float64)


class LearnedModelEnv(gym.Env):
    """One copy of the learned-model MDP, with the same interface as the real benchmark environment."""

    metadata = {"render_modes": []}

    def __init__(self, model: SymbolicModel, card: Any, seed: int | None = None, on_nonfinite: str = "truncate",
                 reward_fn: Any = None):
        super().__init__()
        self.model = model
        self.card = card
        self.stepper = ModelStepper(model, card, on_nonfinite, reward_fn)
        self.observation_space = _obs_space(self.stepper)
        self.action_space = gym.spaces.Box(self.stepper.a_low, self.stepper.a_high, dtype=np.float64)
        self.state = np.zeros(self.stepper.n)
        self.t = 0
        if seed is not None:
            super().reset(seed=seed)

    @property
    def nonfinite_count(self) -> int:
        return self.stepper.nonfinite_count

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        if "state" in options:
            state = np.array(options["state"], dtype=float)
            if state.shape != (self.stepper.n,):
                raise ValueError(f"options['state'] must have shape ({self.stepper.n},), got {state.shape}")
        else:
            state = self.stepper.initial(self.np_random, ())
        self.state = state
        self.t = 0
        self.stepper.reset_reward(())
        return self.state.copy(), {"t": 0}

    def step(self, action):
        a_raw = np.asarray(action, dtype=float).reshape(self.stepper.m)
        s2, r, cost, unsafe, a, bad = self.stepper.step(self.state, a_raw, self.np_random)
        self.state = s2
        self.t += 1
        truncated = self.t >= self.stepper.horizon or bool(bad)
        info = {
            "cost": float(cost), "unsafe": bool(unsafe), "t": self.t, "action": a,
            "action_clipped": bool(np.any(a != a_raw)), "model_nonfinite": bool(bad),
        }
        return s2.copy(), float(r), False, truncated, info


try:  # stable-baselines3 is a dependency; keep the import local to this adapter
    from stable_baselines3.common.vec_env import VecEnv as _SB3VecEnv
except ImportError:  # pragma: no cover
    _SB3VecEnv = object  # type: ignore[assignment,misc]


class VectorModelEnv(_SB3VecEnv):  # type: ignore[misc,valid-type]
    """``num_envs`` copies of the learned-model MDP stepped together (a stable-baselines3 ``VecEnv``).

    SB3 semantics: ``step`` returns (obs, rewards, dones, infos); a finished copy is reset at once, its
    final observation is in ``infos[i]["terminal_observation"]`` and ``infos[i]["TimeLimit.truncated"]``
    is True (episodes only end by the horizon, or by a non-finite model step in "truncate" mode).
    """

    def __init__(self, model: SymbolicModel, card: Any, num_envs: int = 1, seed: int | None = None,
                 on_nonfinite: str = "truncate", reward_fn: Any = None):
        if num_envs < 1:
            raise ConfigError(f"num_envs must be positive, got {num_envs}")
        self.model = model
        self.card = card
        self.stepper = ModelStepper(model, card, on_nonfinite, reward_fn)
        self.render_mode = None
        obs_space = _obs_space(self.stepper)
        act_space = gym.spaces.Box(self.stepper.a_low, self.stepper.a_high, dtype=np.float64)
        super().__init__(num_envs, obs_space, act_space)
        self.rng = np.random.default_rng(seed)
        self.states = np.zeros((num_envs, self.stepper.n))
        self.t = np.zeros(num_envs, dtype=int)
        self._actions: np.ndarray | None = None

    @property
    def nonfinite_count(self) -> int:
        return self.stepper.nonfinite_count

    # ------------------------------------------------------------------ SB3 VecEnv interface
    def reset(self) -> np.ndarray:
        seeds = getattr(self, "_seeds", None)
        if seeds and seeds[0] is not None:
            self.rng = np.random.default_rng(seeds[0])
            self._reset_seeds()
        self.states = self.stepper.initial(self.rng, (self.num_envs,))
        self.t[:] = 0
        self.stepper.reset_reward((self.num_envs,))
        return self.states.copy()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=float).reshape(self.num_envs, self.stepper.m)

    def step_wait(self):
        if self._actions is None:
            raise ModelError("step_wait called without step_async")
        A_raw = self._actions
        self._actions = None
        S2, r, cost, unsafe, A, bad = self.stepper.step(self.states, A_raw, self.rng)
        self.t += 1
        done = (self.t >= self.stepper.horizon) | bad
        infos: list[dict] = [
            {"cost": float(cost[i]), "unsafe": bool(unsafe[i]), "t": int(self.t[i]), "model_nonfinite": bool(bad[i])}
            for i in range(self.num_envs)
        ]
        obs = S2.copy()
        if done.any():
            idx = np.flatnonzero(done)
            for i in idx:
                infos[i]["terminal_observation"] = S2[i].copy()
                infos[i]["TimeLimit.truncated"] = True
            obs[idx] = self.stepper.initial(self.rng, (idx.size,))
            self.t[idx] = 0
            self.stepper.reset_reward((self.num_envs,), done)
        self.states = obs.copy()
        return obs, np.asarray(r, dtype=np.float32), done, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [getattr(self, attr_name, None) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        fn = getattr(self, method_name)
        return [fn(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    # ------------------------------------------------------------------ plain-array rollouts
    def rollout(self, policy: Callable[[np.ndarray, int], np.ndarray], n: int | None = None,
                horizon: int | None = None, init_states: np.ndarray | None = None,
                rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
        """Roll ``policy(states (B, n), t) -> actions (B, m)`` out for ``horizon`` steps (default the card's)
        from ``init_states`` (default: ``n`` (default num_envs) draws from the initial set).

        Returns arrays: ``states`` (H+1, B, n), ``actions`` (H, B, m) (clipped), ``rewards`` (H, B),
        ``costs`` (H, B), ``nonfinite`` (H, B) bool. After a non-finite step a row is frozen (its state stays,
        its cost is 1) in "truncate" mode. Does not touch the VecEnv's own episode state.
        """
        rng = self.rng if rng is None else rng
        H = self.stepper.horizon if horizon is None else int(horizon)
        if init_states is None:
            S = self.stepper.initial(rng, (self.num_envs if n is None else int(n),))
        else:
            S = np.array(init_states, dtype=float).reshape(-1, self.stepper.n)
        B = S.shape[0]
        saved_flags = getattr(self.stepper.reward_fn, "flags", None)
        saved_flags = None if saved_flags is None else saved_flags.copy()
        self.stepper.reset_reward((B,))
        states = np.empty((H + 1, B, self.stepper.n))
        actions = np.empty((H, B, self.stepper.m))
        rewards = np.empty((H, B))
        costs = np.empty((H, B))
        nonfinite = np.zeros((H, B), dtype=bool)
        dead = np.zeros(B, dtype=bool)
        states[0] = S
        try:
            for t in range(H):
                A = np.asarray(policy(S, t), dtype=float).reshape(B, self.stepper.m)
                S2, r, c, _, A_c, bad = self.stepper.step(S, A, rng)
                dead |= bad
                S2 = np.where(dead[:, None], S, S2)
                c = np.where(dead, 1.0, c)
                states[t + 1], actions[t], rewards[t], costs[t], nonfinite[t] = S2, A_c, r, c, bad
                S = S2
        finally:
            if saved_flags is not None:
                self.stepper.reward_fn.flags = saved_flags
        return {"states": states, "actions": actions, "rewards": rewards, "costs": costs, "nonfinite": nonfinite}
