"""The fast torch encoder computes what the plain formulation of the spec computes: the same
stored values and the same gradients (RGBA input with zero alpha channels, explicit padding,
clamp with a detached rounding step)."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from shaders.spec import PRESETS, ConvLayer, EncoderSpec, PoolLayer
from tests.strategies import random_spec
from trainer.miniconv import MiniConvEncoder, store_rgba8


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


def _compare_with_plain(spec: EncoderSpec, seed: int) -> None:
    torch.manual_seed(seed)
    enc = MiniConvEncoder(spec).double()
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


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_preset_gradients_equal_the_plain_formulation(preset):
    _compare_with_plain(PRESETS[preset].with_input(36, 36), seed=0)


def test_gradients_equal_the_plain_formulation_over_random_specs():
    rng = np.random.default_rng(3)
    for i in range(25):
        _compare_with_plain(random_spec(rng), seed=i)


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
