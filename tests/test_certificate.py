"""Certificates and the independent checker: accepted on controllers verified for five benchmarks (modal
coordinates, state clipping, model noise), rejected with the failing claim named on mutated ones, tight to the
last ulp on an exact linear example, and independent of velm's verifier code (sys.modules in a fresh process)."""

import copy
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import velm.benchmarks as vb
from velm.bench.shield import heuristic_policy, learned_model
from velm.certificate import CertificateError, check, to_dict
from velm.control import DistillConfig, approximate_card
from velm.control.lqr import dlqr, linearise


def _obstacle_lqr(card, model):
    """A stiff LQR policy holding the origin: only modal coordinates verify it (tests/test_inductive_clip.py)."""
    A, B, _ = linearise(model, np.zeros(4), np.zeros(2))
    Kg = dlqr(A, B, np.eye(4), np.eye(2))
    return lambda S: np.clip(-np.atleast_2d(S) @ Kg.T, card.action_low, card.action_high)


CASES = {   # benchmark -> (policy maker, distill config or None, what it exercises)
    # B_0 = X_0 (no widening) for these two: the initial claim is then tight to one ulp
    "pendulum": (heuristic_policy, DistillConfig(widen=()), "sin in the model, splitting"),
    "acc": (heuristic_policy, DistillConfig.for_benchmark("acc", widen=()),
            "modal coordinates, eps > 0 from the noise"),
    "obstacle": (_obstacle_lqr, DistillConfig(max_iters=10), "modal coordinates with a state clip"),
    "road_2d": (heuristic_policy, None, "state clip in the original coordinates, a polynomial formula"),
    "cartpole_move": (heuristic_policy, None, "a rational model (division, cos, sin)"),
}


@pytest.fixture(scope="module")
def certificates():
    out = {}
    for name, (make_policy, config, _) in CASES.items():
        card = vb.card(name)
        model = learned_model(card, seed=0)
        res = approximate_card(card, model, make_policy(card, model), config=config)
        assert res.verified, (name, getattr(res, "reason", ""))
        out[name] = to_dict(card, model, res, epoch=1)
    return out


def _hx(x: str) -> float:
    return float.fromhex(x)


@pytest.mark.parametrize("name", list(CASES))
def test_checker_accepts_verified_controllers(certificates, name):
    cert = certificates[name]
    res = check(json.loads(json.dumps(cert)))   # what a file holds
    assert res.ok, res.message
    assert res.claim is None and res.boxes >= 2 * cert["horizon"]


def test_the_cases_cover_modal_coordinates_clipping_and_noise(certificates):
    assert not certificates["acc"]["coordinates"]["identity"]
    assert max(_hx(e) for e in certificates["acc"]["model"]["eps"]) > 1e-3
    ob = certificates["obstacle"]
    assert not ob["coordinates"]["identity"] and ob["state_clip"] is not None
    assert "clip" in {c["id"] for c in ob["claims"]}
    assert certificates["road_2d"]["coordinates"]["identity"] and certificates["road_2d"]["state_clip"] is not None
    widened = [name for name, c in certificates.items() if c["boxes"][0] != c["initial_box"] and
               c["coordinates"]["identity"]]
    assert widened, "no certificate with a B_0 widened beyond X_0"


def _failing(cert: dict) -> tuple[str, str]:
    res = check(cert)
    assert not res.ok
    return res.claim, res.message


def test_initial_box_tight_to_one_ulp_and_enlarged(certificates):
    cert = certificates["pendulum"]             # original coordinates: B_0 is the initial box itself
    assert cert["boxes"][0] == cert["initial_box"]
    m = copy.deepcopy(cert)
    m["boxes"][0][0][1] = math.nextafter(_hx(m["boxes"][0][0][1]), -math.inf).hex()
    claim, msg = _failing(m)
    assert claim == "initial" and "theta" in msg
    m = copy.deepcopy(cert)
    m["initial_box"][1][0] = (2 * _hx(m["initial_box"][1][0])).hex()
    assert _failing(m)[0] == "initial"
    m = copy.deepcopy(certificates["acc"])      # modal: T X_0 must lie in B_0
    m["initial_box"][0][1] = (_hx(m["initial_box"][0][1]) + 0.01).hex()
    claim, msg = _failing(m)
    assert claim == "initial" and "z" in msg


@pytest.mark.parametrize("name", ["pendulum", "acc", "obstacle"])
def test_a_changed_gain_is_rejected_at_its_step(certificates, name):
    m = copy.deepcopy(certificates[name])
    K = m["controller"]["K"]
    K[7][0][0] = (_hx(K[7][0][0]) * 1.05 + 0.01).hex()
    claim, msg = _failing(m)
    assert claim == "step 7" and "B_8" in msg


def test_lowered_eps_and_changed_statistics_are_rejected(certificates):
    cert = certificates["acc"]
    m = copy.deepcopy(cert)
    m["model"]["eps"] = [(_hx(e) / 2).hex() for e in m["model"]["eps"]]
    claim, msg = _failing(m)
    assert claim == "model" and "below the largest held-out residual" in msg
    m = copy.deepcopy(cert)
    m["model"]["delta"] = (_hx(m["model"]["delta"]) / 2).hex()
    assert _failing(m)[0] == "model"


