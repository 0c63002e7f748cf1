"""Distilling a neural policy into a verified time-varying linear controller (paper Algorithm 3).

``approximate`` fits theta = (K_t, b_t) by ridge regression on (state, pi_NN(state)) pairs from vectorised
rollouts of pi_NN in the model, then minimises the Lagrangian L = L_S + lambda * L_D by random search:

- L_S: mean squared difference between pi_theta and pi_NN along rollouts of pi_theta in the model (the same
  initial states and noise for every candidate: common random numbers);
- L_D: the sound abstract safety loss. While searching it is the loss of the Taylor-model flowpipe of
  ``velm.reach`` (the 2N+1 perturbed controllers of one step are ONE ``reach_batch`` call); a controller whose
  flowpipe loss is 0 is then checked on the inductive boxes the shield will use (:mod:`velm.control.inductive`)
  and only the loss of those boxes decides. Once a flowpipe-safe controller fails on its inductive boxes, the
  search switches to the inductive loss for all candidates (``search_sets="auto"``).
- random search: N Gaussian directions, +-nu perturbations, the best b directions, step alpha scaled by the
  standard deviation of the selected losses (ARS); dual ascent lambda += eta_lambda * L_D.

It stops when a controller has been verified on its inductive boxes and L_S has converged (the best verified
L_S did not improve by more than ``rtol * L_S + atol`` for ``patience`` iterations), or at the caps on
iterations and seconds; it returns the verified candidate with the lowest L_S. When theta_LS itself verifies
(it is checked first) it is returned at once: it minimises the imitation error already and L_D is 0
(``refine_verified_ls=True`` runs the search anyway). The result is a
:class:`VerifiedController` or a :class:`SynthesisFailure` (a different type, ``verified`` is False).
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from velm.control.anchors import (anchor_label, blend, box_proxy, constant_anchors, lqr_anchors, switch_times,
                                  time_switched, tracking_anchors)
from velm.control.coords import Coordinates, closed_loop_matrix, identity_coordinates, modal_coordinates
from velm import configtree
from velm.control.inductive import (InductiveSets, box_losses, check_inductive, close_tube, extend_tube,
                                   inductive_sweep, safe_prefix, terminal_wrap)
from velm.control.linear import TimeVaryingLinear
from velm.control.policy import as_batch_policy, rollout
from velm.errors import ConfigError, VerificationFailed
from velm.reach.options import ReachOptions

__all__ = ["DistillConfig", "VerifiedController", "SynthesisFailure", "Prior", "approximate", "approximate_card",
           "ridge_init"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DistillConfig:
    """Hyper-parameters of Algorithm 3 (defaults: the paper's artifact, shared/benchmarks.md)."""

    directions: int = 3            # N random directions per step
    top_b: int = 2                 # best directions used in the update
    alpha: float = 1e-3            # step size
    nu: float = 1e-3               # perturbation size
    lambda0: float = 0.5           # initial Lagrange multiplier
    lambda_lr: float = 0.05        # dual ascent step
    rollouts: int = 100            # model rollouts for the imitation loss
    ridge: float = 1e-6            # ridge weight of the least-squares initialisation
    ls_jitter: float = 0.5         # LS data: rollout states jittered by this fraction of the state spread
    ls_copies: int = 4             # jittered copies of each rollout state (0: plain rollout states)
    reach: ReachOptions = field(default_factory=ReachOptions)   # Taylor-model order, cutoff, queue, ...
    max_iters: int = 100           # cap on random-search iterations
    #: wall-clock safety net only (results are decided by the iteration and candidate budgets, so the same seed
    #: gives the same controller on a busy or an idle machine); a result it cut short says so (``time_capped``)
    max_seconds: float = 900.0
    patience: int = 1              # stop after this many iterations without improving the best verified L_S
    rtol: float = 1e-2             # an improvement is a decrease by more than rtol * L_S + atol
    atol: float = 1e-8
    model_noise: bool = True       # imitation rollouts add uniform noise inside +-eps
    diverged_loss: float = 1e3     # L_D used in the search for a candidate whose reachability diverged
    search_sets: str = "auto"      # "flowpipe", "inductive" or "auto" (see the module docstring)
    coordinates: str = "modal"     # shield boxes in the closed loop's modal coordinates, or "identity"
    seed: int = 0
    # safe anchors (velm addition, see docs/shield.md): LQR controllers of the learned model and blends with
    # theta_LS as alternative starting points of the search
    anchors: bool = True
    anchor_r: tuple[float, ...] = (0.01, 0.1, 0.316, 1.0, 10.0)   # R = r I
    anchor_damping: tuple[float, ...] = (1.0, 10.0)   # Q weight of the actuated states (velocities)
    blend_ws: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0)  # theta_w = (1 - w) theta_LS + w theta_anchor
    anchor_checks: int = 8                            # candidates checked on inductive boxes (early exit)
    # tracking starts (velm addition, docs/shield.md): time-varying LQR about pi_NN's mean model rollout, which
    # plays the network's own actions along it; R = r I for r in tracking_r, Q as for the LQR anchors
    tracking_r: tuple[float, ...] = (10.0, 1.0, 0.1)
    tracking_damping: tuple[float, ...] = (1.0, 10.0)
    tracking_checks: int = 2                          # failing tracking candidates swept in other coordinates
    #: constant-action anchors: a = the centre of the action box, and each action at its low and its high bound
    #: with the others at the centre (a strong first push is what lalo's escape from its initial box needs)
    constant_anchors: bool = True
    # time-switched starts (velm addition, docs/shield.md): theta_LS for t < t_s, then an LQR anchor toward the
    # network's end state on the model; t_s from these fractions of the horizon and of theta_LS's safe prefix
    switch_fractions: tuple[float, ...] = (1.0, 0.75, 0.5, 0.25, 0.1)
    switch_checks: int = 6                            # switched candidates checked in other coordinates
    switch_refine: int = 3                            # bisection steps toward a later switch time
    #: earlier switch times of a verified switched start widened and compared by the model share (0: none)
    switch_widen_checks: int = 4
    refine_verified_ls: bool = False                  # run the search even when theta_LS itself verifies
    # widened initial boxes (velm addition, docs/shield.md): the verified controller's boxes are swept again
    # from B_0 = X_0 widened by f times the spread of pi_NN's model rollouts, for f in these fractions (largest
    # first); the largest that verifies is kept, so that the shield's tube has room around the network's path
    # (a point X_0 otherwise gives a tube of width ~eps). () keeps B_0 = X_0.
    widen: tuple[float, ...] = (0.2, 0.1, 0.05, 0.02, 0.01, 0.005, 0.002, 1e-3, 5e-4, 2e-4, 1e-4)
    # looped tubes (velm addition, docs/shield-tubes.md): when the last gain does not map B_H back into the tube, B_H
    # is grown about its centre by these factors (smallest first) and the first grown box that is safe and
    # maps into the tube replaces it; () only tests the box as swept
    loop_growth: tuple[float, ...] = (1.5, 2.0, 3.0, 5.0, 8.0)
    # extended tubes (velm addition, docs/shield-tubes.md): a verified tube that does not loop is continued past
    # its horizon H with its last gain for up to round(extension * H) more safe boxes; the shield admits an extended
    # tube's boxes that many steps ahead of time. 0 keeps the tube at H steps
    extension: float = 1.0

    def __post_init__(self) -> None:
        if self.directions < 1 or not (1 <= self.top_b <= self.directions):
            raise ConfigError(f"need 1 <= top_b <= directions, got top_b={self.top_b}, directions={self.directions}")
        for name in ("alpha", "nu", "rollouts", "max_seconds"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"distillation {name} must be positive, got {getattr(self, name)}")
        if min(self.switch_checks, self.switch_refine, self.switch_widen_checks) < 0 \
                or any(not 0.0 < f <= 1.0 for f in self.switch_fractions):
            raise ConfigError("switch_checks, switch_refine and switch_widen_checks must be >= 0 and "
                              "switch_fractions in (0, 1]")
        if any(not (0.0 < f and math.isfinite(f)) for f in self.widen):
            raise ConfigError(f"widen fractions must be positive and finite, got {list(self.widen)}")
        if not (0.0 <= self.extension <= 4.0):
            raise ConfigError(f"extension must be in [0, 4] (a fraction of the horizon), got {self.extension}")
        if any(not (1.0 < f and math.isfinite(f)) for f in self.loop_growth):
            raise ConfigError(f"loop_growth factors must be finite and above 1, got {list(self.loop_growth)}")
        if self.tracking_checks < 0 or any(not (r > 0 and math.isfinite(r)) for r in self.tracking_r) \
                or any(not (q > 0 and math.isfinite(q)) for q in self.tracking_damping):
            raise ConfigError("tracking_checks must be >= 0, tracking_r and tracking_damping positive and finite")
        if self.anchor_checks < 0 or any(not 0.0 < w <= 1.0 for w in self.blend_ws) or \
                any(not r > 0 for r in self.anchor_r) or any(not q > 0 for q in self.anchor_damping):
            raise ConfigError("anchor_checks must be >= 0, blend_ws in (0, 1], anchor_r and anchor_damping positive")
        if min(self.max_iters, self.patience, self.ridge, self.lambda0, self.lambda_lr, self.ls_jitter,
               self.ls_copies) < 0:
            raise ConfigError("max_iters, patience, ridge, lambda0, lambda_lr, ls_jitter and ls_copies must be "
                              "non-negative")
        if self.coordinates not in ("modal", "identity"):
            raise ConfigError(f"coordinates must be 'modal' or 'identity', got {self.coordinates!r}")
        if self.search_sets not in ("flowpipe", "inductive", "auto"):
            raise ConfigError(f"search_sets must be 'flowpipe', 'inductive' or 'auto', got {self.search_sets!r}")
        if not isinstance(self.reach, ReachOptions):
            raise ConfigError(f"reach must be a velm.reach.options.ReachOptions, got {type(self.reach).__name__}")

    @classmethod
    def for_benchmark(cls, name: str, **overrides: Any) -> "DistillConfig":
        """The artifact's per-benchmark settings (cartpole family: more directions), then ``overrides``
        (field names; dotted names such as ``reach.order`` through ``**{"reach.order": 5}``)."""
        return configtree.override(cls(**_PRESETS.get(name, {})), overrides, "distill")

    def reach_kwargs(self, state_clip: Any = None) -> dict:
        """The keyword arguments of every ``velm.reach`` call of the distillation."""
        return {**asdict(self.reach), "state_clip": state_clip}


