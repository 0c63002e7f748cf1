"""Inductive boxes for the shield: for every s in B_i, F(s, pi_theta(s, i)) is inside B_{i+1}.

A Taylor-model flowpipe box B_{i+1} encloses the image of the *flowpipe* at step i, not the image of the whole
box B_i (the wrapping effect), so the flowpipe boxes are not inductive in general. The sets the shield uses are
built by a forward sweep instead: B_0 is the initial box and B_{i+1} is the box of the sound one-step reachable
set from the box B_i under the gain of step i (``velm.reach`` with horizon 1, the model error eps included and
the saturation modelled). By construction F(B_i, pi_theta(., i)) is inside B_{i+1} for every i: the sweep is
its own fixed point, so no iteration is needed. The sweep for many controllers is batched: step i of all of
them is one ``reach_batch`` call.

:func:`check_inductive` re-checks a finished family of boxes independently with ONE batched call (element i
starts from B_i with its own gain K[i]), and :func:`box_losses` bounds the formula's loss on every box soundly
(``Spec.box_loss``). :func:`extend_tube` continues a verified tube past its horizon with its last gain (the
shield then admits its boxes that many steps ahead of time), and :func:`terminal_wrap` asks whether the last
gain maps the last box back into a safe box of the tube (a looped tube, usable past its horizon).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from velm.control.coords import Coordinates
from velm.errors import ReachError
from velm.reach.options import ReachOptions, Status

__all__ = ["InductiveSets", "inductive_sweep", "check_inductive", "extend_tube", "terminal_wrap", "box_losses",
           "clip_excess", "safe_prefix", "reach_options"]

log = logging.getLogger(__name__)


def reach_options(order: int | None = None, cutoff: float | None = None, remainder_queue: int | None = None,
                  state_clip: Any = None) -> dict:
    """The keyword arguments passed to every ``velm.reach`` call: a validated :class:`velm.reach.ReachOptions`
    (``options``; an argument left None keeps ReachOptions' default) and the state clip (``state_clip``)."""
    given = {"order": order, "cutoff": cutoff, "remainder_queue": remainder_queue}
    return {"options": ReachOptions.from_kwargs(**{k: v for k, v in given.items() if v is not None}),
            "state_clip": state_clip}


@dataclass
class InductiveSets:
    """Boxes (P, H+1, n, 2) of P controllers, whether each sweep completed, and the sound formula loss."""

    boxes: np.ndarray
    ok: np.ndarray
    loss: np.ndarray
    step_loss: np.ndarray
    reach_calls: int
    seconds: float


def box_losses(spec, boxes: np.ndarray) -> np.ndarray:
    """Sound upper bound of the formula's loss on each box; boxes (..., n, 2) -> (...)."""
    boxes = np.asarray(boxes, dtype=float)
    lo, hi = boxes[..., 0], boxes[..., 1]
    flat_lo = lo.reshape(-1, lo.shape[-1])
    flat_hi = hi.reshape(-1, hi.shape[-1])
    bad = ~(np.all(np.isfinite(flat_lo), axis=-1) & np.all(np.isfinite(flat_hi), axis=-1))
    safe_lo = np.where(bad[:, None], 0.0, flat_lo)
    safe_hi = np.where(bad[:, None], 0.0, flat_hi)
    out = np.asarray(spec.box_loss(safe_lo, safe_hi), dtype=float).reshape(-1)
    out = np.where(bad, np.inf, out)
    return out.reshape(lo.shape[:-1])


def _reach_batch():
    from velm.reach import reach_batch
    return reach_batch


def inductive_sweep(model, K: np.ndarray, b: np.ndarray, low: np.ndarray, high: np.ndarray,
                    init_box: np.ndarray, spec, options: dict | None = None,
                    coords: Coordinates | None = None, stop_at_violation: bool = False,
                    in_coords: bool = False) -> InductiveSets:
    """Forward sweep of one-step images for P controllers: K (P, H, m, n), b (P, H, m) acting on s.

    With ``coords`` (z = T s) the boxes live in z: ``boxes`` are z-boxes, the model is the z-model and the gains
    are K T^-1; the formula is checked on the s-space enclosures of the z-boxes. With ``in_coords`` the gains
    and ``init_box`` are given in z already (a sweep continued from a z-box, :func:`extend_tube`). The loss of
    controller p is max over steps 1..H of the sound box loss (inf if a one-step image could not be computed:
    divergence or a possibly vanishing denominator). With ``stop_at_violation`` a controller's sweep ends at the
    first box with a positive loss, whose loss is then reported (a cheaper yes/no check; ``ok`` is False for it).
    """
    reach_batch = _reach_batch()
    options = dict(options or {})
    K = np.asarray(K, dtype=float)
    b = np.asarray(b, dtype=float)
    P, H, m, n = K.shape
    init_box = np.asarray(init_box, dtype=float)
    if init_box.shape != (n, 2):
        raise ReachError(f"initial box must have shape {(n, 2)}, got {init_box.shape}")
    t_start = time.perf_counter()
    clip = None
    transformed = coords is not None and not coords.identity
    if transformed:
        clip = options.pop("state_clip", None)   # replaced by a containment condition, see clip_excess
        zmodel = coords.model(model)
        model = zmodel
        if not in_coords:
            K = coords.gains(K)
            init_box = coords.to_z(init_box)
    boxes = np.full((P, H + 1, n, 2), np.nan)
    boxes[:, 0] = init_box
    ok = np.ones(P, dtype=bool)
    stopped_loss = np.full(P, np.nan)      # loss at the first violating box (stop_at_violation)
    calls = 0
    for i in range(H):
        idx = np.flatnonzero(ok)               # only the sweeps still running are computed
        if idx.size == 0:
            break
        res = reach_batch(model, K[idx, i:i + 1], b[idx, i:i + 1], low, high, boxes[idx, i], 1, **options)
        calls += 1
        nxt = _inflate(np.asarray(res.boxes, dtype=float)[:, 1])
        good = np.array([s == Status.OK for s in res.status], dtype=bool) & np.all(np.isfinite(nxt), axis=(-2, -1))
        ok[idx[~good]] = False
        idx, nxt = idx[good], nxt[good]
        boxes[idx, i + 1] = nxt
        if stop_at_violation and idx.size:
            sb = coords.to_s(nxt) if transformed else nxt
            lv = box_losses(spec, sb)
            if clip is not None:
                lv = lv + clip_excess(sb, clip)
            bad = lv > 0.0
            stopped_loss[idx[bad]] = lv[bad]
            ok[idx[bad]] = False
    step_loss = np.full((P, H + 1), np.inf)
    if ok.any():
        s_boxes = coords.to_s(boxes[ok]) if transformed else boxes[ok]
        sl = box_losses(spec, s_boxes)
        if clip is not None:
            excess = clip_excess(s_boxes, clip)
            excess[:, 0] = 0.0                  # B_0 is the initial box; only the images must avoid the clip
            sl = sl + excess
        step_loss[ok] = sl
    loss = np.where(ok, step_loss[:, 1:].max(axis=1), np.inf)
    loss = np.where(np.isnan(stopped_loss), loss, stopped_loss)
    seconds = time.perf_counter() - t_start
    log.debug("inductive sweep of %d controllers over %d steps: %.3fs", P, H, seconds)
    return InductiveSets(boxes, ok, loss, step_loss, calls, seconds)


def safe_prefix(sets: InductiveSets, spec, coords: Coordinates | None = None, state_clip: Any = None) -> int:
    """How many boxes after B_0 of the first sweep of ``sets`` (possibly stopped at a violation or a divergence)
    are safe: boxes 1..v have formula loss 0, computed again soundly on their s-space enclosures (and, in
    transformed coordinates, none sticks out of ``state_clip``)."""
    boxes = sets.boxes[0]
    finite = np.all(np.isfinite(boxes), axis=(-2, -1))
    f = int(np.argmin(finite)) if not finite.all() else len(finite)
    transformed = coords is not None and not coords.identity
    sb = coords.to_s(boxes[:f]) if transformed else boxes[:f]
    loss = box_losses(spec, sb)
    if transformed and state_clip is not None:
        loss = loss + clip_excess(sb, state_clip)
    bad = np.flatnonzero(~(loss[1:] == 0.0))       # a NaN loss is not a proof of safety either
    return int(bad[0]) if bad.size else f - 1


def clip_excess(s_boxes: np.ndarray, clip: Any) -> np.ndarray:
    """How far boxes (..., n, 2) stick out of the state-clip box (summed over coordinates; 0 when inside).

    Boxes in transformed coordinates are swept with the *unclipped* model. That is sound for the clipped one
    when every image box lies in the clip box [low, high]: if f(s, a) + e is in B_{i+1} and B_{i+1} is inside
    [low, high], then clip(f(s, a) + e) = f(s, a) + e. A positive excess therefore counts as a violation.
    """
    lo = np.asarray(clip[0], dtype=float)
    hi = np.asarray(clip[1], dtype=float)
    with np.errstate(invalid="ignore"):
        out = np.maximum(s_boxes[..., 1] - hi, 0.0) + np.maximum(lo - s_boxes[..., 0], 0.0)
    out = np.where(np.isfinite(out), out, np.inf)
    return out.sum(axis=-1)


def _inflate(box: np.ndarray, rel: float = 1e-9) -> np.ndarray:
    """Widen boxes (..., n, 2) by rel * width + 4 ulp-scale slack on each side (still a superset, and robust to
    rounding differences between the sweep's and the re-check's reachability calls)."""
    w = box[..., 1] - box[..., 0]
    pad = rel * w + 1e-15 * np.maximum(np.abs(box[..., 0]), np.abs(box[..., 1])) + 1e-300
    with np.errstate(invalid="ignore"):
        return np.stack([box[..., 0] - pad, box[..., 1] + pad], axis=-1)


def _in_coordinates(model, options: dict | None, coords: Coordinates | None) -> tuple[Any, dict, Any]:
    """(model, reach options, state clip) for one-step checks of boxes in ``coords``: in transformed coordinates
    the z-model (with its Jacobian) and no clip in the options (the caller tests the boxes against the clip)."""
    options = dict(options or {})
    if coords is None or coords.identity:
        return model, options, None
    clip = options.pop("state_clip", None)
    zmodel = coords.model(model)
    return zmodel, options, clip


def check_inductive(model, controller, boxes: np.ndarray, options: dict | None = None,
                    coords: Coordinates | None = None) -> tuple[bool, np.ndarray]:
    """One batched sound check that F(B_i, pi_theta(., i)) is inside B_{i+1} for i = 0..H-1.

    ``controller`` acts on the coordinates of the boxes (with ``coords``: z-boxes, z-gains, and ``model`` is
    transformed here). Returns (all inductive, indices i that fail). Element i of the batch starts from B_i with
    the gain of step i.
    """
    reach_batch = _reach_batch()
    model, options, clip = _in_coordinates(model, options, coords)
    boxes = np.asarray(boxes, dtype=float)
    H = controller.horizon
    if boxes.shape[0] != H + 1:
        raise ReachError(f"need H+1 = {H + 1} boxes for a controller of horizon {H}, got {boxes.shape[0]}")
    if not np.all(np.isfinite(boxes)):
        return False, np.arange(H)
    K = controller.K[:, None]  # (H, 1, m, n): element i uses K[i] at its only step
    b = controller.b[:, None]
    res = reach_batch(model, K, b, controller.low, controller.high, boxes[:H], 1, **options)
    img = np.asarray(res.boxes, dtype=float)[:, 1]
    status_ok = np.array([s == Status.OK for s in res.status], dtype=bool)
    inside = np.all((img[..., 0] >= boxes[1:, :, 0]) & (img[..., 1] <= boxes[1:, :, 1]), axis=-1)
    good = status_ok & inside
    if clip is not None:   # the unclipped z-model stands for the clipped one only inside the clip box
        good &= clip_excess(coords.to_s(boxes[1:]), clip) == 0.0
    return bool(np.all(good)), np.flatnonzero(~good)


def extend_tube(model, controller, boxes: np.ndarray, spec, options: dict | None = None,
                coords: Coordinates | None = None, steps: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``steps`` boxes B_{H+1}, B_{H+2}, ... after the last box B_H of a tube, with the gain of step H-1
    held: :func:`inductive_sweep` continued from the box B_H itself, in the boxes' coordinates (``controller``
    acts on them), stopped at its first violation; the boxes before the first one that is not safe (formula
    loss above 0, or outside the clip box in transformed coordinates) or that could not be computed are kept.
    Returns (boxes (E, n, 2), their losses (E,)), E <= ``steps``, every loss 0.

    Each new box is inductive for the held gain by construction, so the tube B_0..B_{H+E} with the controller
    extended by E copies of its last step is inductive; the caller re-checks the whole family all the same."""
    boxes = np.asarray(boxes, dtype=float)
    H = controller.horizon
    n = boxes.shape[-2]
    if boxes.shape[0] != H + 1:
        raise ReachError(f"need H+1 = {H + 1} boxes for a controller of horizon {H}, got {boxes.shape[0]}")
    steps = int(steps)
    if steps <= 0 or not np.all(np.isfinite(boxes[-1])):
        return np.empty((0, n, 2)), np.zeros(0)
    K = np.repeat(controller.K[H - 1:H], steps, axis=0)[None]
    b = np.repeat(controller.b[H - 1:H], steps, axis=0)[None]
    sets = inductive_sweep(model, K, b, controller.low, controller.high, boxes[-1], spec, options, coords,
                           stop_at_violation=True, in_coords=True)
    E = safe_prefix(sets, spec, coords, (options or {}).get("state_clip"))
    return sets.boxes[0, 1:E + 1].copy(), np.zeros(E)


def _loop_targets(model, controller, boxes: np.ndarray, box_loss: np.ndarray, lasts: np.ndarray,
                  last_loss: np.ndarray, options: dict | None, coords: Coordinates | None) -> list[int | None]:
    """For each candidate last box L (F, n, 2) of the tube B_0..B_{H-1}, L: the largest w in 1..H with
    F(L, pi_theta(., H-1)) inside B_w (B_H = L) and B_w safe, or None. One batched reachability call."""
    model, options, clip = _in_coordinates(model, options, coords)
    H = controller.horizon
    F = len(lasts)
    res = _reach_batch()(model, np.repeat(controller.K[H - 1:H, None], F, axis=0),
                         np.repeat(controller.b[H - 1:H, None], F, axis=0), controller.low, controller.high,
                         lasts, 1, **options)
    imgs = np.asarray(res.boxes, dtype=float)[:, 1]                               # (F, n, 2)
    safe = np.asarray(box_loss, dtype=float)[:H] == 0.0
    safe[0] = False                                       # B_0 need not be safe and is never a target
    if clip is not None:   # the unclipped z-model stands for the clipped one only inside the clip box
        safe &= clip_excess(coords.to_s(boxes[:H]), clip) == 0.0
        last_ok = (np.asarray(last_loss) == 0.0) & (clip_excess(coords.to_s(lasts), clip) == 0.0)
    else:
        last_ok = np.asarray(last_loss) == 0.0
    out: list[int | None] = []
    for f in range(F):
        if res.status[f] != Status.OK or not np.all(np.isfinite(imgs[f])):
            out.append(None)
            continue
        targets = np.concatenate([boxes[:H], lasts[f:f + 1]])
        inside = np.all((imgs[f][None, :, 0] >= targets[:, :, 0]) & (imgs[f][None, :, 1] <= targets[:, :, 1]),
                        axis=-1) & np.append(safe, last_ok[f])
        hits = np.flatnonzero(inside)
        out.append(int(hits[-1]) if hits.size else None)
    return out


def terminal_wrap(model, controller, boxes: np.ndarray, box_loss: np.ndarray, options: dict | None = None,
                  coords: Coordinates | None = None) -> int | None:
    """The largest w in 1..H with F(B_H, pi_theta(., H-1)) inside B_w and B_w safe (box loss 0), or None.

    One sound reachability step from the last box with the last gain (the same call as one element of
    :func:`check_inductive`; ``controller`` acts on the coordinates of the boxes). Such a w closes the tube into a
    loop: from B_H the controller's last gain leads back into B_w, so the fallback never runs out of boxes and a
    state in any box of the tube can be kept in the tube's safe boxes for ever (docs/shield-tubes.md, "Looped
    tubes")."""
    boxes = np.asarray(boxes, dtype=float)
    H = controller.horizon
    if boxes.shape[0] != H + 1:
        raise ReachError(f"need H+1 = {H + 1} boxes for a controller of horizon {H}, got {boxes.shape[0]}")
    if not np.all(np.isfinite(boxes)):
        return None
    loss = np.asarray(box_loss, dtype=float)
    return _loop_targets(model, controller, boxes, loss, boxes[H:], loss[H:], options, coords)[0]


def close_tube(model, controller, boxes: np.ndarray, box_loss: np.ndarray, spec, options: dict | None = None,
               coords: Coordinates | None = None, growth: tuple[float, ...] = ()
               ) -> tuple[np.ndarray, np.ndarray, int | None, bool]:
    """(boxes, box_loss, wrap, grown): the tube as it is when its B_H loops (:func:`terminal_wrap`), else with B_H
    grown about its centre by the first factor of ``growth`` whose grown box is safe and loops. The swept B_H and
    all grown ones are checked in ONE batched reachability call.

    A grown B_H contains the old one, so F(B_{H-1}, pi_theta(., H-1)) inside B_H still holds and the family stays
    inductive; the caller re-checks it all the same. Returns the boxes unchanged (wrap None) when nothing loops."""
    boxes = np.asarray(boxes, dtype=float)
    loss = np.asarray(box_loss, dtype=float)
    H = controller.horizon
    if boxes.shape[0] != H + 1:
        raise ReachError(f"need H+1 = {H + 1} boxes for a controller of horizon {H}, got {boxes.shape[0]}")
    if not np.all(np.isfinite(boxes)):
        return boxes, loss, None, False
    last = boxes[-1]
    c, r = (last[:, 0] + last[:, 1]) / 2, (last[:, 1] - last[:, 0]) / 2
    g = np.asarray(sorted(growth), dtype=float)[:, None]
    grown = np.stack([np.minimum(last[None, :, 0], c - g * r), np.maximum(last[None, :, 1], c + g * r)], axis=-1)
    lasts = np.concatenate([last[None], grown])
    grown_loss = box_losses(spec, grown if coords is None else coords.to_s(grown)) if len(grown) else np.zeros(0)
    last_loss = np.concatenate([loss[H:], grown_loss])
    found = _loop_targets(model, controller, boxes, loss, lasts, last_loss, options, coords)
    if found[0] is not None:
        return boxes, loss, found[0], False
    for f, w in enumerate(found[1:], start=1):
        if w is not None:
            out, out_loss = boxes.copy(), loss.copy()
            out[-1], out_loss[-1] = lasts[f], last_loss[f]
            return out, out_loss, w, True
    return boxes, loss, None, False
