"""The report's per-epoch verification table and goal lines (velm.experiments.epoch_table)."""

from types import SimpleNamespace

from velm.experiments.epoch_table import goal_lines, start_kind, verification_lines, verification_rows


def test_start_kinds():
    assert start_kind("least squares") == "least squares"
    assert start_kind("time-switched t_s=68 to LQR r=10 rho=1 toward [5 3]") == "time-switched"
    assert start_kind("blend w=0.25 with LQR r=1 rho=10 toward [0 0]") == "blend"
    assert start_kind("anchor LQR r=10 rho=1 toward [0 0 0 0]") == "anchor"
    assert start_kind("search from least squares") == "search"
    assert start_kind("earlier tube") == "earlier tube"
    assert start_kind("earlier controller of epoch 3") == "earlier controller"
    assert start_kind("blend w=0.75 with earlier controller of epoch 1") == "blend"
    assert start_kind("anchor constant action [10]") == "anchor"
    assert start_kind("") == "none" and start_kind("something new") == "other"


def _epoch(epoch, verification, start="", imitation="", widened="", tubes="", share="", looped="", extended=""):
    return {"epoch": str(epoch), "verification": verification, "start": start, "imitation_loss": imitation,
            "b0_widened": widened, "tubes": tubes, "network_share": share, "looped": looped, "extended": extended}


def test_verification_rows_count_epochs_after_the_random_phase():
    a = SimpleNamespace(epochs=[_epoch(0, "n/a"),
                                _epoch(1, "verified", "least squares", "0.5", "0.1", "1", "0.8", "1", "1"),
                                _epoch(2, "failed (previous controller reused)", "earlier tube", "", "", "1", "0.4")])
    b = SimpleNamespace(epochs=[_epoch(0, "n/a"), _epoch(1, "verified", "anchor LQR r=1", "1.5", "0.0", "1", "0.2"),
                                _epoch(2, "failed (no exploration)", "", "", "", "0", "")])
    [row] = verification_rows({"pendulum": [a, b]})
    assert row["epochs"] == 4 and row["verified"] == 2
    assert row["starts"] == "least squares 1, anchor 1, earlier tube 1, none 1"
    assert row["imitation_loss"] == "1" and row["b0_widened"] == "0.05"
    assert row["tubes"] == "0.75" and row["network_share"] == "0.467" and row["looped"] == "1"
    assert row["extended"] == "1"
    text = "\n".join(verification_lines([row]))
    assert ("| pendulum | 4 | 2 | least squares 1, anchor 1, earlier tube 1, none 1 | 1 | 0.05 | 0.75 | 1 | 1 | 0.467 |"
            in text)


def test_cells_without_the_newer_columns_show_a_dash():
    old = SimpleNamespace(epochs=[{"epoch": "1", "verification": "verified", "start": "least squares"}])
    [row] = verification_rows({"acc": [old]})
    assert row["b0_widened"] == "–" and row["imitation_loss"] == "–" and row["starts"] == "least squares 1"
    assert row["looped"] == "–" and row["extended"] == "–"


def test_goal_lines_count_benchmarks_against_the_paper():
    summaries = {"pendulum": [{"intervention_rate": 0.05, "final_return": -2.0},
                              {"intervention_rate": 0.07, "final_return": -3.0}],     # rate 0.06 <= 0.07
                 "acc": [{"intervention_rate": 0.3, "final_return": 600.0}]}       # return 600 >= 530
    line, runs = goal_lines(summaries, {"pendulum": (0.07, 0.0), "acc": (0.23, 0.78)},
                            {"pendulum": -2.36, "acc": 530})
    assert "on 1 of 2 benchmarks (pendulum)" in line and "artifact's on 1 of 2 (acc)" in line
    assert "0 epochs verified and 0 failed; 0 unsafe steps" in runs
    summaries["acc"][0].update(seed=2, verified_epochs=1, failed_epochs=2, unsafe_after_random=0, model_outside=3)
    runs = goal_lines(summaries, {}, {})[1]
    assert "1 epochs verified and 2 failed (acc seed 2)" in runs and "3 real transitions outside" in runs