def test_a_raised_eps_is_rejected_where_the_boxes_do_not_allow_it(certificates):
    m = copy.deepcopy(certificates["acc"])
    m["model"]["eps"] = [(4 * _hx(e)).hex() for e in m["model"]["eps"]]
    assert _failing(m)[0].startswith("step ")


@pytest.mark.parametrize("name, formula", [("pendulum", "abs(theta) <= {m}"), ("road_2d", "x**2 + y**2 <= {m2}"),
                                           ("obstacle", "abs(x) <= {m}")])
def test_a_tightened_formula_is_rejected(certificates, name, formula):
    cert = certificates[name]
    m = copy.deepcopy(cert)
    boxes = np.vectorize(_hx)(np.array(cert["boxes"]))
    if not cert["coordinates"]["identity"]:
        from velm.control.coords import Coordinates   # only to find a bound the boxes break
        boxes = Coordinates.from_dict({"T": np.vectorize(_hx)(np.array(cert["coordinates"]["T"])).tolist(),
                                       "identity": False}).to_s(boxes)
    top = float(np.max(np.abs(boxes[1:, 0, :])))      # the first state's largest |value| on B_1..B_H
    m["safety_formula"] = formula.format(m=repr(top / 2), m2=repr(top * top / 4))
    claim, msg = _failing(m)
    assert claim.startswith("safe ") and "not proved" in msg


def test_changed_coordinates_or_model_are_rejected(certificates):
    m = copy.deepcopy(certificates["acc"])
    m["coordinates"]["T_inverse"][0][0] = "1/3"
    assert _failing(m)[0] == "inverse"
    m = copy.deepcopy(certificates["pendulum"])
    m["model"]["expressions"][1] += " + 1e-6"     # a drift of 1e-6 per step
    assert _failing(m)[0].startswith("step ")
    m = copy.deepcopy(certificates["road_2d"])
    m["state_clip"]["high"] = [(0.5).hex()] * 4
    assert _failing(m)[0].startswith("step ")
    m = copy.deepcopy(certificates["obstacle"])
    m["state_clip"]["high"] = [(0.12).hex()] * 4
    assert _failing(m)[0].startswith("clip ")


def _linear_certificate(hi_x: float) -> dict:
    """x' = x + v/4, v' = v + u/2 with u = -x - v on B_0 = [-1, 1]^2: the exact image is [-1.25, 1.25] x [-1, 1]."""
    h = float.hex
    return {"format": "velm.Certificate/1", "benchmark": "linear", "epoch": None, "state_names": ["x", "v"],
            "action_names": ["u"], "horizon": 1, "action_box": {"low": [h(-8.0)], "high": [h(8.0)]},
            "state_clip": None, "initial_box": [[h(-1.0), h(1.0)], [h(-1.0), h(1.0)]],
            "model": {"expressions": ["x + v/4", "v + u/2"], "eps": [h(0.0), h(0.0)], "delta": None,
                      "confidence": None, "evidence": None},
            "safety_formula": "abs(x) <= 1.25 and -1 <= v <= 1",
            "coordinates": {"identity": True, "T": [[h(1.0), h(0.0)], [h(0.0), h(1.0)]],
                            "T_inverse": [["1", "0"], ["0", "1"]]},
            "controller": {"K": [[[h(-1.0), h(-1.0)]]], "b": [[h(0.0)]]},
            "boxes": [[[h(-1.0), h(1.0)], [h(-1.0), h(1.0)]], [[h(-1.25), h(hi_x)], [h(-1.0), h(1.0)]]],
            "claims": [{"id": k} for k in ("initial", "inverse", "step", "safe")]}


def test_the_step_claim_is_tight_to_one_ulp():
    assert check(_linear_certificate(1.25)).ok
    claim, msg = _failing(_linear_certificate(math.nextafter(1.25, 0.0)))
    assert claim == "step 0" and "x reaches" in msg and "1.25" in msg
    tight = _linear_certificate(1.25)
    tight["safety_formula"] = "abs(x) < 1.25 and -1 <= v <= 1"    # strict: B_1 touches the boundary
    assert _failing(tight)[0] == "safe 1"


@pytest.mark.parametrize("text", ["__import__('os').system('true')", "x.real", "[x][0]", "x if v else v",
                                  "lambda: 1", "x @ v", "x ** v", "open('f')"])
def test_expression_text_outside_the_whitelist_is_refused(text):
    cert = _linear_certificate(1.25)
    cert["model"]["expressions"][0] = text
    with pytest.raises(CertificateError, match="cannot read an expression"):
        check(cert)


