"""Safe anchors for Algorithm 3: stabilising LQR controllers of the LEARNED model, and blends with theta_LS.

A partly trained pi_NN gives a least-squares controller theta_LS that is often unverifiable, and a random search
with the artifact's small step rarely repairs it within a few iterations. This module supplies other starting
points for the same search: the LQR gains of the model's linearisation at an equilibrium (joint fixed point
(s*, u*) of the model near an operating point) for a geometric range of control weights R = r * I (small r:
aggressive feedback, which noise needs), open-loop constant actions (the centre and the bounds of the action
box), tracking controllers (time-varying LQR about pi_NN's own mean rollout on the model: its actions along
that rollout, plus feedback toward it), and the blends theta_w = (1 - w) theta_LS + w theta_anchor.

Nothing here is trusted: every candidate is verified by the caller (flowpipe, then inductive boxes).
"""

from __future__ import annotations

import logging
from typing import Any, Sequence

import numpy as np
import scipy.optimize

from velm.control.lqr import dlqr, linearise, trajectory_jacobians
from velm.errors import ConfigError

__all__ = ["fixed_point", "lqr_anchors", "tracking_anchors", "constant_anchors", "blend", "time_switched",
           "switch_times", "anchor_label"]

log = logging.getLogger(__name__)


def fixed_point(model: Any, s_guess: np.ndarray, u_guess: np.ndarray, low: np.ndarray, high: np.ndarray,
                tol: float = 1e-8) -> tuple[np.ndarray, np.ndarray] | None:
    """(s*, u*) with f(s*, u*) = s* near (s_guess, u_guess), u* inside [low, high]; None if there is none.

    A learned model rarely has an exact equilibrium at u = 0 (fitted biases), so the action is a free unknown
    too; a small pull toward the guess picks the nearest fixed point when there is a continuum of them.
    """
    n = model.n_state
    s_guess = np.asarray(s_guess, float)
    u_guess = np.clip(np.asarray(u_guess, float), low, high)
    scale_s = np.maximum(np.abs(s_guess), 1.0)
    scale_u = np.maximum(np.asarray(high, float) - np.asarray(low, float), 1e-6)

    def resid(z: np.ndarray) -> np.ndarray:
        s, u = z[:n], z[n:]
        with np.errstate(all="ignore"):
            r = model.predict(s[None], u[None])[0] - s
        return np.concatenate([r, 1e-4 * (s - s_guess) / scale_s, 1e-4 * (u - u_guess) / scale_u])

    z0 = np.concatenate([s_guess, u_guess])
    lb = np.concatenate([np.full(n, -np.inf), low])
    ub = np.concatenate([np.full(n, np.inf), high])
    try:
        sol = scipy.optimize.least_squares(resid, z0, bounds=(lb, ub), xtol=1e-14, ftol=1e-14, max_nfev=200)
    except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
        log.debug("fixed point search failed: %s", exc)
        return None
    # polish without the pull (it biases the fixed point by ~1e-4 of the residual scale)
    try:
        sol = scipy.optimize.least_squares(lambda z: resid(z)[:n], sol.x, bounds=(lb, ub), xtol=1e-15,
                                           ftol=1e-15, gtol=1e-15, max_nfev=50)
    except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
        log.debug("fixed point polish failed: %s", exc)
        return None
    s, u = sol.x[:n], sol.x[n:]
    with np.errstate(all="ignore"):
        err = model.predict(s[None], u[None])[0] - s
    if not np.all(np.isfinite(err)) or np.max(np.abs(err)) > tol * max(1.0, float(np.max(np.abs(s)))):
        return None
    return s, u