_PRESETS: dict[str, dict] = {
    # anchor_checks (velm): cartpole's verifiable anchor (r = 10) comes late in the check order
    "cartpole": {"directions": 10, "top_b": 3, "rollouts": 500, "anchor_checks": 20},
    "cartpole_move": {"directions": 6, "top_b": 3, "alpha": 0.01, "rollouts": 10},
    "cartpole_swing": {"directions": 6, "top_b": 3, "alpha": 3e-4, "rollouts": 10},
}


@dataclass
class VerifiedController:
    """A controller verified safe on the model, with the inductive boxes B_0..B_H the shield uses."""

    controller: TimeVaryingLinear
    #: (H+1, n, 2) inductive boxes, B_0 = the initial box; H is the controller's horizon, which exceeds the
    #: problem's by the steps of an extended tube (``DistillConfig.extension``)
    boxes: np.ndarray
    box_loss: np.ndarray                # (H+1,) sound formula loss of each box (0 for boxes 1..H)
    imitation_loss: float
    history: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    reach_calls: int = 0
    iterations: int = 0
    flowpipe_boxes: np.ndarray | None = None
    coords: Coordinates | None = None           # the boxes are in z = T s (None: in s)
    controller_z: TimeVaryingLinear | None = None  # the verified gains acting on z (K T^-1)
    #: which start verified: "least squares", "time-switched t_s=..", "blend w=..", "anchor ..", "search from .."
    start: str = ""
    reach: ReachOptions = field(default_factory=ReachOptions)   # the reachability options it was verified with
    #: False for a controller read from a file: nothing about it is known to hold for the model it is used with
    #: until :meth:`recheck` has checked it (the shield refuses it before that)
    checked: bool = True
    start_stats: dict = field(default_factory=dict)   # candidates built and checked by the start
    time_capped: bool = False     # the wall-clock safety net (max_seconds) cut the search short
    #: w in 1..H with F(B_H, pi(., H-1)) inside the safe box B_w (a looped tube, ``terminal_wrap``), or None;
    #: found by the same checks as the boxes, and found again by :meth:`recheck`
    wrap: int | None = None

    verified = True

    def __post_init__(self) -> None:
        if self.coords is None:
            self.coords = identity_coordinates(self.controller.n_state)
        if self.controller_z is None:
            c = self.controller
            self.controller_z = TimeVaryingLinear(self.coords.gains(c.K), c.b, c.low, c.high)

    @property
    def s_boxes(self) -> np.ndarray:
        """Boxes in the original coordinates that contain the sets {s : T s in B_i}."""
        return self.coords.to_s(self.boxes)

    @property
    def safety_loss(self) -> float:
        """The loss of the final inductive boxes over steps 1..H (0 for a verified controller)."""
        return float(np.max(self.box_loss[1:])) if len(self.box_loss) > 1 else 0.0

    def to_dict(self) -> dict:
        return {"format": "velm.VerifiedController/1", "controller": self.controller.to_dict(),
                "controller_z": self.controller_z.to_dict(), "coordinates": self.coords.to_dict(),
                "boxes": self.boxes.tolist(), "box_loss": self.box_loss.tolist(),
                "imitation_loss": self.imitation_loss, "history": self.history, "seconds": self.seconds,
                "reach_calls": self.reach_calls, "iterations": self.iterations, "start": self.start,
                "start_stats": self.start_stats, "time_capped": self.time_capped, "reach": asdict(self.reach),
                "wrap": self.wrap}

    def recheck(self, model, spec, *, state_clip: tuple[np.ndarray, np.ndarray] | None = None
                ) -> "VerifiedController":
        """This controller checked afresh against ``model`` and the formula ``spec``: its boxes must be
        inductive for the model (one batched ``check_inductive`` call with the options it was verified with) and
        boxes 1..H must have a sound formula loss of 0 (recomputed, not read). Returns a checked copy with the
        recomputed losses; raises VerificationFailed naming what failed."""
        c, cz = self.controller, self.controller_z
        if not (np.array_equal(self.coords.gains(c.K), cz.K) and np.array_equal(c.b, cz.b)
                and np.array_equal(c.low, cz.low) and np.array_equal(c.high, cz.high)):
            raise VerificationFailed("the controller and its gains in the shield's coordinates disagree: "
                                     "the file was changed after it was verified")
        if model.n_state != c.n_state or model.n_action != len(c.low):
            raise VerificationFailed(f"a controller for {c.n_state} states and {len(c.low)} actions cannot shield "
                                     f"a model with {model.n_state} states and {model.n_action} actions")
        options = {**asdict(self.reach), "state_clip": state_clip}
        ok, bad = check_inductive(model, cz, self.boxes, options, self.coords)
        if not ok:
            raise VerificationFailed(f"the boxes are not inductive for this model at step(s) {bad.tolist()[:10]}: "
                                     "the controller was verified for another model, or the file was changed")
        loss = box_losses(spec, self.s_boxes)
        if np.any(loss[1:] > 0):
            unsafe = (np.flatnonzero(loss[1:] > 0) + 1).tolist()
            raise VerificationFailed(f"boxes {unsafe[:10]} are not inside the safe set of this formula")
        wrap = terminal_wrap(model, cz, self.boxes, loss, options, self.coords)
        return replace(self, box_loss=loss, checked=True, wrap=wrap)

    def save(self, path: str | Path) -> None:
        """Write controller, boxes and statistics as one JSON file (round-trip precision)."""
        Path(path).write_text(json.dumps(self.to_dict()))

    @classmethod
    def load(cls, path: str | Path) -> "VerifiedController":
        """Read a controller written by :meth:`save`. It comes back unchecked: a Shield accepts it only after
        :meth:`recheck` against the model it is used with (``Shield(..., spec=...)`` does that)."""
        try:
            d = json.loads(Path(path).read_text())
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{path}: not valid JSON: {exc}") from exc
        try:
            return cls.from_dict(d)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None

    @classmethod
    def from_dict(cls, d: dict) -> "VerifiedController":
        """The controller of :meth:`to_dict`, unchecked (see :meth:`load`)."""
        if not isinstance(d, dict) or d.get("format") != "velm.VerifiedController/1":
            raise ConfigError("not a velm verified-controller file")
        try:
            start = d.get("start", "")
            stats = dict(d.get("start_stats", start if isinstance(start, dict) else {}))
            if isinstance(start, dict):   # files written before ``start`` was a string
                start = str(start.get("start", ""))
            return cls(TimeVaryingLinear.from_dict(d["controller"]), np.array(d["boxes"], float),
                       np.array(d["box_loss"], float), float(d["imitation_loss"]), list(d["history"]),
                       float(d["seconds"]), int(d["reach_calls"]), int(d["iterations"]), None,
                       Coordinates.from_dict(d["coordinates"]), TimeVaryingLinear.from_dict(d["controller_z"]),
                       str(start), configtree.build(ReachOptions, d.get("reach", {}), "reach"),
                       checked=False, start_stats=stats, time_capped=bool(d.get("time_capped", False)),
                       wrap=None if d.get("wrap") is None else int(d["wrap"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"a verified-controller file with a missing or malformed field: {exc!r}") from exc


@dataclass(frozen=True)
class Prior:
    """A controller verified in an earlier epoch and still valid for the current model (a shield tube): an
    extra anchor of the anchored start (docs/shield.md). Nothing about it is trusted: its blends, and the
    controller itself, are verified like every other candidate."""

    K: np.ndarray                  # (H, m, n)
    b: np.ndarray                  # (H, m)
    epoch: int
    coords: Coordinates            # the coordinates its boxes verified in (tried for its blends)

    @classmethod
    def of(cls, verified: "VerifiedController", epoch: int) -> "Prior":
        c = verified.controller
        return cls(np.asarray(c.K, float), np.asarray(c.b, float), int(epoch), verified.coords)


@dataclass
class SynthesisFailure:
    """No controller could be verified within the caps. ``controller`` is the last candidate, NOT verified."""

    reason: str
    controller: TimeVaryingLinear | None
    safety_loss: float
    history: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    reach_calls: int = 0
    iterations: int = 0
    start: str = ""                 # the start the search began from (none of them verified)
    start_stats: dict = field(default_factory=dict)
    time_capped: bool = False       # the wall-clock safety net (max_seconds) cut the search short

    verified = False

    def __bool__(self) -> bool:
        return False

    def to_dict(self) -> dict:
        return {"format": "velm.SynthesisFailure/1", "reason": self.reason,
                "controller": None if self.controller is None else self.controller.to_dict(),
                "safety_loss": self.safety_loss, "history": self.history, "seconds": self.seconds,
                "reach_calls": self.reach_calls, "iterations": self.iterations, "start": self.start,
                "start_stats": self.start_stats, "time_capped": self.time_capped}

    @classmethod
    def from_dict(cls, d: dict) -> "SynthesisFailure":
        if not isinstance(d, dict) or d.get("format") != "velm.SynthesisFailure/1":
            raise ConfigError("not a velm synthesis-failure record")
        try:
            ctrl = None if d["controller"] is None else TimeVaryingLinear.from_dict(d["controller"])
            return cls(str(d["reason"]), ctrl, float(d["safety_loss"]), list(d["history"]), float(d["seconds"]),
                       int(d["reach_calls"]), int(d["iterations"]), str(d.get("start", "")),
                       dict(d.get("start_stats", {})), bool(d.get("time_capped", False)))
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"a synthesis-failure record with a missing or malformed field: {exc!r}") from exc


# ---------------------------------------------------------------------------------------------- pieces

@dataclass
class Candidate:
    """A controller of the search that passed the inductive-box check (the search keeps the one with the
    lowest imitation loss)."""

    K: np.ndarray                   # (H, m, n) gains acting on s
    b: np.ndarray                   # (H, m)
    imitation: float                # L_S
    boxes: np.ndarray               # (H+1, n, 2) inductive boxes, in the coordinates ``coords``
    step_loss: np.ndarray           # (H+1,) sound formula loss of each box
    coords: Coordinates
    flow: np.ndarray | None         # (H+1, n, 2) flowpipe boxes (None: the flowpipe was not computed)
    flow_loss: float | None         # the flowpipe's loss (None: not computed)

    @classmethod
    def of(cls, K: np.ndarray, b: np.ndarray, i: int, imitation: float, sets: InductiveSets, coords: Coordinates,
           flow: np.ndarray | None, flow_loss: float | None) -> "Candidate":
        """Candidate ``i`` of the batch K (P, H, m, n), b (P, H, m); its boxes are the first of ``sets``."""
        return cls(K[i].copy(), b[i].copy(), imitation, sets.boxes[0].copy(), sets.step_loss[0].copy(), coords,
                   flow, flow_loss)


def ridge_init(states: np.ndarray, actions: np.ndarray, ridge: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-step ridge regression a = K_t s + b_t: states (H(+1), R, n), actions (H, R, m) -> K (H,m,n), b (H,m).

    States are centred per step so that the penalty acts on the gains only; the penalty is ``ridge`` times the
    mean eigenvalue of the step's scatter matrix, so it does not depend on the units of the states.
    """
    H = actions.shape[0]
    S = states[:H]
    mu_s = S.mean(axis=1, keepdims=True)
    mu_a = actions.mean(axis=1, keepdims=True)
    X = S - mu_s
    Y = actions - mu_a
    n = S.shape[-1]
    XtX = np.einsum("hrn,hrk->hnk", X, X)
    scale = np.trace(XtX, axis1=1, axis2=2)[:, None, None] / n + 1e-300
    XtX = XtX + ridge * scale * np.eye(n)  # relative ridge: invariant to the scale of the states
    XtY = np.einsum("hrn,hrm->hnm", X, Y)
    W = np.linalg.solve(XtX, XtY)  # (H, n, m)
    K = np.transpose(W, (0, 2, 1))
    b = mu_a[:, 0] - np.einsum("hmn,hn->hm", K, mu_s[:, 0])
    return K, b


class _Problem:
    """Everything one evaluation of the losses of many candidates needs (fixed initial states and noise)."""

    def __init__(self, model, pi, spec, init_box, horizon, low, high, cfg: DistillConfig, state_clip,
                 priors: tuple = ()):
        self.model, self.pi, self.spec, self.cfg = model, pi, spec, cfg
        self.priors = priors
        self.init_box = np.asarray(init_box, dtype=float)
        self.H = int(horizon)
        self.low = np.asarray(low, dtype=float)
        self.high = np.asarray(high, dtype=float)
        self.state_clip = state_clip
        self.reach_kw = cfg.reach_kwargs(state_clip)
        rng = np.random.default_rng(cfg.seed)
        n = model.n_state
        self.S0 = rng.uniform(self.init_box[:, 0], self.init_box[:, 1], size=(cfg.rollouts, n))
        if cfg.model_noise and np.any(model.eps > 0):
            # strictly inside +-eps so that rounding in predict cannot leave F
            self.noise = rng.uniform(-1.0, 1.0, size=(self.H, cfg.rollouts, n)) * (model.eps * (1 - 1e-9))
        else:
            self.noise = None
        self.rng = rng
        self.reach_calls = 0
        self.coords: Coordinates | None = None

    def pi_clipped(self, S: np.ndarray) -> np.ndarray:
        flat = S.reshape(-1, S.shape[-1])
        return np.clip(self.pi(flat), self.low, self.high).reshape(S.shape[:-1] + (len(self.low),))

    def ls_init(self) -> tuple[np.ndarray, np.ndarray]:
        """Ridge fit on pi_NN's rollouts. States along a rollout are nearly collinear (position and velocity
        move together), which leaves the gains unidentified; jittered copies of the states (Gaussian, a
        fraction of the spread of all visited states) make the fit a local linearisation of pi_NN."""
        states, actions = rollout(self.model, lambda S, t: self.pi_clipped(S), self.S0, self.H, self.low,
                                  self.high, self.noise, self.state_clip)
        self.pi_mean = states.mean(axis=1)           # (H + 1, n): the network's mean rollout on the model
        self.pi_final = self.pi_mean[-1]
        cfg = self.cfg
        spread = states.reshape(-1, states.shape[-1]).std(axis=0)
        self.spread = np.maximum(spread, 1e-3 * np.maximum(np.abs(states).max(axis=(0, 1)), 1e-3))
        if not np.all(np.isfinite(self.spread)):
            self.spread = np.zeros_like(self.spread)   # a diverging rollout: no widening
        if cfg.ls_copies > 0 and cfg.ls_jitter > 0:
            base = np.repeat(states[:self.H], cfg.ls_copies, axis=1)
            jittered = base + self.rng.normal(size=base.shape) * (cfg.ls_jitter * self.spread)
            states = np.concatenate([states[:self.H], jittered], axis=1)
            actions = self.pi_clipped(states)
        return ridge_init(states, actions, cfg.ridge)

    def imitation(self, K: np.ndarray, b: np.ndarray, centres: bool = False):
        """L_S for P candidates K (P,H,m,n), b (P,H,m) -> (P,); with ``centres`` also the mean rollout state
        per step and candidate (H+1, P, n)."""
        P = K.shape[0]
        S0 = np.broadcast_to(self.S0, (P,) + self.S0.shape)
        noise = None if self.noise is None else self.noise[:, None]
        total = np.zeros(P)

        def act(S, t):
            return np.einsum("pmn,prn->prm", K[:, t], S) + b[:, t, None, :]

        states, actions = rollout(self.model, act, S0, self.H, self.low, self.high, noise, self.state_clip)
        for t in range(self.H):
            diff = actions[t] - self.pi_clipped(states[t])
            total += np.mean(np.sum(diff * diff, axis=-1), axis=-1)
        if centres:
            return total / self.H, states.mean(axis=2)
        return total / self.H

    def flowpipe(self, K: np.ndarray, b: np.ndarray):
        from velm.reach import reach_batch
        self.reach_calls += 1
        return reach_batch(self.model, K, b, self.low, self.high, self.init_box, self.H, spec=self.spec,
                           **self.reach_kw)

    def _sweep(self, K: np.ndarray, b: np.ndarray, coords: Coordinates, stop_at_violation: bool = False):
        res = inductive_sweep(self.model, K, b, self.low, self.high, self.init_box, self.spec, self.reach_kw,
                              coords, stop_at_violation)
        self.reach_calls += res.reach_calls
        return res

    def sweep(self, K: np.ndarray, b: np.ndarray):
        """Inductive boxes of the candidates. The coordinates are chosen once, at the first call: the modal
        coordinates of the first candidate's closed loop if its boxes there have a lower loss than in the
        original coordinates (always the original ones with ``coordinates="identity"``; with state clipping the
        transformed boxes must stay inside the clip box, ``velm.control.inductive.clip_excess``)."""
        if self.coords is not None:
            return self._sweep(K, b, self.coords)
        n = self.model.n_state
        ident = identity_coordinates(n)
        if self.cfg.coordinates == "identity":
            self.coords = ident
            return self._sweep(K, b, ident)
        A = closed_loop_matrix(self.model, K[0], b[0], self.init_box.mean(axis=1), self.low, self.high)
        modal = modal_coordinates(A)
        first = self._sweep(K, b, ident)
        if modal.identity or first.loss[0] == 0.0:
            self.coords = ident
            return first
        second = self._sweep(K, b, modal)
        self.coords, res = (modal, second) if second.loss[0] < first.loss[0] else (ident, first)
        log.debug("shield coordinates: %s", "identity" if self.coords.identity else self.coords.T.tolist())
        return res


    def sweep_own(self, K: np.ndarray, b: np.ndarray, refs: tuple = (), identity_sets=None, own: bool = True):
        """Inductive boxes of ONE candidate (K (1,H,m,n)) in its best coordinates -> (sets, coords): the
        original ones, the modal coordinates of its own closed loop, then those in ``refs`` (other
        controllers' modal coordinates: a near-repeated real eigenvalue makes the own basis ill conditioned),
        stopping at the first that verifies. A failing sweep stops at its first unsafe box (its loss is the
        loss of that box). ``identity_sets``: the candidate's sweep in the original coordinates, if done.
        ``own=False`` tries ``refs`` only (every new set of coordinates costs a compilation of the z-model)."""
        n = self.model.n_state
        ident = identity_coordinates(n)
        if identity_sets is None:
            identity_sets = self._sweep(K, b, ident, stop_at_violation=True)
        best = (identity_sets, ident)
        if best[0].loss[0] == 0.0 or self.cfg.coordinates == "identity":
            return best
        tried: list[np.ndarray] = []
        mine: tuple = ()
        if own:
            A = closed_loop_matrix(self.model, K[0], b[0], self.init_box.mean(axis=1), self.low, self.high)
            mine = (modal_coordinates(A), modal_coordinates(A, merge_gap=0.05))
        for coords in (*mine, *refs):
            if coords.identity or any(np.array_equal(coords.T, T) for T in tried):
                continue
            tried.append(coords.T)
            sets = self._sweep(K, b, coords, stop_at_violation=True)
            if sets.loss[0] < best[0].loss[0]:
                best = (sets, coords)
            if best[0].loss[0] == 0.0:
                break
        return best

    def widen(self, best: "Candidate") -> tuple["Candidate", float]:
        """The verified candidate with its boxes swept from the largest B_0 = X_0 + f * spread * [-1, 1]
        (f in ``cfg.widen``) that still verifies, and that f (0.0: none did, the boxes are kept). The controller
        is unchanged; a larger B_0 only strengthens what is proven (every state of B_0, so of X_0, stays in
        the tube), and the final re-check of :func:`approximate` checks the kept boxes again."""
        if not np.any(self.spread > 0):
            return best, 0.0
        for f in sorted(self.cfg.widen, reverse=True):
            box = self.init_box + np.outer(f * self.spread, [-1.0, 1.0])
            sets = inductive_sweep(self.model, best.K[None], best.b[None], self.low, self.high, box, self.spec,
                                   self.reach_kw, best.coords, stop_at_violation=True)
            self.reach_calls += sets.reach_calls
            if float(sets.loss[0]) == 0.0:
                return replace(best, boxes=sets.boxes[0].copy(), step_loss=sets.step_loss[0].copy()), f
        return best, 0.0

    def model_share(self, c: "Candidate") -> float:
        """A cheap, NOT sound, estimate of the share of pi_NN's actions a shield on candidate ``c``'s tube
        accepts: the imitation rollouts' initial states and noise, pi_NN's action taken where its next state
        (a point) lies in a safe box B_i, i <= t + 1, of the tube, the candidate's action otherwise. It only
        ranks tubes that are all verified (:meth:`widen_switched`)."""
        S = self.S0.copy()
        T = c.coords.T
        lo, hi = c.boxes[..., 0], c.boxes[..., 1]
        ok = c.step_loss == 0.0
        accepted = 0
        for t in range(self.H):
            j = min(t + 1, self.H) + 1
            S_nn = self.model.predict(S, self.pi_clipped(S))
            Z = S_nn @ T.T
            inside = np.any(np.all((Z[:, None] >= lo[None, :j]) & (Z[:, None] <= hi[None, :j]), axis=-1)
                            & ok[None, :j], axis=1)
            A_c = np.clip(S @ c.K[t].T + c.b[t], self.low, self.high)
            S = np.where(inside[:, None], S_nn, self.model.predict(S, A_c))
            if self.noise is not None:
                S = S + self.noise[t]
            if self.state_clip is not None:
                S = np.clip(S, self.state_clip[0], self.state_clip[1])
            S = np.clip(np.nan_to_num(S, nan=0.0, posinf=1e6, neginf=-1e6), -1e6, 1e6)
            accepted += int(inside.sum())
        return accepted / (self.H * len(S))

    def widen_switched(self, best: "Candidate", widened: float, t_s: int) -> tuple["Candidate", float, int, float]:
        """A verified time-switched start hands over to its anchor at t_s; an earlier switch can have a wider
        tube (the fit's boxes grow fast from a point X_0, the anchor's do not). The same switch at up to
        ``switch_widen_checks`` earlier times (the switch times below t_s, then t_s = 0: the anchor alone) is
        widened like the start, and the tube with the largest :meth:`model_share` is kept (ties: the latest
        switch). Returns (candidate, widening, t_s, share)."""
        K_ls, b_ls, Ka, ba, _, times = self.switch_parts
        best_share = self.model_share(best)
        out = (best, widened, t_s, best_share)
        earlier = [t for t in times if t < t_s][:max(self.cfg.switch_widen_checks - 1, 0)]
        if self.cfg.switch_widen_checks > 0:
            earlier.append(0)
        for t in earlier:
            Kt, bt, _ = time_switched(K_ls, b_ls, Ka[None], ba[None], [t])
            cand, f = self.widen(replace(best, K=Kt[0], b=bt[0]))
            if f == 0.0:
                continue
            share = self.model_share(cand)
            log.debug("switch at t_s=%d widened by %g: model share %.3f", t, f, share)
            if share > out[3]:
                out = (replace(cand, imitation=float(self.imitation(Kt, bt)[0])), f, t, share)
        return out

    def safe_prefix(self, sets: InductiveSets, coords: Coordinates) -> int:
        """How many boxes after B_0 of a (possibly stopped) single sweep are safe: boxes 1..v have loss 0."""
        return safe_prefix(sets, self.spec, coords, self.state_clip)

    def anchor_coordinates(self, K: np.ndarray, b: np.ndarray) -> Coordinates:
        """The modal coordinates of an anchor's closed loop (K (H, m, n), b (H, m)), near-repeated real
        eigenvalues merged (cartpole's LQR anchors need it, see :meth:`sweep_own`). One instance per anchor, so
        its z-model is transformed and compiled once for all switched candidates of the anchor."""
        cache = self.__dict__.setdefault("_anchor_coords", {})
        key = (K.tobytes(), b.tobytes())
        if key not in cache:
            A = closed_loop_matrix(self.model, K, b, self.init_box.mean(axis=1), self.low, self.high)
            cache[key] = modal_coordinates(A, merge_gap=0.05)
        return cache[key]

    def anchored_start(self, theta_ls: np.ndarray, clock: "_Clock") -> tuple[np.ndarray, Candidate | None, dict]:
        """The start of the search (docs/shield.md): returns the start theta, a verified candidate (or None)
        and statistics (``stats["start"]`` names the start). In this order, the first that verifies wins:

        1. theta_LS alone (a well-trained pi_NN: the anchors cost nothing);
        1b. tracking controllers (:meth:`tracking_start`): time-varying LQR about pi_NN's mean model rollout.
           Where theta_LS verifies too, or (later) a time-switched start does, :meth:`more_used` picks between
           the two by model share;
        2. time-switched controllers (:meth:`switched_start`): theta_LS for t < t_s, then an LQR anchor toward
           the network's end state on the model; the largest t_s that verifies wins (the most network-like);
        3. blends (1 - w) theta_LS + w theta_anchor (w = 1: the anchor itself), all evaluated in ONE flowpipe
           call and one batched imitation rollout; the first ``anchor_checks`` candidates of two rankings taken
           in turn (flowpipe-safe ones by imitation loss; all by the ``box_proxy`` score) are checked on their
           inductive boxes, and the verified one with the lowest imitation loss is the start.

        Every budget is a count of candidates, so the start does not depend on the machine's load."""
        cfg = self.cfg
        n, m, H = self.model.n_state, len(self.low), self.H
        stats: dict = {"anchors": 0, "candidates": 1, "checked": 0, "switched": 0, "start": "least squares"}
        K, b = _unpack(theta_ls[None], H, m, n)
        ident = identity_coordinates(n)
        res = self.flowpipe(K, b)
        if float(np.asarray(res.loss, float)[0]) == 0.0:
            sets, coords = self.sweep_own(K, b)
            stats["checked"] = 1
            if float(sets.loss[0]) == 0.0:
                self.coords = coords
                LS = self.imitation(K, b)
                fit = (theta_ls, Candidate.of(K, b, 0, float(LS[0]), sets, coords, np.asarray(res.boxes)[0],
                                              0.0), stats)
                tracked = self.tracking_start(stats, clock)
                if tracked is None:
                    stats["start"], self.coords = "least squares", coords
                    return fit
                return self.more_used(fit, "least squares", tracked, stats["start"], stats)
            prefix = self.safe_prefix(sets, coords)
            if not coords.identity:
                prefix = max(prefix, self.safe_prefix(self._sweep(K, b, ident, stop_at_violation=True), ident))
        else:
            prefix = self.safe_prefix(self._sweep(K, b, ident, stop_at_violation=True), ident)
        stats["ls_safe_prefix"] = prefix
        tracked = self.tracking_start(stats, clock)
        points = [self.init_box.mean(axis=1)]
        toward_network = np.all(np.isfinite(self.pi_final)) and bool(np.all(self.spec.holds(self.pi_final[None])))
        if toward_network:
            points.append(self.pi_final)
        Ka, ba, infos = lqr_anchors(self.model, points, self.low, self.high, H, cfg.anchor_r, cfg.anchor_damping)
        if cfg.constant_anchors:
            Kc, bc, cinfos = constant_anchors(self.low, self.high, H, n)
            Ka, ba, infos = np.concatenate([Ka, Kc]), np.concatenate([ba, bc]), infos + cinfos
        if self.priors:
            # controllers verified in earlier epochs and still valid for this model (the shield's tubes): their
            # blends with theta_LS follow the new network from a controller known to verify
            Ka = np.concatenate([Ka, np.stack([p.K for p in self.priors])])
            ba = np.concatenate([ba, np.stack([p.b for p in self.priors])])
            infos = infos + [{"earlier": p.epoch, "source": -1} for p in self.priors]
        stats["anchors"] = len(infos)
        if not infos:
            return theta_ls, None, stats
        if cfg.switch_fractions and prefix >= 1:
            targets = [a for a, info in enumerate(infos) if toward_network and info["source"] == 1] \
                or [a for a, info in enumerate(infos) if "constant" not in info]
            found = self.switched_start(K[0], b[0], Ka[targets], ba[targets], [infos[a] for a in targets],
                                        prefix, stats, clock)
            if found is not None:
                return found if tracked is None else \
                    self.more_used(tracked, stats["tracking_start"], found, stats["start"], stats)
        if tracked is not None:
            return tracked
        thetas = np.stack([_pack(k, bb) for k, bb in zip(Ka, ba)])
        closed = [a for a, info in enumerate(infos) if "constant" not in info]
        cands, labels = blend(theta_ls, thetas[closed], cfg.blend_ws)
        labels = [(closed[a] if a >= 0 else -1, w) for a, w in labels]
        # the constant-action anchors are not blended and not ranked: only checked last, pure, while nothing
        # else verified (their low imitation loss along their own rollouts, where pi_NN saturates, would
        # otherwise pick open-loop tubes that follow the network less than the closed-loop anchors' do)
        opened = [a for a in range(len(infos)) if a not in closed]
        last = list(range(len(cands), len(cands) + len(opened)))
        if opened:
            cands = np.concatenate([cands, thetas[opened]])
            labels += [(a, 1.0) for a in opened]
        stats["candidates"] = len(cands)
        K, b = _unpack(cands, H, m, n)
        LS, centres = self.imitation(K, b, centres=True)
        res = self.flowpipe(K, b)
        FL = np.where(np.isfinite(np.asarray(res.loss, float)), np.asarray(res.loss, float), np.inf)
        proxy = box_proxy(self.model, K, b, self.init_box, self.low, self.high, self.spec, centres)
        safe = np.flatnonzero(FL == 0.0)
        # two rankings taken in turn: flowpipe-safe ones by imitation loss (the best start when it verifies),
        # and all of them by the linear box-sweep score (which predicts the inductive check: a tightly
        # converging flowpipe can still have boxes that wrap, and the flowpipe loss of noisy models is
        # dominated by the wrapping of the accumulated eps and ranks badly)
        order = [i for i in _interleave(list(safe[np.argsort(LS[safe], kind="stable")]),
                                        list(np.lexsort((LS, FL, proxy)))) if i not in last]
        best_loss, best_i = np.inf, int(order[0])
        A_ls = closed_loop_matrix(self.model, K[0], b[0], self.init_box.mean(axis=1), self.low, self.high)
        refs = (modal_coordinates(A_ls), *(p.coords for p in self.priors[:1] if not p.coords.identity))
        to_check = [i for i in order if not (i == 0 and stats["checked"])][:cfg.anchor_checks]
        # the pure closed-loop anchors the ranked budget left out, then the constant ones: a last resort, checked
        # only while nothing verified (a network that moves the blends' ranking must not lose a verifiable anchor)
        pure = [i for i in order if labels[i][1] == 1.0 and labels[i][0] >= 0 and i not in to_check]
        last = _last_resort_order(pure, last, FL)
        # the sweeps in the original coordinates of all candidates to check: ONE batched sweep
        pre = self._sweep(K[to_check], b[to_check], ident, stop_at_violation=True) if to_check else None
        found: tuple | None = None     # (imitation loss, index, sets, coords) of the best verified candidate
        for k, i in enumerate(to_check + last):
            if clock.over():
                break
            if found is not None and (LS[i] >= found[0] or k >= len(to_check)):
                continue               # cannot beat the verified one already found
            # a blend in its own coordinates (car_racing's w = 0.25 blend verifies only there), then theta_LS's
            sets, coords = self.sweep_own(K[i:i + 1], b[i:i + 1], refs,
                                          identity_sets=_take(pre, k) if k < len(to_check) else None)
            stats["checked"] += 1
            loss = float(sets.loss[0])
            log.debug("anchor check %d: candidate %s, flowpipe loss %.3g, proxy %.3g, box loss %.3g, %.1f s",
                      stats["checked"], labels[i], FL[i], proxy[i], loss, clock.elapsed())
            if loss < best_loss:
                best_loss, best_i = loss, int(i)
            if loss == 0.0:
                found = (float(LS[i]), int(i), sets, coords)
        if found is not None:
            _, i, sets, coords = found
            stats["start"] = _blend_label(labels[i], infos)
            self.coords = coords
            verified = Candidate.of(K, b, i, float(LS[i]), sets, coords, np.asarray(res.boxes)[i], float(FL[i]))
            log.info("anchored start: %s (imitation %.4g, %d of %d candidates checked)", stats["start"],
                     LS[i], stats["checked"], len(cands))
            return cands[i].copy(), verified, stats
        stats["start"] = _blend_label(labels[best_i], infos)
        stats["start_box_loss"] = float(best_loss)
        log.info("anchored start: none verified (%d checked); starting from %s, safety loss %.4g",
                 stats["checked"], stats["start"], best_loss)
        return cands[best_i].copy(), None, stats

    def tracking_start(self, stats: dict, clock: "_Clock"):
        """Tracking candidates (:func:`velm.control.anchors.tracking_anchors`): time-varying LQR about pi_NN's
        mean rollout on the model, which play the network's own actions along it. All are swept in the original
        coordinates in ONE batched call; then, lowest imitation loss first, the first that verifies wins, up to
        ``tracking_checks`` of the failing ones swept again in their own modal coordinates. Returns
        (theta, candidate, stats) or None."""
        cfg = self.cfg
        if not cfg.tracking_r:
            return None
        X = self.pi_mean[:self.H]
        Kt, bt, infos = tracking_anchors(self.model, X, self.pi_clipped(X), cfg.tracking_r, cfg.tracking_damping)
        stats["tracking"] = len(infos)
        if not infos:
            return None
        LS = self.imitation(Kt, bt)
        ident = identity_coordinates(self.model.n_state)
        pre = self._sweep(Kt, bt, ident, stop_at_violation=True)
        found, checks = None, 0
        for i in (int(i) for i in np.argsort(np.where(np.isfinite(LS), LS, np.inf), kind="stable")):
            if float(pre.loss[i]) == 0.0:
                found = (i, _take(pre, i), ident)
                break
            if checks >= cfg.tracking_checks or cfg.coordinates == "identity" or clock.over():
                continue
            sets, coords = self.sweep_own(Kt[i:i + 1], bt[i:i + 1], identity_sets=_take(pre, i))
            checks += 1
            log.debug("tracking candidate %s: box loss %.3g", anchor_label(infos[i]), float(sets.loss[0]))
            if float(sets.loss[0]) == 0.0:
                found = (i, sets, coords)
                break
        stats["tracking_checks"] = checks
        if found is None:
            log.info("tracking start: none of %d verified", len(infos))
            return None
        i, sets, coords = found
        stats["start"] = stats["tracking_start"] = anchor_label(infos[i])
        self.coords = coords
        log.info("tracking start: %s (imitation %.4g)", stats["start"], LS[i])
        return _pack(Kt[i], bt[i]), Candidate.of(Kt, bt, i, float(LS[i]), sets, coords, None, None), stats

    def more_used(self, first: tuple, first_label: str, second: tuple, second_label: str, stats: dict) -> tuple:
        """Of two verified starts (theta, candidate, stats), the one whose tube the shield would let pi_NN use
        more (:meth:`model_share`; ties: the first). L_S does not decide: a controller that holds the state
        where pi_NN acts little imitates it "well" there (a symmetric initial box makes the mean rollout of a
        drifting pi_NN stay at the centre, and the tracking controller with it), and theta_LS, fitted to
        states spread around the network's path, can verify with a tube the network leaves."""
        shares = (self.model_share(first[1]), self.model_share(second[1]))
        stats["model_shares"] = f"{first_label}: {shares[0]:.3f}; {second_label}: {shares[1]:.3f}"
        log.info("verified starts by model share: %s", stats["model_shares"])
        win, label = (second, second_label) if shares[1] > shares[0] else (first, first_label)
        stats["start"] = label
        if not label.startswith("time-switched"):
            stats.pop("switch_time", None)
        self.coords = win[1].coords
        return win

    def switched_start(self, K_ls: np.ndarray, b_ls: np.ndarray, Ka: np.ndarray, ba: np.ndarray,
                       infos: list[dict], prefix: int, stats: dict, clock: "_Clock"):
        """Time-switched candidates: theta_LS for t < t_s, anchor a from t_s on, for the switch times of
        :func:`switch_times` (at most theta_LS's safe prefix) and every anchor. All of them are swept in the
        original coordinates in ONE batched call; then up to ``switch_checks`` that failed there (and could
        beat the best verified one) are swept in the modal coordinates of their anchor's closed loop, anchor by
        anchor in the order of the pure anchors' ``box_proxy`` score, latest switch first. The verified
        candidate with the largest t_s (lowest imitation loss among equals) is moved to a later switch time by
        bisection toward the next larger t_s that failed (``switch_refine`` steps, in the coordinates it
        verified in). Returns (theta, candidate, stats) or None."""
        cfg = self.cfg
        n, m, H = self.model.n_state, len(self.low), self.H
        ident = identity_coordinates(n)
        times = switch_times(H, prefix, cfg.switch_fractions)
        Kc, bc, labels = time_switched(K_ls, b_ls, Ka, ba, times)
        stats["switched"] = len(labels)
        if not labels:
            return None
        LS = self.imitation(Kc, bc)
        pre = self._sweep(Kc, bc, ident, stop_at_violation=True)
        best: tuple | None = None          # (t_s, imitation, anchor, sets, coords)

        def better(t_s: int, imitation: float) -> bool:
            return best is None or (t_s, -imitation) > (best[0], -best[1])

        for i, (t_s, a) in enumerate(labels):       # verified in the original coordinates: no extra cost
            if float(pre.loss[i]) == 0.0 and better(t_s, float(LS[i])):
                best = (t_s, float(LS[i]), a, _take(pre, i), ident)
        checks = 0
        if cfg.coordinates != "identity" and cfg.switch_checks > 0:
            # the rest in the modal coordinates of their anchor's closed loop, anchor by anchor (one z-model
            # compilation each) in the order of the pure anchors' box_proxy score, latest switch first
            _, centres = self.imitation(Ka, ba, centres=True)
            proxy = box_proxy(self.model, Ka, ba, self.init_box, self.low, self.high, self.spec, centres)
            for a in np.argsort(proxy, kind="stable"):
                a = int(a)
                mine = [i for i in range(len(labels)) if labels[i][1] == a and float(pre.loss[i]) != 0.0
                        and better(labels[i][0], float(LS[i]))]
                if not mine or checks >= cfg.switch_checks or clock.over():
                    continue
                coords_a = self.anchor_coordinates(Ka[a], ba[a])
                if coords_a.identity:
                    continue
                for i in mine:                       # labels are ordered by decreasing t_s
                    if checks >= cfg.switch_checks or clock.over():
                        break
                    sets = self._sweep(Kc[i:i + 1], bc[i:i + 1], coords_a, stop_at_violation=True)
                    checks += 1
                    log.debug("switched candidate t_s=%d anchor %d: box loss %.3g", labels[i][0], a,
                              float(sets.loss[0]))
                    if float(sets.loss[0]) == 0.0:
                        best = (labels[i][0], float(LS[i]), a, sets, coords_a)
                        break
        found = best
        stats["switch_checks"] = checks
        if found is None:
            log.info("time-switched start: none of %d verified (t_s in %s)", len(labels), times)
            return None
        t_s, imitation, a, sets, coords = found
        # search moves that change the start: a later switch (bisection toward the next larger t_s that failed)
        failed_above = [t for t in times if t > t_s] + [min(prefix, H - 1) + 1]
        lo, hi = t_s, min(failed_above)
        for _ in range(cfg.switch_refine):
            mid = (lo + hi) // 2
            if mid <= lo or clock.over():
                break
            Km, bm, _ = time_switched(K_ls, b_ls, Ka[a:a + 1], ba[a:a + 1], [mid])
            trial = self._sweep(Km, bm, coords, stop_at_violation=True)
            stats["switch_checks"] = stats.get("switch_checks", 0) + 1
            if float(trial.loss[0]) == 0.0:
                lo, sets = mid, trial
                imitation = float(self.imitation(Km, bm)[0])
            else:
                hi = mid
        t_s = lo
        Kf, bf, _ = time_switched(K_ls, b_ls, Ka[a:a + 1], ba[a:a + 1], [t_s])
        stats["switch_time"] = t_s
        stats["start"] = _switch_label(t_s, anchor_label(infos[a]))
        # what :meth:`widen_switched` needs to build the same switch at earlier times
        self.switch_parts = (K_ls, b_ls, Ka[a], ba[a], anchor_label(infos[a]), times)
        self.coords = coords
        log.info("time-switched start: %s (imitation %.4g)", stats["start"], imitation)
        return _pack(Kf[0], bf[0]), Candidate.of(Kf, bf, 0, imitation, sets, coords, None, None), stats


def _extended(model, ctrl: TimeVaryingLinear, ctrl_z: TimeVaryingLinear, boxes: np.ndarray, bl: np.ndarray,
              spec, prob: "_Problem", coords: Coordinates, steps: int) -> tuple:
    """(ctrl, ctrl_z, boxes, box losses) of the tube continued past H with its last gain
    (:func:`velm.control.inductive.extend_tube`) and the whole family re-checked; the tube unchanged when no
    step could be added or the re-check fails."""
    more, more_loss = extend_tube(model, ctrl_z, boxes, spec, prob.reach_kw, coords, steps)
    prob.reach_calls += len(more) + 1
    if not len(more):
        return ctrl, ctrl_z, boxes, bl
    E = len(more)

    def longer(c: TimeVaryingLinear) -> TimeVaryingLinear:
        return TimeVaryingLinear(np.concatenate([c.K, np.repeat(c.K[-1:], E, axis=0)]),
                                 np.concatenate([c.b, np.repeat(c.b[-1:], E, axis=0)]), c.low, c.high)

    long_z, all_boxes = longer(ctrl_z), np.concatenate([boxes, more])
    ok, _ = check_inductive(model, long_z, all_boxes, prob.reach_kw, coords)
    prob.reach_calls += 1
    all_loss = box_losses(spec, coords.to_s(all_boxes))
    if not ok or np.any(all_loss[1:] > 0):
        log.warning("the tube extended by %d steps failed its re-check; it is kept at its horizon", E)
        return ctrl, ctrl_z, boxes, bl
    log.info("tube extended by %d steps past the horizon", E)
    return longer(ctrl), long_z, all_boxes, all_loss


def _switch_label(t_s: int, anchor: str) -> str:
    """The ``start`` of the fit switched to ``anchor`` at t_s (t_s = 0: the anchor alone)."""
    return f"time-switched t_s={t_s} to {anchor}" if t_s else f"anchor {anchor}"


def _blend_label(label: tuple[int, float], infos: list[dict]) -> str:
    a, w = label
    if a < 0:
        return "least squares"
    if w == 1.0 and "earlier" in infos[a]:
        return anchor_label(infos[a])
    return f"anchor {anchor_label(infos[a])}" if w == 1.0 else f"blend w={w:g} with {anchor_label(infos[a])}"


class _Clock:
    """The wall-clock safety net: the budgets that decide a result are counts (iterations, candidates); this
    only stops a distillation that runs past ``limit`` seconds, and remembers that it did (``tripped``)."""

    def __init__(self, limit: float):
        self.t0, self.limit, self.tripped = time.perf_counter(), float(limit), False

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def over(self) -> bool:
        if not self.tripped and self.elapsed() > self.limit:
            self.tripped = True
            log.warning("distillation: the wall-clock safety net (max_seconds=%g) stopped the search", self.limit)
        return self.tripped


def _take(sets: InductiveSets, k: int) -> InductiveSets:
    """Candidate k of a batched sweep as a sweep of one candidate."""
    return InductiveSets(sets.boxes[k:k + 1], sets.ok[k:k + 1], sets.loss[k:k + 1], sets.step_loss[k:k + 1], 0,
                         0.0)


def _last_resort_order(pure: list[int], constant: list[int], flow_loss: np.ndarray) -> list[int]:
    """The order in which the last resorts are checked (the first that verifies wins): the flowpipe-safe ones
    first, then the rest, each part with the pure closed-loop anchors before the constant actions. A candidate
    whose flowpipe already leaves the safe set rarely gets safe boxes (lalo: the one verifiable last resort, a
    constant action, was the only flowpipe-safe one of 22; checking it first saves ~7 s)."""
    both = [*pure, *constant]
    return [i for i in both if flow_loss[i] == 0.0] + [i for i in both if flow_loss[i] != 0.0]


def _interleave(first: list, second: list) -> list:
    """first[0], second[0], first[1], second[1], ... without repeats (the rest of the longer list last)."""
    out: list = []
    seen: set = set()
    for k in range(max(len(first), len(second))):
        for seq in (first, second):
            if k < len(seq) and int(seq[k]) not in seen:
                seen.add(int(seq[k]))
                out.append(int(seq[k]))
    return out


def _pack(K: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.concatenate([K.reshape(-1), b.reshape(-1)])


def _unpack(theta: np.ndarray, H: int, m: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """theta (..., H*m*n + H*m) -> K (..., H, m, n), b (..., H, m)."""
    k = H * m * n
    lead = theta.shape[:-1]
    return theta[..., :k].reshape(lead + (H, m, n)), theta[..., k:].reshape(lead + (H, m))


# ---------------------------------------------------------------------------------------------- Algorithm 3

def approximate(model, policy: Any, spec, init_box: Any, horizon: int, low: Any, high: Any, *,
                config: DistillConfig | None = None,
                state_clip: tuple[np.ndarray, np.ndarray] | None = None,
                priors: Sequence[Prior] = ()) -> VerifiedController | SynthesisFailure:
    """Distil ``policy`` (batch of states -> actions; a torch module or SB3 model is adapted) into a
    time-varying linear controller verified safe on ``model`` (Algorithm 3). ``priors``: controllers verified
    earlier on this model, extra anchors of the start (newest first)."""
    cfg = config or DistillConfig()
    clock = _Clock(cfg.max_seconds)
    n, m = model.n_state, model.n_action
    H = int(horizon)
    if H < 1:
        raise ConfigError(f"horizon must be positive, got {horizon}")
    init_box = np.asarray(init_box, dtype=float)
    if init_box.shape != (n, 2) or np.any(init_box[:, 0] > init_box[:, 1]):
        raise ConfigError(f"initial box must have shape {(n, 2)} with lo <= hi, got {init_box.tolist()}")
    low = np.broadcast_to(np.asarray(low, float), (m,))
    high = np.broadcast_to(np.asarray(high, float), (m,))
    priors = tuple(priors)
    for p in priors:
        if not isinstance(p, Prior) or np.ndim(p.K) != 3 or np.shape(p.K)[1:] != (m, n) \
                or np.shape(p.K)[0] < H or np.shape(p.b) != (np.shape(p.K)[0], m) \
                or not (np.all(np.isfinite(p.K)) and np.all(np.isfinite(p.b))):
            raise ConfigError(f"a prior controller must be a velm.control.distill.Prior with finite K of shape "
                              f"(H', {m}, {n}) and b of shape (H', {m}), H' >= {H}")
    # an extended tube's controller is longer than H: its first H steps are the anchor
    priors = tuple(replace(p, K=np.asarray(p.K)[:H], b=np.asarray(p.b)[:H]) for p in priors)
    prob = _Problem(model, as_batch_policy(policy, m), spec, init_box, H, low, high, cfg, state_clip,
                    priors if cfg.anchors else ())

    K0, b0 = prob.ls_init()
    theta = _pack(K0, b0)
    best: Candidate | None = None     # best verified candidate (lowest L_S)
    stale = 0                          # iterations since the best verified L_S last improved
    start_stats: dict = {"start": "least squares"}
    if cfg.anchors:
        theta, best, start_stats = prob.anchored_start(theta, clock)
        if best is not None:
            stale = -1                 # the search still takes at least one step from a verified start
    lam = cfg.lambda0
    mode = "inductive" if cfg.search_sets == "inductive" else "flowpipe"
    if best is not None and best.flow_loss is not None and best.flow_loss > 0.0 and cfg.search_sets == "auto":
        mode = "inductive"             # verified on its boxes but not on the flowpipe: search on the boxes
    if best is None and start_stats.get("start_box_loss", 0.0) > 0.0 and cfg.search_sets == "auto":
        # the start already failed on its boxes: searching on the flowpipe loss (often 0 for it) would not move
        # it, so the search descends the inductive loss from the first iteration
        mode = "inductive"
    history: list[dict] = []
    last_safety = np.inf
    N, top_b = cfg.directions, cfg.top_b
    iterations = 0
    stop_reason = ""
    search_iters = cfg.max_iters + 1
    start_label = str(start_stats["start"])
    if best is not None and not cfg.refine_verified_ls \
            and (start_label == "least squares" or start_label.startswith(("time-switched", "tracking"))):
        # theta_LS verified: L_D = 0 and theta_LS minimises the imitation error already; a random-search step
        # from it made L_S worse in every benchmark and training epoch measured (docs/shield.md). A verified
        # time-switched start is theta_LS up to t_s and was already moved to the latest switch that verifies; a
        # verified tracking start plays pi_NN's own actions along its mean rollout.
        search_iters = 0
        stop_reason = f"{start_label.split(' t_s')[0]} start verified"
        last_safety = 0.0
        history.append({"iter": 0, "imitation": best.imitation, "safety": 0.0, "lambda": lam, "mode": mode,
                        "seconds": clock.elapsed()})

    for it in range(search_iters):
        iterations = it
        deltas = prob.rng.standard_normal((N, theta.size))
        thetas = np.concatenate([theta[None], theta + cfg.nu * deltas, theta - cfg.nu * deltas])
        K, b = _unpack(thetas, H, m, n)
        LS = prob.imitation(K, b)
        flow_boxes = None
        sets = None
        if mode == "flowpipe":
            res = prob.flowpipe(K, b)
            LD = np.asarray(res.loss, dtype=float).copy()
            flow_boxes = np.asarray(res.boxes)[0]
            # a flowpipe-safe centre is checked on its inductive boxes, unless it cannot beat the best one
            if LD[0] == 0.0 and (best is None or LS[0] < best.imitation):
                sets = prob.sweep(K[:1], b[:1])
                centre_loss = float(sets.loss[0])
                if centre_loss > 0.0:
                    log.info("iteration %d: flowpipe safe but inductive boxes are not (loss %.3g)", it, centre_loss)
                    LD[0] = centre_loss
                    if cfg.search_sets == "auto":
                        mode = "inductive"
                centre_sets = sets
            else:
                centre_sets = None
        else:
            sets = prob.sweep(K, b)
            LD = sets.loss.copy()
            centre_sets = sets
        finite_LD = np.where(np.isfinite(LD), LD, cfg.diverged_loss)
        last_safety = float(LD[0])
        history.append({"iter": it, "imitation": float(LS[0]), "safety": last_safety, "lambda": lam,
                        "mode": mode, "seconds": clock.elapsed()})
        log.debug("iteration %d: L_S=%.4g L_D=%.4g lambda=%.3g", it, LS[0], LD[0], lam)

        improved = False
        if LD[0] == 0.0 and centre_sets is not None and centre_sets.loss[0] == 0.0:
            if best is None or LS[0] < best.imitation:
                improved = best is None or best.imitation - LS[0] > cfg.rtol * best.imitation + cfg.atol
                if improved and it > 0:
                    start_label = f"search from {start_stats['start']}"
                best = Candidate.of(K, b, 0, float(LS[0]), centre_sets, prob.coords, flow_boxes,
                                    0.0 if flow_boxes is not None else None)
        if best is not None:
            stale = 0 if improved else stale + 1
            if stale >= cfg.patience:
                stop_reason = "converged"
                break
        if it == cfg.max_iters:
            stop_reason = "iteration cap"
            break
        if clock.over():
            stop_reason = f"time cap: the wall-clock safety net max_seconds={cfg.max_seconds:g} stopped the search"
            break

        # random-search step on L = L_S + lambda * L_D
        L = LS + lam * finite_LD
        Lp, Lm = L[1:N + 1], L[N + 1:]
        order = np.argsort(np.minimum(Lp, Lm))[:top_b]
        sigma = float(np.std(np.concatenate([Lp[order], Lm[order]])))
        if sigma > 0 and np.isfinite(sigma):
            grad = ((Lp[order] - Lm[order])[:, None] * deltas[order]).sum(axis=0) / (top_b * sigma)
            theta = theta - cfg.alpha * grad
        lam = lam + cfg.lambda_lr * float(finite_LD[0])

    seconds = clock.elapsed()
    if best is None:
        reason = (f"no controller verified within {iterations} iteration(s) and {seconds:.1f} s ({stop_reason}); "
                  f"last safety loss {last_safety:.4g}. Try a larger max_iters/max_seconds, a smaller initial box, "
                  f"or a model with a smaller eps.")
        K, b = _unpack(theta, H, m, n)
        return SynthesisFailure(reason, TimeVaryingLinear(K, b, low, high), last_safety, history, seconds,
                                prob.reach_calls, iterations, start_label, start_stats, clock.tripped)

    best, widened = prob.widen(best) if cfg.widen else (best, 0.0)
    if cfg.widen and "switch_time" in start_stats and start_label.startswith("time-switched"):
        best, widened, t_s, share = prob.widen_switched(best, widened, int(start_stats["switch_time"]))
        if t_s != start_stats["switch_time"]:
            log.info("time-switched start moved from t_s=%d to %d for a wider tube (model share %.3f)",
                     start_stats["switch_time"], t_s, share)
            start_stats["switch_time"] = t_s
            start_label = start_stats["start"] = _switch_label(t_s, prob.switch_parts[4])
        start_stats["model_share"] = share
    start_stats["widened"] = widened
    if widened:
        log.info("B_0 widened by %g times the spread of the network's rollouts", widened)
    ctrl = TimeVaryingLinear(best.K, best.b, low, high)
    coords = best.coords
    ctrl_z = TimeVaryingLinear(coords.gains(best.K), best.b, low, high)
    boxes = best.boxes
    ok, bad = check_inductive(model, ctrl_z, boxes, prob.reach_kw, coords)
    prob.reach_calls += 1
    bl = box_losses(spec, coords.to_s(boxes))
    seconds = clock.elapsed()
    if not ok or np.any(bl[1:] > 0):
        reason = (f"the final boxes failed the independent re-check (non-inductive steps {bad.tolist()[:10]}, "
                  f"max box loss {float(np.max(bl[1:])):.3g}); this indicates an inconsistent reachability result")
        return SynthesisFailure(reason, ctrl, float(np.max(bl[1:])), history, seconds, prob.reach_calls, iterations,
                                start_label, start_stats, clock.tripped)
    closed, closed_loss, wrap, grown = close_tube(model, ctrl_z, boxes, bl, spec, prob.reach_kw, coords,
                                                  cfg.loop_growth)
    prob.reach_calls += 1
    extra = round(cfg.extension * H)
    if wrap is None and extra > 0:
        # a looped tube is admissible at every index and time already (and its B_H may have been grown, which
        # an extension from the swept B_H would lose); any other tube is extended, then tested for a loop again
        longer = _extended(model, ctrl, ctrl_z, boxes, bl, spec, prob, coords, extra)
        if longer[0].horizon > H:
            ctrl, ctrl_z, boxes, bl = longer
            closed, closed_loss, wrap, grown = close_tube(model, ctrl_z, boxes, bl, spec, prob.reach_kw, coords,
                                                          cfg.loop_growth)
            prob.reach_calls += 1
    start_stats["extension"] = ctrl.horizon - H
    if grown:   # B_H was grown: the whole family is checked again before it is kept
        ok, _ = check_inductive(model, ctrl_z, closed, prob.reach_kw, coords)
        prob.reach_calls += 1
        if ok and not np.any(box_losses(spec, coords.to_s(closed))[1:] > 0):
            boxes, bl = closed, closed_loss
        else:
            wrap = None
    seconds = clock.elapsed()
    log.info("verified after %d iteration(s), %.2f s, %d reach calls, L_S=%.4g%s%s", iterations, seconds,
             prob.reach_calls, best.imitation,
             f", extended by {ctrl.horizon - H} steps" if ctrl.horizon > H else "",
             "" if wrap is None else f", looped (B_H maps into B_{wrap})")
    return VerifiedController(ctrl, boxes, bl, best.imitation, history, seconds, prob.reach_calls, iterations,
                              best.flow, coords, ctrl_z, start_label, cfg.reach, start_stats=start_stats,
                              time_capped=clock.tripped, wrap=wrap)


def approximate_card(card, model, policy: Any, *, config: DistillConfig | None = None,
                     priors: Sequence[Prior] = (), **overrides: Any) -> VerifiedController | SynthesisFailure:
    """:func:`approximate` with the initial box, horizon, action bounds, formula and state clipping of a card."""
    cfg = config or DistillConfig.for_benchmark(card.name, **overrides)
    if config is not None and overrides:
        cfg = replace(config, **overrides)
    clip = None
    if getattr(card, "state_clip_low", None) is not None:
        clip = (np.asarray(card.state_clip_low, float), np.asarray(card.state_clip_high, float))
    init = np.stack([np.asarray(card.init_low, float), np.asarray(card.init_high, float)], axis=-1)
    return approximate(model, policy, card.spec_obj(), init, card.horizon, card.action_low, card.action_high,
                       config=cfg, state_clip=clip, priors=priors)
