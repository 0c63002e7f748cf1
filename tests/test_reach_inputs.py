"""Every input of ``reach`` / ``reach_batch`` is checked: an out-of-range option or argument is a ReachError
naming it (never a numpy error, never a result); the order-0 false proof of issue 16 is refused; random valid
options keep Monte-Carlo containment; the rounding allowance of the remainder-queue sums covers their length."""

from __future__ import annotations

import copy
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from velm.control import TimeVaryingLinear
from velm.errors import ReachError
from velm.model import SymbolicModel
from velm.reach import ReachOptions, Status, jit, reach, reach_batch
from velm.bench.cases import benchmark_case, sample_initial, simulate
from velm.reach.engine import queue_upf
from velm.reach.options import MAX_HORIZON
from velm.reach.tm import basis
from velm.rounding import gamma, up_factor

LINEAR = SymbolicModel(["x", "y"], ["u"], ["x + 0.1*y", "y + 0.1*u"], eps=0.0)
CTRL = TimeVaryingLinear(np.array([[[-1.0, -1.0]]]), np.zeros((1, 1)), -np.inf, np.inf)
BOX = np.array([[-1.0, 1.0], [-1.0, 1.0]])


def _batch(**kw):
    args = dict(model=LINEAR, K=CTRL.K[None], b=CTRL.b[None], low=-np.inf, high=np.inf, init_boxes=BOX, horizon=5)
    args.update(kw)
    return reach_batch(args.pop("model"), args.pop("K"), args.pop("b"), args.pop("low"), args.pop("high"),
                       args.pop("init_boxes"), args.pop("horizon"), **args)


def test_order_zero_is_refused_not_a_false_proof():
    """Issue 16: order 0 gave status ok with boxes of half-width 5e-270 where the exact set has 1.236 and 0.668."""
    with pytest.raises(ReachError, match="order"):
        reach(LINEAR, CTRL, BOX, 10, order=0)
    with pytest.raises(ReachError, match="order"):
        reach(LINEAR, CTRL, BOX, 10, order=-1)
    res = reach(LINEAR, CTRL, BOX, 10, order=1)
    assert res.status == Status.OK
    half = (res.boxes[10, :, 1] - res.boxes[10, :, 0]) / 2
    assert np.allclose(half, [1.236, 0.668], atol=1e-3)


@pytest.mark.parametrize("option,value", [
    ("order", 0), ("order", -1), ("order", 2.5), ("order", True), ("order", 13),
    ("cutoff", float("nan")), ("cutoff", -1.0), ("cutoff", 0.0), ("cutoff", float("inf")), ("cutoff", "x"),
    ("remainder_queue", 0), ("remainder_queue", 10**6), ("divergence", 0.0), ("divergence", float("nan")),
    ("jac_pad", -0.1), ("jac_pad", float("nan")), ("jac_lookahead", -1.0), ("jac_lookahead", float("inf")),
    ("rescale", 1),
])
def test_bad_option_names_it(option, value):
    with pytest.raises(ReachError, match=option):
        _batch(**{option: value})
    with pytest.raises(ReachError, match=option):
        reach(LINEAR, CTRL, BOX, 3, **{option: value})
    with pytest.raises(ReachError, match=option):
        ReachOptions(**{option: value})


def test_unknown_option_and_options_object():
    with pytest.raises(ReachError, match="ordr"):
        _batch(ordr=3)
    with pytest.raises(ReachError, match="options"):
        _batch(options={"order": 3})
    base = ReachOptions(order=2)
    assert _batch(options=base).status == [Status.OK]
    # keywords replace fields of ``options``, validated
    with pytest.raises(ReachError, match="cutoff"):
        _batch(options=base, cutoff=-1.0)


