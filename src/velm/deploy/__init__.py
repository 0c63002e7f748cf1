"""Deploying a trained run: ``velm.load(run_dir)`` gives its policy, shielded as the run explored with it
(:class:`DeployedPolicy`); :func:`evaluate` runs it in the real environment; :class:`ShieldedActionWrapper` is
the same shield as a Gymnasium wrapper for users who step the environment themselves. See docs/deploy.md."""

from velm.deploy.evaluate import EvalEpisode, EvalResult, evaluate, real_env, replay_seeds
from velm.deploy.policy import DeployedPolicy, load
from velm.deploy.wrapper import ShieldedActionWrapper

__all__ = ["DeployedPolicy", "EvalEpisode", "EvalResult", "ShieldedActionWrapper", "evaluate", "load", "real_env",
           "replay_seeds"]
