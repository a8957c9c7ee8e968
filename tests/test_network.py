import pytest
import torch

from facefind_common.network import QNetwork, conv1_by_patches, fingerprint, frames_nchw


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
def test_bf16_conv1_by_patches_is_the_convolution(shape):
    """Under bf16 conv 1 runs as a matmul over gathered 8x8 patches: the same values and weight gradients as
    the convolution, to bfloat16's rounding (a wrong patch index would be off by the activations' scale)."""
    torch.manual_seed(0)
    conv = torch.nn.Conv2d(1, 32, kernel_size=8, stride=4)
    frames = torch.randint(0, 256, shape, dtype=torch.uint8)
    ref = torch.nn.functional.conv2d(frames.reshape(6, 1, 84, 84).float() / 255, conv.weight, conv.bias, stride=4)
    ref.square().sum().backward()
    ref_grad, conv.weight.grad = conv.weight.grad.clone(), None
    with torch.autocast("cpu", torch.bfloat16):
        got = conv1_by_patches(conv, frames_nchw(frames))
    assert got.shape == (6, 32, 20, 20) and got.dtype == torch.bfloat16
    assert got.is_contiguous(memory_format=torch.channels_last)
    scale = ref.abs().max()
    assert (got.float() - ref.detach()).abs().max() < 0.01 * scale
    got.float().square().sum().backward()
    assert (conv.weight.grad - ref_grad).abs().max() < 0.02 * ref_grad.abs().max()


def test_bf16_q_values_follow_the_fp32_ones():
    net = QNetwork()
    x = torch.randint(0, 256, (8, 84, 84), dtype=torch.uint8)
    q32 = net(x)
    with torch.autocast("cpu", torch.bfloat16):
        q16 = net(x)
    assert q16.dtype == torch.float32  # the output layer stays fp32
    torch.testing.assert_close(q16, q32, rtol=0.02, atol=0.02 * q32.abs().max().item())