@pytest.mark.parametrize("kw,name", [
    (dict(horizon=0), "horizon"), (dict(horizon=-3), "horizon"), (dict(horizon=2.0), "horizon"),
    (dict(horizon=MAX_HORIZON + 1), "horizon"), (dict(t0=-1), "t0"), (dict(t0=1.5), "t0"),
    (dict(init_boxes=np.zeros((3, 2))), "init_boxes"), (dict(init_boxes=np.zeros((2, 3))), "init_boxes"),
    (dict(init_boxes=np.array([[0.0, np.nan], [0, 1]])), "init_boxes"),
    (dict(init_boxes=np.array([[0.0, np.inf], [0, 1]])), "init_boxes"),
    (dict(init_boxes=np.array([[1.0, 0.0], [0, 1]])), "init_boxes"),
    (dict(init_boxes="box"), "init_boxes"),
    (dict(K=np.zeros((1, 1, 1, 3))), "K"), (dict(K=np.zeros((2, 2))), "K"),
    (dict(K=np.full((1, 1, 1, 2), np.nan)), "K"), (dict(b=np.zeros((1, 2, 1))), "b"),
    (dict(low=np.nan), "low"), (dict(low=1.0, high=0.0), "low"), (dict(low=np.zeros(3)), "low"),
    (dict(state_clip=(np.zeros(3), np.ones(3))), "state_clip"), (dict(state_clip=(1.0, 0.0)), "state_clip"),
    (dict(state_clip=(np.nan, 1.0)), "state_clip"), (dict(state_clip=5.0), "state_clip"),
])
def test_bad_argument_names_it(kw, name):
    with pytest.raises(ReachError, match=name):
        _batch(**kw)


@pytest.mark.parametrize("eps", [[-1e-3, 0.0], [np.nan, 0.0], [np.inf, 0.0], [0.0, 0.0, 0.0]])
def test_bad_model_eps_is_refused(eps):
    model = copy.copy(LINEAR)
    model.eps = np.array(eps)  # bypassing the model's own check
    with pytest.raises(ReachError, match="eps"):
        _batch(model=model)


def test_split_is_checked():
    with pytest.raises(ReachError, match="split"):
        reach(LINEAR, CTRL, BOX, 3, split=0)


@settings(max_examples=12, deadline=None)
@given(order=st.integers(1, 5), cutoff=st.sampled_from([1e-12, 1e-6, 1e-3, 0.05]),
       queue=st.integers(1, 30), pad=st.sampled_from([0.0, 0.02, 0.5]),
       look=st.sampled_from([None, 0.0, 4.0, 30.0]), rescale=st.booleans())
def test_random_valid_options_keep_containment(order, cutoff, queue, pad, look, rescale):
    """Any valid options: the pendulum's sets (eps > 0, saturation) contain simulated trajectories."""
    case = benchmark_case("pendulum", eps=1e-3)
    H = 25
    opts = ReachOptions(order=order, cutoff=cutoff, remainder_queue=queue, jac_pad=pad, jac_lookahead=look,
                        rescale=rescale)
    res = reach(case.model, case.controller, case.init_box, H, options=opts, spec=case.spec)
    rng = np.random.default_rng(order * 100 + queue)
    traj = simulate(case.model, case.controller, sample_initial(case.init_box, 500, rng), H, noise="bang", rng=rng)
    T = H if res.status == Status.OK else res.failed_step - 1
    lo, hi = res.boxes[: T + 1, None, :, 0], res.boxes[: T + 1, None, :, 1]
    assert np.all((traj[: T + 1] >= lo) & (traj[: T + 1] <= hi))


