"""The report's per-epoch view of velm's verification (epochs.csv of every velm cell, epochs after the random
phase): which start verified, the imitation loss, the widening of B_0, the tubes in the shield and the network's
share of the shielded steps; and the issue's goal lines (intervention rate against the paper's Table 1, final
return against the artifact's)."""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np

from velm.train.records import Verification

__all__ = ["START_KINDS", "start_kind", "verification_rows", "verification_lines", "goal_lines"]

#: the kinds of start a ``start`` label begins with (docs/shield.md), in the order the table lists them
START_KINDS = ("least squares", "tracking", "time-switched", "blend", "anchor", "earlier controller", "search",
               "earlier tube")


def start_kind(label: str) -> str:
    """The kind of a ``start`` label ('none' for an epoch where nothing verified and no tube was kept)."""
    label = (label or "").strip()
    for kind in START_KINDS:
        if label.startswith(kind):
            return kind
    return "none" if not label else "other"


def _numbers(rows: list[dict], key: str) -> list[float]:
    out = []
    for r in rows:
        try:
            v = float(r.get(key, ""))
        except (TypeError, ValueError):
            continue
        if np.isfinite(v):
            out.append(v)
    return out


def _mean(values: list[float], digits: int = 3) -> str:
    return f"{float(np.mean(values)):.{digits}g}" if values else "–"


def verification_rows(cells_by_benchmark: dict[str, list[Any]]) -> list[dict]:
    """Per benchmark: over the velm cells' epochs >= 1, the number of epochs, how many verified, the starts
    by kind, and the means of imitation loss (verified epochs), b0_widened, tubes and network_share."""
    out = []
    for b, cells in cells_by_benchmark.items():
        epochs = [e for c in cells for e in c.epochs if str(e.get("epoch", "0")) not in ("0", "")]
        if not epochs:
            continue
        verified = [e for e in epochs if e.get("verification") == Verification.VERIFIED.value]
        kinds = Counter(start_kind(e.get("start", "")) for e in epochs)
        order = [*START_KINDS, "other", "none"]
        out.append({
            "benchmark": b, "epochs": len(epochs), "verified": len(verified),
            "starts": ", ".join(f"{k} {kinds[k]}" for k in order if kinds.get(k)),
            "imitation_loss": _mean(_numbers(verified, "imitation_loss")),
            "b0_widened": _mean(_numbers(verified, "b0_widened")),
            "tubes": _mean(_numbers(epochs, "tubes")),
            "looped": _mean(_numbers(epochs, "looped")),
            "extended": _mean(_numbers(epochs, "extended")),
            "network_share": _mean(_numbers(epochs, "network_share")),
        })
    return out


def verification_lines(rows: list[dict]) -> list[str]:
    """The markdown section of :func:`verification_rows`."""
    lines = ["## velm per epoch: what verified and how much the network played", "",
             "Over the epochs after the random phase of all seeds (epochs.csv). starts: the kind of start that "
             "verified (docs/shield.md; 'earlier controller': a kept tube's controller, verified again on the epoch's "
             "model; 'earlier tube': nothing verified, the kept tubes shielded the epoch; "
             "'none': nothing verified and no tube was kept). imitation loss: mean over the verified epochs. "
             "B_0 widened: the fraction of the network's rollout spread kept (docs/shield.md step 6). tubes, "
             "looped: the shield's tubes per epoch, and those of them whose last box maps back into the tube "
             "(usable at every time, docs/shield.md); extended: those verified past the episode horizon (their "
             "boxes are admissible ahead of time). network share: the share of shielded steps that played the "
             "network's own action.", "",
             "| benchmark | epochs | verified | starts | imitation loss | B_0 widened | tubes | looped | extended | "
             "network share |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['benchmark']} | {r['epochs']} | {r['verified']} | {r['starts']} | "
                     f"{r['imitation_loss']} | {r['b0_widened']} | {r['tubes']} | {r['looped']} | "
                     f"{r['extended']} | {r['network_share']} |")
    return lines + [""]


def goal_lines(summaries_by_benchmark: dict[str, list[dict]], paper_rates: dict[str, tuple],
               artifact_returns: dict[str, float]) -> list[str]:
    """How many benchmarks have velm's mean intervention rate at or below the paper's VELM rate and its mean
    final return at or above the artifact's (the benchmarks named)."""
    rate_ok, ret_ok, rated, returned = [], [], [], []
    for b, summaries in summaries_by_benchmark.items():
        rates = [float(s["intervention_rate"]) for s in summaries if s.get("intervention_rate") is not None]
        if b in paper_rates and rates:
            rated.append(b)
            if float(np.mean(rates)) <= paper_rates[b][0]:
                rate_ok.append(b)
        rets = [float(s["final_return"]) for s in summaries if s.get("final_return") is not None]
        if b in artifact_returns and rets:
            returned.append(b)
            if float(np.mean(rets)) >= artifact_returns[b]:
                ret_ok.append(b)
    lines = [f"- **velm against the paper**: intervention rate at or below the paper's VELM rate on "
             f"{len(rate_ok)} of {len(rated)} benchmarks ({', '.join(rate_ok) or 'none'}); final return at or "
             f"above the artifact's on {len(ret_ok)} of {len(returned)} ({', '.join(ret_ok) or 'none'}); means "
             "over seeds."]
    runs = [(b, s) for b, ss in summaries_by_benchmark.items() for s in ss]
    if runs:
        def total(key: str) -> int:
            return int(sum(float(s.get(key) or 0) for _, s in runs))

        failed = sorted({f"{b} seed {s.get('seed', '?')}" for b, s in runs if float(s.get("failed_epochs") or 0)})
        lines.append(f"- **velm, every run**: {total('verified_epochs')} epochs verified and "
                     f"{total('failed_epochs')} failed" + (f" ({', '.join(failed)})" if failed else "")
                     + f"; {total('unsafe_after_random')} unsafe steps after epoch 0; "
                     f"{total('model_outside')} real transitions outside the model's F.")
    return lines
