import pytest
import torch

from facefind_common.rl import network
from facefind_common.rl.network import ConvReLU, QNetwork, _conv1_as_2x2, fingerprint, frames_nchw, space_to_depth


def conv_params(c_in, c_out, k):
    return c_out * c_in * k * k + c_out


def fc_params(n_in, n_out):
    return n_out * n_in + n_out


# Paper section 3: conv 32 8x8 s4 -> conv 64 4x4 s2 -> conv 64 3x3 s1 -> FC 256 -> FC 8.
# Spatial size: (84 - 8) / 4 + 1 = 20, (20 - 4) / 2 + 1 = 9, 9 - 3 + 1 = 7, so FC 256 sees 64 * 7 * 7.
CONVS = conv_params(1, 32, 8) + conv_params(32, 64, 4) + conv_params(64, 64, 3)  # 2080 + 32832 + 36928
FLAT = 64 * 7 * 7


def n_params(net):
    return sum(p.numel() for p in net.parameters())


def test_parameter_count_matches_the_paper_architecture():
    assert n_params(QNetwork()) == CONVS + fc_params(FLAT, 256) + fc_params(256, 8) == 876_968
    dueling = CONVS + fc_params(FLAT, 256) + fc_params(256, 1) + fc_params(FLAT, 256) + fc_params(256, 8)
    assert n_params(QNetwork(dueling=True)) == dueling == 1_680_297


@pytest.mark.parametrize("dueling", [False, True])
@pytest.mark.parametrize("shape", [(5, 1, 84, 84), (5, 84, 84), (5, 84, 84, 1)])
def test_output_shape_for_every_accepted_layout(shape, dueling):
    net = QNetwork(dueling=dueling)
    assert net(torch.zeros(shape, dtype=torch.uint8)).shape == (5, 8)


def test_layouts_give_the_same_q_values():
    net = QNetwork()
    x = torch.randint(0, 256, (3, 84, 84), dtype=torch.uint8)
    q = net(x)
    torch.testing.assert_close(net(x[:, None]), q, rtol=0, atol=0)
    torch.testing.assert_close(net(x[..., None].contiguous()), q, rtol=0, atol=0)


def test_uint8_is_scaled_to_unit_range_inside():
    net = QNetwork()
    full = torch.full((2, 84, 84), 255, dtype=torch.uint8)
    torch.testing.assert_close(net(full), net.q_from_scaled(torch.ones(2, 1, 84, 84)))


def test_rejects_float_input_and_wrong_shapes():
    net = QNetwork()
    with pytest.raises(TypeError, match="uint8"):
        net(torch.zeros(1, 84, 84))
    with pytest.raises(ValueError, match="expected frames"):
        net(torch.zeros(1, 3, 84, 84, dtype=torch.uint8))
    with pytest.raises(ValueError, match="expected frames"):
        net(torch.zeros(1, 64, 64, dtype=torch.uint8))


def test_no_rectifier_after_the_last_layer_but_after_the_others():
    net = QNetwork()
    relus = [m for m in net.modules() if isinstance(m, torch.nn.ReLU)]
    assert len(relus) == 4  # 3 conv + FC 256
    with torch.no_grad():  # a negative output must come through: no ReLU on the Q-values
        net.head[-1].weight.zero_()
        net.head[-1].bias.fill_(-3.0)
    assert torch.all(net(torch.zeros(1, 84, 84, dtype=torch.uint8)) == -3.0)


def test_fingerprint_depends_on_architecture_not_on_values():
    a, b = QNetwork(), QNetwork()
    assert not torch.equal(a.head[0].weight, b.head[0].weight)
    assert a.fingerprint() == b.fingerprint() == fingerprint(b)
    assert QNetwork(dueling=True).fingerprint() != a.fingerprint()
    assert QNetwork(n_actions=4).fingerprint() != a.fingerprint()
    assert a.to(memory_format=torch.channels_last).fingerprint() == b.fingerprint()


