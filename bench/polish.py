"""What the model-gradient polish (velm.train.polish) does to a finished run's final network on its last model.

Loads each run's agent and model, evaluates the network on the numpy model environment (20 deterministic
rollouts from the initial set, noise inside ±ε), polishes it with the run's ``polish`` settings (or the defaults
for a run made before they existed) and prints one markdown row per run: model return and unsafe share before
and after, the gradient step kept and the seconds.

    OMP_NUM_THREADS=1 python bench/polish.py experiments/quick_all_sbx/cells/obstacle-velm-s0 ...
"""

from __future__ import annotations

import argparse
import json
import os
import time
from types import SimpleNamespace

os.environ.setdefault("OMP_NUM_THREADS", "1")

from velm.benchmarks import resolve_card  # noqa: E402
from velm.deploy.policy import load  # noqa: E402
from velm.train import agent as agent_mod  # noqa: E402
from velm.train.config import TrainConfig  # noqa: E402
from velm.train.polish import polish_on_model  # noqa: E402


def polish_run(run_dir: str) -> dict:
    """The polish record of ``run_dir``'s final network on its last model, with the unsafe share after."""
    policy = load(run_dir)
    with open(os.path.join(run_dir, "config.json")) as fh:
        saved = json.load(fh)["config"]
    saved.pop("polish", None)          # the current defaults, also for runs made before polishing existed
    cfg = TrainConfig.from_dict(saved)
    card = resolve_card(cfg.benchmark)
    model = policy.shield.model
    ctx = SimpleNamespace(agent=policy.agent, card=card, model_reward=None, cfg=cfg,
                          state=SimpleNamespace(epoch=policy.epoch), rd=SimpleNamespace(event=lambda k, **kw: None))
    seed = agent_mod.model_check_seed(ctx)
    t0 = time.perf_counter()
    record = polish_on_model(ctx, model, cfg.polish, lambda: agent_mod.return_on_model(ctx, model, seed))
    record["wall"] = time.perf_counter() - t0
    record["unsafe_after"] = agent_mod.return_on_model(ctx, model, seed)[1]
    record["run"] = os.path.basename(os.path.normpath(run_dir))
    return record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run directories (velm runs with an SB3 agent)")
    args = parser.parse_args()
    print("| run | model return before | after | unsafe share before | after | step kept | seconds |")
    print("|---|---|---|---|---|---|---|")
    for run in args.runs:
        r = polish_run(run)
        if "skipped" in r:
            print(f"| {r['run']} | skipped: {r['skipped']} | | | | | |")
            continue
        print(f"| {r['run']} | {r['return_before']:.4g} | {r['return_after']:.4g} | {r['unsafe_before']:.2f} | "
              f"{r['unsafe_after']:.2f} | {r['accepted_at']} of {r['iterations']} | {r['wall']:.1f} |", flush=True)


if __name__ == "__main__":
    main()
