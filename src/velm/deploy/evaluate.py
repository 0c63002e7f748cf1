"""``velm.deploy.evaluate``: a loaded policy's episodes in the real environment, counted as training counts them.

Episode ``i`` of an evaluation resets the environment with seed ``seed + i``. Training resets real episode
``k`` of a run with seed ``config.seed * 100003 + k`` (:func:`velm.train.context.episode_seed`, the ``seed``
column of metrics.csv), so an evaluation whose ``seed`` is the seed of the first real episode of the run's last
epoch plays that epoch's episodes again. That is the default (``seed=None``; ``episodes=None``: as many as the
epoch played): for a ``velm`` run, whose shielded episodes leave the agent unchanged, the default evaluation of
the loaded policy reproduces the return, unsafe steps and interventions of each of them (proposals are SAC's
deterministic actions, as in training unless ``stochastic_exploration`` was on). A ``sac`` run's episodes were
played while its agent learned; the final agent plays other actions.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import gymnasium as gym
import numpy as np

from velm.deploy.policy import DeployedPolicy, load
from velm.deploy.wrapper import ShieldedActionWrapper
from velm.errors import ConfigError
from velm.train.episodes import run_episode
from velm.train.userenv import EnvSource

__all__ = ["EvalEpisode", "EvalResult", "evaluate", "replay_seeds", "real_env"]


@dataclass
class EvalEpisode:
    """One evaluation episode: its seed, counters and trajectory."""

    seed: int
    ret: float
    unsafe_steps: int
    steps: int
    interventions: int
    model_outside: int
    unproven_fallbacks: int
    states: np.ndarray          # (steps + 1, n): the visited states, the initial one first
    actions: np.ndarray         # (steps, m): the actions played
    intervened: np.ndarray      # (steps,) bool: where the shield replaced the proposal

    def as_dict(self) -> dict:
        return {"seed": self.seed, "return": self.ret, "unsafe_steps": self.unsafe_steps, "steps": self.steps,
                "interventions": self.interventions, "model_outside": self.model_outside,
                "unproven_fallbacks": self.unproven_fallbacks}


@dataclass
class EvalResult:
    """The episodes of one evaluation and their summary."""

    run_dir: Path
    method: str
    shielded: bool
    shield_epoch: int | None            # the epoch whose shield played (None: unshielded)
    replayed_epoch: int | None          # the run's epoch whose episodes' seeds these are (None: other seeds)
    episodes: list[EvalEpisode] = field(default_factory=list)

    @property
    def seeds(self) -> list[int]:
        return [e.seed for e in self.episodes]

    @property
    def returns(self) -> np.ndarray:
        return np.array([e.ret for e in self.episodes], dtype=float)

    @property
    def return_mean(self) -> float:
        return float(self.returns.mean()) if self.episodes else float("nan")

    @property
    def return_std(self) -> float:
        """The standard deviation of the returns over the episodes (population, ddof 0)."""
        return float(self.returns.std()) if self.episodes else float("nan")

    @property
    def steps(self) -> int:
        return sum(e.steps for e in self.episodes)

    @property
    def unsafe_steps(self) -> int:
        return sum(e.unsafe_steps for e in self.episodes)

    @property
    def unsafe_episodes(self) -> int:
        """Episodes with at least one unsafe step."""
        return sum(e.unsafe_steps > 0 for e in self.episodes)

    @property
    def interventions(self) -> int:
        return sum(e.interventions for e in self.episodes)

    @property
    def intervention_rate(self) -> float:
        """Interventions per step, over all episodes."""
        return self.interventions / self.steps if self.steps else 0.0

    @property
    def model_outside(self) -> int:
        return sum(e.model_outside for e in self.episodes)

    @property
    def unproven_fallbacks(self) -> int:
        return sum(e.unproven_fallbacks for e in self.episodes)

    def summary(self) -> dict:
        """Plain data: what ``velm eval`` prints."""
        return {"run_dir": str(self.run_dir), "method": self.method, "shielded": self.shielded,
                "shield_epoch": self.shield_epoch, "replayed_epoch": self.replayed_epoch,
                "episodes": len(self.episodes), "seeds": self.seeds, "return_mean": self.return_mean,
                "return_std": self.return_std, "steps": self.steps, "unsafe_steps": self.unsafe_steps,
                "unsafe_episodes": self.unsafe_episodes, "interventions": self.interventions,
                "intervention_rate": self.intervention_rate, "model_outside": self.model_outside,
                "unproven_fallbacks": self.unproven_fallbacks}


def replay_seeds(policy: DeployedPolicy) -> tuple[int | None, list[int]]:
    """The run's last epoch that played real episodes, and the seeds of those episodes (``(None, [])``: none)."""
    return policy.run_files.last_epoch_episodes()