@pytest.mark.parametrize("shape", [(6, 1, 84, 84), (6, 84, 84), (6, 84, 84, 1)])
def test_space_to_depth_conv1_is_the_8x8_stride_4_convolution(shape):
    """Conv 1 as a 2x2 convolution over 4x4 blocks: the fp32 convolution's values and weight gradients, exactly
    up to summation order (a wrong block index or weight permutation would be off by the activations' scale)."""
    torch.manual_seed(0)
    conv = torch.nn.Conv2d(1, 32, kernel_size=8, stride=4)
    frames = torch.randint(0, 256, shape, dtype=torch.uint8)
    ref = torch.nn.functional.conv2d(frames.reshape(6, 1, 84, 84).float() / 255, conv.weight, conv.bias, stride=4)
    ref_grad = torch.autograd.grad(ref.square().sum(), conv.weight)[0]
    blocks = space_to_depth(frames_nchw(frames), torch.bfloat16)  # exact: pixels are integers 0..255
    assert blocks.shape == (6, 16, 21, 21) and blocks.is_contiguous(memory_format=torch.channels_last)
    got = torch.nn.functional.conv2d(blocks.float(), _conv1_as_2x2(conv), conv.bias)  # fp32, to compare tightly
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(torch.autograd.grad(got.square().sum(), conv.weight)[0], ref_grad, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="16-bit"):
        space_to_depth(frames_nchw(frames), torch.float32)


@pytest.mark.parametrize("fused", [True, False], ids=["oneDNN-fused", "plain"])
@pytest.mark.parametrize("stride, needs_x", [(1, False), (2, True)])
def test_conv_relu_matches_relu_of_conv2d_with_gradients(fused, stride, needs_x, monkeypatch):
    if not fused:
        monkeypatch.setattr(network, "_FUSED_CONV_RELU", None)
    elif network._FUSED_CONV_RELU is None:
        pytest.skip("this torch has no oneDNN fused convolution")
    torch.manual_seed(0)
    x = torch.randn(4, 32, 20, 20).contiguous(memory_format=torch.channels_last).requires_grad_(needs_x)
    w = torch.randn(64, 32, 4, 4, requires_grad=True)
    b = torch.randn(64, requires_grad=True)
    ref = torch.relu(torch.nn.functional.conv2d(x, w, b, stride))
    got = ConvReLU.apply(x, w, b, stride)
    torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-4)
    assert (got == 0).float().mean() > 0.3  # the ReLU did cut: the mask matters below
    upstream = torch.randn_like(ref)
    inputs = (x, w, b) if needs_x else (w, b)
    for g_got, g_ref in zip(torch.autograd.grad(got, inputs, upstream), torch.autograd.grad(ref, inputs, upstream),
                            strict=True):
        torch.testing.assert_close(g_got, g_ref, rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize("shape", [(6, 1, 84, 84), (6, 84, 84), (6, 84, 84, 1)])
def test_16bit_conv_stack_follows_the_fp32_one(shape):
    """QNetwork.features_16bit (what a bf16 forward runs): the fp32 stack's features and every conv weight's
    gradient to bfloat16's rounding, which the plain autocast convolutions share (~2-3 % of the norm)."""
    torch.manual_seed(0)
    net = QNetwork().to(memory_format=torch.channels_last)
    frames = torch.randint(0, 256, shape, dtype=torch.uint8)
    convs = [p for n, p in net.named_parameters() if n.startswith("features.")]
    ref = net.features(frames_nchw(frames).float() / 255)
    ref_grads = torch.autograd.grad(ref.square().sum(), convs)
    with torch.autocast("cpu", torch.bfloat16):
        got = net.features_16bit(frames_nchw(frames))
    assert got.dtype == torch.bfloat16 and got.shape == ref.shape == (6, 64 * 7 * 7)
    assert (got.float() - ref).abs().max() < 0.02 * ref.abs().max()
    for g, r in zip(torch.autograd.grad(got.float().square().sum(), convs), ref_grads, strict=True):
        assert (g - r).norm() < 0.06 * r.norm()


def test_bf16_q_values_follow_the_fp32_ones():
    net = QNetwork()
    x = torch.randint(0, 256, (8, 84, 84), dtype=torch.uint8)
    q32 = net(x)
    with torch.autocast("cpu", torch.bfloat16):
        q16 = net(x)
    assert q16.dtype == torch.float32  # the output layer stays fp32
    torch.testing.assert_close(q16, q32, rtol=0.02, atol=0.02 * q32.abs().max().item())
