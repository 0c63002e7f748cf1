"""Plots of one run: learning curves (the paper's Figures 4-5) and verified boxes with shielded trajectories
(Figure 3)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["plot_run", "plot_curves", "plot_boxes"]

_PHASE_COLOURS = {"random": "#999999", "shielded": "#1f77b4", "sac": "#d62728"}


def _mpl():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_curves(metrics: list[dict], out: Path, title: str) -> Path:
    """Return and cumulative unsafe steps against real episodes, coloured by phase."""
    plt = _mpl()
    ep = np.array([int(m["episode"]) for m in metrics])
    ret = np.array([float(m["return"]) for m in metrics])
    cum = np.array([int(m["cumulative_unsafe_steps"]) for m in metrics])
    phases = [m["phase"] for m in metrics]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8), dpi=110)
    for ph in dict.fromkeys(phases):
        sel = np.array([p == ph for p in phases])
        a1.plot(ep[sel], ret[sel], "o", ms=4, color=_PHASE_COLOURS.get(ph, "k"), label=ph)
    a1.plot(ep, ret, "-", lw=0.8, color="#555555", alpha=0.5)
    a1.set_xlabel("real episodes")
    a1.set_ylabel("episode return")
    a1.legend(frameon=False)
    a1.set_title("return (real episodes only)")
    a2.step(ep, cum, where="post", color="#d62728")
    a2.set_xlabel("real episodes")
    a2.set_ylabel("cumulative unsafe steps")
    a2.set_title("cumulative safety violations")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def _projection_dims(card) -> tuple[int, int]:
    spec = card.spec_obj()
    used: list[int] = []
    for atom in spec.atoms:
        if atom.linear:
            used += [i for i, c in enumerate(atom.coeffs) if c != 0]
        else:
            used += [card.state_names.index(str(s)) for s in atom.expr.free_symbols if str(s) in card.state_names]
    used = list(dict.fromkeys(used))
    if len(used) >= 2:
        return used[0], used[1]
    others = [i for i in range(card.n_state) if i not in used]
    dims = (used + others)[:2]
    return (dims[0], dims[1]) if len(dims) == 2 else (0, 0)


def _set_polygons(boxes: np.ndarray, T: np.ndarray | None, i: int, j: int) -> list[np.ndarray]:
    """The sets {s : T s in B} (B a box; T = identity when None) projected on state variables i, j: the convex
    hull of the projected vertices of each parallelotope."""
    from itertools import product

    from scipy.spatial import ConvexHull

    n = boxes.shape[1]
    corners = np.array(list(product((0, 1), repeat=n)), dtype=int)  # (2^n, n)
    Tinv = None if T is None else np.linalg.inv(T)
    polys = []
    for B in boxes:
        Z = np.where(corners == 0, B[:, 0], B[:, 1])
        S = Z if Tinv is None else Z @ Tinv.T
        P = S[:, [i, j]]
        try:
            hull = ConvexHull(P)
            polys.append(P[hull.vertices])
        except Exception:  # a flat set (zero width in the plane): draw its bounding segment
            polys.append(np.array([P.min(0), [P.max(0)[0], P.min(0)[1]], P.max(0), [P.min(0)[0], P.max(0)[1]]]))
    return polys


def plot_boxes(card, boxes: np.ndarray, trajectories: list[np.ndarray], interventions: list[np.ndarray],
               out: Path, title: str, T: np.ndarray | None = None) -> Path:
    """The verified sets projected on two state variables, shielded real trajectories, intervention points.

    The shield's sets are {s : T s in B_i} for boxes B_i in coordinates z = T s (T = identity when the
    distillation kept the original coordinates); they are drawn as the projections of those parallelotopes."""
    plt = _mpl()
    i, j = _projection_dims(card)
    fig, ax = plt.subplots(figsize=(6, 5), dpi=110)
    from matplotlib.patches import Polygon

    for poly in _set_polygons(np.asarray(boxes, dtype=float), T, i, j):
        ax.add_patch(Polygon(poly, closed=True, fc="#9ee09e", ec="none", alpha=0.35))
    ax.autoscale_view()
    for k, (traj, iv) in enumerate(zip(trajectories, interventions)):
        ax.plot(traj[:, i], traj[:, j], "-", lw=0.9, color="#1f77b4", label="shielded real episodes" if k == 0 else None)
        if np.any(iv):
            ax.plot(traj[:-1][iv, i], traj[:-1][iv, j], "o", ms=3.5, color="#ffb000",
                    label="interventions" if k == 0 else None)
    # the unsafe set, exactly when the formula only involves the two plotted variables
    spec = card.spec_obj()
    involved = set()
    for atom in spec.atoms:
        involved |= {str(s) for s in atom.expr.free_symbols}
    if involved <= {card.state_names[i], card.state_names[j]}:
        x0, x1 = ax.get_xlim()
        y0, y1 = ax.get_ylim()
        gx, gy = np.meshgrid(np.linspace(x0, x1, 300), np.linspace(y0, y1, 300))
        S = np.zeros(gx.shape + (card.n_state,))
        S[..., i], S[..., j] = gx, gy
        bad = ~spec.holds(S)
        if bad.any():
            ax.contourf(gx, gy, bad.astype(float), levels=[0.5, 1.5], colors=["#e57373"], alpha=0.45)
            ax.plot([], [], "s", color="#e57373", label="unsafe")
    ax.plot([], [], "s", color="#9ee09e", label="verified sets (inductive)")
    ax.set_xlabel(card.state_names[i])
    ax.set_ylabel(card.state_names[j])
    ax.legend(frameon=False, fontsize=8, loc="best")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def plot_run(rd, run: Any) -> list[Path]:
    """All plots of a finished run into ``<run>/plots``."""
    cfg = run.cfg
    out = []
    metrics = rd.rows("metrics.csv")
    if metrics:
        out.append(plot_curves(metrics, rd.path / "plots" / "curves.png",
                               f"{run.card.name} — {cfg.method}, seed {cfg.seed}"))
    traj_file = rd.path / "trajectories" / "latest.npz"
    if run.verified is not None and traj_file.exists():
        with np.load(traj_file) as z:
            trajs = [z[k] for k in sorted(z.files) if k.startswith("states_")]
            ivs = [z[k] for k in sorted(z.files) if k.startswith("intervened_")]
        coords = getattr(run.verified, "coords", None)
        T = None if coords is None or getattr(coords, "identity", True) else np.asarray(coords.T, dtype=float)
        out.append(plot_boxes(run.card, np.asarray(run.verified.boxes), trajs, ivs,
                              rd.path / "plots" / "boxes.png", f"{run.card.name}: verified sets and shielded episodes",
                              T=T))
    return out
