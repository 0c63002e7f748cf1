"""Looped tubes: a tube whose last gain maps B_H back into one of its safe boxes B_w is usable at every time.

Hand-made one-state models (x' = a x + u + e, |e| <= eps) where the loop can be worked out exactly:
- finding the loop (``terminal_wrap``), growing B_H until it loops (``close_tube``), and finding it afresh when
  the model changes (``recheck_tubes``, ``VerifiedController.recheck``);
- Lemma 1 past the horizon: 1000 shielded rollouts of 5 H steps with noise in +-eps and adversarial proposals
  stay in the looped tube's safe boxes, and the same shield with a loop claimed for a tube that has none
  (a mutation of the check) lets states leave every box.
"""

from dataclasses import replace

import numpy as np
import pytest

from velm.control import TimeVaryingLinear, VerifiedController
from velm.control.inductive import check_inductive, close_tube, terminal_wrap
from velm.errors import ConfigError
from velm.model import SymbolicModel
from velm.shield import Shield
from velm.shield.tubes import recheck_tubes
from velm.spec import parse

H = 6
SPEC = parse("-1.5 <= x <= 2.5", ["x"])


def controller(gain: float, offsets) -> TimeVaryingLinear:
    offsets = np.broadcast_to(np.asarray(offsets, float), (H,))
    return TimeVaryingLinear(np.full((H, 1, 1), gain), offsets[:, None].copy(), [-2.0], [2.0])


def tube(ctrl: TimeVaryingLinear, boxes) -> VerifiedController:
    boxes = np.asarray(boxes, float).reshape(H + 1, 1, 2)
    return VerifiedController(ctrl, boxes, np.zeros(H + 1), 0.0)


def swept(model: SymbolicModel, ctrl: TimeVaryingLinear, r0: float, a: float) -> np.ndarray:
    """The radii of the boxes of x' = (a + K) x + e from [-r0, r0], rounded outward by 1e-9."""
    r = [r0]
    for _ in range(H):
        r.append(abs(a + ctrl.K[0, 0, 0]) * r[-1] + float(model.eps[0]) + 1e-9)
    return np.array([[-x, x] for x in r])


HALF = SymbolicModel(["x"], ["u"], ["x/2 + u"], eps=0.1)


def test_the_loop_of_a_contracting_tube_is_found():
    # u = -x/2: x' = e, F(B_i) = [-0.1, 0.1] inside every box [-1, 1]: the largest index, H
    v = tube(controller(-0.5, 0.0), [[-0.2, 0.2]] + [[-1.0, 1.0]] * H)
    assert terminal_wrap(HALF, v.controller_z, v.boxes, v.box_loss) == H
    # B_H = [0.5, 1.5] reached with u = -x/2 + 1 at step H-1: F(B_H) = [0.9, 1.1] is inside B_H only
    v = tube(controller(-0.5, [0.0] * (H - 1) + [1.0]), [[-0.2, 0.2]] + [[-1.0, 1.0]] * (H - 1) + [[0.5, 1.5]])
    assert check_inductive(HALF, v.controller_z, v.boxes)[0]
    assert terminal_wrap(HALF, v.controller_z, v.boxes, v.box_loss) == H
    # an unsafe box is never a loop target: with B_H's loss set to 1, nothing
    assert terminal_wrap(HALF, v.controller_z, v.boxes, np.r_[np.zeros(H), 1.0]) is None


def test_growing_boxes_have_no_loop_and_growing_B_H_finds_one():
    # x' = x/2 + e with u = 0 from the point 0: radii 0.1, 0.15, ... below the invariant radius 0.2, so F(B_H)
    # is wider than every box; B_H grown by 1.5 is wider than 0.2 and maps into itself
    ctrl = controller(0.0, 0.0)
    boxes = swept(HALF, ctrl, 0.0, 0.5)
    v = tube(ctrl, boxes)
    assert check_inductive(HALF, ctrl, v.boxes)[0]
    assert terminal_wrap(HALF, ctrl, v.boxes, v.box_loss) is None
    grown, loss, wrap, was_grown = close_tube(HALF, ctrl, v.boxes, v.box_loss, SPEC, growth=(1.5, 3.0))
    assert wrap == H and was_grown and loss[-1] == 0.0
    assert grown[-1, 0, 1] == pytest.approx(1.5 * boxes[-1, 1]) and np.array_equal(grown[:-1], v.boxes[:-1])
    assert check_inductive(HALF, ctrl, grown)[0] and terminal_wrap(HALF, ctrl, grown, loss) == H
    # no growth allowed: unchanged; a growth that would leave the safe set is refused
    same, _, w, was_grown = close_tube(HALF, ctrl, v.boxes, v.box_loss, SPEC)
    assert w is None and not was_grown and np.array_equal(same, v.boxes)
    # a B_H that loops as swept is kept as it is, whatever the growth factors
    looped = tube(controller(-0.5, 0.0), [[-0.2, 0.2]] + [[-1.0, 1.0]] * H)
    kept, _, w, was_grown = close_tube(HALF, looped.controller_z, looped.boxes, looped.box_loss, SPEC,
                                       growth=(1.5,))
    assert w == H and not was_grown and np.array_equal(kept, looped.boxes)
    narrow = parse("-0.25 <= x <= 0.25", ["x"])
    assert close_tube(HALF, ctrl, v.boxes, v.box_loss, narrow, growth=(1.5, 3.0))[2] is None