def test_queue_sum_allowance_covers_the_queue_length():
    """n = 2, order 1, a queue of 1000 blocks: the sum |G| over 2000 columns is longer than the basis' chain,
    and round-to-nearest loses a term of 2^-54 next to 1 each time (fl(1 + 2^-54) = 1). The remainder-update
    kernel's g, and the observe kernel's atom bound over the same columns, must still bound the exact sum."""
    n, Q = 2, 1000
    Bs = basis(n, 1)
    assert Q * n > Bs.chain
    upf_q = queue_upf(Bs, Q, n)
    assert upf_q >= up_factor(Q * n)
    tiny = 2.0**-54
    G = np.zeros((1, n, Q * n))
    G[0, 0, 0] = 1.0
    G[0, 0, 1:(Q - 1) * n] = tiny
    exact = Fraction(1) + ((Q - 1) * n - 1) * Fraction(tiny)
    Gn = np.zeros_like(G)
    Phi, JrP = np.eye(n)[None], np.zeros((1, n, n))
    zero = np.zeros((1, n))
    g, _ = jit.remainder_update(Phi, JrP, G, Gn, Q - 1, Q, zero, zero, np.zeros(n), zero, zero, np.zeros(n),
                                np.zeros(n), False, Bs.upf, upf_q, Bs.eta)
    assert Fraction(float(g[0, 0])) >= exact
    # the allowance of the basis alone would not have covered the sequential round-to-nearest sum
    seq = 0.0
    for v in Gn[0, 0]:
        seq += abs(v)
    assert seq == 1.0 and Fraction(seq * Bs.upf + Bs.eta) < exact
    # the linear atom x (coefficients [1, 0]): its upper bound over p + G e with p = 0 is sum |G row 0|
    p = np.zeros((1, n, Bs.N))
    M = np.array([[[1.0, 0.0]]])
    out = jit.observe(p, Gn, Q * n, g, M, np.abs(M), 1, gamma(n + 1), np.zeros((1, n)), False, np.zeros(1),
                      np.zeros((1, 0)), False, zero, zero, False, np.zeros(0), np.zeros(0), 1e8, Bs.oddf, Bs.upf,
                      upf_q, Bs.eta)
    vals = out[5]
    assert Fraction(float(vals[0, 0])) >= exact


def test_long_queue_linear_system_against_exact_rationals():
    """x' = x + v/8, v' = v + u/8 with u = -x - 3v/2 (dyadic: every step exact in rationals), eps = 2^-10, order 1,
    a queue of 1000 blocks over 1000 steps (nothing is ever boxed): the boxes contain the exact reachable box
    (a zonotope's support) and are within 1e-9 of it."""
    eps = 2.0**-10
    model = SymbolicModel(["x", "v"], ["u"], ["x + v/8", "v + u/8"], eps=eps)
    H = 1000
    K = np.array([[[-1.0, -1.5]]])
    box = np.array([[-0.25, 0.25], [-0.125, 0.125]])
    res = reach_batch(model, K[None], np.zeros((1, 1, 1)), -np.inf, np.inf, box, H, order=1, remainder_queue=1000)
    assert res.status == [Status.OK]
    e = Fraction(1, 8)
    Mx = [[Fraction(1), e], [e * Fraction(-1), 1 + e * Fraction(-3, 2)]]
    r0 = [Fraction(1, 4), Fraction(1, 8)]
    P = [[Fraction(1), Fraction(0)], [Fraction(0), Fraction(1)]]  # M^t
    S = [[Fraction(0)] * 2 for _ in range(2)]  # sum_{s<t} |M^s|
    for t in range(1, H + 1):
        for i in range(2):
            for j in range(2):
                S[i][j] += abs(P[i][j])
        P = [[sum(Mx[i][k] * P[k][j] for k in range(2)) for j in range(2)] for i in range(2)]
        if t % 50 and t != H:
            continue
        for i in range(2):
            rad = sum(abs(P[i][j]) * r0[j] for j in range(2)) + sum(S[i][j] for j in range(2)) * Fraction(eps)
            lo, hi = res.boxes[0, t, i]
            assert Fraction(lo) <= -rad and Fraction(hi) >= rad, (t, i)
            assert hi - lo <= 2 * float(rad) * (1 + 1e-9) + 1e-12, (t, i)
