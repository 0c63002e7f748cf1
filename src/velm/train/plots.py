"""Plots of one run: learning curves (the paper's Figures 4-5) and verified boxes with shielded trajectories
(Figure 3)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

__all__ = ["plot_run", "plot_curves", "plot_boxes", "plot_epoch", "plot_run_dir"]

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


def _slice_states(card, gx: np.ndarray, gy: np.ndarray, i: int, j: int, fixed: np.ndarray) -> np.ndarray:
    """Grid points of the (i, j) plane with the other state variables at ``fixed``."""
    S = np.broadcast_to(fixed, gx.shape + (card.n_state,)).copy()
    S[..., i], S[..., j] = gx, gy
    return S


def _unsafe_grid(card, spec, xlim, ylim, i: int, j: int, fixed: np.ndarray, res: int = 300):
    gx, gy = np.meshgrid(np.linspace(*xlim, res), np.linspace(*ylim, res))
    bad = ~np.asarray(spec.holds(_slice_states(card, gx, gy, i, j, fixed)), dtype=bool)
    return gx, gy, bad


def _context_limits(card, spec, lo: np.ndarray, hi: np.ndarray, i: int, j: int, fixed: np.ndarray):
    """The smallest window around the data (its bounding box grown 1.5x, 3x, 6x, ... up to 200x about its
    centre) in which part of the unsafe slice is visible; None when the unsafe set is not in reach."""
    centre = (lo + hi) / 2
    half = np.maximum((hi - lo) / 2, 1e-3 * np.maximum(1.0, np.abs(centre)))
    for grow in (1.5, 3.0, 6.0, 12.0, 25.0, 50.0, 100.0, 200.0):
        xlim = (centre[0] - grow * half[0], centre[0] + grow * half[0])
        ylim = (centre[1] - grow * half[1], centre[1] + grow * half[1])
        _, _, bad = _unsafe_grid(card, spec, xlim, ylim, i, j, fixed, res=120)
        if bad.any():
            # keep the window but make sure the safe side around the data stays the larger part
            return xlim, ylim
    return None


def _draw_unsafe(ax, card, spec, i: int, j: int, fixed: np.ndarray) -> np.ndarray | None:
    """Shade the unsafe part of the current view and draw the boundary of the safe set as a line."""
    gx, gy, bad = _unsafe_grid(card, spec, ax.get_xlim(), ax.get_ylim(), i, j, fixed)
    if not bad.any():
        return None
    ax.contourf(gx, gy, bad.astype(float), levels=[0.5, 1.5], colors=["#e57373"], alpha=0.4, zorder=0)
    if not bad.all():
        ax.contour(gx, gy, bad.astype(float), levels=[0.5], colors=["#b71c1c"], linewidths=1.2, zorder=1)
    return np.stack([gx[bad], gy[bad]], axis=-1)


def _closest_approach(points: np.ndarray, unsafe_pts: np.ndarray | None) -> float | None:
    """Distance in the plotted plane from the trajectories to the nearest unsafe grid point (None: none seen)."""
    if unsafe_pts is None or len(points) == 0:
        return None
    from scipy.spatial import cKDTree

    d, _ = cKDTree(unsafe_pts).query(points)
    return float(np.min(d))


def plot_boxes(card, boxes: np.ndarray, trajectories: list[np.ndarray], interventions: list[np.ndarray],
               out: Path, title: str, T: np.ndarray | None = None,
               more_tubes: Sequence[tuple[np.ndarray, np.ndarray | None]] = ()) -> Path:
    """The verified sets projected on two state variables, shielded real trajectories, intervention points and
    the safe set's boundary: on the left a view wide enough to show the nearest unsafe region (with the
    closest approach of the trajectories to it), on the right the detail of the sets.

    The shield's sets are {s : T s in B_i} for boxes B_i in coordinates z = T s (T = identity when the
    distillation kept the original coordinates); they are drawn as the projections of those parallelotopes.
    ``more_tubes`` are the shield's other tubes, (boxes, T) each: the plot shows the union of all tubes' sets.
    A trajectory's steps without a marker are the network's own actions; a marker is an intervention.
    When the formula involves more than the two plotted variables, the unsafe region drawn is the slice
    with the other state variables at the centre of the first set."""
    plt = _mpl()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Polygon

    i, j = _projection_dims(card)
    spec = card.spec_obj()
    boxes = np.asarray(boxes, dtype=float)
    polys = _set_polygons(boxes, T, i, j)
    for more_boxes, more_T in more_tubes:
        polys += _set_polygons(np.asarray(more_boxes, dtype=float), more_T, i, j)
    n_tubes = 1 + len(more_tubes)
    s_centre = np.mean(np.asarray(polys[0]), axis=0) if polys else np.zeros(2)
    B0 = boxes[0]
    z0 = B0.mean(axis=1)
    fixed = z0 if T is None else np.linalg.solve(T, z0)
    fixed = np.asarray(fixed, dtype=float)
    fixed[i], fixed[j] = s_centre
    pts = [p for p in polys] + [np.asarray(t)[:, [i, j]] for t in trajectories]
    allp = np.concatenate(pts) if pts else np.zeros((1, 2))
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    involved = set()
    for atom in spec.atoms:
        involved |= {str(s) for s in atom.expr.free_symbols}
    sliced = not involved <= {card.state_names[i], card.state_names[j]}
    context = _context_limits(card, spec, lo, hi, i, j, fixed)

    panels = 2 if context is not None else 1
    fig, axes = plt.subplots(1, panels, figsize=(5.6 * panels, 5.0), dpi=110, squeeze=False)
    axes = axes[0]
    closest = None
    for p, ax in enumerate(axes):
        for poly in polys:
            ax.add_patch(Polygon(poly, closed=True, fc="#9ee09e", ec="none", alpha=0.35, zorder=2))
        ax.add_patch(Polygon(polys[0], closed=True, fc="none", ec="#2e7d32", lw=1.0, zorder=3))
        for traj, iv in zip(trajectories, interventions):
            traj = np.asarray(traj)
            ax.plot(traj[:, i], traj[:, j], "-", lw=0.9, color="#1f77b4", zorder=4)
            iv = np.asarray(iv, dtype=bool)
            if np.any(iv):
                ax.plot(traj[:-1][iv, i], traj[:-1][iv, j], "o", ms=3.5, color="#ffb000", mec="#8a6100",
                        mew=0.4, zorder=5)
        if p == 0 and context is not None:
            ax.set_xlim(*context[0])
            ax.set_ylim(*context[1])
            ax.set_title("whole picture: verified sets and the unsafe set", fontsize=9)
        else:
            pad_x, pad_y = 0.05 * max(hi[0] - lo[0], 1e-9), 0.05 * max(hi[1] - lo[1], 1e-9)
            ax.set_xlim(lo[0] - pad_x, hi[0] + pad_x)
            ax.set_ylim(lo[1] - pad_y, hi[1] + pad_y)
            ax.set_title("detail: the verified sets" if panels == 2 else "verified sets (no unsafe state nearby)",
                         fontsize=9)
        unsafe_pts = _draw_unsafe(ax, card, spec, i, j, fixed)
        if p == 0 and trajectories:
            closest = _closest_approach(np.concatenate([np.asarray(t)[:, [i, j]] for t in trajectories]), unsafe_pts)
        ax.set_xlabel(card.state_names[i])
        ax.set_ylabel(card.state_names[j])
    any_iv = any(np.any(np.asarray(iv, dtype=bool)) for iv in interventions)
    n_iv = int(sum(int(np.sum(np.asarray(iv, dtype=bool))) for iv in interventions))
    n_steps = int(sum(len(np.asarray(iv)) for iv in interventions))
    sets_label = "verified sets (inductive)" if n_tubes == 1 else f"verified sets: union of {n_tubes} tubes"
    handles = [Patch(fc="#9ee09e", alpha=0.6, label=sets_label),
               Patch(fc="none", ec="#2e7d32", label="B_0 of the first tube (holds the initial states)"),
               Line2D([], [], color="#1f77b4", lw=0.9, label="shielded real episodes (network's actions)")]
    if any_iv:
        handles.append(Line2D([], [], ls="none", marker="o", ms=4, color="#ffb000", mec="#8a6100",
                              label=f"shield interventions ({n_iv} of {n_steps} steps)"))
    else:
        handles.append(Line2D([], [], ls="none", label=f"no shield intervention ({n_steps} steps)"))
    unsafe_label = "unsafe" + (" (slice: other states at B_0's centre)" if sliced else "")
    handles += [Patch(fc="#e57373", alpha=0.5, label=unsafe_label),
                Line2D([], [], color="#b71c1c", lw=1.2, label="boundary of the safe set")]
    if closest is not None:
        handles.append(Line2D([], [], ls="none", label=f"closest approach to unsafe (in this plane): {closest:.3g}"))
    fig.legend(handles=handles, loc="lower center", ncol=3, frameon=False, fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.12, 1, 0.95))
    fig.savefig(out)
    plt.close(fig)
    return out


def _tube_files(path: Path, e: int) -> list[Path]:
    """The controller files of the tubes epoch ``e`` explored with (``controllers/tubes_epoch_<e>.json``; a run
    without that file: the epoch's own controller), those that exist, the epoch's own first."""
    import json

    listing = path / "controllers" / f"tubes_epoch_{e}.json"
    epochs = [e]
    if listing.is_file():
        try:
            epochs = [int(k) for k in json.loads(listing.read_text())["epochs"]]
        except (ValueError, KeyError, TypeError):
            epochs = [e]
    files = [path / "controllers" / f"epoch_{k}.json" for k in epochs]
    return [f for f in files if f.is_file()]


def _epoch_files(path: Path) -> list[tuple[int, list[Path], Path]]:
    """(epoch, controller files of its tubes, trajectory file) for every epoch that has both."""
    out = []
    for traj in sorted((path / "trajectories").glob("epoch_*.npz")):
        try:
            e = int(traj.stem.split("_", 1)[1])
        except ValueError:
            continue
        ctls = _tube_files(path, e)
        if ctls:
            out.append((e, ctls, traj))
    return sorted(out)


def plot_epoch(path: Path, card, epoch: int, out: Path | None = None) -> Path:
    """The verified-set plot of one epoch of the run in ``path`` (from its controller and trajectory files)."""
    from velm.control.distill import VerifiedController
    from velm.errors import ConfigError

    files = {e: (c, t) for e, c, t in _epoch_files(path)}
    if epoch not in files:
        raise ConfigError(f"{path}: no verified controller with shielded trajectories for epoch {epoch}; "
                          f"epochs with both: {sorted(files) or 'none'}")
    ctl_files, traj_file = files[epoch]
    tubes = []
    for f in ctl_files:
        verified = VerifiedController.load(f)
        coords = verified.coords
        T = None if coords is None or getattr(coords, "identity", True) else np.asarray(coords.T, dtype=float)
        tubes.append((np.asarray(verified.boxes), T))
    with np.load(traj_file) as z:
        trajs = [z[k] for k in sorted(z.files) if k.startswith("states_")]
        ivs = [z[k] for k in sorted(z.files) if k.startswith("intervened_")]
    out = out or path / "plots" / f"boxes_epoch_{epoch}.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    what = "verified sets" if len(tubes) == 1 else f"union of {len(tubes)} verified tubes"
    return plot_boxes(card, tubes[0][0], trajs, ivs, out,
                      f"{card.name}, epoch {epoch}: {what} and shielded real episodes", T=tubes[0][1],
                      more_tubes=tubes[1:])


def plot_run_dir(path: str | Path, epoch: int | None = None) -> list[Path]:
    """Re-draw the verified-set plot of one epoch (default: every epoch) of a run directory, from its files."""
    import json

    from velm.benchmarks import card_from_dict
    from velm.errors import ConfigError

    path = Path(path)
    try:
        card = card_from_dict(json.loads((path / "config.json").read_text())["card"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"{path}: not a velm run directory (config.json unreadable: {exc})") from exc
    epochs = [e for e, _, _ in _epoch_files(path)] if epoch is None else [epoch]
    if not epochs:
        raise ConfigError(f"{path}: no epoch with a verified controller and shielded trajectories to plot")
    return [plot_epoch(path, card, e) for e in epochs]


def plot_run(rd, cfg: Any, card: Any) -> list[Path]:
    """All plots of a finished run into ``<run>/plots``: the curves, one verified-set plot per epoch
    (``boxes_epoch_<e>.png``) and the last of them again as ``boxes.png``."""
    out = []
    metrics = rd.rows("metrics.csv")
    if metrics:
        out.append(plot_curves(metrics, rd.path / "plots" / "curves.png", f"{card.name} — {cfg.method}, seed {cfg.seed}"))
    epochs = _epoch_files(rd.path)
    for e, _, _ in epochs:
        out.append(plot_epoch(rd.path, card, e))
    if epochs:
        import shutil

        latest = rd.path / "plots" / "boxes.png"
        shutil.copyfile(out[-1], latest)
        out.append(latest)
    return out
