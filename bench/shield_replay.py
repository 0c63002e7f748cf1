"""The shield's cost per step on a trained run: an epoch's shield, the run's own agent proposing, real episodes.

One warm-up episode (numba's first calls), then ``--episodes`` real episodes (seeds 0, 1, ...) with the run's
agent and the same number with uniformly random proposals; prints one markdown row per run: steps, intervention
rate and the shield's CPU and wall µs per step (``ShieldStats``; the network's forward pass not included).

    OMP_NUM_THREADS=1 python bench/shield_replay.py experiments/quick_all_sbx/cells/lalo-velm-s1 --epoch 1
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

import velm  # noqa: E402
from velm.deploy.policy import load  # noqa: E402


def replay(run_dir: str, epoch: int | None, episodes: int) -> dict:
    """Shield statistics of the run's agent and of a random proposer on ``episodes`` real episodes each."""
    policy = load(run_dir, shielded=True, epoch=epoch)
    shield = policy.shield
    card = policy.card
    env = velm.make(card)
    rng = np.random.default_rng(0)
    out = {"run": os.path.basename(os.path.normpath(run_dir)), "epoch": policy.epoch, "tubes": shield.n_tubes}
    for kind, count in (("warm-up", 1), ("agent", episodes), ("random", episodes)):
        shield.reset_stats()
        for ep in range(count):
            s, _ = env.reset(seed=ep)
            shield.landing = None
            for t in range(card.horizon):
                a = (rng.uniform(card.action_low, card.action_high) if kind == "random"
                     else policy.propose(s))
                a, _ = shield.filter(s, t, a)
                s, _, term, trunc, _ = env.step(a)
                if term or trunc:
                    break
        st = shield.stats
        if kind != "warm-up":
            out.update({f"{kind} steps": st.steps, f"{kind} rate": round(st.intervention_rate, 3),
                        f"{kind} CPU µs": round(1e6 * st.mean_step_cpu_seconds, 1),
                        f"{kind} wall µs": round(1e6 * st.mean_step_seconds, 1)})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--epoch", type=int, default=None, help="the epoch's shield (default: the last)")
    parser.add_argument("--episodes", type=int, default=10)
    args = parser.parse_args()
    rows = [replay(r, args.epoch, args.episodes) for r in args.runs]
    keys = list(rows[0])
    print("| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for r in rows:
        print("| " + " | ".join(str(r[k]) for k in keys) + " |")


if __name__ == "__main__":
    main()
