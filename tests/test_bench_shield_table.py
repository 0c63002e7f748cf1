"""``velm bench shield``'s table: the several-tubes columns only when a row has several tubes."""

import numpy as np

from velm.bench.shield import format_table


def _row(tubes: int) -> dict:
    return {"benchmark": "pendulum", "verified": True, "distill_s": 0.1, "target_s": 0.86, "reach_calls": 202,
            "iterations": 0, "imitation": 1e-17, "intervention_rate": 0.0, "unsafe_steps": 0, "model_outside": 0,
            "unproven_fallbacks": 0, "shield_us": 21.0, "shield_cpu_us": 20.0, "random_intervention_rate": 0.8,
            "random_unsafe_steps": 0, "random_model_outside": 0, "tubes": tubes,
            "tubes_intervention_rate": np.nan if tubes == 1 else 0.0, "tubes_unsafe_steps": -1 if tubes == 1 else 0,
            "tubes_shield_us": np.nan, "tubes_shield_cpu_us": np.nan, "tubes_random_us": np.nan,
            "tubes_random_cpu_us": np.nan}


def test_one_tube_leaves_the_several_tubes_columns_out():
    head, sep, row = format_table([_row(1)]).splitlines()
    assert "all tubes" not in head and "nan" not in row
    assert head.count("|") == sep.count("|") == row.count("|")


def test_several_tubes_have_their_columns():
    head, sep, row = format_table([_row(3)]).splitlines()
    assert "all tubes: intervention rate" in head and head.count("|") == row.count("|") == sep.count("|")
