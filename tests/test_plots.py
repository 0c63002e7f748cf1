"""Run plots: the verified-set plot shows the safe set's boundary, the interventions and every epoch."""

from __future__ import annotations

import numpy as np
import pytest

from velm.benchmarks import card, names
from velm.errors import ConfigError
from velm.train.plots import _context_limits, _projection_dims, plot_boxes, plot_epoch


def _fake_run(c, rng):
    """Boxes growing from the initial box, two trajectories inside them, some intervention steps."""
    B0 = c.init_box.astype(float)
    H = 12
    widen = np.linspace(0.0, 0.05, H + 1)[:, None]
    boxes = np.stack([B0[:, 0] - widen, B0[:, 1] + widen], axis=-1)
    trajs = [B0[:, 0] + rng.random((H + 1, c.n_state)) * (B0[:, 1] - B0[:, 0]) for _ in range(2)]
    ivs = [np.arange(H) % 3 == 0, np.zeros(H, dtype=bool)]
    return boxes, trajs, ivs


@pytest.mark.parametrize("name", names())
def test_plot_boxes_every_benchmark(tmp_path, name):
    c = card(name)
    boxes, trajs, ivs = _fake_run(c, np.random.default_rng(0))
    out = plot_boxes(c, boxes, trajs, ivs, tmp_path / "b.png", name)
    assert out.is_file() and out.stat().st_size > 10_000


@pytest.mark.parametrize("name", ["pendulum", "acc", "obstacle", "cartpole"])
def test_context_view_reaches_the_unsafe_set(name):
    """The whole-picture panel exists (the unsafe set is found within the growing windows)."""
    c = card(name)
    i, j = _projection_dims(c)
    B0 = c.init_box.astype(float)
    fixed = B0.mean(axis=1)
    lims = _context_limits(c, c.spec_obj(), B0[[i, j], 0], B0[[i, j], 1], i, j, fixed)
    assert lims is not None
    (x0, x1), (y0, y1) = lims
    assert x0 <= B0[i, 0] and x1 >= B0[i, 1] and y0 <= B0[j, 0] and y1 >= B0[j, 1]


def test_plot_epoch_names_the_epochs_it_has(tmp_path):
    (tmp_path / "trajectories").mkdir()
    with pytest.raises(ConfigError, match="epochs with both: none"):
        plot_epoch(tmp_path, card("pendulum"), 3)


def test_velm_plot_draws_every_epoch_of_a_run_directory(tmp_path):
    import json

    from typer.testing import CliRunner

    from velm.cli import app
    from velm.control.distill import VerifiedController
    from velm.control.linear import TimeVaryingLinear

    c = card("pendulum")
    boxes, trajs, ivs = _fake_run(c, np.random.default_rng(1))
    H = boxes.shape[0] - 1
    ctl = TimeVaryingLinear(np.zeros((H, 1, 2)), np.zeros((H, 1)), c.action_low, c.action_high)
    (tmp_path / "controllers").mkdir()
    (tmp_path / "trajectories").mkdir()
    (tmp_path / "config.json").write_text(json.dumps({"config": {}, "card": c.to_dict()}))
    for e in (1, 2):
        VerifiedController(ctl, boxes, np.zeros(H + 1), 0.0).save(tmp_path / "controllers" / f"epoch_{e}.json")
        np.savez(tmp_path / "trajectories" / f"epoch_{e}.npz",
                 **{f"states_{k:03d}": t for k, t in enumerate(trajs)},
                 **{f"intervened_{k:03d}": iv for k, iv in enumerate(ivs)})
    res = CliRunner().invoke(app, ["plot", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "plots" / "boxes_epoch_1.png").is_file() and (tmp_path / "plots" / "boxes_epoch_2.png").is_file()
    res = CliRunner().invoke(app, ["plot", str(tmp_path), "--epoch", "5"])
    assert res.exit_code != 0 and "epochs with both: [1, 2]" in " ".join(res.output.split())
