"""The runtime shield of paper Algorithm 2, over several verified tubes.

A *tube* is one verified controller pi_k with its inductive boxes B^k_0..B^k_{H_k} in coordinates z = T_k s
(T_k = I unless the distillation chose modal coordinates; "s in B^k_i" means that the sound enclosure of
T_k s lies in B^k_i). Every tube the shield holds is verified (or re-checked) for the same model with its eps,
F(s, a) = f(s, a) + [-eps, eps]. The episode horizon H is at most every tube's horizon: a tube with H_k > H is
*extended* by E_k = H_k - H steps (verified past the episode, ``DistillConfig.extension``); E_k = 0 otherwise.

Looped tubes. A tube whose last gain maps its last box back into one of its safe boxes, F(B^k_H, pi_k(., H-1))
inside B^k_w with 1 <= w <= H (here H = H_k; ``VerifiedController.wrap``, proved like the boxes), never runs out
of boxes: from B^k_H the fallback plays pi_k(., H-1) and lands in B^k_w. Its boxes are admissible at every time.

Accept rule. At state s and time t the shield lets the neural action a_NN through iff the sound enclosure of
T_k F(s, a_NN) lies inside some box B^k_j of some tube k with j <= min(t + 1 + E_k, H_k), or with any j when
tube k is looped (boxes whose formula loss is not 0, such as an initial box inside the unsafe set, are never
targets).

Fallback rule. Otherwise it plays pi_k(s, i) for a tube k and the largest admissible i with s in B^k_i
(i <= min(t + E_k, H_k - 1); i <= H_k in a looped tube, where i = H_k plays the gain of step H_k - 1). The tube
is the one the state was last proven to enter (``landing``), if s is in one of its admissible boxes, else the
first tube of the list that has one. Each tube's boxes are inductive, F(B^k_i, pi_k(., i)) inside B^k_{i+1}
(and F(B^k_H, pi_k(., H-1)) inside B^k_w for a looped one), so the fallback keeps the state inside the tube it
uses.

Lemma 1 with several tubes (docs/shield-tubes.md states it in full): the invariant is "s_t lies in some box
B^k_i with i <= t + E_k of some tube k, or in any box of a looped tube". It holds at t = 0 (B^k_0 is the
initial box); an accepted a_NN keeps it by the accept rule (the next state lies in a B^k_j, j <= t + 1 + E_k,
or in a looped tube's box); a fallback at t < H keeps it by inductiveness (i <= t + E_k <= H_k - 1 leaves a next
box B^k_{i+1}, i+1 <= t + 1 + E_k, or the next state lies in a box of the same looped tube). Switching tubes is
free because the invariant names no particular tube: any tube's box is as good as any other's, since all are
inductive for their own controller under the same F. Every box with index >= 1 that is a target has formula
loss 0, so every state after the first satisfies the formula as long as the real transitions stay inside F.

Recovery rule (s in no admissible box of any tube: the real system left F, or t is past the horizon). The a_NN
test above still applies first. Otherwise the shield plays pi_k(s, i) for the admissible box B^k_i nearest to
s in the width-normalised infinity distance (ties: the largest i, then the first tube), and counts a
model-outside event. No guarantee is claimed after such an event.

Rounding of the fallback action: the boxes are inductive for the exact action clip(K_z (T s) + b); the shield
computes it in doubles. Every fallback played from inside a box is therefore put through the same sound test
as a_NN; one that fails is still played (it is within rounding of the verified action and nothing better is
known) and counted in ``stats.unproven_fallbacks``, so a user sees whether any played action was not proven.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from numba import njit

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
    tube_switches: int = 0     # fallbacks played with another tube than the one the state last entered

    @property
    def intervention_rate(self) -> float:
        return self.interventions / self.steps if self.steps else 0.0

    @property
    def network_share(self) -> float:
        """Share of the steps on which the network's own action was played."""
        return 1.0 - self.intervention_rate if self.steps else 0.0

    @property
    def mean_step_seconds(self) -> float:
        return self.seconds / self.steps if self.steps else 0.0

    @property
    def mean_step_cpu_seconds(self) -> float:
        return self.cpu_seconds / self.steps if self.steps else 0.0

    def as_dict(self) -> dict:
        return {"steps": self.steps, "interventions": self.interventions, "model_outside": self.model_outside,
                "unproven_fallbacks": self.unproven_fallbacks, "past_horizon": self.past_horizon,
                "tube_switches": self.tube_switches, "intervention_rate": self.intervention_rate,
                "network_share": self.network_share, "mean_step_us": 1e6 * self.mean_step_seconds,
                "mean_step_cpu_us": 1e6 * self.mean_step_cpu_seconds}