def test_a_model_change_that_breaks_only_the_loop_keeps_the_tube_without_it():
    # steps i < H-1: u = -x/2 into [-1, 1]; step H-1: u = -x/2 + 1 into [0.5, 1.5]. For x' = x/2 + u the loop
    # maps B_H to [0.95, 1.05] (inside B_H); for x' = 0.9 x + u the steps still hold (F(B_i) in [-0.45, 0.45] and
    # [0.55, 1.45]) but F(B_H) = [1.15, 1.65] is in no box
    ctrl = controller(-0.5, [0.0] * (H - 1) + [1.0])
    v = tube(ctrl, [[-0.2, 0.2]] + [[-1.0, 1.0]] * (H - 1) + [[0.5, 1.5]])
    before = SymbolicModel(["x"], ["u"], ["x/2 + u"], eps=0.05)
    after = SymbolicModel(["x"], ["u"], ["0.9*x + u"], eps=0.05)
    assert v.recheck(before, SPEC).wrap == H
    assert v.recheck(after, SPEC).wrap is None          # still inductive: kept, but no longer looped
    res = recheck_tubes([v], after, SPEC)
    assert res.kept_index == [0] and res.kept[0].wrap is None
    assert recheck_tubes([v], before, SPEC).kept[0].wrap == H


def test_a_wrap_that_is_not_a_safe_box_index_is_refused():
    v = tube(controller(-0.5, 0.0), [[-0.2, 0.2]] + [[-1.0, 1.0]] * H)
    for bad in (0, H + 1, -1):
        with pytest.raises(ConfigError, match="wrap"):
            Shield(HALF, replace(v, wrap=bad), None)
    with pytest.raises(ConfigError, match="wrap"):
        Shield(HALF, replace(v, wrap=H, box_loss=np.r_[np.zeros(H), 1.0]), None)


def _adversary(rng, n):
    """Half the proposals uniform, half at the action bounds."""
    a = rng.uniform(-2, 2, size=(n, 1))
    a[: n // 2] = rng.choice([-2.0, 2.0], size=(n // 2, 1))
    return a


def _in_boxes(v, S, upto):
    lo, hi = v.boxes[: upto + 1, :, 0], v.boxes[: upto + 1, :, 1]
    return np.any(np.all((S[:, None] >= lo[None]) & (S[:, None] <= hi[None]), axis=-1), axis=1)


def _rollouts(model, tubes, steps, seed=0, n=1000):
    """Batched shielded rollouts; returns (states of every step, the shield)."""
    rng = np.random.default_rng(seed)
    shield = Shield(model, tubes, None)
    S = rng.uniform(-0.2, 0.2, size=(n, 1))
    out = []
    for t in range(steps):
        A, _ = shield.batch(S, t, _adversary(rng, n))
        W = np.where(np.arange(n)[:, None] % 2 == 0, rng.uniform(-1, 1, size=(n, 1)), rng.choice([-1.0, 1.0], (n, 1)))
        S = model.predict(S, A) + W * model.eps * (1 - 1e-9)
        out.append(S.copy())
    return out, shield


def test_lemma1_past_the_horizon_with_a_looped_tube():
    # x' = x + u: u = -x/2 halves the state, boxes [-0.2, 0.2] then [-1, 1]; found looped by the re-check
    model = SymbolicModel(["x"], ["u"], ["x + u"], eps=0.1)
    v = tube(controller(-0.5, 0.0), [[-0.2, 0.2]] + [[-1.0, 1.0]] * H).recheck(model, SPEC)
    assert v.wrap == H
    states, shield = _rollouts(model, [v], 5 * H)
    for t, S in enumerate(states):
        assert SPEC.holds(S).all(), f"unsafe at step {t + 1}"
        assert _in_boxes(v, S, H).all(), f"a state left the looped tube at step {t + 1}"
    st = shield.stats
    assert st.model_outside == 0 and st.unproven_fallbacks == 0 and st.interventions > 0
    # past the horizon the network's actions are still let through into the loop
    assert st.steps - st.interventions > 0.1 * st.steps


def test_a_loop_claimed_for_a_tube_without_one_is_caught():
    # x' = x + u with u = 0: boxes grow by eps per step and F(B_H) is wider than B_H; claiming wrap = H lets the
    # shield run past the horizon on boxes it cannot hold, and states leave every box
    model = SymbolicModel(["x"], ["u"], ["x + u"], eps=0.1)
    ctrl = controller(0.0, 0.0)
    v = tube(ctrl, swept(model, ctrl, 0.2, 1.0)).recheck(model, SPEC)
    assert v.wrap is None
    states, _ = _rollouts(model, [replace(v, wrap=H)], 5 * H)
    assert not all(_in_boxes(v, S, H).all() for S in states)
