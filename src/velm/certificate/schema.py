"""The certificate file format: its version tag, the claims it makes, and its error type (shared by the writer
and the checker; nothing here computes)."""

from __future__ import annotations

from velm.errors import VelmError

__all__ = ["FORMAT", "CLAIMS", "CertificateError"]

#: the schema version written into every certificate (``"format"``); the checker reads only this version
FORMAT = "velm.Certificate/1"

#: the claims a certificate makes, by id (``clip`` only for boxes in
#: transformed coordinates with a state clip; ``model`` only where the learner recorded its held-out statistics;
#: ``loop`` only for a looped tube, one with a ``wrap`` index)
CLAIMS = {
    "model": "each eps_k is at least the largest held-out residual the learner recorded, and delta_M = "
             "min(1, n ln(n / beta) / N) and confidence = 1 - beta for its N held-out transitions (to 1e-12)",
    "inverse": "T_inverse is the exact inverse of T (T T_inverse = I in rationals)",
    "initial": "B_0 contains T x for every x in the initial box",
    "step": "for every i < H, z in B_i and e in [-eps, eps]: T g(f(T^-1 z, clip_A(K_i z + b_i)) + e) is in B_{i+1}, "
            "where clip_A is the action box and g the state clip in untransformed coordinates (T = I), else none",
    "loop": "for every z in B_H and e in [-eps, eps]: T g(f(T^-1 z, clip_A(K_{H-1} z + b_{H-1})) + e) is in "
            "B_w, w = wrap (1 <= w <= H): the last gain leads from the last box back into the tube",
    "clip": "for every i >= 1, T^-1 B_i lies inside the state clip box (so clip_S is the identity there)",
    "safe": "for every i >= 1, the safety formula holds at every x = T^-1 z with z in B_i",
}


class CertificateError(VelmError):
    """A certificate file is missing, malformed or of an unknown format version."""