def test_malformed_certificates_are_certificate_errors(tmp_path):
    for bad in ({}, {**_linear_certificate(1.25), "format": "velm.Certificate/0"},
                {**_linear_certificate(1.25), "claims": [{"id": "step"}]},
                {**_linear_certificate(1.25), "boxes": [[["0x1p+0", "0x0p+0"]] * 2] * 2},
                {**_linear_certificate(1.25), "horizon": 2},
                {**_linear_certificate(1.25), "action_names": ["x"]},
                {**_linear_certificate(1.25), "claims": ["step"]},
                {**_linear_certificate(1.25), "initial_box": [["-1", "1"], ["-1", "1"]]},   # decimals, not hex
                {**_linear_certificate(1.25), "safety_formula": "x <= 1 and u <= 1"},        # not a state name
                {**_linear_certificate(1.25), "model": {**_linear_certificate(1.25)["model"],
                                                        "expressions": ["+".join(["x"] * 50_000), "v"]}}):
        with pytest.raises(CertificateError):
            check(bad)
    (tmp_path / "c.json").write_text("{not json")
    with pytest.raises(CertificateError, match="cannot read"):
        check(tmp_path / "c.json")


def test_the_checker_does_not_load_the_verifier(tmp_path):
    path = tmp_path / "linear.json"
    path.write_text(json.dumps(_linear_certificate(1.25)))
    src = Path(__file__).resolve().parents[1] / "src"
    code = ("import sys, velm.certificate.checker as c\n"
            f"assert c.check({str(path)!r}).ok\n"
            "print(' '.join(sorted(sys.modules)))\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(src), os.environ.get("PYTHONPATH", "")])}
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    loaded = set(res.stdout.split())
    assert loaded, "nothing printed"
    for banned in ("velm.reach", "velm.interval", "velm.shield", "velm.rounding", "velm.control", "velm.spec",
                   "velm.expr", "velm.model"):
        assert not any(m == banned or m.startswith(banned + ".") for m in loaded), (banned, sorted(loaded))
    assert "velm.certificate.checker" in loaded and "numba" not in loaded and "torch" not in loaded


def _loop_certificate(expr: str, boxes: list, wrap) -> dict:
    """x' = expr(x, u) with u = 0 (K = 0, b = 0) over two steps, claiming that F(B_2) lies in B_wrap."""
    h = float.hex
    return {"format": "velm.Certificate/1", "benchmark": "loop", "epoch": None, "state_names": ["x"],
            "action_names": ["u"], "horizon": 2, "action_box": {"low": [h(-1.0)], "high": [h(1.0)]},
            "state_clip": None, "initial_box": [[h(-1.0), h(1.0)]],
            "model": {"expressions": [expr], "eps": [h(0.0)], "delta": None, "confidence": None,
                      "evidence": None},
            "safety_formula": "abs(x) <= 4",
            "coordinates": {"identity": True, "T": [[h(1.0)]], "T_inverse": [["1"]]},
            "controller": {"K": [[[h(0.0)]]] * 2, "b": [[h(0.0)]] * 2},
            "boxes": [[[h(lo), h(hi)]] for lo, hi in boxes], "wrap": wrap,
            "claims": [{"id": k} for k in ("initial", "inverse", "step", "safe")
                       + (("loop",) if wrap is not None else ())]}


def test_the_loop_claim_is_proved_tight_and_refused_when_it_fails():
    # x' = x: F(B_2) = B_2, inside B_1 = [-1, 1] exactly; one ulp more on B_2 and the loop into B_1 fails
    # while every step still holds (F(B_1) = B_1 is inside the wider B_2)
    same = [(-1.0, 1.0)] * 3
    assert check(_loop_certificate("x + u", same, 1)).ok
    wider = same[:2] + [(-1.0, math.nextafter(1.0, 2.0))]
    assert check(_loop_certificate("x + u", wider, 2)).ok
    claim, msg = _failing(_loop_certificate("x + u", wider, 1))
    assert claim == "loop" and "B_1" in msg and "wrap" in msg
    # x' = 2 x: boxes [-1, 1], [-2, 2], [-4, 4] are inductive, F(B_2) = [-8, 8] is in no box
    growing = [(-1.0, 1.0), (-2.0, 2.0), (-4.0, 4.0)]
    assert check(_loop_certificate("2*x + u", growing, None)).ok
    assert _failing(_loop_certificate("2*x + u", growing, 2))[0] == "loop"


def test_a_loop_claim_and_its_wrap_come_together():
    same = [(-1.0, 1.0)] * 3
    no_claim = _loop_certificate("x + u", same, 2)
    no_claim["claims"] = [c for c in no_claim["claims"] if c["id"] != "loop"]
    no_wrap = _loop_certificate("x + u", same, 2)
    no_wrap["wrap"] = None
    for bad in (no_claim, no_wrap, *(_loop_certificate("x + u", same, w) for w in (0, 3, True, "2", 1.0))):
        with pytest.raises(CertificateError):
            check(bad)


def test_a_looped_controller_writes_its_loop_claim(certificates):
    looped = {k: c for k, c in certificates.items() if c.get("wrap") is not None}
    assert looped, "none of the verified controllers is looped"
    for name, cert in looped.items():
        assert "loop" in {c["id"] for c in cert["claims"]}, name
    for name, cert in certificates.items():
        assert ("loop" in {c["id"] for c in cert["claims"]}) == (cert.get("wrap") is not None), name
