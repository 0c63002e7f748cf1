"""A finished run directory read for deployment, without writing to it.

Every file read here is checked against the run's checkpoint manifest (:mod:`velm.train.manifest`) first: a
missing, truncated or edited file is a :class:`~velm.errors.RunDirectoryError` naming it. Only what the last
checkpoint committed is used: the rows of metrics.csv and epochs.csv it recorded, and the models, controllers
and agent it hashed (a run still under way, or killed, is read as its last checkpoint left it).

Which shield an epoch explored with follows from the committed rows of epochs.csv: the model of epoch ``k`` is
``models/model_<j>.json`` with ``j + 1`` the number of epochs up to ``k`` that re-learned the model, and its
controllers are the tubes ``controllers/tubes_epoch_<k>.json`` names (the verified controllers of earlier epochs
the run kept, re-checked on that model, newest first); a run without that file explored with
``controllers/epoch_<i>.json`` for the last epoch ``i <= k`` whose controller was verified on that same model (an
epoch that reused a controller explored with it again).
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from velm.benchmarks import Card, card_from_dict
from velm.errors import RunDirectoryError, VelmError
from velm.train import manifest
from velm.train.config import TrainConfig
from velm.train.records import Verification

__all__ = ["RunFiles", "EpochShield", "open_run"]

_CONFIG = "config.json"
_AGENT = "checkpoint/sac.zip"


@dataclass(frozen=True)
class EpochShield:
    """The shield an epoch's real episodes went through: its controller files (the tubes, newest first) and the
    model they are verified on."""

    epoch: int
    controller_epoch: int          # controllers/epoch_<controller_epoch>.json: the first (newest) tube
    model_index: int               # models/model_<model_index>.json
    tube_epochs: tuple[int, ...] = ()   # every tube's controllers/epoch_<e>.json (empty: the first one only)

    @property
    def controller_files(self) -> list[str]:
        return [f"controllers/epoch_{e}.json" for e in (self.tube_epochs or (self.controller_epoch,))]

    @property
    def controller_file(self) -> str:
        return f"controllers/epoch_{self.controller_epoch}.json"

    @property
    def model_file(self) -> str:
        return f"models/model_{self.model_index}.json"


@dataclass(frozen=True)
class RunFiles:
    """The committed content of one run directory."""

    path: Path
    config: TrainConfig
    card: Card
    metrics: list[dict[str, str]]      # the committed rows of metrics.csv (one per real episode)
    epochs: list[dict[str, str]]       # the committed rows of epochs.csv
    _manifest: dict = field(repr=False)

    def read(self, rel: str) -> bytes:
        """The bytes of ``rel``, verified against the checkpoint manifest."""
        return _read(self.path, self._manifest, rel)

    def read_json(self, rel: str) -> Any:
        return _read_json(self.path, self._manifest, rel)

    @property
    def agent_file(self) -> Path:
        """The checkpointed SAC agent, verified (a RunDirectoryError when the run has none)."""
        self.read(_AGENT)
        return self.path / _AGENT

    def epoch_shields(self) -> dict[int, EpochShield | None]:
        """For every committed epoch after the random phase, the shield its real episodes went through (None:
        the epoch had no controller verified on its model)."""
        out: dict[int, EpochShield | None] = {}
        model, current = -1, None
        for row in self.epochs:
            epoch = int(row["epoch"])
            if row.get("relearned") in ("1", "True"):
                model, current = model + 1, None      # a controller is verified for one model only
            verification = row.get("verification", "")
            tubes = self._tubes(epoch) if verification in (Verification.VERIFIED.value,
                                                           Verification.REUSED.value) else None
            if tubes:
                current = EpochShield(epoch, tubes[0], model, tubes)
            elif verification == Verification.VERIFIED.value:
                current = EpochShield(epoch, epoch, model)
            elif verification == Verification.NO_EXPLORATION.value:
                current = None
            if epoch >= 1:
                out[epoch] = None if current is None else EpochShield(epoch, current.controller_epoch, model,
                                                                      current.tube_epochs)
        return out

    def _tubes(self, epoch: int) -> tuple[int, ...]:
        """The epochs of the tubes epoch ``epoch`` explored with (``controllers/tubes_epoch_<epoch>.json``;
        empty when the run did not write it)."""
        rel = f"controllers/tubes_epoch_{epoch}.json"
        if rel not in self._manifest.get("files", {}):
            return ()
        d = self.read_json(rel)
        epochs = d.get("epochs") if isinstance(d, dict) else None
        if not isinstance(epochs, list) or not epochs or not all(isinstance(e, int) and e >= 1 for e in epochs):
            raise RunDirectoryError(f"{self.path / rel} does not name the tubes of epoch {epoch} "
                                    "(expected {\"epochs\": [e, ...]})")
        return tuple(epochs)

    def last_epoch_episodes(self) -> tuple[int | None, list[int]]:
        """The last epoch that played real episodes and the seeds of its episodes (the run's final policy played
        them, for a method whose episodes do not change its agent); ``(None, [])`` for a run without any."""
        if not self.metrics:
            return None, []
        last = self.metrics[-1]["epoch"]
        return int(last), [int(r["seed"]) for r in self.metrics if r["epoch"] == last]

    def epoch_files(self, folder: str) -> list[Path]:
        """The files ``<folder>/epoch_<k>.json`` of the run, in the order of k."""
        d = self.path / folder
        found = [p for p in d.glob("epoch_*.json") if p.stem.removeprefix("epoch_").isdigit()] if d.is_dir() else []
        return sorted(found, key=lambda p: int(p.stem.removeprefix("epoch_")))


def _read(root: Path, m: dict, rel: str) -> bytes:
    entry = m["files"].get(rel)
    if entry is None:
        what = "does not exist" if not (root / rel).exists() else "was written after the run's last checkpoint"
        raise RunDirectoryError(f"{root / rel} {what}: the run's checkpoint does not record it, so it cannot be "
                                "loaded (resume the run to finish it, or load another epoch)")
    manifest.verify_file(root, rel, entry, roll_forward=False)
    return (root / rel).read_bytes()


def _read_json(root: Path, m: dict, rel: str) -> Any:
    try:
        return json.loads(_read(root, m, rel).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RunDirectoryError(f"{root / rel} is not JSON ({exc}); not used") from None


def open_run(path: str | Path) -> RunFiles:
    """The run directory at ``path``, its configuration, card and committed rows checked; nothing is written."""
    root = Path(path)
    if not root.is_dir():
        raise RunDirectoryError(f"{root} is not a directory: give the directory of a velm run (velm train "
                                "prints it at the end)")
    if not (root / _CONFIG).is_file():
        raise RunDirectoryError(f"{root} is not a velm run directory (no {_CONFIG})")
    m = manifest.load(root)
    if m is None:
        raise RunDirectoryError(f"{root} has no checkpoint ({manifest.MANIFEST}): the run was stopped before its "
                                "first epoch ended, so it holds no trained policy; resume it first")
    saved = _read_json(root, m, _CONFIG)
    if not (isinstance(saved, dict) and isinstance(saved.get("config"), dict) and isinstance(saved.get("card"), dict)):
        raise RunDirectoryError(f"{root / _CONFIG} is not a velm run configuration (needs 'config' and 'card')")
    try:
        config = TrainConfig.from_dict(saved["config"])
        card = card_from_dict(saved["card"], str(root / _CONFIG))
    except VelmError as exc:
        raise RunDirectoryError(f"{root / _CONFIG} cannot be used: {exc}") from None
    rows = {}
    for name in manifest.ROW_FILES:
        if name not in m["rows"]:
            raise RunDirectoryError(f"{root / manifest.MANIFEST} does not record the rows of {name}; not used")
        size = manifest.check_rows(root, name, m["rows"][name])
        text = (root / name).read_bytes()[:size].decode("utf-8")
        rows[name] = list(csv.DictReader(io.StringIO(text)))
    return RunFiles(root, config, card, rows["metrics.csv"], rows["epochs.csv"], m)
