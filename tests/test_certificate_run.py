"""A real (tiny) training run writes a certificate next to every verified controller; ``velm certificate``
lists them and ``velm check`` re-proves them (exit 0) or names the claim it could not re-prove (exit 1)."""

import copy
import json

from typer.testing import CliRunner

from velm.certificate import check, summaries
from velm.cli import app
from velm.train import train

TINY = {"card.horizon": 40, "real_episodes": 5, "max_epochs": 1, "episodes_per_epoch": 1, "verify_retries": 1,
        "sac.steps_per_epoch": 400, "sac.eval_every": 200, "sac.learning_starts": 100, "sac.eval_episodes": 1,
        "polish.iterations": 20, "polish.eval_every": 10,
        "sac.batch_size": 64, "sac.net_arch": "32,32", "distill.max_iters": 15, "distill.max_seconds": 20,
        "distill.rollouts": 20}


def test_a_training_run_writes_checkable_certificates(tmp_path):
    run = train("pendulum", "quick", seed=0, out=tmp_path, plots=False, **TINY).path
    controllers = sorted(p.name for p in (run / "controllers").glob("epoch_*.json"))
    certificates = sorted(p.name for p in (run / "certificates").glob("epoch_*.json"))
    assert controllers and certificates == controllers
    rows = summaries(run)
    assert [f"epoch_{r['epoch']}.json" for r in rows] == certificates
    assert any(r["horizon"] > 40 for r in rows)     # an extended tube's certificate is among those re-proved
    for r in rows:
        cert = json.loads(r["path"].read_text())
        ctrl = json.loads((run / "controllers" / r["path"].name).read_text())
        # the tube's own horizon: the card's 40 steps, and more when the tube was extended past them
        assert cert["horizon"] == len(ctrl["controller"]["K"]) >= 40
        assert cert["benchmark"] == "pendulum" and r["coordinates"] in ("identity", "modal")
        assert [[float.fromhex(x) for x in row] for row in cert["controller"]["b"]] == ctrl["controller_z"]["b"]
        res = check(r["path"])
        assert res.ok, res.message

    runner = CliRunner()
    listed = runner.invoke(app, ["certificate", str(run), "--check"])
    assert listed.exit_code == 0, listed.output
    assert "pendulum" in listed.output and "re-proved" in listed.output
    path = rows[-1]["path"]
    ok = runner.invoke(app, ["check", str(path)])
    assert ok.exit_code == 0 and "all claims re-proved" in ok.output
    bad = copy.deepcopy(json.loads(path.read_text()))
    bad["controller"]["b"][3][0] = (float.fromhex(bad["controller"]["b"][3][0]) + 0.5).hex()
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    failed = runner.invoke(app, ["check", str(tmp_path / "bad.json")])
    assert failed.exit_code == 1 and "claim 'step 3' not re-proved" in failed.output
    missing = runner.invoke(app, ["check", str(tmp_path / "nothing.json")])
    assert missing.exit_code == 2 and "cannot read the certificate" in missing.output
    empty = runner.invoke(app, ["certificate", str(tmp_path)])
    assert empty.exit_code == 0 and "no certificates" in empty.output


def test_tubes_kept_on_a_new_model_get_their_own_certificates(tmp_path):
    """A tube re-checked on a re-learned model is a new claim: its certificate on that model is written and
    re-proves."""
    run = train("pendulum", "quick", seed=0, out=tmp_path, plots=False,
                **{**TINY, "max_epochs": 2, "real_episodes": 6, "relearn": "always"}).path
    events = [json.loads(x) for x in (run / "events.jsonl").read_text().splitlines()]
    kept = [(e["epoch"], k) for e in events if e["event"] == "tubes_rechecked" and e["why"] == "model_learned"
            for k in e["kept"]]
    learned = {e["epoch"]: e["index"] for e in events if e["event"] == "model_learned"}
    assert kept, "the run kept no tube across a new model: the test needs one"
    for epoch, tube in kept:
        path = run / "certificates" / f"epoch_{tube}_on_model_{learned[epoch]}.json"
        assert path.exists(), path
        res = check(path)
        assert res.ok, res.message
