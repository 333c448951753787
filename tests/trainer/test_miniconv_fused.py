"""The fast torch encoder computes what the plain formulation of the spec computes: the same
stored values and the same gradients (RGBA input with zero alpha channels, explicit padding,
clamp with a detached rounding step)."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from shaders.spec import PRESETS, ConvLayer, EncoderSpec, PoolLayer
from tests.strategies import random_spec
from trainer.library import miniconv
from trainer.library.miniconv import MiniConvEncoder, padded_channels_last, store_rgba8, wide_conv2d


def plain_store(z: torch.Tensor) -> torch.Tensor:
    zc = torch.clamp(z, 0.0, 1.0)
    q = torch.floor(zc * 255.0 + 0.5) / 255.0
    return zc + (q - zc).detach()


def plain_forward(spec: EncoderSpec, params: list[torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """The spec written out directly, on (B, 3S, H, W) values in [0, 1]."""
    b, _, h, w = x.shape
    x = F.pad(x.reshape(b, spec.frame_stack, 3, h, w), (0, 0, 0, 0, 0, 1))
    x = x.reshape(b, 4 * spec.frame_stack, h, w)
    it = iter(params)
    for g in spec.geometry():
        layer = g.layer
        if isinstance(layer, ConvLayer):
            weight, bias = next(it), next(it)
            k, s = layer.kernel, layer.stride
            top, left = layer.pad_before(g.in_height), layer.pad_before(g.in_width)
            bottom = max((g.out_height - 1) * s + k - g.in_height - top, 0)
            right = max((g.out_width - 1) * s + k - g.in_width - left, 0)
            z = layer.scale * F.conv2d(F.pad(x, (left, right, top, bottom)), weight, bias, s)
            x = plain_store(0.5 + z if layer.activation == "clamp" else z)
        else:
            k, n = layer.kernel, layer.kernel ** 2
            if layer.mode == "max":
                x = F.max_pool2d(x, k)
            else:
                mean = F.avg_pool2d(x, k)
                total = F.avg_pool2d(torch.round(x * 255.0), k) * n
                x = mean + (torch.floor((total + n // 2) / n) / 255.0 - mean).detach()
    return x


@pytest.mark.parametrize(("scale", "offset"), [(1.0, 0.0), (2.0, 0.0), (0.5, 0.5), (1.0, 0.5)])
def test_fused_storage_gives_the_plain_values_and_gradient(scale, offset):
    edges = [-0.3, -0.0, 0.0, 0.5 / 255, 1.5 / 255, 0.3, 127.5 / 255, 1.0, 1.0 + 1e-7, 1.7,
             float("nan"), float("inf"), -float("inf")]
    raw = torch.tensor(edges + torch.randn(500, generator=torch.Generator().manual_seed(1))
                       .tolist())
    y1, y2 = raw.clone().requires_grad_(), raw.clone().requires_grad_()
    z = y2 * scale
    ours, plain = store_rgba8(y1, scale, offset), plain_store(offset + z if offset else z)
    assert torch.equal(ours.isnan(), plain.isnan())
    assert torch.equal(torch.nan_to_num(ours), torch.nan_to_num(plain))
    upstream = torch.randn(raw.shape, generator=torch.Generator().manual_seed(2))
    ours.backward(upstream)
    plain.backward(upstream)
    assert torch.equal(y1.grad, y2.grad)
    # without a graph the same values come out
    with torch.no_grad():
        assert torch.equal(torch.nan_to_num(store_rgba8(raw, scale, offset)),
                           torch.nan_to_num(ours))


def _compare_with_plain(spec: EncoderSpec, seed: int, first_conv: str = "one") -> None:
    torch.manual_seed(seed)
    enc = MiniConvEncoder(spec, first_conv).double()
    for p in enc.parameters():  # biases away from zero, so every branch of the clamp is used
        if p.dim() == 1:
            torch.nn.init.uniform_(p, -0.3, 0.6)
    params = [p.detach().clone().requires_grad_() for p in enc.parameters()]
    x = torch.rand(3, spec.observation_channels, spec.height, spec.width, dtype=torch.float64)
    ours, plain = enc(x), plain_forward(spec, params, x)
    assert torch.equal(ours, plain)
    upstream = torch.randn(ours.shape, dtype=torch.float64)
    ours.backward(upstream)
    plain.backward(upstream)
    for (name, p), q in zip(enc.named_parameters(), params, strict=True):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-9, atol=1e-12, msg=name)
        assert p.grad.abs().sum() > 0, name


@pytest.mark.parametrize(("first_conv", "phases"), [("one", 1), ("two", 2)])
@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_preset_gradients_equal_the_plain_formulation(preset, first_conv, phases):
    # the first conv's one- and two-column forms (chosen by measurement) on every machine
    spec = PRESETS[preset].with_input(36, 36)
    assert MiniConvEncoder(spec, first_conv).layers[0].phases == phases
    _compare_with_plain(spec, seed=0, first_conv=first_conv)


def test_a_forced_two_column_first_conv_needs_an_even_output_width():
    assert miniconv.first_conv_phases("two", 42) == 2
    assert miniconv.first_conv_phases("two", 41) == 1  # odd width: one column
    assert miniconv.first_conv_phases("one", 42) == 1


def test_gradients_equal_the_plain_formulation_over_random_specs():
    rng = np.random.default_rng(3)
    for i in range(25):
        _compare_with_plain(random_spec(rng), seed=i, first_conv=("one", "two")[i % 2])


def test_one_sided_same_padding_pool_first_and_stride_one_layers():
    spec = EncoderSpec("mixed", 17, 20, 2, (
        PoolLayer("avg", 2),
        ConvLayer(8, kernel=4, stride=1, activation="clamp", scale=0.5),
        ConvLayer(4, kernel=2, stride=2),
        ConvLayer(4, kernel=3, stride=1, padding="valid", scale=2.0),
    ))
    _compare_with_plain(spec, seed=5)


def test_uint8_input_is_byte_over_255_and_output_is_contiguous():
    spec = PRESETS["miniconv-4"]
    enc = MiniConvEncoder(spec).eval()
    obs = torch.randint(0, 256, (4, 9, 84, 84), dtype=torch.uint8)
    with torch.no_grad():
        from_bytes, from_float = enc(obs), enc(obs.float() / 255.0)
    assert torch.equal(from_bytes, from_float)
    assert from_bytes.is_contiguous() and from_bytes.dtype == torch.float32


def test_alpha_weight_columns_get_zero_gradient_and_keep_their_values():
    enc = MiniConvEncoder(PRESETS["miniconv-4"])
    enc(torch.rand(2, 9, 84, 84)).sum().backward()
    grad = enc.layers[0].conv.weight.grad
    assert torch.all(grad[:, 3::4] == 0) and grad[:, [0, 1, 2, 4, 5, 6, 8, 9, 10]].abs().sum() > 0


@pytest.mark.parametrize(("stride", "phases", "width"), [(2, 2, 17), (1, 2, 12), (2, 4, 25)])
def test_wide_conv_is_the_plain_conv_in_values_and_gradients(stride, phases, width):
    gen = torch.Generator().manual_seed(stride * 10 + phases)
    x = torch.rand(3, 5, 9, width, dtype=torch.float64, generator=gen)
    x = x.contiguous(memory_format=torch.channels_last)
    weight = torch.randn(8, 5, 3, 3, dtype=torch.float64, generator=gen)
    bias = torch.randn(8, dtype=torch.float64, generator=gen)
    ours_in = [t.clone().requires_grad_() for t in (x, weight, bias)]
    plain_in = [t.clone().requires_grad_() for t in (x, weight, bias)]
    plain = F.conv2d(*plain_in, stride)
    assert plain.shape[-1] % phases == 0  # the sizes above give whole groups of columns
    ours = wide_conv2d(*ours_in, stride, phases)
    torch.testing.assert_close(ours, plain, rtol=1e-12, atol=1e-12)
    upstream = torch.randn(plain.shape, dtype=torch.float64, generator=gen)
    ours.backward(upstream)
    plain.backward(upstream)
    for a, b in zip(ours_in, plain_in, strict=True):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-10, atol=1e-10)


def test_stored_border_is_zero_and_passes_no_gradient():
    y = torch.randn(2, 4, 5, 6, generator=torch.Generator().manual_seed(4)).requires_grad_()
    out = store_rgba8(y, 1.0, 0.5, border=(1, 2))
    assert out.shape == (2, 4, 7, 7)
    assert torch.equal(out[:, :, :5, :6], store_rgba8(y.detach(), 1.0, 0.5))
    assert not out[:, :, 5:].any() and not out[:, :, :, 6:].any()
    with torch.no_grad():
        assert torch.equal(store_rgba8(y, 1.0, 0.5, border=(1, 2)), out)
    out.sum().backward()
    inside = ((0.5 + y.detach()) >= 0) & ((0.5 + y.detach()) <= 1)
    assert torch.equal(y.grad, inside.float())


@pytest.mark.parametrize("dtype", [torch.uint8, torch.float32, torch.float64])
def test_observation_copy_is_the_same_with_and_without_autograd(dtype):
    x = torch.randint(0, 256, (3, 6, 7, 9), dtype=torch.uint8)
    x = x if dtype == torch.uint8 else x.to(dtype) / 255
    out_dtype = torch.float64 if dtype == torch.float64 else torch.float32
    fast = padded_channels_last(x[:, :, :, 1:], (1, 2, 0, 1), out_dtype)  # a strided input
    assert fast.shape == (3, 6, 8, 11) and fast.is_contiguous(memory_format=torch.channels_last)
    expected = F.pad(x[:, :, :, 1:].to(out_dtype), (1, 2, 0, 1))
    assert torch.equal(fast, expected / 255 if dtype == torch.uint8 else expected)
    if dtype != torch.uint8:  # an input that needs its gradient (saliency) takes torch's copy
        leaf = x[:, :, :, 1:].clone().requires_grad_()
        through = padded_channels_last(leaf, (1, 2, 0, 1), out_dtype)
        assert torch.equal(through, fast)
        through.sum().backward()
        assert torch.equal(leaf.grad, torch.ones_like(leaf))


def test_input_gradient_equals_the_plain_formulation():
    spec = PRESETS["miniconv-4"].with_input(20, 24)
    torch.manual_seed(2)
    enc = MiniConvEncoder(spec).double()
    for p in enc.parameters():
        if p.dim() == 1:
            torch.nn.init.uniform_(p, -0.3, 0.6)
    params = [p.detach().clone() for p in enc.parameters()]
    x = torch.rand(2, 9, 20, 24, dtype=torch.float64)
    x1, x2 = x.clone().requires_grad_(), x.clone().requires_grad_()
    ours, plain = enc(x1), plain_forward(spec, params, x2)
    assert torch.equal(ours, plain)
    upstream = torch.randn(ours.shape, dtype=torch.float64)
    ours.backward(upstream)
    plain.backward(upstream)
    torch.testing.assert_close(x1.grad, x2.grad, rtol=1e-9, atol=1e-12)
    assert x1.grad.abs().sum() > 0


def test_wide_conv_refuses_a_width_it_cannot_split():
    with pytest.raises(ValueError, match=r"phases = 2: must divide the output width 7"):
        wide_conv2d(torch.zeros(1, 3, 5, 15), torch.zeros(8, 3, 3, 3), torch.zeros(8), 2, 2)
