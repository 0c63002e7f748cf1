"""Linear coordinates z = T s in which the shield's boxes live (sets P = {s : T s in box}).

Boxes in the original coordinates are rarely inductive for Euler-discretised mechanics: a row such as
x' = x + dt*v keeps a 1 on the diagonal, so the image of a box always sticks out of a box of the same shape
(the wrapping effect) and a box-by-box sweep grows geometrically. In the real modal basis of the closed loop
the linearised dynamics are (nearly) block diagonal and a box-by-box sweep stays bounded.

Soundness: T has dyadic entries (multiples of 2^-20), so it is the same matrix as a double array and as exact
rationals; T^-1 is computed exactly in rationals. The model in z coordinates is z' = T f(T^-1 z, a) with the
error |T| eps (rounded up): for every z in a box, T F(T^-1 z, a) lies in the transformed F. Its programs are
the model's compiled ones composed with the change of coordinates (``velm.reach.compose``). Boxes are moved
between coordinates by interval matrix-vector products with outward rounding.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import numpy as np
import sympy
from numba import njit

from velm.rounding import ETA_FLOOR, enclose_rational, gamma, next_down, next_up, up_factor
from velm.control.lqr import trajectory_jacobians

__all__ = ["Coordinates", "identity_coordinates", "modal_coordinates", "interval_matvec", "interval_matvec_point",
           "closed_loop_matrix"]

_SCALE = 2 ** 20


def _radius_chain(n: int) -> int:
    """Operations between the exact radius of :func:`interval_matvec` and its computed upper bound.

    The radius ``Y = |M| r + Mr (|m| + r) + gamma(n) |M| |m|`` of n columns is a round-to-nearest chain of at most
    n + 3 operations on non-negative numbers (a dot product of n terms is a chain of n, then ``|m| + r``, the
    product by gamma(n) and the two sums of the three parts); one more for the half-width ``r = RN(max(hi - m,
    m - lo))``, which is at least the exact half-width times (1 - U); two more for the product by the factor and
    the addition of ``ETA_FLOOR`` in ``next_up(Y * up_factor(chain) + ETA_FLOOR)``."""
    return n + 6


def interval_matvec(M: np.ndarray, Mr: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sound enclosure of {M' x : |M' - M| <= Mr, lo <= x <= hi} for x of shape (..., n); returns (lo, hi).

    With m = RN(lo/2 + hi/2) and r = RN(max(hi - m, m - lo)), every such M' x lies within
    ``|M| R + Mr (|m| + R)`` of M m, where R <= r / (1 - U) is the exact half-width; the computed centre RN(M m)
    is within ``gamma(n) |M| |m|`` of M m (a dot product of n terms, any order). The computed radius
    ``next_up(Y * up_factor(_radius_chain(n)) + ETA_FLOOR)`` is at least the sum of the two (the chain covers the
    roundings of Y and R; ``ETA_FLOOR`` the at most 4n + 2 products that may underflow, each by ETA / 2), and the
    endpoints are rounded outward."""
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    m = lo / 2 + hi / 2
    r = np.maximum(hi - m, m - lo)
    n = M.shape[-1]
    centre = m @ M.T
    A = np.abs(M)
    am = np.abs(m)
    rad = (r @ A.T) + ((am + r) @ Mr.T) + gamma(n) * (am @ A.T)
    rad = next_up(rad * up_factor(_radius_chain(n)) + ETA_FLOOR)
    return next_down(centre - rad), next_up(centre + rad)


def interval_matvec_point(T: np.ndarray | list, lo: list[float], hi: list[float]) -> tuple[list[float], list[float]]:
    """One vector's form of :func:`interval_matvec` for an exact matrix T (Mr = 0), as lists (the shield's per-step
    path, compiled); the same bound, its radius ``|T| r + gamma(n) |T| |m|`` a shorter chain than the one
    allowed for."""
    T = np.ascontiguousarray(T, dtype=float)
    n = T.shape[1]
    g, factor = gamma(n), up_factor(_radius_chain(n))
    out_lo, out_hi = _matvec_point(T, np.array(lo, dtype=float), np.array(hi, dtype=float), g, factor, ETA_FLOOR)
    return out_lo.tolist(), out_hi.tolist()


