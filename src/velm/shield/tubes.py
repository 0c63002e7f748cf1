"""Re-checking the shield's tubes when the model changes.

A tube (a :class:`VerifiedController` and its boxes) is valid only for the model it was verified on. When a new
model is learned, every tube the shield kept is checked afresh: its boxes must still be inductive for the new
model with its eps, F(B_i, pi(., i)) inside B_{i+1}, and boxes 1..H must still have a sound formula loss of 0.
The inductive checks of all tubes are one batched reachability call (element (k, i) starts from B^k_i with the
gain of step i of tube k; the elements of a batch are independent and bit-identical to single calls), per group
of tubes that share their coordinates and reachability options (a transformed model is built per coordinate
system; tubes in the state's own coordinates all share one call). The verdict of each tube is the one
``VerifiedController.recheck`` gives it, and so is its loop (``wrap``): found afresh for the new model, one
reachability step from B_H per kept tube, and None when the new model no longer maps B_H back into the tube.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any, Sequence

import numpy as np

from velm.control.distill import VerifiedController
from velm.control.inductive import box_losses, clip_excess, terminal_wrap
from velm.reach.options import Status

__all__ = ["Recheck", "recheck_tubes"]


@dataclass
class Recheck:
    """The outcome of :func:`recheck_tubes`: the tubes that are still valid (checked copies, in the given order)
    and, for each dropped one, its position in the input and why it was dropped."""

    kept: list
    kept_index: list
    dropped: list            # [(position, reason)]
    reach_calls: int = 0


def _static_reason(v: VerifiedController, model) -> str:
    """Why ``v`` cannot shield ``model`` before any reachability ("" when nothing is wrong)."""
    c, cz = v.controller, v.controller_z
    if not (np.array_equal(v.coords.gains(c.K), cz.K) and np.array_equal(c.b, cz.b)
            and np.array_equal(c.low, cz.low) and np.array_equal(c.high, cz.high)):
        return "the controller and its gains in the shield's coordinates disagree"
    if model.n_state != c.n_state or model.n_action != len(c.low):
        return (f"a controller for {c.n_state} states and {len(c.low)} actions cannot shield a model with "
                f"{model.n_state} states and {model.n_action} actions")
    if np.asarray(v.boxes).shape != (c.horizon + 1, c.n_state, 2) or not np.all(np.isfinite(v.boxes)):
        return "its boxes are malformed or not finite"
    return ""


def _group_key(v: VerifiedController) -> tuple:
    return (v.coords.identity, v.coords.T.tobytes(), tuple(sorted(asdict(v.reach).items())))


def recheck_tubes(tubes: Sequence[VerifiedController], model, spec, *,
                  state_clip: tuple[np.ndarray, np.ndarray] | None = None) -> Recheck:
    """Check every tube against ``model`` and the formula ``spec``; see the module docstring."""
    from velm.reach import reach_batch

    reasons = {k: _static_reason(v, model) for k, v in enumerate(tubes)}
    groups: dict[tuple, list[int]] = {}
    for k, v in enumerate(tubes):
        if not reasons[k]:
            groups.setdefault(_group_key(v), []).append(k)
    calls = 0
    for members in groups.values():
        first = tubes[members[0]]
        options: dict[str, Any] = {**asdict(first.reach), "state_clip": state_clip}
        zmodel, clip = model, None
        if not first.coords.identity:
            clip = options.pop("state_clip")
            zmodel = first.coords.model(model)
        K = np.concatenate([tubes[k].controller_z.K for k in members])[:, None]     # (sum H, 1, m, n)
        b = np.concatenate([tubes[k].controller_z.b for k in members])[:, None]
        init = np.concatenate([np.asarray(tubes[k].boxes, float)[:-1] for k in members])
        res = reach_batch(zmodel, K, b, first.controller.low, first.controller.high, init, 1, **options)
        calls += 1
        img = np.asarray(res.boxes, dtype=float)[:, 1]
        ok = np.array([s == Status.OK for s in res.status], dtype=bool)
        at = 0
        for k in members:
            boxes = np.asarray(tubes[k].boxes, float)
            H = boxes.shape[0] - 1
            part = img[at:at + H]
            good = ok[at:at + H] & np.all((part[..., 0] >= boxes[1:, :, 0]) & (part[..., 1] <= boxes[1:, :, 1]),
                                          axis=-1)
            if clip is not None:   # the unclipped z-model stands for the clipped one only inside the clip box
                good &= clip_excess(tubes[k].coords.to_s(boxes[1:]), clip) == 0.0
            at += H
            if not good.all():
                reasons[k] = (f"the boxes are not inductive for this model at step(s) "
                              f"{np.flatnonzero(~good).tolist()[:10]}")
    kept, kept_index, dropped = [], [], []
    for k, v in enumerate(tubes):
        if not reasons[k]:
            loss = box_losses(spec, v.s_boxes)
            if np.any(loss[1:] > 0):
                reasons[k] = f"boxes {(np.flatnonzero(loss[1:] > 0) + 1).tolist()[:10]} are not inside the safe set"
            else:
                wrap = terminal_wrap(model, v.controller_z, v.boxes, loss,
                                     {**asdict(v.reach), "state_clip": state_clip}, v.coords)
                kept.append(replace(v, box_loss=loss, checked=True, wrap=wrap))
                kept_index.append(k)
                continue
        dropped.append((k, reasons[k]))
    return Recheck(kept, kept_index, dropped, calls)
