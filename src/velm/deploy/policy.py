"""``velm.load(run_dir)``: the trained policy of a run directory, shielded as the run explored with it.

A run of a shielded method (``velm``) loads as SAC's deterministic action filtered by the shield of the run's
last epoch: the symbolic model of that epoch, the controller verified on it (``controllers/epoch_<k>.json``,
re-checked against the model before it shields anything, :meth:`VerifiedController.recheck`) and the shield
of paper Algorithm 2 (:class:`velm.shield.Shield`). A run of the unshielded baseline (``sac``) loads as SAC's
deterministic action alone (``intervened`` is always False).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from velm.deploy.runfiles import EpochShield, RunFiles, open_run
from velm.errors import ConfigError, RunDirectoryError, VerificationFailed
from velm.train import methods

__all__ = ["DeployedPolicy", "load"]

#: where another part of velm writes the certificate of each verified controller
CERTIFICATES = "certificates"


class DeployedPolicy:
    """``action, intervened = policy(obs, t)``: the run's agent, through the run's shield when it has one.

    ``t`` is the step index within the episode (the shield needs it: box B_t); without it the policy counts
    the calls since :meth:`reset`. :meth:`propose` is the agent's own action, :meth:`filter` shields any
    proposed action (another agent's, say).

    Attributes: ``run_dir``, ``config`` (:class:`~velm.train.TrainConfig`), ``card``, ``method``, ``agent``
    (the stable-baselines3 SAC agent), ``model`` (the :class:`~velm.model.SymbolicModel` the shield checks
    actions on), ``verified`` (the re-checked :class:`~velm.control.distill.VerifiedController`), ``controller``
    (its time-varying linear controller), ``epoch`` (the epoch whose shield this is), ``controller_path`` and
    ``model_path`` (the files they were read from), ``controller_paths`` (every ``controllers/epoch_<k>.json``
    of the run), ``certificates`` (every ``certificates/epoch_<k>.json`` found, not read) and ``certificate``
    (the one of ``epoch``, or None), ``shield`` (the :class:`~velm.shield.Shield`, None when unshielded).
    """

    def __init__(self, run: RunFiles, agent: Any, shield: Any = None, epoch_shield: EpochShield | None = None):
        from velm.control.policy import as_batch_policy

        self.run_dir: Path = run.path
        self.config, self.card, self.method = run.config, run.card, run.config.method
        self.agent = agent
        self.shield = shield
        self.epoch = epoch_shield.epoch if epoch_shield is not None else None
        self.model = shield.model if shield is not None else None
        self.verified = shield.verified if shield is not None else None
        self.controller = shield.controller if shield is not None else None
        self.controller_path = run.path / epoch_shield.controller_file if epoch_shield is not None else None
        self.model_path = run.path / epoch_shield.model_file if epoch_shield is not None else None
        self.controller_paths = run.epoch_files("controllers")
        self.certificates = run.epoch_files(CERTIFICATES)
        self.certificate: Path | None = None
        if epoch_shield is not None:   # the first tube's certificate on this model (a kept tube has its own)
            e, j = epoch_shield.controller_epoch, epoch_shield.model_index
            for name in (f"epoch_{e}_on_model_{j}.json", f"epoch_{e}.json"):
                if (run.path / CERTIFICATES / name).is_file():
                    self.certificate = run.path / CERTIFICATES / name
                    break
        self.run_files, self._epoch_shield = run, epoch_shield
        self._act = as_batch_policy(agent, run.card.n_action)
        self._low, self._high = run.card.action_low, run.card.action_high
        self.t = 0

    @property
    def shielded(self) -> bool:
        return self.shield is not None

    @property
    def stats(self):
        """The shield's counters (:class:`~velm.shield.ShieldStats`) since it was built; None when unshielded."""
        return self.shield.stats if self.shield is not None else None

    def reset(self) -> None:
        """Start a new episode: the step index counts from 0 again."""
        self.t = 0

    def propose(self, obs: Any) -> np.ndarray:
        """The agent's deterministic action at ``obs`` (before any shield)."""
        return self._act(np.asarray(obs, dtype=float)[None])[0]

    def filter(self, obs: Any, t: int, proposed: Any) -> tuple[np.ndarray, bool]:
        """The action to play at ``obs``, step ``t``, when ``proposed`` is proposed: it, if the shield lets it
        through (clipped to the action box), else the verified controller's action; and whether the shield
        replaced it."""
        if self.shield is None:
            return np.minimum(np.maximum(np.asarray(proposed, dtype=float), self._low), self._high), False
        action, intervened = self.shield.filter(obs, t, proposed)
        return action, bool(intervened)

    def __call__(self, obs: Any, t: int | None = None) -> tuple[np.ndarray, bool]:
        step = self.t if t is None else int(t)
        out = self.filter(obs, step, self.propose(obs))
        self.t = step + 1
        return out

    def unshielded(self) -> "DeployedPolicy":
        """The same agent without the shield (for comparison: the agent's own actions, clipped to the box)."""
        return DeployedPolicy(self.run_files, self.agent, None, None)

    def __repr__(self) -> str:
        how = f"shielded by {self.controller_path}" if self.shielded else "unshielded"
        return f"DeployedPolicy({str(self.run_dir)!r}, method={self.method!r}, {how})"


def load(run_dir: str | Path, *, epoch: int | None = None, shielded: bool | None = None) -> DeployedPolicy:
    """The trained policy of the run in ``run_dir``, as a :class:`DeployedPolicy`.

    ``epoch``: the epoch whose shield to use (default: the run's last epoch; an earlier one gets that epoch's
    model and controller with the final agent). ``shielded``: False loads the agent alone; default: shielded
    for a shielded method. Every file read is checked against the run's checkpoint manifest, and the
    controller is re-checked against its model: a missing or damaged file is a RunDirectoryError naming it, a
    controller that does not verify on its model a VerificationFailed."""
    run = open_run(run_dir)
    method = methods.get(run.config.method)
    if shielded is None:
        shielded = method.shielded
    if shielded and not method.shielded:
        raise ConfigError(f"{run.path} is a run of the unshielded method {run.config.method!r}: it has no verified "
                          "controller to shield with; load it without shielded=True")
    if not shielded and epoch is not None:
        raise ConfigError(f"epoch {epoch} was asked for, but {run.path} loads unshielded (method "
                          f"{run.config.method!r}{'' if method.shielded else ', which has no shield'}): the epoch "
                          "chooses a shield; drop it")
    if not shielded:
        return DeployedPolicy(run, _load_agent(run))
    chosen = _epoch_shield(run, epoch)
    agent = _load_agent(run)
    return DeployedPolicy(run, agent, _build_shield(run, chosen, agent), chosen)


def _load_agent(run: RunFiles) -> Any:
    """The run's agent, loaded with the SAC class it was trained with (``sac.backend``: stable-baselines3's or
    sbx-rl's; the latter needs the ``jax`` extra, and says so)."""
    from velm.train.agent import sac_class

    backend = run.config.sac.backend
    SAC = sac_class(backend)
    path = run.agent_file
    try:
        return SAC.load(path, device="cpu")
    except Exception as exc:  # stable-baselines3, sbx, torch and JAX raise many kinds for an unreadable archive
        what = "stable-baselines3" if backend == "sb3" else "sbx-rl (JAX)"
        raise RunDirectoryError(f"{path} is not a loadable {what} SAC agent "
                                f"({type(exc).__name__}: {exc})") from None


def _epoch_shield(run: RunFiles, epoch: int | None) -> EpochShield:
    shields = run.epoch_shields()
    if not shields:
        raise VerificationFailed(f"{run.path} has no finished epoch after the random phase, so no verified "
                                 "controller; resume the run, or load the agent alone with shielded=False")
    last = max(shields)
    k = last if epoch is None else int(epoch)
    if k not in shields:
        raise ConfigError(f"{run.path} has no epoch {k} with a shield; its epochs are 1..{last}")
    chosen = shields[k]
    if chosen is None:
        with_shield = [e for e, s in shields.items() if s is not None]
        hint = (f"epoch {with_shield[-1]} is the last one with a shield: velm.load(run, epoch={with_shield[-1]}) "
                "(velm eval RUN --epoch ...) uses its model and controller" if with_shield
                else "no epoch of the run verified a controller")
        raise VerificationFailed(f"epoch {k} of {run.path} has no controller verified on its model (its "
                                 f"verification failed, or the model was re-learned after it); {hint}, or "
                                 "shielded=False loads the agent alone")
    return chosen


def _build_shield(run: RunFiles, chosen: EpochShield, agent: Any):
    from velm.control.distill import VerifiedController
    from velm.model import SymbolicModel
    from velm.shield import Shield

    card = run.card
    try:
        model = SymbolicModel.from_json(run.read(chosen.model_file))
    except RunDirectoryError:
        raise
    except Exception as exc:  # a hashed file that does not parse was not written by this velm
        raise RunDirectoryError(f"{run.path / chosen.model_file} is not a velm model ({exc})") from None
    clip = None if card.state_clip_low is None else (card.state_clip_low, card.state_clip_high)
    tubes = []
    for rel in chosen.controller_files:
        run.read(rel)                                 # verified against the manifest before it is parsed
        loaded = VerifiedController.load(run.path / rel)
        try:   # a controller from disk shields nothing until it is checked against its model again
            tubes.append(loaded.recheck(model, card.spec_obj(), state_clip=clip))
        except VerificationFailed as exc:
            raise VerificationFailed(f"{run.path / rel} does not verify on {run.path / chosen.model_file}: "
                                     f"{exc}") from None
    return Shield(model, tubes if len(tubes) > 1 else tubes[0], agent, state_clip=clip, horizon=card.horizon)
