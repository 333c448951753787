"""MiniConv in torch: encoders that train exactly as the device will run them.

Every layer stores its output the way an RGBA8 texture does (clamp to [0, 1], round to k/255),
with a straight-through gradient, so the trained encoder is bit-for-bit the deployed one up to
float summation order. The layer semantics are defined once in `shaders.spec`.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from shaders.preprocess import CropWindow, source_indices
from shaders.spec import ConvLayer, EncoderSpec, PoolLayer
from shaders.weights import check_weights, weight_names


def store_rgba8(z: torch.Tensor) -> torch.Tensor:
    """Clamp to [0, 1] and round to k/255 as an RGBA8 texture would; straight-through gradient."""
    zc = torch.clamp(z, 0.0, 1.0)
    q = torch.floor(zc * 255.0 + 0.5) / 255.0
    return zc + (q - zc).detach()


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


def pad_rgb_to_rgba(x: torch.Tensor, frame_stack: int) -> torch.Tensor:
    """(B, 3*S, H, W) -> (B, 4*S, H, W) with a zero alpha channel after each RGB frame."""
    b, _, h, w = x.shape
    x = x.reshape(b, frame_stack, 3, h, w)
    x = F.pad(x, (0, 0, 0, 0, 0, 1))
    return x.reshape(b, frame_stack * 4, h, w)


class MiniConvConv(nn.Module):
    """One conv layer of a spec, with the device's padding, activation and RGBA8 storage."""

    def __init__(self, layer: ConvLayer, in_channels: int, in_height: int, in_width: int) -> None:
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

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = self.layer.scale * self.conv(F.pad(x, self.padding))
        if self.layer.activation == "clamp":
            z = 0.5 + z
        return store_rgba8(z)


class MiniConvPool(nn.Module):
    """Max or integer-rounded average pooling on stored values."""

    def __init__(self, layer: PoolLayer) -> None:
        super().__init__()
        self.layer = layer

    def forward(self, x: torch.Tensor) -> torch.Tensor:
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

    Inputs are byte / 255, as SB3's image normalisation gives. `encode_uint8` returns the map the
    device sends.
    """

    def __init__(self, spec: EncoderSpec) -> None:
        super().__init__()
        spec.validate()
        self.spec = spec
        blocks: list[nn.Module] = []
        for g in spec.geometry():
            if isinstance(g.layer, ConvLayer):
                blocks.append(MiniConvConv(g.layer, g.in_channels, g.in_height, g.in_width))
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
        x = pad_rgb_to_rgba(x, self.spec.frame_stack)
        for layer in self.layers:
            x = layer(x)
        return x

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
