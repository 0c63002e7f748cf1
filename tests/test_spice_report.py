"""``velm report`` with the SPICE baseline (and any other methods): Table 1 shows the measured SPICE column next
to the paper's, Table 2 every method's seconds, and the summary line names every present baseline."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from velm.experiments import report

HEADER = ("episode,epoch,phase,return,unsafe_steps,cumulative_unsafe_steps,steps,interventions,intervention_rate,"
          "model_outside,seed\n")


def _cell(root: Path, method: str, seed: int, unsafe: int, rate: float | None, us: float | None) -> None:
    d = root / "cells" / f"pendulum-{method}-s{seed}"
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"config": {"method": method, "seed": seed},
                                               "card": {"name": "pendulum"}}))
    (d / "summary.json").write_text(json.dumps({
        "final_return": -2.0, "unsafe_random_phase": 0, "unsafe_after_random": unsafe, "intervention_rate": rate,
        "model_seconds": 1.0, "network_seconds": 2.0, "shield_seconds": 0.5, "verified_epochs": 0,
        "failed_epochs": 0, "model_outside": 0, "unsafe_total": unsafe}))
    (d / "metrics.csv").write_text(HEADER + "0,0,random,-3.0,0,0,10,0,0.0,0,0\n"
                                   f"1,1,shielded,-2.0,{unsafe},{unsafe},10,{int(10 * (rate or 0))},{rate or 0},0,1\n")
    (d / "epochs.csv").write_text("epoch,model_seconds,network_seconds,shield_seconds,verification\n0,,,,n/a\n")
    events = [{"event": "start"}]
    if us is not None:
        events += [{"event": "shield_stats", "steps": 10, "mean_step_us": us},
                   {"event": "shield_stats", "steps": 30, "mean_step_us": 2 * us}]
    (d / "events.jsonl").write_text("\n".join(json.dumps(e) for e in events) + "\n")


def test_table1_has_our_spice_column_and_the_summary_names_every_baseline(tmp_path):
    for seed in (0, 1):
        _cell(tmp_path, "velm", seed, unsafe=1, rate=0.1 + 0.2 * seed, us=40.0)
        _cell(tmp_path, "spice", seed, unsafe=4, rate=0.3, us=400.0)
        _cell(tmp_path, "sac", seed, unsafe=10, rate=None, us=None)
        _cell(tmp_path, "mbppo_lag", seed, unsafe=20, rate=None, us=None)
    text = report(tmp_path).read_text()
    t1 = text.split("## Table 1")[1].split("## Table 2")[0]
    # velm here, spice here, the paper's VELM and SPICE, then us/step (weighted by steps: (10*u + 30*2u) / 40)
    assert "| pendulum | 0.2 [0.1, 0.3] | 0.3 [0.3, 0.3] | 0.07 | 0 | 70 [70, 70] | 700 [700, 700] |" in t1
    rows = list(csv.DictReader(open(tmp_path / "table1.csv")))
    assert rows == [{"benchmark": "pendulum", "velm_intervention_rate": "0.2 [0.1, 0.3]",
                     "spice_intervention_rate": "0.3 [0.3, 0.3]", "paper_velm": "0.07", "paper_spice": "0.0",
                     "velm_shield_us_per_step": "70 [70, 70]", "spice_shield_us_per_step": "700 [700, 700]"}]
    line = next(x for x in text.splitlines() if x.startswith("- **velm**"))
    assert "75.0% fewer unsafe steps than spice" in line and "95.0% fewer unsafe steps than mbppo_lag" in line
    assert "90.0% fewer unsafe steps than sac" in line
    t2 = text.split("## Table 2")[1].split("## Figures")[0]
    assert all(f"| pendulum | {m} |" in t2 for m in ("velm", "spice", "sac", "mbppo_lag"))
    assert {r["method"] for r in csv.DictReader(open(tmp_path / "table2.csv"))} == {"velm", "spice", "sac",
                                                                                      "mbppo_lag"}
    assert (tmp_path / "figure4.png").stat().st_size > 0 and (tmp_path / "figure5.png").stat().st_size > 0
    assert "methods velm, mbppo_lag, sac, spice" in text


def test_table1_without_spice_cells_shows_a_dash(tmp_path):
    _cell(tmp_path, "velm", 0, unsafe=0, rate=0.2, us=50.0)
    t1 = report(tmp_path).read_text().split("## Table 1")[1]
    assert "| pendulum | 0.2 | – | 0.07 | 0 | 87.5 | – |" in t1      # (10 * 50 + 30 * 100) / 40