@njit(cache=True)
def _matvec_point(T, lo, hi, g, factor, eta):
    """The loop of :func:`interval_matvec_point`: centre m, half-width r >= the exact one, each row's centre
    ``T m`` and radius ``up((|T| r + g |T| |m|) factor + eta)``, the ends one more double outward."""
    rows, n = T.shape
    m = np.empty(n)
    r = np.empty(n)
    for k in range(n):
        m[k] = lo[k] / 2 + hi[k] / 2
        r[k] = max(hi[k] - m[k], m[k] - lo[k])
    out_lo = np.empty(rows)
    out_hi = np.empty(rows)
    for i in range(rows):
        c = 0.0
        rad = 0.0
        mag = 0.0
        for k in range(n):
            t = T[i, k]
            c += t * m[k]
            at = abs(t)
            rad += at * r[k]
            mag += at * abs(m[k])
        rad = np.nextafter((rad + g * mag) * factor + eta, np.inf)
        out_lo[i] = np.nextafter(c - rad, -np.inf)
        out_hi[i] = np.nextafter(c + rad, np.inf)
    return out_lo, out_hi


@dataclass
class Coordinates:
    """z = T s. ``T`` (n, n) doubles that are exact dyadic rationals; ``Tinv_exact`` sympy Matrix."""

    T: np.ndarray
    Tinv_exact: sympy.Matrix | None  # None: identity

    @property
    def identity(self) -> bool:
        return self.Tinv_exact is None

    @property
    def n(self) -> int:
        return self.T.shape[0]

    def _tinv_enclosure(self) -> tuple[np.ndarray, np.ndarray]:
        """T^-1 as midpoints and radii (M, Mr) with |T^-1 - M| <= Mr entrywise: each exact rational entry lies
        in the tightest pair of doubles [lo, hi] around it, and Mr = next_up(max(hi - M, M - lo)) for the
        rounded midpoint M (0 where the entry is a double)."""
        if not hasattr(self, "_tinv"):
            lo = np.empty((self.n, self.n))
            hi = np.empty((self.n, self.n))
            for i in range(self.n):
                for j in range(self.n):
                    q = self.Tinv_exact[i, j]
                    lo[i, j], hi[i, j] = enclose_rational(Fraction(int(q.p), int(q.q)))
            mid = lo / 2 + hi / 2
            rad = np.where(hi > lo, next_up(np.maximum(hi - mid, mid - lo)), 0.0)
            self._tinv = (mid, rad)
        return self._tinv

    def to_z(self, boxes: np.ndarray) -> np.ndarray:
        """Boxes (..., n, 2) in s -> boxes in z containing their image."""
        if self.identity:
            return np.asarray(boxes, dtype=float).copy()
        lo, hi = interval_matvec(self.T, np.zeros_like(self.T), boxes[..., 0], boxes[..., 1])
        return np.stack([lo, hi], axis=-1)

    def to_s(self, boxes: np.ndarray) -> np.ndarray:
        """Boxes (..., n, 2) in z -> boxes in s containing the sets {T^-1 z}."""
        if self.identity:
            return np.asarray(boxes, dtype=float).copy()
        M, Mr = self._tinv_enclosure()
        lo, hi = interval_matvec(M, Mr, boxes[..., 0], boxes[..., 1])
        return np.stack([lo, hi], axis=-1)

    def gains(self, K: np.ndarray) -> np.ndarray:
        """K (..., m, n) acting on s -> K T^-1 acting on z (double precision)."""
        if self.identity:
            return np.asarray(K, dtype=float).copy()
        M, _ = self._tinv_enclosure()
        return np.asarray(K, dtype=float) @ M

    def model(self, model):
        """The model in z coordinates for ``velm.reach``: z' = T f(T^-1 z, a), eps_z = |T| eps rounded up, as a
        :class:`velm.reach.PrecompiledModel` whose programs are the model's own, composed with the change of
        coordinates (``velm.reach.compose``; no sympy expressions are built). Cached per model."""
        if self.identity:
            return model
        cache = self.__dict__.setdefault("_models", {})
        if id(model) in cache and cache[id(model)][0] is model:
            return cache[id(model)][1]
        from velm.reach.compiled import PrecompiledModel, compile_model
        from velm.reach.compose import change_coordinates
        n = self.n
        znames = _fresh_names(n, [*model.state_names, *model.action_names])
        eps = _transformed_eps(self.T, np.asarray(model.eps, dtype=float))
        Tinv = [[self.Tinv_exact[i, j] for j in range(n)] for i in range(n)]
        compiled = change_coordinates(compile_model(model), model.symbols, self.T, Tinv)
        zmodel = PrecompiledModel(tuple(znames), tuple(model.action_names), eps, compiled)
        cache[id(model)] = (model, zmodel)
        return zmodel

    def z_of(self, S: np.ndarray) -> np.ndarray:
        """T s in double precision (for choosing the fallback action)."""
        return S if self.identity else np.asarray(S, dtype=float) @ self.T.T

    def to_dict(self) -> dict:
        return {"T": self.T.tolist(), "identity": self.identity}

    @classmethod
    def from_dict(cls, d: dict) -> "Coordinates":
        T = np.array(d["T"], dtype=float)
        if d.get("identity", False):
            return identity_coordinates(T.shape[0])
        return _from_dyadic(T)


