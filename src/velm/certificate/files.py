"""Writing certificates (one JSON file per verified controller) and listing those of a run directory.

Every double is written with ``float.hex`` (exact), the inverse coordinate change as exact rationals ``p/q``.
The fields are documented in docs/certificates.md. Nothing here is part of the checker's trusted base: a
certificate written wrongly is rejected by :func:`velm.certificate.check`.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

from velm.certificate.schema import CLAIMS, FORMAT, CertificateError

__all__ = ["to_dict", "to_json", "write", "summaries"]

CERTIFICATES_DIR = "certificates"


def _hex(x: Any) -> str:
    return float(x).hex()


def _hexes(a: Any) -> Any:
    if hasattr(a, "tolist"):
        a = a.tolist()
    return [_hexes(v) for v in a] if isinstance(a, (list, tuple)) else _hex(a)


def to_dict(card, model, verified, epoch: int | None = None) -> dict:
    """The certificate of ``verified`` (a VerifiedController) for ``model`` (the SymbolicModel it was verified
    on) and ``card`` (its benchmark card: names, initial box, formula, state clip)."""
    if list(model.state_names) != list(card.state_names) or list(model.action_names) != list(card.action_names):
        raise CertificateError(f"the model's names {model.state_names}/{model.action_names} are not the card's "
                               f"{card.state_names}/{card.action_names}")
    coords, ctrl = verified.coords, verified.controller_z
    n = len(card.state_names)
    if coords.identity:
        tinv = [["1" if i == j else "0" for j in range(n)] for i in range(n)]
    else:
        tinv = [[f"{int(coords.Tinv_exact[i, j].p)}/{int(coords.Tinv_exact[i, j].q)}" for j in range(n)]
                for i in range(n)]
    clip = None
    if getattr(card, "state_clip_low", None) is not None:
        clip = {"low": _hexes(card.state_clip_low), "high": _hexes(card.state_clip_high)}
    meta = getattr(model, "meta", None) or {}
    evidence = None
    if all(k in meta for k in ("n_holdout", "beta", "max_residual")) and model.delta is not None:
        evidence = {"held_out": int(meta["n_holdout"]), "beta": _hex(meta["beta"]),
                    "max_residual": _hexes(meta["max_residual"])}
    wrap = getattr(verified, "wrap", None)
    claims = [k for k in CLAIMS if (k != "clip" or (clip is not None and not coords.identity))
              and (k != "model" or evidence is not None) and (k != "loop" or wrap is not None)]
    return {
        "format": FORMAT,
        "benchmark": card.name,
        "epoch": epoch,
        "state_names": list(card.state_names),
        "action_names": list(card.action_names),
        "horizon": int(ctrl.horizon),
        "action_box": {"low": _hexes(ctrl.low), "high": _hexes(ctrl.high)},
        "state_clip": clip,
        "initial_box": _hexes([[lo, hi] for lo, hi in zip(card.init_low, card.init_high)]),
        "model": {"expressions": list(model.to_dict()["exprs"]), "eps": _hexes(model.eps),
                  "delta": None if model.delta is None else _hex(model.delta),
                  "confidence": None if model.confidence is None else _hex(model.confidence), "evidence": evidence},
        "safety_formula": card.spec,
        "coordinates": {"identity": bool(coords.identity), "T": _hexes(coords.T), "T_inverse": tinv},
        "controller": {"K": _hexes(ctrl.K), "b": _hexes(ctrl.b)},
        "boxes": _hexes(verified.boxes),
        "wrap": None if wrap is None else int(wrap),
        "claims": [{"id": k, "statement": CLAIMS[k]} for k in claims],
        "verifier": {"reach": asdict(verified.reach), "imitation_loss": float(verified.imitation_loss),
                     "seconds": float(verified.seconds)},
    }


def to_json(card, model, verified, epoch: int | None = None) -> str:
    return json.dumps(to_dict(card, model, verified, epoch), indent=1)


def write(target: str | Path, card, model, verified, epoch: int | None = None) -> Path:
    """Write the certificate to ``target``: a ``.json`` path, or a run directory (then
    ``certificates/epoch_<epoch>.json`` in it). Returns the path written."""
    target = Path(target)
    if target.suffix != ".json":
        target = target / CERTIFICATES_DIR / f"epoch_{epoch}.json"
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(to_json(card, model, verified, epoch))
    return target


def summaries(run_dir: str | Path) -> list[dict]:
    """One row per certificate of a run directory (by epoch): path, epoch, benchmark, horizon, states,
    coordinates, the largest eps, delta. Reads the files only; :func:`velm.certificate.check` proves them."""
    folder = Path(run_dir) / CERTIFICATES_DIR
    if not Path(run_dir).is_dir():
        raise CertificateError(f"{run_dir}: not a directory")
    rows = []
    for p in folder.glob("epoch_*.json"):
        try:
            d = json.loads(p.read_text())
            eps = max(float.fromhex(e) for e in d["model"]["eps"])
            rows.append({"path": p, "epoch": d.get("epoch"), "benchmark": d["benchmark"], "horizon": d["horizon"],
                         "states": len(d["state_names"]),
                         "coordinates": "identity" if d["coordinates"]["identity"] else "modal",
                         "eps_max": eps,
                         "delta": None if d["model"]["delta"] is None else float.fromhex(d["model"]["delta"])})
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise CertificateError(f"{p}: not a readable certificate: {exc!r}") from None
    return sorted(rows, key=lambda r: (r["epoch"] is None, r["epoch"] or 0))