def real_env(policy: DeployedPolicy, env: EnvSource | None = None) -> gym.Env:
    """The run's real environment: its card's own dynamics, or for a problem card the user's environment
    (``env``, else the SPEC saved in the run's config) seen through the card."""
    card, saved = policy.card, policy.config.env
    if card.has_dynamics:
        if env is not None:
            raise ConfigError(f"{policy.run_dir} is a run of the card {card.name!r}, whose own dynamics are its "
                              "environment; it takes no env")
        from velm.benchmarks import make

        return make(card)
    if env is None and not saved:
        raise ConfigError(f"{policy.run_dir} trained the problem card {card.name!r} on an environment given as a "
                          "Python object; pass it again: evaluate(run, env=...) or velm eval RUN --env SPEC")
    from velm.train.driver import problem_env

    return problem_env(card, saved if env is None else env)


def evaluate(policy_or_run: DeployedPolicy | str | Path, episodes: int | None = None, seed: int | None = None,
             unshielded: bool = False, *, env: EnvSource | None = None, epoch: int | None = None) -> EvalResult:
    """Run a policy (or the run directory ``velm.load`` reads) in the real environment for ``episodes``
    episodes, episode ``i`` reset with seed ``seed + i``; counted as training counts real episodes (return,
    unsafe steps, shield interventions, states outside the model's F).

    ``seed=None``: the seed of the first real episode of the run's last epoch (with ``episodes=None``, as many
    episodes as that epoch had: the run's last-epoch episodes again). ``unshielded``: the agent's own actions,
    for comparison. ``env``: the environment of a problem-card run (default: the SPEC saved with the run).
    ``epoch``: the epoch whose shield :func:`~velm.deploy.load` uses, when given a run directory."""
    if isinstance(policy_or_run, DeployedPolicy):
        if epoch is not None:
            raise ConfigError("epoch= chooses the shield when loading a run directory; this policy is loaded already")
        policy = policy_or_run.unshielded() if unshielded else policy_or_run
    else:
        policy = load(policy_or_run, epoch=epoch, shielded=False if unshielded else None)
    last_epoch, last_seeds = replay_seeds(policy)
    if not last_seeds and (seed is None or episodes is None):
        raise ConfigError(f"{policy.run_dir} has no committed real episode to take the default seed and number of "
                          "episodes from: give both (velm eval RUN --episodes N --seed S)")
    first = last_seeds[0] if seed is None else int(seed)
    n = len(last_seeds) if episodes is None else int(episodes)
    if n < 1:
        raise ConfigError(f"episodes must be at least 1, got {n}")
    seeds = [first + i for i in range(n)]
    replayed = last_epoch if seeds == last_seeds else None
    result = EvalResult(policy.run_dir, policy.method, policy.shielded, policy.epoch, replayed)
    real = real_env(policy, env)
    wrapped = ShieldedActionWrapper(real, policy)
    try:
        with _torch_threads(policy.config.torch_threads):
            for i, s in enumerate(seeds):
                result.episodes.append(_episode(wrapped, policy, s, i))
    finally:
        if not isinstance(env, gym.Env):    # made here (an env object given by the caller stays open)
            real.close()
    return result


def _episode(env: ShieldedActionWrapper, policy: DeployedPolicy, seed: int, index: int) -> EvalEpisode:
    """One episode: the agent proposes, the wrapper plays what the shield lets through."""
    flags: list[bool] = []
    unproven = [0]

    def on_step(s, a, s2, t, info) -> None:
        flags.append(bool(info["intervened"]))
        unproven[0] += int(info["unproven_fallback"])

    ep = run_episode(env, lambda s, t: policy.propose(s), seed, index, on_step=on_step)
    tr = ep.transitions
    states = np.vstack([tr.states, tr.next_states[-1:]]) if len(tr) else np.zeros((0, policy.card.n_state))
    return EvalEpisode(seed, ep.ret, ep.unsafe_steps, ep.steps, ep.interventions, ep.model_outside, unproven[0],
                       states, np.asarray(tr.actions, dtype=float), np.array(flags, dtype=bool))


@contextmanager
def _torch_threads(threads: int) -> Iterator[None]:
    """torch's thread count set to the run's (the agent's actions then come out as in training), then restored."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)