def _transformed_eps(T: np.ndarray, eps: np.ndarray) -> np.ndarray:
    """An upper bound of |T| eps, and 0 exactly where it is 0: the dot product RN(|T| eps) of n non-negative
    terms is a chain of n operations, two more for the product by the factor and the addition of ``ETA_FLOOR``
    (which covers the n products that may underflow, each by ETA / 2), and the last addition is rounded up."""
    n = T.shape[-1]
    A = np.abs(T)
    raw = A @ eps
    noisy = (A @ (eps > 0).astype(float)) > 0
    return np.where(noisy, next_up(raw * up_factor(n + 2) + ETA_FLOOR), 0.0)


def _fresh_names(n: int, taken) -> list[str]:
    base = "z"
    while any(f"{base}{i}" in taken for i in range(n)):
        base += "z"
    return [f"{base}{i}" for i in range(n)]


def identity_coordinates(n: int) -> Coordinates:
    return Coordinates(np.eye(n), None)


def modal_coordinates(A_cl: np.ndarray, max_cond: float = 1e4, merge_gap: float = 0.0) -> Coordinates:
    """T = V^-1 for the real modal basis V of the closed-loop matrix (identity if V is ill conditioned).

    With ``merge_gap`` > 0, two real eigenvalues closer than it share a 2-d block spanned by v1 + v2 and
    v1 - v2 (their eigenvectors are nearly parallel, so the plain basis is badly conditioned and a box in it
    wraps badly, as for a complex pair with a tiny imaginary part it is the sum and difference that are
    well conditioned)."""
    n = A_cl.shape[0]
    w, V = np.linalg.eig(A_cl)
    cols = []
    used = np.zeros(n, dtype=bool)
    for k in np.argsort(-np.abs(w)):
        if used[k]:
            continue
        used[k] = True
        v = V[:, k]
        if abs(w[k].imag) > 1e-12:
            # the conjugate partner
            partner = np.argmin(np.abs(w - np.conj(w[k])) + used * 1e9)
            used[partner] = True
            cols += [v.real, v.imag]
        else:
            near = [j for j in np.argsort(np.abs(w - w[k])) if not used[j] and abs(w[j].imag) <= 1e-12
                    and abs(w[j] - w[k]) < merge_gap]
            if near:
                j = near[0]
                used[j] = True
                u = V[:, j].real * (1.0 if V[:, j].real @ v.real >= 0 else -1.0)
                cols += [v.real + u, v.real - u]
            else:
                cols.append(v.real)
    Vr = np.stack(cols[:n], axis=1)
    Vr = Vr / np.linalg.norm(Vr, axis=0, keepdims=True)
    if not np.all(np.isfinite(Vr)) or np.linalg.cond(Vr) > max_cond:
        return identity_coordinates(n)
    T = np.linalg.inv(Vr)
    T = T / np.max(np.abs(T), axis=1, keepdims=True)  # scale rows to order one
    T = np.round(T * _SCALE) / _SCALE                  # dyadic: exact in double and rational
    if abs(np.linalg.det(T)) < 1e-9:
        return identity_coordinates(n)
    return _from_dyadic(T)


def _from_dyadic(T: np.ndarray) -> Coordinates:
    n = T.shape[0]
    Tq = sympy.Matrix([[sympy.Rational(Fraction(float(T[i, j]))) for j in range(n)] for i in range(n)])
    return Coordinates(T, Tq.inv())


def closed_loop_matrix(model, K: np.ndarray, b: np.ndarray, s0: np.ndarray, low: np.ndarray,
                       high: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """Average over the nominal trajectory from s0 of d f(s, clip(K_t s + b_t)) / ds (finite differences;
    only chooses coordinates, soundness does not depend on it)."""
    n = model.n_state
    H = K.shape[0]
    S = np.empty((H, n))
    s = np.asarray(s0, dtype=float)
    for t in range(H):
        S[t] = s
        s = model.predict(s, np.clip(K[t] @ s + b[t], low, high))
    U = np.clip(np.einsum("hmn,hn->hm", K, S) + b, low, high)
    free = (U > low) & (U < high)
    A, B = trajectory_jacobians(model, S, U, h)      # (H, n, n), (H, n, m)
    Acl = A + np.einsum("hnm,hmk->hnk", B * free[:, None, :], K)
    out = Acl.mean(axis=0)
    return out if np.all(np.isfinite(out)) else np.eye(n)