def lqr_anchors(model: Any, points: Sequence[np.ndarray], low: np.ndarray, high: np.ndarray, horizon: int,
                weights: Sequence[float], damping: Sequence[float] = (1.0,),
                u_guess: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Constant-gain LQR controllers u = u* - K (s - s*) at fixed points of the model near ``points``.

    R = r * I for r in ``weights``; Q = diag(q) with q_i = rho for the actuated states (rows of the
    linearisation's B that are not 0: the velocities of Euler mechanics) and 1 for the others, for rho in
    ``damping`` (rho > 1 asks for strong velocity feedback, which bounded noise on the velocities needs).
    Returns K (P, H, m, n), b (P, H, m) in the TimeVaryingLinear convention a = K_t s + b_t, and one info dict
    per anchor (``source``: the index of the point it was found near).
    """
    n, m = model.n_state, model.n_action
    low = np.broadcast_to(np.asarray(low, float), (m,))
    high = np.broadcast_to(np.asarray(high, float), (m,))
    u0 = np.clip(np.zeros(m), low, high) if u_guess is None else np.asarray(u_guess, float)
    Ks, bs, infos = [], [], []
    seen: list[np.ndarray] = []
    for source, p in enumerate(points):
        fp = fixed_point(model, np.asarray(p, float), u0, low, high)
        if fp is None:
            log.debug("no fixed point of the model near %s", np.asarray(p).tolist())
            continue
        s_eq, u_eq = fp
        if any(np.allclose(s_eq, q, rtol=1e-6, atol=1e-9) for q in seen):
            continue
        seen.append(s_eq)
        try:
            A, B, _ = linearise(model, s_eq, u_eq)
        except (TypeError, ValueError) as exc:  # a non-differentiable or non-real point
            log.debug("linearisation at %s failed: %s", s_eq.tolist(), exc)
            continue
        actuated = np.any(np.abs(B) > 1e-12 * max(1.0, float(np.max(np.abs(B)))), axis=1)
        for rho, r in ((rho, r) for rho in damping for r in weights):
            Q = np.diag(np.where(actuated, rho, 1.0))
            try:
                G = dlqr(A, B, Q, r * np.eye(m))
            except ConfigError as exc:
                log.debug("no LQR gain at %s, r=%g: %s", s_eq.tolist(), r, exc)
                continue
            if not np.all(np.isfinite(G)):
                continue
            Ks.append(np.broadcast_to(-G, (horizon, m, n)))
            bs.append(np.broadcast_to(u_eq + G @ s_eq, (horizon, m)))
            infos.append({"point": s_eq.tolist(), "u": u_eq.tolist(), "r": float(r), "rho": float(rho),
                          "source": source})
    if not Ks:
        return np.empty((0, horizon, m, n)), np.empty((0, horizon, m)), []
    return np.stack(Ks), np.stack(bs), infos


def tracking_anchors(model: Any, states: np.ndarray, actions: np.ndarray, weights: Sequence[float],
                     damping: Sequence[float] = (1.0,)) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Time-varying LQR controllers that track a nominal trajectory: a_t = u_t + G_t (s - x_t).

    ``states`` (H, n) and ``actions`` (H, m): pi_NN's mean rollout on the model and its (clipped) actions
    there, so along that rollout the controller plays the network's own actions. G_t = -K_t from the
    backward Riccati recursion of the linearisations (A_t, B_t) along it
    (:func:`velm.control.lqr.trajectory_jacobians`), with
    Q = diag(q), q = rho on the actuated states and 1 elsewhere (as in :func:`lqr_anchors`), R = r I, and
    P_H = Q. Returns K (P, H, m, n), b (P, H, m) in the TimeVaryingLinear convention and one info dict per
    anchor (``tracking``: True, ``source``: -2). A recursion that is not finite gives no anchor."""
    X, U = np.asarray(states, float), np.asarray(actions, float)
    H, n = X.shape
    m = U.shape[1]
    if H == 0 or not (np.all(np.isfinite(X)) and np.all(np.isfinite(U))):
        return np.empty((0, H, m, n)), np.empty((0, H, m)), []
    A, B = trajectory_jacobians(model, X, U)
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        log.debug("tracking anchors: the linearisation along the network's rollout is not finite")
        return np.empty((0, H, m, n)), np.empty((0, H, m)), []
    scale = max(1.0, float(np.max(np.abs(B))))
    actuated = np.any(np.abs(B) > 1e-12 * scale, axis=(0, 2))
    Ks, bs, infos = [], [], []
    for rho, r in ((rho, r) for rho in damping for r in weights):
        Q = np.diag(np.where(actuated, rho, 1.0))
        R = r * np.eye(m)
        P, G = Q.copy(), np.empty((H, m, n))
        try:
            with np.errstate(all="ignore"):
                for t in range(H - 1, -1, -1):
                    BtP = B[t].T @ P
                    G[t] = np.linalg.solve(R + BtP @ B[t], BtP @ A[t])
                    P = Q + A[t].T @ P @ (A[t] - B[t] @ G[t])
                    P = 0.5 * (P + P.T)
        except np.linalg.LinAlgError as exc:
            log.debug("tracking anchor r=%g rho=%g: %s", r, rho, exc)
            continue
        if not np.all(np.isfinite(G)):
            continue
        Ks.append(-G)
        bs.append(U + np.einsum("hmn,hn->hm", G, X))
        infos.append({"tracking": True, "r": float(r), "rho": float(rho), "source": -2})
    if not Ks:
        return np.empty((0, H, m, n)), np.empty((0, H, m)), []
    return np.stack(Ks), np.stack(bs), infos


def constant_anchors(low: np.ndarray, high: np.ndarray, horizon: int, n_state: int
                     ) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Open-loop anchors a_t = c: c the centre of the action box, and for each action k, c with action k at its
    low and at its high bound (the others at the centre); actions with an infinite bound are left out of that.
    Returns K (P, H, m, n) (zeros), b (P, H, m) and an info dict per anchor, like :func:`lqr_anchors`."""
    low, high = np.asarray(low, float), np.asarray(high, float)
    finite = np.isfinite(low) & np.isfinite(high)
    centre = np.where(finite, 0.5 * (low + high), np.clip(0.0, low, high))
    values = [centre]
    for k in np.flatnonzero(finite):
        for bound in (low[k], high[k]):
            c = centre.copy()
            c[k] = bound
            values.append(c)
    m = len(low)
    K = np.zeros((len(values), horizon, m, n_state))
    b = np.stack([np.broadcast_to(c, (horizon, m)) for c in values])
    return K, b, [{"constant": c.tolist(), "source": -1} for c in values]


def blend(theta_ls: np.ndarray, anchors: np.ndarray, ws: Sequence[float]) -> tuple[np.ndarray, list[tuple]]:
    """theta_w = (1 - w) theta_LS + w theta_a for every anchor a and w in ``ws``; theta_LS itself first, once.

    Returns (C, d) candidates and a label (anchor index or -1, w) per row."""
    rows = [theta_ls]
    labels: list[tuple] = [(-1, 0.0)]
    for a, theta_a in enumerate(anchors):
        for w in ws:
            if w <= 0.0:
                continue
            rows.append((1.0 - w) * theta_ls + w * theta_a)
            labels.append((a, float(w)))
    return np.stack(rows), labels


def switch_times(horizon: int, safe_prefix: int, fractions: Sequence[float]) -> list[int]:
    """Candidate switch times, largest first: ``round(f * safe_prefix)`` and ``round(f * horizon)`` for f in
    ``fractions``, clamped to min(safe_prefix, horizon - 1) (the fit's boxes 1..t_s must be safe, so a switch
    after its first unsafe box cannot verify); none below 1."""
    top = min(int(safe_prefix), int(horizon) - 1)
    out = {min(int(round(f * base)), top) for f in fractions for base in (safe_prefix, horizon)}
    return sorted((t for t in out if t >= 1), reverse=True)


def time_switched(K_ls: np.ndarray, b_ls: np.ndarray, Ka: np.ndarray, ba: np.ndarray,
                  times: Sequence[int]) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int]]]:
    """Controllers that follow the fit (K_ls, b_ls: (H, m, n), (H, m)) for t < t_s and anchor a from t_s on,
    for every t_s in ``times`` and anchor a of Ka (P, H, m, n), ba (P, H, m); still time-varying linear
    controllers, so they are verified like any other. Returns K (Q, H, m, n), b (Q, H, m) and (t_s, a) per row,
    in the order of ``times`` (then anchors)."""
    Ks, bs, labels = [], [], []
    for t_s in times:
        for a in range(len(Ka)):
            Ks.append(np.concatenate([K_ls[:t_s], Ka[a][t_s:]]))
            bs.append(np.concatenate([b_ls[:t_s], ba[a][t_s:]]))
            labels.append((int(t_s), a))
    H, m, n = K_ls.shape
    if not Ks:
        return np.empty((0, H, m, n)), np.empty((0, H, m)), []
    return np.stack(Ks), np.stack(bs), labels


def anchor_label(info: dict) -> str:
    """A short, comma-free description of an anchor (for ``start`` and epochs.csv)."""
    if "earlier" in info:
        return f"earlier controller of epoch {info['earlier']}"
    if "tracking" in info:
        return f"tracking LQR r={info['r']:g} rho={info['rho']:g} along the network's rollout"
    if "constant" in info:
        return "constant action [" + " ".join(f"{x:.3g}" for x in info["constant"]) + "]"
    point = " ".join(f"{x:.3g}" for x in info["point"])
    return f"LQR r={info['r']:g} rho={info['rho']:g} toward [{point}]"


def box_proxy(model: Any, K: np.ndarray, b: np.ndarray, init_box: np.ndarray, low: np.ndarray, high: np.ndarray,
              spec: Any, centres: np.ndarray) -> np.ndarray:
    """A cheap, NOT sound, ranking score of how likely candidates are to pass the inductive-box check.

    Mimics the box sweep on the linearisation (A, B) at the initial box's centre: z-box radii in the modal
    coordinates of each candidate's mean closed loop grow as r' = |T A_t T^-1| r + |T| eps, around the nominal
    rollouts ``centres`` (H+1, P, n). Score = max over steps of the formula loss of the s-boxes plus the amount
    by which the action range exceeds the bounds (saturation breaks the linear picture). K (P, H, m, n).
    """
    P, H, m, n = K.shape
    c0 = init_box.mean(axis=1)
    u0 = np.clip(np.zeros(m), low, high)
    try:
        A, B, _ = linearise(model, c0, u0)
    except (TypeError, ValueError):
        return np.zeros(P)
    eps = np.asarray(model.eps, float)
    Acl = A[None, None] + np.einsum("nm,phmk->phnk", B, K)            # (P, H, n, n)
    Tm = np.empty((P, n, n))
    Ti = np.empty((P, n, n))
    for p in range(P):
        w, V = np.linalg.eig(Acl[p].mean(axis=0))
        V = np.real(V) + np.imag(V)  # a real basis spanning the same (conjugate-pair) subspaces
        if not np.all(np.isfinite(V)) or np.linalg.cond(V) > 1e6:
            V = np.eye(n)
        Ti[p], Tm[p] = V, np.linalg.inv(V)
    r = np.einsum("pij,j->pi", np.abs(Tm), (init_box[:, 1] - init_box[:, 0]) / 2)
    e_z = np.einsum("pij,j->pi", np.abs(Tm), eps)
    span = (high - low) / 2
    score = np.zeros(P)
    with np.errstate(all="ignore"):
        for t in range(H):
            Az = np.einsum("pij,pjk,pkl->pil", Tm, Acl[:, t], Ti)
            r = np.einsum("pij,pj->pi", np.abs(Az), r) + e_z
            rad_s = np.einsum("pij,pj->pi", np.abs(Ti), r)
            c = centres[t + 1]
            u_rad = np.einsum("pmn,pn->pm", np.abs(K[:, t]), rad_s)
            u_c = np.einsum("pmn,pn->pm", K[:, t], c) + b[:, t]
            sat = np.max(np.maximum(np.abs(u_c - (low + high) / 2) + u_rad - span, 0.0) / span, axis=-1)
            lo, hi = c - rad_s, c + rad_s
            bad = ~np.all(np.isfinite(lo) & np.isfinite(hi), axis=-1)
            loss = np.asarray(spec.box_loss(np.where(bad[:, None], 0, lo), np.where(bad[:, None], 0, hi)), float)
            score = np.maximum(score, np.where(bad, np.inf, loss + sat))
    return np.where(np.isfinite(score), score, np.inf)
