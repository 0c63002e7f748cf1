"""Many runs: benchmarks × seeds × methods, in parallel here or on a Ray cluster; aggregated reports."""

from velm.experiments.grid import Cell, Grid, grid_from_dict, load_grid
from velm.experiments.report import report
from velm.experiments.runner import ExperimentResult, cell_finished, run

__all__ = ["Cell", "Grid", "ExperimentResult", "cell_finished", "grid_from_dict", "load_grid", "report", "run"]
