"""velm report on cells whose files are damaged: the cell is left out and named, never a traceback."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from velm.errors import ConfigError
from velm.experiments import report

CELL_FILES = {
    "config.json": '{"config": {"method": "velm", "seed": 0}, "card": {"name": "pendulum"}}',
    "summary.json": '{"final_return": -2.5, "unsafe_random_phase": 0, "unsafe_after_random": 0, '
                    '"intervention_rate": 0.1, "model_seconds": 1.0, "network_seconds": 2.0, "shield_seconds": 0.5, '
                    '"verified_epochs": 1, "failed_epochs": 0, "model_outside": 0, "unsafe_total": 0}',
    "metrics.csv": "episode,epoch,phase,return,unsafe_steps,cumulative_unsafe_steps,steps,interventions,"
                   "intervention_rate,model_outside,seed\n0,0,random,-3.0,0,0,10,0,0.0,0,0\n"
                   "1,1,shielded,-2.5,0,0,10,1,0.1,0,1\n",
    "epochs.csv": "epoch,model_seconds,network_seconds,shield_seconds,verification\n0,,,,n/a\n1,1.0,2.0,0.5,verified\n",
}


def _experiment(root: Path, damage: tuple[str, str] | None) -> Path:
    for k, name in enumerate(("pendulum-velm-s0", "pendulum-velm-s1")):
        d = root / "cells" / name
        d.mkdir(parents=True)
        for f, text in CELL_FILES.items():
            (d / f).write_text(text.replace('"seed": 0', f'"seed": {k}'))
    if damage is not None:
        f, text = damage
        (root / "cells" / "pendulum-velm-s1" / f).write_bytes(text.encode("latin-1"))
    return root


@pytest.mark.parametrize("damage", [
    ("summary.json", "{not json"), ("summary.json", '{"final_return": 1}'), ("config.json", "\xff\xfe\x00"),
    ("config.json", '{"config": {}}'), ("metrics.csv", "episode,return\n0,abc\n"), ("metrics.csv", "episode\n0\n"),
])
def test_a_damaged_cell_is_left_out_and_named(tmp_path, damage):
    out = report(_experiment(tmp_path, damage))
    text = out.read_text()
    assert "left out because their files could not be read" in text and "pendulum-velm-s1" in text
    assert "1 finished runs" in text


def test_no_readable_cell_is_an_error(tmp_path):
    _experiment(tmp_path, ("summary.json", "{"))
    shutil.rmtree(tmp_path / "cells" / "pendulum-velm-s0")
    with pytest.raises(ConfigError, match="no finished cells"):
        report(tmp_path)