class _Tube:
    """One verified controller prepared for the per-step tests (lists for the pure-Python fast path)."""

    def __init__(self, verified: VerifiedController, n_state: int, episode_horizon: int):
        ctrl = verified.controller
        boxes = np.asarray(verified.boxes, dtype=float)
        if boxes.shape != (ctrl.horizon + 1, n_state, 2):
            raise ConfigError(f"boxes of shape {boxes.shape} do not fit a controller of horizon {ctrl.horizon} "
                              f"and a model with {n_state} states")
        self.verified = verified
        self.lo_rows = boxes[..., 0].tolist()
        self.hi_rows = boxes[..., 1].tolist()
        self.ok_rows = (np.asarray(verified.box_loss, dtype=float) == 0.0).tolist()
        H = ctrl.horizon
        self.H = H
        self.slack = H - episode_horizon     # the steps an extended tube was verified past the episode (>= 0)
        self.wrap = verified.wrap
        if self.wrap is not None and not (isinstance(self.wrap, (int, np.integer)) and 1 <= self.wrap <= H
                                          and self.ok_rows[self.wrap]):
            raise ConfigError(f"a tube's wrap must be the index of one of its safe boxes 1..{H}, got {self.wrap!r}")
        #: exclusive bound on the box indices beyond the time rule: all H+1 boxes of a looped tube
        self.all_boxes = H + 1 if self.wrap is not None else 0
        coords = verified.coords
        self.ident = coords.identity
        self.T = coords.T
        self.Tr = np.zeros_like(self.T)
        self.Tc = np.ascontiguousarray(self.T, dtype=float)
        self.controller_z = verified.controller_z
        self.Kz, self.bz = self.controller_z.K, self.controller_z.b

    def target_limit(self, t: int) -> int:
        """Exclusive bound on the index of a box the next state may enter at time t: j <= t + 1 + slack (all
        boxes of a looped tube)."""
        return self.all_boxes if self.all_boxes else min(t + 1 + self.slack, self.H) + 1

    def fallback_top(self, t: int) -> int:
        """The largest index of a box the fallback may start from at time t: i <= t + slack, i <= H - 1 (H in a
        looped tube, whose B_H leads to B_wrap)."""
        return self.H if self.all_boxes else min(t + self.slack, self.H - 1)

    def z_point(self, lo: list, hi: list) -> tuple[list, list]:
        """Sound enclosure of T [lo, hi] (pure Python)."""
        return (lo, hi) if self.ident else interval_matvec_point(self.Tc, lo, hi)

    def z_batch(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (lo, hi) if self.ident else interval_matvec(self.T, self.Tr, lo, hi)

    def in_box(self, i: int, lo: list, hi: list) -> bool:
        """[lo, hi] (in this tube's coordinates) inside box B_i."""
        return (all(x >= y for x, y in zip(lo, self.lo_rows[i]))
                and all(x <= y for x, y in zip(hi, self.hi_rows[i])))


def _as_tubes(verified: Any) -> list:
    if isinstance(verified, (list, tuple)):
        if not verified:
            raise VerificationFailed("a shield needs at least one VerifiedController, got an empty sequence")
        return list(verified)
    return [verified]


class Shield:
    """``action, intervened = shield(state, t)``; ``shield.filter(state, t, proposed)`` checks a given action
    (e.g. a sampled exploratory one); ``shield.batch(states, t)`` does many states at once.

    ``verified``: one :class:`VerifiedController` or a sequence of them (the tubes, all verified for ``model``
    with one action range; the first is preferred when several could serve). ``horizon``: the episode horizon
    (the card's), at most every tube's horizon; default the shortest tube's (then no tube is extended). A
    controller read from a file (``VerifiedController.load``) is accepted only with ``spec``: its boxes are then
    re-checked to be inductive for ``model`` and safe for ``spec`` (``VerifiedController.recheck``).

    ``landing`` is the (tube, box index) the last step's next state was proven to enter (None: not proven)."""

    def __init__(self, model, verified: VerifiedController | Sequence[VerifiedController], policy: Any = None, *,
                 state_clip: tuple[np.ndarray, np.ndarray] | None = None, spec: Any = None,
                 horizon: int | None = None):
        checked = [self._checked(model, v, spec, state_clip) for v in _as_tubes(verified)]
        first = checked[0].controller
        for v in checked[1:]:
            c = v.controller
            if not (np.array_equal(c.low, first.low) and np.array_equal(c.high, first.high)):
                raise ConfigError("the tubes of one shield need one action range: got "
                                  f"{first.low}..{first.high} and {c.low}..{c.high}")
        horizons = [v.controller.horizon for v in checked]
        H = min(horizons) if horizon is None else int(horizon)
        if not 1 <= H <= min(horizons):
            raise ConfigError(f"the episode horizon must be between 1 and the shortest tube's horizon "
                              f"{min(horizons)}, got {horizon}")
        self.model, self.tubes = model, checked
        self.verified, self.controller = checked[0], first     # the preferred tube (one-tube code reads these)
        self.H = H                       # the episode horizon: Lemma 1 covers t < H
        self.low, self.high = first.low, first.high
        self._tubes = [_Tube(v, model.n_state, H) for v in checked]
        self._horizons = np.array(horizons)                                            # (K,)
        self._slack = self._horizons - H                                                # (K,)
        self.Hmax = max(horizons)
        # (K, Hmax+1, n, 2); a shorter tube is padded with empty boxes (lo = inf > hi = -inf: nothing fits)
        boxes = np.empty((len(checked), self.Hmax + 1, model.n_state, 2))
        boxes[..., 0], boxes[..., 1] = np.inf, -np.inf
        ok = np.zeros((len(checked), self.Hmax + 1), dtype=bool)
        for k, v in enumerate(checked):
            boxes[k, :horizons[k] + 1] = np.asarray(v.boxes, dtype=float)
            ok[k, :horizons[k] + 1] = np.asarray(v.box_loss, dtype=float) == 0.0
        self.box_lo = np.ascontiguousarray(boxes[..., 0])
        self.box_hi = np.ascontiguousarray(boxes[..., 1])
        with np.errstate(invalid="ignore"):
            self._width = np.maximum(self.box_hi - self.box_lo, 1e-12)
        # [-lo, hi] against [-B_lo, B_hi]: one comparison tests both sides (negation is exact)
        self._neg_lo_hi = np.ascontiguousarray(np.concatenate([-self.box_lo, self.box_hi], axis=-1))
        self.target_ok = ok                                                              # (K, Hmax+1)
        self.looped = np.array([tb.wrap is not None for tb in self._tubes])           # (K,): admissible at any t
        self.enclosure = PointEnclosure(model, state_clip)
        self.policy = None if policy is None else as_batch_policy(policy, model.n_action)
        self.landing: tuple[int, int] | None = None
        self.stats = ShieldStats()

    @staticmethod
    def _checked(model, verified, spec, state_clip) -> VerifiedController:
        if not isinstance(verified, VerifiedController) or not getattr(verified, "verified", False):
            raise VerificationFailed(
                f"a shield needs a VerifiedController, got {type(verified).__name__}"
                + (f" ({verified.reason})" if hasattr(verified, "reason") else "")
                + "; do not explore with an unverified controller")
        if verified.checked:
            return verified
        # read from a file: re-check it against THIS model (and the formula) before trusting its boxes
        if spec is None:
            raise VerificationFailed(
                "this controller was read from a file and has not been checked against the model it is used "
                "with: pass spec=<the safety formula> to Shield (it then re-checks), or use "
                "verified.recheck(model, spec, state_clip=...)")
        return verified.recheck(model, spec, state_clip=state_clip)

    @property
    def n_tubes(self) -> int:
        return len(self._tubes)

    @property
    def n_extended(self) -> int:
        """Tubes verified past the episode horizon (their boxes are admissible ahead of time, docs/shield.md)."""
        return int((self._slack > 0).sum())

    @property
    def n_looped(self) -> int:
        """Tubes whose last box maps back into the tube (usable at every time, docs/shield.md)."""
        return int(self.looped.sum())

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
        """Shield a proposed action: returns it if it is safe to play, else a verified controller's action."""
        start = (time.perf_counter(), time.process_time())
        return self._filter(np.asarray(state, dtype=float), int(t), np.asarray(proposed, dtype=float), start)

    def _landing(self, s: np.ndarray, a: np.ndarray, limits: list[int], prefer: int,
                 likely: int) -> tuple[int, int] | None:
        """(tube, index) of a target box B^k_i, i < limits[k], that the sound enclosure of T_k F(s, a) lies in, or
        None. Box ``likely`` of tube ``prefer`` is tested first, in pure Python; then all tubes at once (tube
        ``prefer`` first, the largest index in the tube)."""
        lo, hi = self.enclosure.bounds(s, a)
        tube = self._tubes[prefer]
        known = None
        if 0 <= likely < limits[prefer] and tube.ok_rows[likely]:
            zlo, zhi = tube.z_point(lo, hi)
            if tube.in_box(likely, zlo, zhi):
                return prefer, likely
            known = (zlo, zhi)
        return self._search(lo, hi, limits, prefer, True, known)

    def _search(self, lo: list, hi: list, limits: list[int], prefer: int, targets: bool,
                known: tuple[list, list] | None = None) -> tuple[int, int] | None:
        """(tube, index) of a box B^k_i, i < limits[k] (a target box when ``targets``), that contains the
        enclosure of T_k [lo, hi]: tube ``prefer`` if it has one, else the first; the largest index in the tube
        (one compiled loop over all tubes, ``_largest_box``). ``known``: the enclosure in tube ``prefer``'s
        coordinates, when already computed."""
        own = None
        rows = []
        for k, tb in enumerate(self._tubes):
            if tb.ident:
                if own is None:
                    own = [-x for x in lo] + hi
                rows.append(own)
                continue
            zlo, zhi = known if k == prefer and known is not None else interval_matvec_point(tb.Tc, lo, hi)
            rows.append([-x for x in zlo] + zhi)
        k, j = _largest_box(np.array(rows), np.array(limits, dtype=np.int64), self._neg_lo_hi, self.target_ok,
                            targets, prefer)
        return None if k < 0 else (int(k), int(j))

    def _filter(self, s: np.ndarray, t: int, a_nn: np.ndarray, start: tuple) -> tuple[np.ndarray, bool]:
        a_nn = np.minimum(np.maximum(a_nn, self.low), self.high)
        limits = [tb.target_limit(t) for tb in self._tubes]
        st = self.stats
        st.steps += 1
        st.past_horizon += int(t >= self.H)
        fresh = t == 0 or self.landing is None
        prefer = 0 if fresh else self.landing[0]
        # the box after the one the state entered last is the likely target (B_{t+1} on a fresh start)
        likely = min(t + 1 if fresh else self.landing[1] + 1, limits[prefer] - 1)
        landing = self._landing(s, a_nn, limits, prefer, likely)
        if landing is not None:
            self.landing = landing
            st.seconds += time.perf_counter() - start[0]
            st.cpu_seconds += time.process_time() - start[1]
            return a_nn, False
        k, i, found = self._containing(s, t, prefer)
        st.tube_switches += int(found and k != prefer)
        tube = self._tubes[k]
        z = s if tube.ident else tube.T @ s
        g = min(i, tube.H - 1)                     # i = H only in a looped tube: its last gain leads to B_wrap
        action = np.minimum(np.maximum(tube.Kz[g] @ z + tube.bz[g], self.low), self.high)
        nxt = i + 1 if i < tube.H else tube.wrap
        self.landing = self._landing(s, action, limits, k, min(nxt, limits[k] - 1)) if found else None
        if found and self.landing is None:
            # the boxes are inductive for the exact action K T s + b; the double one differs by rounding
            st.unproven_fallbacks += 1
        st.model_outside += int(not found)
        st.interventions += 1
        st.seconds += time.perf_counter() - start[0]
        st.cpu_seconds += time.process_time() - start[1]
        return action, True

    def _containing(self, s: np.ndarray, t: int, prefer: int) -> tuple[int, int, bool]:
        """(tube, index, found): the largest i <= fallback_top(t) of its tube with s in B^k_i, tube ``prefer``
        first, then the first tube with one; (nearest box, False) when s is in no admissible box of any tube."""
        sl = s.tolist()
        tops = [tb.fallback_top(t) for tb in self._tubes]
        tube = self._tubes[prefer]
        zlo, zhi = tube.z_point(sl, sl)
        top = tops[prefer]
        if tube.in_box(top, zlo, zhi):
            return prefer, top, True     # the largest admissible index of the preferred tube
        hit = self._search(sl, sl, [x + 1 for x in tops], prefer, False, (zlo, zhi))
        if hit is not None:
            return hit[0], hit[1], True
        k, i = self._nearest(s[None], np.array([tops]))
        return int(k[0]), int(i[0]), False

    def _fallback_tops(self, t: np.ndarray) -> np.ndarray:
        """(B, K): the largest index each tube's fallback may start from at times t (``_Tube.fallback_top``)."""
        top = np.minimum(t[:, None] + self._slack[None], self._horizons[None] - 1)
        return np.where(self.looped[None], self._horizons[None], top)

    def _target_tops(self, t: np.ndarray) -> np.ndarray:
        """(B, K): the largest index of a box the next state may enter at times t (``_Tube.target_limit`` - 1)."""
        top = np.minimum(t[:, None] + 1 + self._slack[None], self._horizons[None])
        return np.where(self.looped[None], self._horizons[None], top)

    def _nearest(self, S: np.ndarray, tops: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(tube, index) of the nearest box B^k_i, i <= tops[b, k], in width-normalised infinity distance (ties:
        the largest i, then the first tube)."""
        H1 = self.Hmax + 1
        d = np.empty((len(S), len(self._tubes), H1))
        for k, tube in enumerate(self._tubes):
            Z = S if tube.ident else S @ tube.T.T
            with np.errstate(invalid="ignore"):
                gap = np.maximum(np.maximum(self.box_lo[k][None] - Z[:, None], Z[:, None] - self.box_hi[k][None]),
                                 0.0)
            d[:, k] = np.max(gap / self._width[k][None], axis=-1)
        d = np.where(np.arange(H1)[None, None] <= tops[:, :, None], d, np.inf)
        # flatten with the index reversed inside each tube: argmin then prefers the largest i, then the first tube
        flat = d[:, :, ::-1].transpose(0, 2, 1).reshape(len(S), -1)
        best = np.argmin(flat, axis=1)
        i_rev, k = np.divmod(best, len(self._tubes))
        return k, self.Hmax - i_rev

    # ------------------------------------------------------------------ many states
    def _fits_batch(self, lo: np.ndarray, hi: np.ndarray, upto: np.ndarray, J: int, targets: bool) -> np.ndarray:
        """(B, K, J): [lo_b, hi_b] (in s) lies, in tube k's coordinates, in box i <= upto[b, k] of tube k (a
        target box when ``targets``)."""
        out = np.empty((lo.shape[0], len(self._tubes), J), dtype=bool)
        for k, tube in enumerate(self._tubes):
            zlo, zhi = tube.z_batch(lo, hi)
            out[:, k] = (np.all(zlo[:, None] >= self.box_lo[k][None, :J], axis=-1)
                         & np.all(zhi[:, None] <= self.box_hi[k][None, :J], axis=-1))
            if targets:
                out[:, k] &= self.target_ok[k][None, :J]
        return out & (np.arange(J)[None, None] <= upto[:, :, None])

    def batch(self, states: Any, t: Any, proposed: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """Shield B states at once; ``t`` an int or (B,) ints. Returns actions (B, m) and intervened (B,).

        The same rules as one step, without a remembered tube: a fallback uses the first tube with an admissible
        box that contains the state (its largest such index; a looped tube's B_H plays its gain of step H-1)."""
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
        jt = self._target_tops(t)                                    # (B, K)
        J = int(jt.max()) + 1                                        # only boxes that some state may target
        fits = self._fits_batch(lo, hi, jt, J, True).any(axis=(1, 2))
        i_max = self._fallback_tops(t)                               # (B, K)
        need = ~fits
        actions = A.copy()
        outside = np.zeros(B, dtype=bool)
        unproven = 0
        rows = np.flatnonzero(need)
        if rows.size:
            Sn, i_n = S[rows], i_max[rows]
            I = int(i_n.max()) + 1
            inside = self._fits_batch(Sn, Sn, i_n, I, False)     # (b, K, I)
            has_k = inside.any(axis=2)
            has = has_k.any(axis=1)
            k_fb = np.argmax(has_k, axis=1)                                   # the first tube with a box
            in_k = inside[np.arange(rows.size), k_fb]                          # (b, I)
            i_fb = in_k.shape[1] - 1 - np.argmax(in_k[:, ::-1], axis=1)        # its largest index
            out = ~has
            if out.any():
                k_near, i_near = self._nearest(Sn[out], i_n[out])
                k_fb[out], i_fb[out] = k_near, i_near
            fallback = np.empty((rows.size, A.shape[1]))
            for k, tube in enumerate(self._tubes):
                sel = k_fb == k
                if sel.any():
                    Zk = Sn[sel] if tube.ident else Sn[sel] @ tube.T.T
                    fallback[sel] = tube.controller_z(Zk, np.minimum(i_fb[sel], tube.H - 1))
            actions[rows] = fallback
            outside[rows] = out
            check = np.flatnonzero(has)
            if check.size:   # the played fallback action itself must land in a target box (rounding, see _filter)
                flo, fhi = self.enclosure.batch(Sn[check], fallback[check])
                ok = self._fits_batch(flo, fhi, jt[rows][check], J, True).any(axis=(1, 2))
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


@njit(cache=True)
def _largest_box(rows, bounds, neg_lo_hi, target_ok, targets, prefer):
    """(tube, index) of the box a set lies in (``Shield._search``): ``rows[k]`` is the set as [-lo, hi] in tube
    k's coordinates, tested against that tube's boxes j < ``bounds[k]`` (``target_ok`` ones when ``targets``)
    from the largest j down; tube ``prefer`` if it has one, else the first tube that has one; (-1, -1) if
    none."""
    width = rows.shape[1]
    first_k, first_j = -1, -1
    for k in range(rows.shape[0]):
        if first_k >= 0 and k != prefer:
            continue
        for j in range(bounds[k] - 1, -1, -1):
            if targets and not target_ok[k, j]:
                continue
            inside = True
            for q in range(width):
                if not rows[k, q] <= neg_lo_hi[k, j, q]:
                    inside = False
                    break
            if inside:
                if k == prefer:
                    return k, j
                if first_k < 0:
                    first_k, first_j = k, j
                break
    return first_k, first_j
