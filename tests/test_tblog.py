"""TensorBoard logging: the safety scalars land in an event file next to SB3's own."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from velm.errors import ConfigError
from velm.train.tblog import EPISODE_SCALARS, RunLogger


def _scalars(folder: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    files = list(folder.rglob("events.out.tfevents.*"))
    assert files, f"no event file under {folder}"
    out: dict[str, list[tuple[int, float]]] = {}
    for f in files:
        acc = EventAccumulator(str(f))
        acc.Reload()
        for tag in acc.Tags()["scalars"]:
            out.setdefault(tag, []).extend((e.step, e.value) for e in acc.Scalars(tag))
    return out


def test_episode_and_epoch_scalars_are_written(tmp_path):
    lg = RunLogger(tmp_path / "tb", ["tensorboard", "csv"])
    lg.episode({"episode": "0", "return": "-9.5", "unsafe_steps": "2", "cumulative_unsafe_steps": "2",
                "interventions": "0", "intervention_rate": "0.0", "model_outside": "0"}, real_steps=100)
    lg.episode({"return": "-4.0", "unsafe_steps": "0", "cumulative_unsafe_steps": "2", "interventions": "7",
                "intervention_rate": "0.07", "model_outside": "1"}, real_steps=200)
    lg.epoch({"verification": "verified", "eps_max": "1e-3", "delta_model": "0.03", "theorem1_bound": "0.05",
              "imitation_loss": "", "model_seconds": "1.5"}, real_steps=200)
    lg.epoch({"verification": "n/a", "eps_max": ""}, real_steps=300)
    lg.close()
    sc = _scalars(tmp_path / "tb")
    assert sc["real/return"] == [(100, -9.5), (200, -4.0)]
    assert sc["safety/cumulative_unsafe_steps"] == [(100, 2.0), (200, 2.0)]
    assert sc["safety/interventions"][-1] == (200, 7.0)
    assert sc["verify/verified"] == [(200, 1.0)]
    assert sc["model/eps_max"] == [(200, pytest.approx(1e-3))]
    assert sc["verify/theorem1_bound"] == [(200, pytest.approx(0.05))]
    assert "verify/imitation_loss" not in sc  # an empty cell is not a zero
    rows = list(csv.DictReader(open(tmp_path / "tb" / "progress.csv")))
    assert len(rows) == 3 and float(rows[0]["real/return"]) == -9.5


def test_bad_format_and_unwritable_folder(tmp_path):
    with pytest.raises(ConfigError, match="unknown log format"):
        RunLogger(tmp_path / "x", ["stdout"])
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(ConfigError, match="cannot create the log directory"):
        RunLogger(f / "sub", ["csv"])
