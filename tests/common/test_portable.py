"""common.portable: sums in a fixed order, exact matrix products, tanh without libm;
and the portable policies built on them (their results are the same on every CPU, which
tests/common/test_cross_kernel.py checks under every kernel this machine offers)."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import torch

from common import portable
from common.episodes import portable_policy
from common.episodes.policy import AtariNet, MlpNet, Policy, certified


def test_fixed_sum_adds_as_a_tree_of_halves() -> None:
    # Left to right, 1e16 + 1 loses the 1; the tree adds (1e16 - 1e16) + (1 + 1).
    assert portable.fixed_sum(np.array([1e16, 1.0, -1e16, 1.0])) == 2.0
    # Three entries pad to four: (a + c) + (b + 0).
    a, b, c = 1e16, 1.0, -1e16
    assert portable.fixed_sum(np.array([a, b, c])) == (a + c) + b
    assert portable.fixed_sum(np.zeros((2, 0))).tolist() == [0.0, 0.0]
    x = np.arange(24.0).reshape(2, 3, 4)
    np.testing.assert_array_equal(portable.fixed_sum(x, axis=1), x.sum(axis=1))


def test_split_slices_are_small_integers_that_rebuild_each_row() -> None:
    rng = np.random.default_rng(0)
    m = rng.normal(size=(5, 9)) * np.logspace(-30, 30, 5)[:, None]
    slices = portable.split(m, bits=20, count=2)
    rebuilt = sum(q * down for q, down in slices)
    for q, _ in slices:
        assert (q == np.trunc(q)).all() and (np.abs(q) < 2**20).all()
    assert (np.abs(rebuilt - m) <= np.abs(m).max(axis=1, keepdims=True) * 2.0**-39).all()


def test_split_and_moments_in_blocks_are_those_of_one_pass_bit_for_bit(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Both bound their copies' memory by working on a few rows or columns at a time; each
    # row's split and each column's sums are its own, so the blocks change no bit.
    rng = np.random.default_rng(1)
    m = rng.normal(size=(37, 300)) * np.logspace(-8, 8, 37)[:, None]
    whole = portable.split(m, bits=20)
    monkeypatch.setattr(portable, "SPLIT_ELEMENTS", 700)  # 2 rows a block, the last alone
    for (q, down), (q_whole, down_whole) in zip(portable.split(m, bits=20), whole, strict=True):
        assert q.tobytes() == q_whole.tobytes() and down.tobytes() == down_whole.tobytes()
    x = rng.normal(size=(1000, 13)) * 1e6
    mean, var = portable_policy._moments(x)
    monkeypatch.setattr(portable_policy, "MOMENT_ENTRIES", 3000)  # 3 columns a block
    blocked = portable_policy._moments(x)
    assert blocked[0].tobytes() == mean.tobytes() and blocked[1].tobytes() == var.tobytes()
    assert np.allclose(mean, x.mean(axis=0)) and np.allclose(var, x.var(axis=0))


def test_exact_matmul_of_small_integers_is_the_exact_product() -> None:
    rng = np.random.default_rng(1)
    a = rng.integers(-(2**20), 2**20, (7, 300)).astype(np.float64)
    b = rng.integers(-(2**20), 2**20, (300, 5)).astype(np.float64)
    exact = [[sum(int(x) * int(y) for x, y in zip(row, col, strict=True)) for col in b.T]
             for row in a]  # fmt: skip
    got = portable.exact_matmul(a, b)
    assert [[Fraction(v) for v in row] for row in got.tolist()] == [
        [Fraction(v) for v in row] for row in exact
    ]


def test_exact_matmul_is_close_to_the_product_and_takes_pixels_whole() -> None:
    rng = np.random.default_rng(2)
    a = rng.normal(size=(40, 3872)) * rng.choice([1e-8, 1.0, 1e8], size=(40, 1))
    b = rng.normal(size=(3872, 17)).astype(np.float32)
    got = portable.exact_matmul(a, b)
    bound = np.abs(a) @ np.abs(b.astype(np.float64))
    assert (np.abs(got - a @ b.astype(np.float64)) <= bound * 2.0**-36).all()
    pixels = rng.integers(0, 256, (6, 256)).astype(np.float64)
    w = rng.normal(size=(256, 16))
    sliced = portable.slice_columns(w)
    np.testing.assert_array_equal(
        portable.exact_matmul(pixels, sliced, integer_a=True), portable.exact_matmul(pixels, w)
    )
    with pytest.raises(ValueError, match="integer_a needs integers"):
        portable.exact_matmul(pixels * 1e6, sliced, integer_a=True)
    with pytest.raises(ValueError, match="inner sizes differ"):
        portable.exact_matmul(pixels[:, :10], sliced)


def test_tanh_and_expm1_are_within_a_few_ulp_of_libm() -> None:
    xs = np.concatenate(
        [np.linspace(-25.0, 25.0, 20001), np.geomspace(1e-300, 1.0, 500), [0.0, 19.1]]
    )
    xs = np.concatenate([xs, -xs])
    got = portable.tanh(xs)
    ref = np.array([math.tanh(v) for v in xs])
    assert (np.abs(got - ref) <= 4 * np.spacing(np.abs(ref))).all()
    np.testing.assert_array_equal(got, -portable.tanh(-xs))
    ys = np.linspace(-30.0, 30.0, 6001)
    ref_e = np.array([math.expm1(v) for v in ys])
    assert (np.abs(portable.expm1(ys) - ref_e) <= 1e-15 * np.abs(ref_e)).all()


def test_the_scalar_tanh_rounds_exactly_as_the_array_path() -> None:
    rng = np.random.default_rng(3)
    xs = np.concatenate([rng.normal(0, 4, 20000), rng.normal(0, 1e-3, 5000), [-0.0, 19.1]])
    array = portable.tanh(xs)  # more than SCALAR_TANH values: numpy
    scalar = np.array([portable.tanh_scalar(v) for v in xs.tolist()])
    np.testing.assert_array_equal(array.view(np.int64), scalar.view(np.int64))


def test_initial_theta_is_a_numpy_draw_in_the_published_ranges() -> None:
    cnn = Policy(AtariNet(18), ref_batch=np.zeros((2, 4, 84, 84), np.uint8))
    theta = cnn.initial_theta(7)
    np.testing.assert_array_equal(theta, cnn.initial_theta(7))
    assert not np.array_equal(theta, cnn.initial_theta(8))
    cnn.load(theta)
    net = cnn.net
    assert isinstance(net, AtariNet)
    for layer, fan_in, fan_out in [(net.conv1, 256, 1024), (net.fc, 3872, 256)]:
        bound = math.sqrt(6.0 / (fan_in + fan_out))  # Glorot uniform
        w = layer.weight.numpy()
        assert np.abs(w).max() <= bound and np.abs(w).max() > 0.99 * bound
        assert abs(w.std() - bound / math.sqrt(3.0)) < 0.02 * bound
        assert not layer.bias.numpy().any()
    assert (net.vbn2.gamma.numpy() == 1.0).all() and not net.vbn2.beta.numpy().any()
    mlp = Policy(MlpNet(4, 2, (64,)))
    mlp.load(mlp.initial_theta(0))
    first = mlp.net.body[0]
    assert isinstance(first, torch.nn.Linear)
    assert np.abs(first.weight.numpy()).max() <= 0.5 and np.abs(first.bias.numpy()).max() <= 0.5


def test_the_portable_mlp_acts_as_the_torch_module_up_to_float32_rounding() -> None:
    rng = np.random.default_rng(4)
    for discrete in (True, False):
        policy = Policy(MlpNet(6, 3, (32, 16)), discrete=discrete)
        policy.load(policy.initial_theta(5))
        for obs in rng.normal(size=(50, 6)).astype(np.float32):
            with torch.inference_mode():
                out = policy.net(torch.from_numpy(obs)[None])[0].numpy()
            action = policy.act(obs)
            if discrete:
                if certified(out.astype(np.float64), float(np.abs(out).max()), 1e-4) is not None:
                    assert action == int(out.argmax())
            else:
                np.testing.assert_allclose(action, np.tanh(out), atol=1e-6)


def test_certified_needs_a_lead_above_the_margin() -> None:
    assert certified(np.array([1.0, 3.0, 2.0]), 10.0, 0.05) == 1  # lead 1 > 0.5
    assert certified(np.array([1.0, 3.0, 2.9]), 10.0, 0.05) is None  # lead 0.1 < 0.5
    assert certified(np.array([4.0]), 1.0, 0.5) == 0


def test_the_portable_cnn_agrees_with_the_module_and_measures_the_same_statistics(
    frostbite_ref_batch: np.ndarray,
) -> None:
    ref = frostbite_ref_batch[:16].copy()
    policy = Policy(AtariNet(18), ref_batch=ref)
    policy.load(policy.initial_theta(3))
    net = policy._portable()
    stats = net.statistics()
    for (mean, var), vbn in zip(stats, policy.vbn, strict=True):
        np.testing.assert_allclose(mean, vbn.mean.numpy(), rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(var, vbn.var.numpy(), rtol=1e-4, atol=1e-9)
    for frame in ref[:6]:
        logits, scale = net.logits(frame, stats)
        with torch.inference_mode():
            module = policy.net(torch.from_numpy(frame)[None])[0].numpy()
        assert np.abs(logits - module).max() <= 1e-5 * scale
        assert policy.exact_action(frame) == int(np.argmax(logits))


def test_log_is_within_a_few_ulp_of_libm_and_exact_at_powers_of_two() -> None:
    xs = np.concatenate([np.geomspace(1e-300, 1e300, 5001), np.linspace(0.5, 2.0, 5001)])
    ref = np.array([math.log(v) for v in xs])
    assert (np.abs(portable.log(xs) - ref) <= 4 * np.spacing(np.abs(ref).clip(1e-300))).all()
    assert portable.log(np.array([1.0]))[0] == 0.0
    assert portable.log(np.array([2.0**-10]))[0] == -10 * portable.LN2_HI + -10 * portable.LN2_LO


def test_mean_std_norm_and_power_in_a_fixed_order() -> None:
    x = np.array([1e16, 1.0, -1e16, 1.0])
    assert portable.mean(x) == 0.5  # the tree gives 2; left to right would give 1
    assert portable.std(np.array([2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0])) == 2.0
    assert portable.norm(np.array([3.0, 4.0])) == 5.0
    assert portable.power(0.5, 10) == 2.0**-10 and portable.power(0.9, 0) == 1.0
    assert portable.power(0.999, 1000) == pytest.approx(0.999**1000, rel=1e-13)
    with pytest.raises(ValueError, match="exponent >= 0"):
        portable.power(2.0, -1)


@pytest.mark.parametrize("chunk", [1, 5, 16])
def test_the_statistics_in_blocks_are_those_of_one_pass_bit_for_bit(
    frostbite_ref_batch: np.ndarray, monkeypatch: pytest.MonkeyPatch, chunk: int
) -> None:
    # An exact product splits each row on its own grid, so a block of frames comes out as
    # it would in one product: the blocks bound the memory (docs/performance.md), not the bits.
    ref = frostbite_ref_batch[:32].copy()
    policy = Policy(AtariNet(18), ref_batch=ref)
    policy.load(policy.initial_theta(5))

    def statistics(rows: int) -> list[bytes]:
        monkeypatch.setattr(portable_policy, "REFERENCE_CHUNK", rows)
        policy._portable_cnn = None
        return [a.tobytes() for pair in policy._portable().statistics() for a in pair]

    assert statistics(chunk) == statistics(len(ref))


def test_same_is_equality_bit_for_bit() -> None:
    """What "the same result" means: dtype, shape and bits, so a NaN is itself and -0.0 is
    not 0.0; tuples item by item; anything else by ==."""
    a = np.array([1.0, np.nan], np.float32)
    assert portable.same(a, a.copy()) and not portable.same(a, a.astype(np.float64))
    assert not portable.same(np.zeros(1), -np.zeros(1))
    assert not portable.same(np.zeros((2, 1)), np.zeros((1, 2)))
    assert not portable.same(np.zeros(1), 0.0) and not portable.same(None, np.zeros(0))
    assert portable.same((1, a), (1, a.copy())) and not portable.same((1, a), (1,))
    assert portable.same("x", "x") and not portable.same(1, 2)
