"""Policy training speed on the learned model: SAC configurations side by side, per benchmark.

    OMP_NUM_THREADS=1 python bench/sac_speed.py --benchmarks obstacle --steps 10000 --repeats 1 --max-seconds 420

Each benchmark's model is learned by ``velm.model.learn`` from 4 random real episodes (as epoch 0 of a velm run
does). Each configuration trains a fresh agent of the quick preset (its network, learning rate, buffer, gSDE)
for ``--steps`` model steps on ``VectorModelEnv`` with the configuration's number of model copies, batch size
and gradient steps, then is evaluated on the model: the mean deterministic return of ``--eval-episodes``
episodes (stable-baselines3's ``evaluate_policy``) and the fraction of ``--unsafe-episodes`` deterministic model
episodes with a step that violates the card's safety formula. Configurations run interleaved (repeat r of
every configuration before repeat r + 1) so that the machine's load hits them alike; the table holds medians
over the repeats, the wall-time ratio to the first configuration, and the 1-minute load average before and
after. ``sbx`` rows (the JAX SAC of sbx-rl, without gSDE, which sbx lacks) appear when ``sbx`` is importable;
JAX runs on one CPU thread like torch (``velm.train.agent.sac_class``). The wall time of a JAX row includes its
compilation (once per process and shape). No run starts after ``--max-seconds``; the configurations it leaves
out get no row.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import time
from dataclasses import replace

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

#: name -> (backend, SACConfig fields replaced in the quick preset); the first row is the quick preset itself
#: (n: model copies, b: batch size, g: gradient steps per step of all copies)
CONFIGS: dict[str, tuple[str, dict]] = {
    "sb3 quick (n4 b128 g1)": ("sb3", {}),
    "sbx n16 b128 g4": ("sbx", {"n_envs": 16, "gradient_steps": 4, "use_sde": False}),
    "sb3 n16 b128 g4": ("sb3", {"n_envs": 16, "gradient_steps": 4}),
    "sbx n4 b128 g1": ("sbx", {"use_sde": False}),
    "sb3 n16 b256 g1": ("sb3", {"n_envs": 16, "batch_size": 256}),
    "sb3 n64 b1024 g4": ("sb3", {"n_envs": 64, "batch_size": 1024, "gradient_steps": 4}),
    "sbx n16 b256 g4": ("sbx", {"n_envs": 16, "batch_size": 256, "gradient_steps": 4, "use_sde": False}),
}


def _loadavg() -> float:
    with open("/proc/loadavg") as f:
        return float(f.read().split()[0])


def _have_sbx() -> bool:
    return importlib.util.find_spec("sbx") is not None     # not imported here: velm.train.agent sets JAX up first


def run_config(card, model, sac, steps: int, seed: int, eval_episodes: int, unsafe_episodes: int) -> dict:
    """Train one fresh agent for ``steps`` model steps; its wall seconds, updates, return and unsafe fraction."""
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import VecMonitor

    from velm.model import VectorModelEnv
    from velm.train.agent import sac_class, sac_kwargs

    env = VectorModelEnv(model, card, num_envs=sac.n_envs, seed=seed)
    t0 = time.perf_counter()
    agent = sac_class(sac.backend)("MlpPolicy", env, **sac_kwargs(sac, seed))
    agent.learn(total_timesteps=steps, progress_bar=False)
    seconds = time.perf_counter() - t0
    eval_env = VecMonitor(VectorModelEnv(model, card, num_envs=1, seed=10_007 + seed))
    ret, _ = evaluate_policy(agent, eval_env, n_eval_episodes=eval_episodes, deterministic=True)
    sim = VectorModelEnv(model, card, num_envs=unsafe_episodes, seed=20_011 + seed)
    out = sim.rollout(lambda S, t: agent.predict(S, deterministic=True)[0])
    unsafe = float(np.mean(np.any(out["costs"] > 0, axis=0)))
    return {"seconds": seconds, "updates": int(agent._n_updates), "return": float(ret), "unsafe": unsafe}


def bench(names: list[str], configs: dict[str, tuple[str, dict]], steps: int, repeats: int, eval_episodes: int,
          unsafe_episodes: int, seed: int = 0, max_seconds: float = float("inf")) -> list[dict]:
    """One row per (benchmark, configuration) that ran: medians over its interleaved runs. No run starts after
    ``max_seconds`` (the rows of configurations that did not run are left out)."""
    import torch

    from velm.bench.shield import learned_model
    from velm.benchmarks import resolve_card
    from velm.train.config import preset

    torch.set_num_threads(1)
    t_start = time.perf_counter()
    rows = []
    for name in names:
        card = resolve_card(name)
        model = learned_model(card, seed=seed)
        quick = preset(name).sac
        runs: dict[str, list[dict]] = {c: [] for c in configs}
        load0 = _loadavg()
        for r in range(repeats):
            for label, (backend, fields) in configs.items():
                if time.perf_counter() - t_start > max_seconds:
                    print(f"# {name} {label} repeat {r}: not run (--max-seconds {max_seconds:g})", flush=True)
                    continue
                res = run_config(card, model, replace(quick, **fields, backend=backend), steps, seed + r,
                                 eval_episodes, unsafe_episodes)
                runs[label].append(res)
                print(f"# {name} {label} repeat {r}: {res}", flush=True)
        load1 = _loadavg()
        base = None
        for label in [c for c in configs if runs[c]]:
            med = {k: statistics.median(x[k] for x in runs[label]) for k in ("seconds", "updates", "return",
                                                                                "unsafe")}
            base = med["seconds"] if base is None else base
            rows.append({"benchmark": name, "config": label, **med, "ratio": med["seconds"] / base,
                         "returns": [x["return"] for x in runs[label]], "load": (load0, load1)})
    return rows


def format_table(rows: list[dict], steps: int) -> str:
    """A markdown table; the returns of every repeat get a column when there was more than one."""
    each = any(len(r["returns"]) > 1 for r in rows)
    head = (f"| benchmark | configuration | wall s / {steps} steps | vs quick | updates | return (median) | "
            + ("returns | " if each else "") + "unsafe episodes | load 1m |")
    lines = [head, "|" + "---|" * (9 if each else 8)]
    for r in rows:
        rets = " " + ", ".join(f"{x:.1f}" for x in r["returns"]) + " |" if each else ""
        lines.append(f"| {r['benchmark']} | {r['config']} | {r['seconds']:.1f} | {r['ratio']:.2f}x | "
                     f"{r['updates']:.0f} | {r['return']:.1f} |{rets} {r['unsafe']:.2f} | "
                     f"{r['load'][0]:.1f} → {r['load'][1]:.1f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--benchmarks", default="pendulum,cartpole,obstacle")
    ap.add_argument("--steps", type=int, default=20_000, help="model steps per training run")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--configs", default="", help="comma-separated configuration names (default: all)")
    ap.add_argument("--eval-episodes", type=int, default=10)
    ap.add_argument("--unsafe-episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-seconds", type=float, default=540.0, help="start no run after this many seconds")
    args = ap.parse_args()
    wanted = [c for c in args.configs.split(",") if c]
    configs = {k: v for k, v in CONFIGS.items() if (not wanted or k in wanted) and (v[0] == "sb3" or _have_sbx())}
    rows = bench(args.benchmarks.split(","), configs, args.steps, args.repeats, args.eval_episodes,
                 args.unsafe_episodes, args.seed, args.max_seconds)
    print(format_table(rows, args.steps))


if __name__ == "__main__":
    main()
