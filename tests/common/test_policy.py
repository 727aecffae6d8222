"""Policies: the Atari CNN of §5.2.2 with virtual batch normalisation (§4.3.1), and the MLP."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from common.episodes.envs import AtariEnv
from common.episodes.policy import AtariNet, MlpNet, Policy, VirtualBatchNorm
from common.episodes.setup import num_params
from common.threads import one_torch_thread

FROSTBITE_ACTIONS = 18

# Hand count for 4×84×84 input and 18 actions, with TensorFlow's SAME padding as the published
# code (tf.contrib.layers defaults): ceil(84/4) = 21, then ceil(21/2) = 11, so fc sees
# 32·11·11 = 3872 inputs. Each VBN has γ and β per feature (batch_norm's scale and centre).
CNN_LAYERS = [
    ("conv1.weight", (16, 4, 8, 8)),
    ("conv1.bias", (16,)),
    ("vbn1.gamma", (16,)),
    ("vbn1.beta", (16,)),
    ("conv2.weight", (32, 16, 4, 4)),
    ("conv2.bias", (32,)),
    ("vbn2.gamma", (32,)),
    ("vbn2.beta", (32,)),
    ("fc.weight", (256, 3872)),
    ("fc.bias", (256,)),
    ("vbn3.gamma", (256,)),
    ("vbn3.beta", (256,)),
    ("out.weight", (FROSTBITE_ACTIONS, 256)),
    ("out.bias", (FROSTBITE_ACTIONS,)),
]
CNN_PARAMS = (
    (16 * 4 * 8 * 8 + 16)
    + 2 * 16
    + (32 * 16 * 4 * 4 + 32)
    + 2 * 32
    + (256 * 3872 + 256)
    + 2 * 256
    + (18 * 256 + 18)
)


def slice_theta(theta: np.ndarray) -> dict[str, torch.Tensor]:
    """θ cut into the named layers by hand, in float64 (independent of vector_to_parameters)."""
    out, start = {}, 0
    for name, shape in CNN_LAYERS:
        size = int(np.prod(shape))
        out[name] = torch.from_numpy(theta[start : start + size].astype(np.float64)).reshape(shape)
        start += size
    assert start == theta.size
    return out


@pytest.fixture(scope="module")
def cnn_policy(frostbite_ref_batch: np.ndarray) -> Policy:
    return Policy(AtariNet(FROSTBITE_ACTIONS), True, frostbite_ref_batch.copy())


def test_cnn_layer_shapes() -> None:
    net = AtariNet(FROSTBITE_ACTIONS)
    assert [(n, tuple(p.shape)) for n, p in net.named_parameters()] == CNN_LAYERS
    assert net.conv1.stride == (4, 4) and net.conv2.stride == (2, 2)
    assert net.conv1.kernel_size == (8, 8) and net.conv2.kernel_size == (4, 4)
    shapes = {}
    for name in ("conv1", "conv2", "fc", "out"):
        getattr(net, name).register_forward_hook(
            lambda _m, _i, out, name=name: shapes.__setitem__(name, tuple(out.shape))
        )
    for vbn in (net.vbn1, net.vbn2, net.vbn3):
        vbn.calibrating = True
    with torch.no_grad():
        net(torch.zeros((2, 4, 84, 84), dtype=torch.uint8))
    assert shapes == {
        "conv1": (2, 16, 21, 21),
        "conv2": (2, 32, 11, 11),
        "fc": (2, 256),
        "out": (2, FROSTBITE_ACTIONS),
    }


def test_num_params_matches_the_hand_count(cnn_policy: Policy, frostbite_config) -> None:
    assert CNN_PARAMS == 1_009_058  # "about 1,009,000" in the published code's log
    assert cnn_policy.num_params == CNN_PARAMS
    assert num_params(frostbite_config) == CNN_PARAMS


def test_vbn_needs_a_reference_batch() -> None:
    with pytest.raises(ValueError, match="reference batch"):
        Policy(AtariNet(FROSTBITE_ACTIONS), True, None)


@pytest.mark.parametrize("shape", [(CNN_PARAMS - 1,), (CNN_PARAMS + 1,), (1, CNN_PARAMS), ()])
def test_theta_of_the_wrong_shape_raises(cnn_policy: Policy, shape: tuple) -> None:
    with pytest.raises(ValueError, match="θ has shape"):
        cnn_policy.load(np.zeros(shape, np.float32))


def test_load_puts_theta_into_the_network(cnn_policy: Policy) -> None:
    theta = np.random.default_rng(0).standard_normal(CNN_PARAMS).astype(np.float32) * 0.01
    cnn_policy.load(theta)
    by_hand = slice_theta(theta)
    for name, param in cnn_policy.net.named_parameters():
        np.testing.assert_array_equal(param.numpy(), by_hand[name].numpy().astype(np.float32))
    cnn_policy.load(theta.astype(np.float64))  # float64 θ is accepted and cast
    np.testing.assert_array_equal(nn.utils.parameters_to_vector(cnn_policy.params).numpy(), theta)


def hand_forward(params: dict, x: torch.Tensor, stats: dict | None):
    """The CNN in float64 with explicit VBN; stats None measures them on this batch."""
    measured = {}

    def vbn(h: torch.Tensor, name: str) -> torch.Tensor:
        dims = (0, 2, 3) if h.dim() == 4 else (0,)
        if stats is None:
            mean = h.mean(dim=dims)
            var = ((h - mean.view((1, -1) + (1,) * (h.dim() - 2))) ** 2).mean(dim=dims)
            measured[name] = (mean, var)
        else:
            mean, var = stats[name]
        shape = (1, -1) + (1,) * (h.dim() - 2)
        normed = (h - mean.view(shape)) / torch.sqrt(var.view(shape) + 1e-3)  # TF's ε
        return normed * params[f"{name}.gamma"].view(shape) + params[f"{name}.beta"].view(shape)

    h = x.double() / 255.0
    h = F.pad(h, (2, 2, 2, 2))  # SAME for 8×8/4 on 84: 4 pixels in all, 2 before, 2 after
    h = torch.relu(vbn(F.conv2d(h, params["conv1.weight"], params["conv1.bias"], stride=4), "vbn1"))
    h = F.pad(h, (1, 2, 1, 2))  # SAME for 4×4/2 on 21: 3 in all, the odd one after (TF)
    h = torch.relu(vbn(F.conv2d(h, params["conv2.weight"], params["conv2.bias"], stride=2), "vbn2"))
    h = torch.relu(vbn(F.linear(h.flatten(1), params["fc.weight"], params["fc.bias"]), "vbn3"))
    return F.linear(h, params["out.weight"], params["out.bias"]), measured


def random_theta(policy: Policy, seed: int) -> np.ndarray:
    """Default-initialised θ with γ, β moved off 1, 0 so that they matter."""
    theta = policy.initial_theta(seed)
    rng = np.random.default_rng(seed)
    start = 0
    for name, shape in CNN_LAYERS:
        size = int(np.prod(shape))
        if ".gamma" in name or ".beta" in name:
            base = 1.0 if ".gamma" in name else 0.0
            theta[start : start + size] = base + 0.2 * rng.standard_normal(size)
        start += size
    return theta


def vbn_buffers(policy: Policy) -> list[tuple[np.ndarray, np.ndarray]]:
    return [(v.mean.clone().numpy(), v.var.clone().numpy()) for v in policy.vbn]


def test_vbn_statistics_come_from_the_reference_batch(
    cnn_policy: Policy, frostbite_ref_batch: np.ndarray
) -> None:
    theta = random_theta(cnn_policy, 1)
    cnn_policy.load(theta)
    ref = torch.from_numpy(frostbite_ref_batch.copy())
    params = slice_theta(theta)
    _, measured = hand_forward(params, ref, None)
    for vbn, name in zip(cnn_policy.vbn, ("vbn1", "vbn2", "vbn3"), strict=True):
        mean, var = measured[name]
        np.testing.assert_allclose(vbn.mean.numpy(), mean.numpy(), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(vbn.var.numpy(), var.numpy(), rtol=1e-3, atol=1e-6)
    # A single observation is normalised with those reference statistics.
    obs = ref[3:4]
    expected, _ = hand_forward(params, obs, measured)
    with torch.inference_mode():
        got = cnn_policy.net(obs)
    np.testing.assert_allclose(got.numpy(), expected.numpy(), rtol=1e-3, atol=1e-4)
    # A new θ gives new statistics.
    before = vbn_buffers(cnn_policy)
    cnn_policy.load(random_theta(cnn_policy, 2))
    assert not np.allclose(before[0][0], vbn_buffers(cnn_policy)[0][0])


def test_vbn_statistics_do_not_change_during_an_episode(cnn_policy: Policy) -> None:
    cnn_policy.load(random_theta(cnn_policy, 3))
    before = vbn_buffers(cnn_policy)
    env = AtariEnv("frostbite")
    obs = env.reset(0)
    actions = []
    with one_torch_thread():  # as an episode runs the module (common/threads.py)
        for _ in range(60):
            action = cnn_policy.act(obs)
            actions.append(action)
            obs, _, done = env.step(action)
            if done:
                break
    assert all(isinstance(a, int) and 0 <= a < FROSTBITE_ACTIONS for a in actions)
    for (m0, v0), (m1, v1) in zip(before, vbn_buffers(cnn_policy), strict=True):
        np.testing.assert_array_equal(m0, m1)
        np.testing.assert_array_equal(v0, v1)


def test_outputs_do_not_depend_on_the_rest_of_the_batch(
    cnn_policy: Policy, frostbite_ref_batch: np.ndarray
) -> None:
    cnn_policy.load(random_theta(cnn_policy, 4))
    batch = torch.from_numpy(frostbite_ref_batch[:6].copy())
    with torch.inference_mode():
        together = cnn_policy.net(batch)
        alone = torch.cat([cnn_policy.net(batch[i : i + 1]) for i in range(6)])
        other = cnn_policy.net(torch.cat([batch[:1], torch.zeros_like(batch[1:])]))
    # Same batch shape, other rows changed: the same GEMM blocking, so bit-identical.
    np.testing.assert_array_equal(together[0].numpy(), other[0].numpy())
    # One row at a time takes another GEMM blocking over the fc's 3,872 inputs: float32
    # rounding alone, measured 1.4e-5 (1 torch thread) and 2.6e-5 (2) on outputs up to 1.24.
    # Batch statistics leaking into a row would move it by O(1).
    np.testing.assert_allclose(together.numpy(), alone.numpy(), rtol=1e-4, atol=1e-4)


def test_initial_theta_is_seeded_and_leaves_vbn_identity(cnn_policy: Policy) -> None:
    torch.manual_seed(123)
    expected_next = torch.rand(3)
    torch.manual_seed(123)
    a = cnn_policy.initial_theta(7)
    assert torch.equal(torch.rand(3), expected_next)  # the global torch RNG is untouched
    b = cnn_policy.initial_theta(7)
    c = cnn_policy.initial_theta(8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.dtype == np.float32 and a.shape == (CNN_PARAMS,)
    params = slice_theta(a)
    for i in (1, 2, 3):
        assert torch.all(params[f"vbn{i}.gamma"] == 1.0) and torch.all(params[f"vbn{i}.beta"] == 0)
    # zero biases, Glorot-uniform weights: U(±sqrt(6/(fan_in + fan_out))), as the published code
    for name in ("conv1", "conv2", "fc", "out"):
        assert torch.all(params[f"{name}.bias"] == 0.0)


GLOROT_FANS = {
    "conv1.weight": (4 * 64, 16 * 64),
    "conv2.weight": (16 * 16, 32 * 16),
    "fc.weight": (3872, 256),
    "out.weight": (256, FROSTBITE_ACTIONS),
}


@pytest.mark.parametrize("name", sorted(GLOROT_FANS))
def test_initial_weights_have_the_glorot_uniform_statistics(cnn_policy: Policy, name) -> None:
    fan_in, fan_out = GLOROT_FANS[name]
    limit = math.sqrt(6.0 / (fan_in + fan_out))
    w = slice_theta(cnn_policy.initial_theta(3))[name].numpy().ravel()
    assert np.abs(w).max() <= limit + 1e-7
    assert np.abs(w).max() > 0.95 * limit  # fills the range: not a narrower init
    std_error = limit / math.sqrt(3) / math.sqrt(2 * w.size)  # of a uniform sample's std
    assert w.std() == pytest.approx(limit / math.sqrt(3), abs=5 * std_error + 1e-4)
    assert abs(w.mean()) < 5 * limit / math.sqrt(3 * w.size)


def test_sigma_is_about_the_fc_weights_std_as_in_the_published_setup(cnn_policy) -> None:
    """σ = 0.02 against the fc std: 0.9× with the published init (1.8× with PyTorch's)."""
    fc = slice_theta(cnn_policy.initial_theta(0))["fc.weight"].numpy()
    assert 0.02 / fc.std() == pytest.approx(0.91, abs=0.01)


def test_vbn_module_normalises_like_batch_norm_on_its_reference() -> None:
    vbn = VirtualBatchNorm(3).requires_grad_(False)
    x = torch.randn(50, 3, 4, 4, generator=torch.Generator().manual_seed(0)) * 5 + 2
    vbn.calibrating = True
    out = vbn(x)
    vbn.calibrating = False
    assert vbn.eps == 1e-3  # tf.contrib.layers.batch_norm(..., epsilon=1e-3)
    bn = F.batch_norm(x, None, None, training=True, eps=1e-3)
    np.testing.assert_allclose(out.numpy(), bn.numpy(), rtol=1e-4, atol=1e-5)
    # afterwards the fixed statistics apply to any input, whatever else is in its batch
    y = torch.ones(1, 3, 4, 4)
    expected = (y - x.mean((0, 2, 3)).view(1, -1, 1, 1)) / torch.sqrt(
        x.var((0, 2, 3), unbiased=False).view(1, -1, 1, 1) + 1e-3
    )
    np.testing.assert_allclose(vbn(y).numpy(), expected.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(
        vbn(torch.cat([y, 9 * y]))[:1].numpy(), expected.numpy(), rtol=1e-4, atol=1e-5
    )


def test_mlp_policy() -> None:
    policy = Policy(MlpNet(4, 2, (16,)), discrete=True)
    assert policy.num_params == (4 * 16 + 16) + (16 * 2 + 2)
    assert policy.vbn == []
    theta = policy.initial_theta(0)
    policy.load(theta)
    action = policy.act(np.array([0.01, 0.0, -0.02, 0.03], np.float32))
    assert isinstance(action, int) and action in (0, 1)
    # Hand forward: argmax(W2 tanh(W1 x + b1) + b2) with θ sliced by hand.
    w1, b1 = theta[:64].reshape(16, 4), theta[64:80]
    w2, b2 = theta[80:112].reshape(2, 16), theta[112:114]
    rng = np.random.default_rng(1)
    for _ in range(20):
        x = rng.standard_normal(4).astype(np.float32)
        assert policy.act(x) == int(np.argmax(w2 @ np.tanh(w1 @ x + b1) + b2))


def test_box_policy_outputs_tanh_actions() -> None:
    policy = Policy(MlpNet(3, 2, (8, 8)), discrete=False)
    assert policy.num_params == (3 * 8 + 8) + (8 * 8 + 8) + (8 * 2 + 2)
    policy.load(policy.initial_theta(0) * 50)  # large weights saturate tanh
    action = policy.act(np.ones(3, np.float32))
    assert isinstance(action, np.ndarray) and action.shape == (2,)
    assert np.all(np.abs(action) <= 1.0)
