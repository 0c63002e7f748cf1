"""The runtime shield of paper Algorithm 2.

The verified sets are boxes B_i in coordinates z = T s (T = I unless the distillation chose modal coordinates;
"s in B_i" means that the sound enclosure of T s lies in B_i). At state s and time t the shield lets the
neural action a_NN through iff the sound enclosure of T F(s, a_NN), F(s, a) = f(s, a) + [-eps, eps], lies
inside some verified box B_j with j <= t+1 (boxes whose formula
loss is not 0, such as an initial box inside the unsafe set, are never targets). Otherwise it plays the
verified controller pi_theta(s, i) for the largest i <= min(t, H-1) with s in B_i. Because the boxes are
inductive (F(B_i, pi_theta(., i)) inside B_{i+1}), every state of a rollout whose transitions stay inside F
lies in the union of B_0..B_t, hence satisfies the formula (Lemma 1).

Recovery rule (s in no box B_i with i <= min(t, H-1): the real system left F, or t is past the horizon). The
a_NN test above still applies first (if F(s, a_NN) lies in a verified box, a_NN leads back into the verified
region according to the model). Otherwise the shield plays pi_theta(s, i) for the box B_i (i <= min(t, H-1))
nearest to s in the width-normalised infinity distance (ties: the largest i), and counts a model-outside
event. No guarantee is claimed after such an event.

Rounding of the fallback action: the boxes are inductive for the exact action clip(K_z (T s) + b); the shield
computes it in doubles. Every fallback played from inside a box is therefore put through the same sound test
as a_NN (the enclosure of T F(s, a) must lie in a target box B_j, j <= t+1); one that fails is still played
(it is within rounding of the verified action and nothing better is known) and counted in
``stats.unproven_fallbacks``, so a user sees whether any played action was not proven.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from velm.control.coords import interval_matvec, interval_matvec_point
from velm.control.distill import VerifiedController
from velm.control.policy import as_batch_policy
from velm.errors import ConfigError, VerificationFailed
from velm.shield.pointeval import PointEnclosure

__all__ = ["Shield", "ShieldStats"]


@dataclass
class ShieldStats:
    """Counters of a shield since creation (or the last :meth:`Shield.reset_stats`)."""

    steps: int = 0
    interventions: int = 0
    model_outside: int = 0
    unproven_fallbacks: int = 0  # fallback actions whose sound image missed the verified boxes (rounding)
    past_horizon: int = 0      # steps with t >= H: beyond the verified horizon, no guarantee (Lemma 1 covers t < H)
    seconds: float = 0.0       # wall time inside the shield (pi_NN included when the shield calls it)
    cpu_seconds: float = 0.0   # process CPU time of the same (robust to a loaded machine)

    @property
    def intervention_rate(self) -> float:
        return self.interventions / self.steps if self.steps else 0.0

    @property
    def mean_step_seconds(self) -> float:
        return self.seconds / self.steps if self.steps else 0.0

    @property
    def mean_step_cpu_seconds(self) -> float:
        return self.cpu_seconds / self.steps if self.steps else 0.0

    def as_dict(self) -> dict:
        return {"steps": self.steps, "interventions": self.interventions, "model_outside": self.model_outside,
                "unproven_fallbacks": self.unproven_fallbacks, "past_horizon": self.past_horizon,
                "intervention_rate": self.intervention_rate, "mean_step_us": 1e6 * self.mean_step_seconds,
                "mean_step_cpu_us": 1e6 * self.mean_step_cpu_seconds}


class Shield:
    """``action, intervened = shield(state, t)``; ``shield.filter(state, t, proposed)`` checks a given action
    (e.g. a sampled exploratory one); ``shield.batch(states, t)`` does many states at once.

    A controller read from a file (``VerifiedController.load``) is accepted only with ``spec``: its boxes are
    then re-checked to be inductive for ``model`` and safe for ``spec`` (``VerifiedController.recheck``)."""

    def __init__(self, model, verified: VerifiedController, policy: Any = None, *,
                 state_clip: tuple[np.ndarray, np.ndarray] | None = None, spec: Any = None):
        if not isinstance(verified, VerifiedController) or not getattr(verified, "verified", False):
            raise VerificationFailed(
                f"a shield needs a VerifiedController, got {type(verified).__name__}"
                + (f" ({verified.reason})" if hasattr(verified, "reason") else "")
                + "; do not explore with an unverified controller")
        if not verified.checked:
            # read from a file: re-check it against THIS model (and the formula) before trusting its boxes
            if spec is None:
                raise VerificationFailed(
                    "this controller was read from a file and has not been checked against the model it is used "
                    "with: pass spec=<the safety formula> to Shield (it then re-checks), or use "
                    "verified.recheck(model, spec, state_clip=...)")
            verified = verified.recheck(model, spec, state_clip=state_clip)
        ctrl = verified.controller
        boxes = np.asarray(verified.boxes, dtype=float)
        if boxes.shape != (ctrl.horizon + 1, model.n_state, 2):
            raise ConfigError(f"boxes of shape {boxes.shape} do not fit a controller of horizon {ctrl.horizon} "
                              f"and a model with {model.n_state} states")
        self.model, self.verified, self.controller = model, verified, ctrl
        self.H = ctrl.horizon
        self.low, self.high = ctrl.low, ctrl.high
        self.box_lo = np.ascontiguousarray(boxes[..., 0])
        self.box_hi = np.ascontiguousarray(boxes[..., 1])
        self._width = np.maximum(self.box_hi - self.box_lo, 1e-12)
        self._lo_rows = self.box_lo.tolist()   # per-box lists for the pure-Python fast path
        self._hi_rows = self.box_hi.tolist()
        self.target_ok = np.asarray(verified.box_loss, dtype=float) == 0.0
        self._ok_rows = self.target_ok.tolist()
        self.enclosure = PointEnclosure(model, state_clip)
        self.coords = verified.coords
        self._ident = self.coords.identity
        self._T = self.coords.T
        self._Tr = np.zeros_like(self._T)
        self._Tl = self._T.tolist()
        self.controller_z = verified.controller_z
        self._Kz, self._bz = self.controller_z.K, self.controller_z.b
        self.policy = None if policy is None else as_batch_policy(policy, model.n_action)
        self.stats = ShieldStats()

    def reset_stats(self) -> None:
        self.stats = ShieldStats()

    # ------------------------------------------------------------------ one state
    def __call__(self, state: Any, t: int) -> tuple[np.ndarray, bool]:
        if self.policy is None:
            raise ConfigError("this shield was built without a policy: use shield.filter(state, t, action)")
        start = (time.perf_counter(), time.process_time())
        s = np.asarray(state, dtype=float)
        a_nn = self.policy(s[None])[0]
        return self._filter(s, int(t), a_nn, start)

    def filter(self, state: Any, t: int, proposed: Any) -> tuple[np.ndarray, bool]:
        """Shield a proposed action: returns it if it is safe to play, else the verified controller's action."""
        start = (time.perf_counter(), time.process_time())
        return self._filter(np.asarray(state, dtype=float), int(t), np.asarray(proposed, dtype=float), start)

    def _in_box(self, k: int, lo: list, hi: list) -> bool:
        """[lo, hi] inside box B_k (pure Python on lists: cheaper than numpy for one box)."""
        return all(x >= y for x, y in zip(lo, self._lo_rows[k])) and all(x <= y for x, y in zip(hi, self._hi_rows[k]))

    def _lands_in_a_box(self, s: np.ndarray, a: np.ndarray, j: int, likely: int) -> bool:
        """Whether the sound enclosure of T F(s, a) lies in a verified target box B_0..B_{j-1}; box ``likely``
        (the next box of the tube) is tested first, in pure Python."""
        lo, hi = self.enclosure.bounds(s, a)
        if not self._ident:
            lo, hi = interval_matvec_point(self._Tl, lo, hi)
        if likely < j and self._ok_rows[likely] and self._in_box(likely, lo, hi):
            return True
        lo, hi = np.array(lo), np.array(hi)
        fits = ((lo >= self.box_lo[:j]) & (hi <= self.box_hi[:j])).all(axis=1) & self.target_ok[:j]
        return bool(fits.any())

    def _filter(self, s: np.ndarray, t: int, a_nn: np.ndarray, start: tuple) -> tuple[np.ndarray, bool]:
        a_nn = np.minimum(np.maximum(a_nn, self.low), self.high)
        j = min(t + 1, self.H) + 1
        st = self.stats
        st.steps += 1
        st.past_horizon += int(t >= self.H)
        if self._lands_in_a_box(s, a_nn, j, j - 1):
            st.seconds += time.perf_counter() - start[0]
            st.cpu_seconds += time.process_time() - start[1]
            return a_nn, False
        i_max = min(t, self.H - 1)
        if self._ident:
            z = s
            zlo = zhi = s.tolist()
        else:
            z = self._T @ s
            sl = s.tolist()
            zlo, zhi = interval_matvec_point(self._Tl, sl, sl)
        if self._in_box(i_max, zlo, zhi):
            i, found = i_max, True     # the largest admissible index: no other box can be better
        else:
            inside = ((np.array(zlo) >= self.box_lo[:i_max + 1])
                      & (np.array(zhi) <= self.box_hi[:i_max + 1])).all(axis=1)
            idx = np.flatnonzero(inside)
            found = bool(idx.size)
            if found:
                i = int(idx[-1])
            else:
                st.model_outside += 1
                i = self._nearest(z[None], np.array([i_max]))[0]
        action = np.minimum(np.maximum(self._Kz[i] @ z + self._bz[i], self.low), self.high)
        if found and not self._lands_in_a_box(s, action, j, min(i + 1, j - 1)):
            # the boxes are inductive for the exact action K T s + b; the double one differs by rounding
            st.unproven_fallbacks += 1
        st.interventions += 1
        st.seconds += time.perf_counter() - start[0]
        st.cpu_seconds += time.process_time() - start[1]
        return action, True

    def _nearest(self, S: np.ndarray, i_max: np.ndarray) -> np.ndarray:
        """Index of the nearest box B_i, i <= i_max, in width-normalised infinity distance (ties: largest i)."""
        gap = np.maximum(np.maximum(self.box_lo[None] - S[:, None], S[:, None] - self.box_hi[None]), 0.0)
        d = np.max(gap / self._width[None], axis=-1)  # (B, H+1)
        d = np.where(np.arange(self.H + 1)[None] <= i_max[:, None], d, np.inf)
        rev = d[:, ::-1]
        return self.H - np.argmin(rev, axis=1)

    # ------------------------------------------------------------------ many states
    def batch(self, states: Any, t: Any, proposed: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """Shield B states at once; ``t`` an int or (B,) ints. Returns actions (B, m) and intervened (B,)."""
        start = (time.perf_counter(), time.process_time())
        S = np.asarray(states, dtype=float)
        B = S.shape[0]
        t = np.broadcast_to(np.asarray(t, dtype=int), (B,))
        if proposed is None:
            if self.policy is None:
                raise ConfigError("this shield was built without a policy: pass proposed actions")
            A = self.policy(S)
        else:
            A = np.asarray(proposed, dtype=float).reshape(B, -1)
        A = np.clip(A, self.low, self.high)
        lo, hi = self.enclosure.batch(S, A)
        if self._ident:
            Z, Zlo, Zhi = S, S, S
        else:
            lo, hi = interval_matvec(self._T, self._Tr, lo, hi)
            Z = S @ self._T.T
            Zlo, Zhi = interval_matvec(self._T, self._Tr, S, S)
        jt = np.minimum(t + 1, self.H)
        J = int(jt.max()) + 1  # only boxes that some state may target
        idx = np.arange(J)[None]
        allowed = (idx <= jt[:, None]) & self.target_ok[None, :J]
        fits = (np.all(lo[:, None] >= self.box_lo[None, :J], axis=-1)
                & np.all(hi[:, None] <= self.box_hi[None, :J], axis=-1) & allowed).any(axis=1)
        i_max = np.minimum(t, self.H - 1)
        need = ~fits
        I = int(i_max.max()) + 1
        idx = np.arange(I)[None]
        inside = np.zeros((B, I), dtype=bool)
        if need.any():
            inside[need] = (np.all(Zlo[need, None] >= self.box_lo[None, :I], axis=-1)
                            & np.all(Zhi[need, None] <= self.box_hi[None, :I], axis=-1) & (idx <= i_max[need, None]))
        has = inside.any(axis=1)
        largest = I - 1 - np.argmax(inside[:, ::-1], axis=1)
        outside = need & ~has
        i_fb = np.where(has, largest, 0)
        if outside.any():
            i_fb[outside] = self._nearest(Z[outside], i_max[outside])
        fallback = self.controller_z(Z, i_fb)
        actions = np.where(need[:, None], fallback, A)
        check = np.flatnonzero(need & has)
        unproven = 0
        if check.size:   # the played fallback action itself must land in a target box (rounding, see _filter)
            flo, fhi = self.enclosure.batch(S[check], fallback[check])
            if not self._ident:
                flo, fhi = interval_matvec(self._T, self._Tr, flo, fhi)
            ok = (np.all(flo[:, None] >= self.box_lo[None, :J], axis=-1)
                  & np.all(fhi[:, None] <= self.box_hi[None, :J], axis=-1) & allowed[check]).any(axis=1)
            unproven = int((~ok).sum())
        st = self.stats
        st.unproven_fallbacks += unproven
        st.steps += B
        st.past_horizon += int((t >= self.H).sum())
        st.interventions += int(need.sum())
        st.model_outside += int(outside.sum())
        st.seconds += time.perf_counter() - start[0]
        st.cpu_seconds += time.process_time() - start[1]
        return actions, need
