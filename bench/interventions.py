"""Why the shield stepped in: replay a run's last shielded epoch and classify each intervention.

For every step of the epoch's saved real episodes where the shield replaced the network's action, the network's
action is proposed again (the run's agent, deterministic) and the sound enclosure of its next state is placed
against the epoch's tubes:

- ``later index``: the enclosure lies in a safe box B_i of some tube k, but only at indices i > t + 1 + E_k, which
  the time rule of Lemma 1 forbids (E_k: the steps tube k was extended past the episode; ``ahead by``: the
  smallest such i - (t + 1 + E_k));
- ``outside``: it lies in no safe box of any tube.

Prints one markdown row per run.

    OMP_NUM_THREADS=1 python bench/interventions.py experiments/quick_all_sbx/cells/obstacle_mid-velm-s0 ...
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from velm.deploy.policy import load  # noqa: E402


def classify(run_dir: str) -> dict:
    """Counts of the last shielded epoch of ``run_dir``: steps, interventions, later index, outside."""
    policy = load(run_dir)
    shield = policy.shield
    saved = np.load(os.path.join(run_dir, "trajectories", f"epoch_{policy.epoch}.npz"))
    out = {"run": os.path.basename(os.path.normpath(run_dir)), "epoch": policy.epoch, "tubes": shield.n_tubes,
           "steps": 0, "interventions": 0, "later index": 0, "outside": 0}
    ahead: list[int] = []
    for key in sorted(k for k in saved.files if k.startswith("states_")):
        states, flags = saved[key], saved[key.replace("states_", "intervened_")]
        out["steps"] += len(flags)
        for t in np.flatnonzero(flags):
            out["interventions"] += 1
            s = states[t]
            a = np.clip(policy.propose(s), shield.low, shield.high)
            lo, hi = shield.enclosure.batch(s[None], a[None])
            # the shield's own containment test, over every index of every tube: (tubes, Hmax + 1)
            every = np.full((1, shield.n_tubes), shield.Hmax)
            fits = shield._fits_batch(lo, hi, every, shield.Hmax + 1, True)[0]
            if not fits.any():
                out["outside"] += 1
            else:
                out["later index"] += 1
                # per tube with a box: its first such index past the time rule's bound t + 1 + E_k
                firsts = [int(np.argmax(row)) - (int(t) + 1 + int(shield._slack[k]))
                          for k, row in enumerate(fits) if row.any()]
                ahead.append(min(firsts))
    out["ahead by (median)"] = float(np.median(ahead)) if ahead else None
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="velm run directories")
    args = ap.parse_args()
    rows = [classify(r) for r in args.runs]
    keys = list(rows[0])
    print("| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for r in rows:
        print("| " + " | ".join("–" if r[k] is None else str(r[k]) for k in keys) + " |")


if __name__ == "__main__":
    main()
