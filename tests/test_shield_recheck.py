"""A controller read from disk shields nothing until it is re-checked against the model it is used with."""

import json

import numpy as np
import pytest

from velm.control import TimeVaryingLinear, VerifiedController
from velm.errors import ConfigError, VerificationFailed
from velm.model import SymbolicModel
from velm.shield import Shield
from velm.spec import parse

H = 5
MODEL = SymbolicModel(["x"], ["u"], ["x/2 + u"], eps=0.1)
SPEC = parse("-1.5 <= x <= 1.5", ["x"])


def _saved(tmp_path, boxes=None, box_loss=None, gain=-0.5):
    # u = gain * x; with gain -1/2, x' = e in [-0.1, 0.1]: boxes [-1, 1] are inductive
    ctrl = TimeVaryingLinear(np.full((H, 1, 1), gain), np.zeros((H, 1)), [-1.0], [1.0])
    boxes = np.array([[[-0.2, 0.2]]] + [[[-1.0, 1.0]]] * H) if boxes is None else np.asarray(boxes, float)
    v = VerifiedController(ctrl, boxes, np.zeros(H + 1) if box_loss is None else box_loss, 0.0)
    path = tmp_path / "c.json"
    v.save(path)
    return v, path


def test_loaded_controller_is_refused_without_a_recheck(tmp_path):
    v, path = _saved(tmp_path)
    loaded = VerifiedController.load(path)
    assert v.checked and not loaded.checked
    with pytest.raises(VerificationFailed, match="read from a file"):
        Shield(MODEL, loaded, None)
    shield = Shield(MODEL, loaded, None, spec=SPEC)          # re-checked here
    assert shield.verified.checked
    direct = Shield(MODEL, v, None)
    for s, t, a in (([0.1], 0, [1.0]), ([0.5], 2, [0.0]), ([0.9], 3, [-1.0])):
        assert np.array_equal(shield.filter(s, t, a)[0], direct.filter(s, t, a)[0])


def test_recheck_is_against_the_model_in_use(tmp_path):
    _, path = _saved(tmp_path)
    noisy = SymbolicModel(["x"], ["u"], ["x/2 + u"], eps=1.5)   # images [-1.5, 1.5]: not inside [-1, 1]
    with pytest.raises(VerificationFailed, match="not inductive for this model"):
        Shield(noisy, VerifiedController.load(path), None, spec=SPEC)
    other = SymbolicModel(["x"], ["u"], ["2*x + u"], eps=0.1)
    with pytest.raises(VerificationFailed, match="not inductive"):
        VerifiedController.load(path).recheck(other, SPEC)


def test_tampered_files_are_caught(tmp_path):
    # boxes that are inductive but leave the safe set, with losses written as 0
    _, path = _saved(tmp_path, boxes=np.array([[[-0.2, 0.2]]] + [[[-1.8, 1.8]]] * H))
    with pytest.raises(VerificationFailed, match=r"boxes \[1, 2, 3, 4, 5\] are not inside the safe set"):
        VerifiedController.load(path).recheck(MODEL, SPEC)
    # a shrunk box: no longer inductive
    _, path = _saved(tmp_path)
    d = json.loads(path.read_text())
    d["boxes"][3] = [[-0.01, 0.01]]
    path.write_text(json.dumps(d))
    with pytest.raises(VerificationFailed, match=r"step\(s\) \[2\]"):
        VerifiedController.load(path).recheck(MODEL, SPEC)
    # gains changed in one of the two copies
    _, path = _saved(tmp_path)
    d = json.loads(path.read_text())
    d["controller_z"]["K"] = (np.array(d["controller_z"]["K"]) * 0).tolist()
    path.write_text(json.dumps(d))
    with pytest.raises(VerificationFailed, match="disagree"):
        VerifiedController.load(path).recheck(MODEL, SPEC)
    # a truncated file
    path.write_text(path.read_text()[:40])
    with pytest.raises(ConfigError, match="not valid JSON"):
        VerifiedController.load(path)
    path.write_text(json.dumps({"format": "velm.VerifiedController/1"}))
    with pytest.raises(ConfigError, match="missing or malformed"):
        VerifiedController.load(path)
