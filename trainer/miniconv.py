"""MiniConv in torch: encoders that train exactly as the device will run them.

Every layer stores its output the way an RGBA8 texture does (clamp to [0, 1], round to k/255),
with a straight-through gradient, so the trained encoder is bit-for-bit the deployed one up to
float summation order. The layer semantics are defined once in `shaders.spec`.

Training speed, with the same function: the zero alpha channel each RGB frame is padded with
on the device is never materialised (the first conv reads only the weight columns of the RGB
channels, which is all a zero channel contributes); the observation is padded, made
channels-last and (if uint8) converted in one copy; later layers pad inside the convolution;
the storage step is one autograd function.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from shaders.preprocess import CropWindow, source_indices
from shaders.spec import CHANNELS_PER_TEXTURE, ConvLayer, EncoderSpec, PoolLayer
from shaders.weights import check_weights, weight_names


def _affine(y: torch.Tensor, scale: float, offset: float) -> torch.Tensor:
    """``offset + scale * y`` in the order the spec writes it (a new tensor unless a no-op)."""
    z = y * scale if scale != 1.0 else y
    if offset:
        z = z.add_(offset) if z is not y else z + offset
    return z


def _round_stored_(zc: torch.Tensor) -> torch.Tensor:
    """In place: values already in [0, 1] -> floor(v * 255 + 0.5) / 255."""
    return zc.mul_(255.0).add_(0.5).floor_().div_(255.0)


class _StoreRGBA8(torch.autograd.Function):
    """Forward: store ``offset + scale * y`` as RGBA8. Backward: the gradient of the clamp
    (passed where ``0 <= z <= 1``, zero elsewhere and for NaN), times ``scale``."""

    @staticmethod
    def forward(ctx: Any, y: torch.Tensor, scale: float, offset: float) -> torch.Tensor:
        z = _affine(y, scale, offset)
        zc = torch.clamp(z, 0.0, 1.0)
        # 1.0 exactly where the clamp passes its gradient, else 0.0: a float mask makes the
        # backward one vectorised multiply (a boolean `where` costs several times more); for
        # finite incoming gradients the result equals the clamp's own.
        inside = torch.empty_like(z)
        torch.eq(zc, z, out=inside)
        ctx.save_for_backward(inside)
        ctx.scale = scale
        return _round_stored_(zc)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None, None]:
        (inside,) = ctx.saved_tensors
        grad = grad * inside
        return (grad * ctx.scale if ctx.scale != 1.0 else grad), None, None


def store_rgba8(y: torch.Tensor, scale: float = 1.0, offset: float = 0.0) -> torch.Tensor:
    """Store ``z = offset + scale * y`` as an RGBA8 texture would: clamp to [0, 1], round to
    k/255; straight-through gradient (that of the clamp) back to ``y``."""
    if torch.is_grad_enabled() and y.requires_grad:
        return _StoreRGBA8.apply(y, scale, offset)
    return _round_stored_(torch.clamp(_affine(y, scale, offset), 0.0, 1.0))


def padded_channels_last(x: torch.Tensor, padding: tuple[int, int, int, int],
                         dtype: torch.dtype | None = None) -> torch.Tensor:
    """(B, C, H, W) -> zero-padded by (left, right, top, bottom), channels-last, in one copy.

    With ``dtype`` the values are converted on the way (a uint8 input becomes byte / 255).
    """
    left, right, top, bottom = padding
    b, c, h, w = x.shape
    out_dtype = dtype or x.dtype
    nhwc = torch.empty((b, h + top + bottom, w + left + right, c), dtype=out_dtype,
                       device=x.device)
    # Only the border is zeroed (filling the whole buffer costs as much as the copy), and on
    # the (B, H, W, C) view, where each border row and column is contiguous in C.
    for region in (nhwc[:, :top], nhwc[:, top + h:], nhwc[:, :, :left], nhwc[:, :, left + w:]):
        if region.numel():
            region.zero_()
    buf = nhwc.permute(0, 3, 1, 2)
    inner = buf[:, :, top:top + h, left:left + w]
    inner.copy_(x)
    if x.dtype == torch.uint8 and out_dtype != torch.uint8:
        inner.div_(255.0)
    return buf


def preprocess_frames(frames: torch.Tensor, out_height: int, out_width: int,
                      crop: CropWindow | None = None) -> torch.Tensor:
    """The device's preprocess step in torch: (B, H, W, 3|4) uint8 -> (B, out_h, out_w, 3) uint8.

    It gathers exactly the source pixels `shaders.preprocess` defines (the GLSL pass and the
    numpy reference read the same ones).
    """
    _, h, w, _ = frames.shape
    crop = crop or CropWindow.full(h, w)
    crop.validate(h, w)
    rows = torch.from_numpy(source_indices(crop.height, crop.y, out_height))
    cols = torch.from_numpy(source_indices(crop.width, crop.x, out_width))
    return frames.index_select(1, rows).index_select(2, cols)[..., :3]


def rgb_channels(frame_stack: int) -> list[int]:
    """Indices of the RGB channels among the 4 * S RGBA input channels (alpha left out)."""
    return [CHANNELS_PER_TEXTURE * f + c for f in range(frame_stack) for c in range(3)]


class MiniConvConv(nn.Module):
    """One conv layer of a spec, with the device's padding, activation and RGBA8 storage.

    The weight keeps the device's shape (out, in, k, k). With ``input_channels`` the layer
    reads only those input channels (the others are the zero alpha channels of the frames,
    whose products are zero) and its input has just those channels.
    """

    def __init__(self, layer: ConvLayer, in_channels: int, in_height: int, in_width: int,
                 input_channels: list[int] | None = None) -> None:
        super().__init__()
        self.layer = layer
        self.conv = nn.Conv2d(in_channels, layer.out_channels, layer.kernel, layer.stride)
        # He init keeps activations spread over the 255 storage levels instead of the first few.
        nn.init.kaiming_normal_(self.conv.weight, nonlinearity="relu")
        nn.init.zeros_(self.conv.bias)
        k, s = layer.kernel, layer.stride
        oh, ow = layer.output_size(in_height), layer.output_size(in_width)
        top, left = layer.pad_before(in_height), layer.pad_before(in_width)
        bottom = max((oh - 1) * s + k - in_height - top, 0)
        right = max((ow - 1) * s + k - in_width - left, 0)
        self.padding = (left, right, top, bottom)
        self.offset = 0.5 if layer.activation == "clamp" else 0.0
        # The first conv reads the observation: one copy pads it and makes it channels-last
        # (and float). Later convs read channels-last activations and pad inside the
        # convolution, symmetrically by (bottom, right); where 'same' padding is one-sided
        # (right = left + 1) the kernel gets a leading zero column (row for bottom / top),
        # which moves its window back to where the spec has it.
        self.kernel_lead = (right - left, bottom - top)
        index = None if input_channels is None else torch.tensor(input_channels)
        self.register_buffer("input_channels", index, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        weight = self.conv.weight
        if self.input_channels is not None:
            weight = weight.index_select(1, self.input_channels)
            x = padded_channels_last(x, self.padding, weight.dtype)
            pad = (0, 0)
        else:
            if any(self.kernel_lead):
                weight = F.pad(weight, (self.kernel_lead[0], 0, self.kernel_lead[1], 0))
            pad = (self.padding[3], self.padding[1])
        y = F.conv2d(x, weight, self.conv.bias, self.layer.stride, pad)
        return store_rgba8(y, self.layer.scale, self.offset)


class MiniConvPool(nn.Module):
    """Max or integer-rounded average pooling on stored values."""

    def __init__(self, layer: PoolLayer) -> None:
        super().__init__()
        self.layer = layer

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not x.is_floating_point():  # a pool before any conv reads the input bytes
            x = padded_channels_last(x, (0, 0, 0, 0), torch.float32)
        k = self.layer.kernel
        if self.layer.mode == "max":
            return F.max_pool2d(x, k)
        n = k * k
        mean = F.avg_pool2d(x, k)
        total = F.avg_pool2d(torch.round(x * 255.0), k) * n  # exact integer byte sums
        q = torch.floor((total + n // 2) / n) / 255.0
        return mean + (q - mean).detach()


class MiniConvEncoder(nn.Module):
    """The device part of a split policy: (B, 3*S, H, W) in [0, 1] -> (B, K, H', W') stored values.

    Inputs are byte / 255, as SB3's image normalisation gives, or the uint8 bytes themselves
    (converted once, inside the first layer's padded copy). `encode_uint8` returns the map the
    device sends.
    """

    def __init__(self, spec: EncoderSpec) -> None:
        super().__init__()
        spec.validate()
        self.spec = spec
        blocks: list[nn.Module] = []
        rgb: list[int] | None = rgb_channels(spec.frame_stack)  # until the first conv
        for g in spec.geometry():
            if isinstance(g.layer, ConvLayer):
                blocks.append(MiniConvConv(g.layer, g.in_channels, g.in_height, g.in_width, rgb))
                rgb = None
            else:
                blocks.append(MiniConvPool(g.layer))
        self.layers = nn.ModuleList(blocks)

    @property
    def output_shape(self) -> tuple[int, int, int]:
        return self.spec.output_shape

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        want = (self.spec.observation_channels, self.spec.height, self.spec.width)
        if x.dim() != 4 or tuple(x.shape[1:]) != want:
            raise ValueError(f"observation: expected (batch, {want[0]}, {want[1]}, {want[2]}), "
                             f"got {tuple(x.shape)}")
        for layer in self.layers:
            x = layer(x)
        return x.contiguous()

    @torch.no_grad()
    def encode_uint8(self, x: torch.Tensor) -> torch.Tensor:
        """The uint8 (B, K, H', W') feature map, exactly as the device computes it."""
        return torch.round(self.forward(x) * 255.0).to(torch.uint8)

    # --- weights as plain tensors (safetensors-ready, shared with numpy and GLSL) ----------
    def export_weights(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        for i, block in enumerate(self.layers):
            if isinstance(block, MiniConvConv):
                w, b = weight_names(i)
                out[w] = block.conv.weight.detach().cpu().numpy().astype(np.float32)
                out[b] = block.conv.bias.detach().cpu().numpy().astype(np.float32)
        return out

    def load_weights(self, weights: dict[str, np.ndarray]) -> None:
        checked = check_weights(self.spec, weights)
        with torch.no_grad():
            for i, block in enumerate(self.layers):
                if isinstance(block, MiniConvConv):
                    w, b = weight_names(i)
                    block.conv.weight.copy_(torch.from_numpy(checked[w]))
                    block.conv.bias.copy_(torch.from_numpy(checked[b]))


class MiniConvHead(nn.Module):
    """The server part: dequantise the uint8 map, flatten, linear to `features_dim`, ReLU."""

    def __init__(self, feature_shape: tuple[int, int, int], features_dim: int) -> None:
        super().__init__()
        self.feature_shape = tuple(feature_shape)
        n = int(np.prod(feature_shape))
        self.linear = nn.Linear(n, features_dim)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """`features`: stored values in [0, 1] (float) or the uint8 map itself."""
        if features.dtype == torch.uint8:
            features = features.float() / 255.0
        return F.relu(self.linear(features.flatten(1)))
