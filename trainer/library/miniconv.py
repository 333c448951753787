"""MiniConv in torch: encoders that train exactly as the device will run them.

Every layer stores its output the way an RGBA8 texture does (clamp to [0, 1], round to k/255),
with a straight-through gradient, so the trained encoder is bit-for-bit the deployed one up to
float summation order. The layer semantics are defined once in `shaders.spec`.

Training speed, with the same function: the zero alpha channel each RGB frame is padded with
on the device is never materialised (the first conv reads only the weight columns of the RGB
channels, which is all a zero channel contributes); the observation is padded, made
channels-last and (if uint8) converted in one copy (numpy's, where no gradient flows to it);
that conv computes one or two output columns per pass (`wide_conv2d`), whichever measured
faster on this machine for the shapes in use (`trainer.library.encoder_tuning`; `first_conv` forces
one); the storage step is one autograd function, which also
writes the zero border the next conv's one-sided 'same' padding needs (the rest of that
padding is symmetric and done inside the convolution), so no conv pads by a copy or by a
widened kernel.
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
from trainer.library import encoder_tuning
from trainer.library.encoder_tuning import FIRST_CONV_FORMS, Choice, check_first_conv


def _affine(y: torch.Tensor, scale: float, offset: float) -> torch.Tensor:
    """``offset + scale * y`` in the order the spec writes it (a new tensor unless a no-op)."""
    z = y * scale if scale != 1.0 else y
    if offset:
        z = z.add_(offset) if z is not y else z + offset
    return z


def _round_stored_(zc: torch.Tensor) -> torch.Tensor:
    """In place: values already in [0, 1] -> floor(v * 255 + 0.5) / 255."""
    return zc.mul_(255.0).add_(0.5).floor_().div_(255.0)


def _bordered(z: torch.Tensor, border: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """A new (B, C, H + bottom, W + right) tensor in `z`'s memory format whose extra rows and
    columns are zero, and the (B, C, H, W) view of it the values go to."""
    right, bottom = border
    b, c, h, w = z.shape
    fmt = (torch.channels_last if not z.is_contiguous()
           and z.is_contiguous(memory_format=torch.channels_last) else torch.contiguous_format)
    out = torch.empty((b, c, h + bottom, w + right), dtype=z.dtype, device=z.device,
                      memory_format=fmt)
    if bottom:
        out[:, :, h:].zero_()
    if right:
        out[:, :, :h, w:].zero_()
    return out, out[:, :, :h, :w]


def _clamped(z: torch.Tensor, border: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """clamp(z, 0, 1) into a new tensor with `border` (see `_bordered`): (whole, values)."""
    if not any(border):
        zc = torch.clamp(z, 0.0, 1.0)
        return zc, zc
    out, inner = _bordered(z, border)
    torch.clamp(z, 0.0, 1.0, out=inner)
    return out, inner


class _StoreRGBA8(torch.autograd.Function):
    """Forward: store ``offset + scale * y`` as RGBA8 (with a zero `border`). Backward: the
    gradient of the clamp (passed where ``0 <= z <= 1``, zero elsewhere and for NaN), times
    ``scale``; the border's gradient is dropped."""

    @staticmethod
    def forward(ctx: Any, y: torch.Tensor, scale: float, offset: float,
                border: tuple[int, int]) -> torch.Tensor:
        z = _affine(y, scale, offset)
        out, zc = _clamped(z, border)
        # 1.0 exactly where the clamp passes its gradient, else 0.0: a float mask makes the
        # backward one vectorised multiply (a boolean `where` costs several times more); for
        # finite incoming gradients the result equals the clamp's own.
        inside = torch.empty_like(z)
        torch.eq(zc, z, out=inside)
        ctx.save_for_backward(inside)
        ctx.scale = scale
        _round_stored_(zc)
        return out

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None, None, None]:
        (inside,) = ctx.saved_tensors
        if grad.shape != inside.shape:  # drop the border
            grad = grad[:, :, :inside.shape[2], :inside.shape[3]]
        grad = grad * inside
        return (grad * ctx.scale if ctx.scale != 1.0 else grad), None, None, None


def store_rgba8(y: torch.Tensor, scale: float = 1.0, offset: float = 0.0,
                border: tuple[int, int] = (0, 0)) -> torch.Tensor:
    """Store ``z = offset + scale * y`` as an RGBA8 texture would: clamp to [0, 1], round to
    k/255; straight-through gradient (that of the clamp) back to ``y``.

    ``border = (right, bottom)`` appends that many zero columns and rows to the (B, C, H, W)
    result (the one-sided part of the next conv's 'same' padding).
    """
    if y.dim() != 4 and any(border):
        raise ValueError(f"border = {border}: needs a (B, C, H, W) input, got {tuple(y.shape)}")
    if torch.is_grad_enabled() and y.requires_grad:
        return _StoreRGBA8.apply(y, scale, offset, border)
    # Without a graph the border is a padded copy: rounding in place inside the bordered
    # tensor, as the autograd function does, makes torch.compile fail on the no-grad graph.
    stored = _round_stored_(torch.clamp(_affine(y, scale, offset), 0.0, 1.0))
    return F.pad(stored, (0, border[0], 0, border[1])) if any(border) else stored


def wide_conv2d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, stride: int,
                phases: int) -> torch.Tensor:
    """``conv2d(x, weight, bias, stride)`` (no padding) computed as one conv with `phases` times
    the output channels: channel group ``p`` of its column ``j`` is output column
    ``phases * j + p``, whose kernel is the weight shifted right by ``p * stride`` columns
    (zeros elsewhere). Few output channels fill part of a vector register; the wider conv
    fills it. On a channels-last input the result is a free view of the wider conv's output,
    and autograd folds the gradient back onto `weight` and `bias`."""
    s = stride
    out_width = (x.shape[3] - weight.shape[3]) // s + 1
    if out_width % phases:
        raise ValueError(f"phases = {phases}: must divide the output width {out_width}")
    wide_w = torch.cat([F.pad(weight, (p * s, (phases - 1 - p) * s)) for p in range(phases)])
    y = F.conv2d(x, wide_w, bias.repeat(phases), (s, phases * s))
    b, _, oh, ow = y.shape
    return y.permute(0, 2, 3, 1).reshape(b, oh, ow * phases, weight.shape[0]).permute(0, 3, 1, 2)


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
    if _numpy_copyable(x, out_dtype):
        # numpy's strided copy does this transpose in under half the time of torch's copy_
        # (same values: an exact copy, or the same C conversion to float).
        np.copyto(nhwc.numpy()[:, top:top + h, left:left + w], x.numpy().transpose(0, 2, 3, 1),
                  casting="same_kind")
    else:
        inner.copy_(x)
    if x.dtype == torch.uint8 and out_dtype != torch.uint8:
        inner.div_(255.0)
    return buf


_NUMPY_COPY_DTYPES = (torch.uint8, torch.float32, torch.float64)


def _numpy_copyable(x: torch.Tensor, out_dtype: torch.dtype) -> bool:
    """Whether `padded_channels_last` may copy through numpy: CPU, no autograd, plain dtypes,
    not while `torch.compile` traces (it gets torch's copy to compile)."""
    return (x.device.type == "cpu" and not x.requires_grad and x.dtype in _NUMPY_COPY_DTYPES
            and out_dtype in _NUMPY_COPY_DTYPES[1:] and not torch.compiler.is_compiling())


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


def same_padding(layer: ConvLayer, in_height: int, in_width: int) -> tuple[int, int, int, int]:
    """The zero padding (left, right, top, bottom) the spec gives a conv on an H x W input;
    'same' puts any odd pixel after (right >= left, bottom >= top)."""
    k, s = layer.kernel, layer.stride
    oh, ow = layer.output_size(in_height), layer.output_size(in_width)
    top, left = layer.pad_before(in_height), layer.pad_before(in_width)
    bottom = max((oh - 1) * s + k - in_height - top, 0)
    right = max((ow - 1) * s + k - in_width - left, 0)
    return left, right, top, bottom


def one_sided_border(layer: ConvLayer, in_height: int, in_width: int) -> tuple[int, int]:
    """(right - left, bottom - top) of `same_padding`: the zero columns and rows the layer
    before a conv appends to its output, so the conv itself pads symmetrically."""
    left, right, top, bottom = same_padding(layer, in_height, in_width)
    return right - left, bottom - top


def first_conv_phases(form: str, out_width: int) -> int:
    """Output columns per pass of the first conv's `form` ("one" or "two", see `wide_conv2d`)
    on an output `out_width` wide: two needs an even width (else one)."""
    phases = FIRST_CONV_FORMS[form]
    return phases if out_width % phases == 0 else 1


# The largest first-conv output (batch x height x width x channels) a measurement times: a
# larger batch is timed at the largest power of two under it (per-sample cost is what differs).
MAX_TIMED_OUTPUTS = 128 * 42 * 42 * 8  # miniconv-4 on 84 x 84 at batch 128


def timed_batch(batch: int, out_values: int) -> int:
    """The batch a measurement for `batch` times, given the first conv's output values per
    sample: `batch` rounded up to a power of two, capped by `MAX_TIMED_OUTPUTS`."""
    bucket = 1 << max(batch - 1, 0).bit_length()
    cap = 1 << max(MAX_TIMED_OUTPUTS // max(out_values, 1), 1).bit_length() - 1
    return min(bucket, cap)


class MiniConvConv(nn.Module):
    """One conv layer of a spec, with the device's padding, activation and RGBA8 storage.

    The weight keeps the device's shape (out, in, k, k). With ``input_channels`` the layer
    reads the observation and only those of its channels (the others are the zero alpha
    channels of the frames, whose products are zero). Otherwise its input already carries
    the one-sided part of its padding (`one_sided_border`). ``border`` is the zero border its
    own output gets for the conv after it. ``first_conv`` is the form of a layer that reads the
    observation (see `MiniConvEncoder`); `phases` is the one in use (None before an "auto"
    layer's first call).
    """

    def __init__(self, layer: ConvLayer, in_channels: int, in_height: int, in_width: int,
                 input_channels: list[int] | None = None,
                 border: tuple[int, int] = (0, 0), first_conv: str = "auto") -> None:
        super().__init__()
        self.layer = layer
        self.conv = nn.Conv2d(in_channels, layer.out_channels, layer.kernel, layer.stride)
        # He init keeps activations spread over the 255 storage levels instead of the first few.
        nn.init.kaiming_normal_(self.conv.weight, nonlinearity="relu")
        nn.init.zeros_(self.conv.bias)
        self.padding = same_padding(layer, in_height, in_width)
        self.border = border
        self.out_width = layer.output_size(in_width)
        self.out_values = layer.output_size(in_height) * self.out_width * layer.out_channels
        # The first conv's form: "auto" picks one per batch size by measurement at first use.
        self.first_conv = check_first_conv(first_conv) if input_channels else "one"
        forms = [f for f in FIRST_CONV_FORMS
                 if first_conv_phases(f, self.out_width) == FIRST_CONV_FORMS[f]]
        self._forms = forms if self.first_conv == "auto" and len(forms) > 1 else None
        fixed = "one" if self.first_conv == "auto" else self.first_conv
        self.phases: int | None = None if self._forms else first_conv_phases(fixed,
                                                                             self.out_width)
        self.choice: Choice | None = None  # the last auto choice (with its measured times)
        self._auto: dict[tuple[int, torch.dtype, torch.dtype], Choice] = {}
        self.offset = 0.5 if layer.activation == "clamp" else 0.0
        index = None if input_channels is None else torch.tensor(input_channels)
        self.register_buffer("input_channels", index, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.input_channels is not None:
            phases = self._auto_phases(x) if self._forms else self.phases
            return self._first(x, self.conv.weight, self.conv.bias, phases)
        pad = (self.padding[2], self.padding[0])  # (top, left); the rest is in x
        y = F.conv2d(x, self.conv.weight, self.conv.bias, self.layer.stride, pad)
        return store_rgba8(y, self.layer.scale, self.offset, self.border)

    def _first(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
               phases: int) -> torch.Tensor:
        """The first conv on the observation: one copy pads it and makes it channels-last
        (and float); the conv computes `phases` output columns per pass."""
        weight = weight.index_select(1, self.input_channels)
        x = padded_channels_last(x, self.padding, weight.dtype)
        if phases > 1:
            y = wide_conv2d(x, weight, bias, self.layer.stride, phases)
        else:
            y = F.conv2d(x, weight, bias, self.layer.stride)
        return store_rgba8(y, self.layer.scale, self.offset, self.border)

    def _auto_phases(self, x: torch.Tensor) -> int:
        """The measured form for `x`'s batch size (see `trainer.library.encoder_tuning`), decided
        once per process and batch bucket; one column off the CPU and while torch.compile traces."""
        if x.device.type != "cpu" or torch.compiler.is_compiling():
            return 1
        batch = timed_batch(x.shape[0], self.out_values)
        memo = (batch, x.dtype, self.conv.weight.dtype)
        if memo not in self._auto:
            self._auto[memo] = self.measure(x, batch, self._forms)
        self.choice = self._auto[memo]
        self.phases = FIRST_CONV_FORMS[self.choice.name]
        return self.phases

    def tuning_shape(self, x: torch.Tensor, batch: int) -> dict[str, Any]:
        """The shape part of the tuning key for `x` timed at `batch`."""
        left, right, top, bottom = self.padding
        return {"layer": "first_conv", "batch": batch,
                "input": [len(self.input_channels), x.shape[2] + top + bottom,
                          x.shape[3] + left + right],
                "out_channels": self.layer.out_channels, "kernel": self.layer.kernel,
                "stride": self.layer.stride, "dtype": str(x.dtype).removeprefix("torch."),
                "weight_dtype": str(self.conv.weight.dtype).removeprefix("torch.")}

    def measure(self, x: torch.Tensor, batch: int, forms: list[str],
                cache: encoder_tuning.TuningCache | None = None) -> Choice:
        """Choose among `forms` for `x`'s shape at `batch` (cached per machine): each timed
        forward+backward on copies of the weights and a fixed input (no global RNG is
        drawn, no gradient reaches the module; also inside no_grad or inference_mode)."""
        with torch.inference_mode(False), torch.enable_grad():
            weight = self.conv.weight.detach().clone().requires_grad_()
            bias = self.conv.bias.detach().clone().requires_grad_()
            gen = torch.Generator().manual_seed(0)
            size = (batch, *x.shape[1:])
            sample = (torch.randint(0, 256, size, generator=gen, dtype=torch.uint8)
                      if x.dtype == torch.uint8
                      else torch.rand(size, generator=gen, dtype=x.dtype))

            def step(phases: int) -> None:
                y = self._first(sample, weight, bias, phases)
                torch.autograd.grad(y.sum(), (weight, bias))

            variants = {f: (lambda p=FIRST_CONV_FORMS[f]: step(p)) for f in forms}
            return encoder_tuning.choose(self.tuning_shape(x, batch), variants, cache=cache)


class MiniConvPool(nn.Module):
    """Max or integer-rounded average pooling on stored values (with a zero ``border`` for
    the conv after it, as `MiniConvConv`)."""

    def __init__(self, layer: PoolLayer, border: tuple[int, int] = (0, 0)) -> None:
        super().__init__()
        self.layer = layer
        self.border = border

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not x.is_floating_point():  # a pool before any conv reads the input bytes
            x = padded_channels_last(x, (0, 0, 0, 0), torch.float32)
        k = self.layer.kernel
        if self.layer.mode == "max":
            out = F.max_pool2d(x, k)
        else:
            n = k * k
            mean = F.avg_pool2d(x, k)
            total = F.avg_pool2d(torch.round(x * 255.0), k) * n  # exact integer byte sums
            q = torch.floor((total + n // 2) / n) / 255.0
            out = mean + (q - mean).detach()
        return F.pad(out, (0, self.border[0], 0, self.border[1])) if any(self.border) else out


class MiniConvEncoder(nn.Module):
    """The device part of a split policy: (B, 3*S, H, W) in [0, 1] -> (B, K, H', W') stored values.

    Inputs are byte / 255, as SB3's image normalisation gives, or the uint8 bytes themselves
    (converted once, inside the first layer's padded copy). `encode_uint8` returns the map the
    device sends. `first_conv` is the first conv's form: "one" or "two" output columns per
    pass, or "auto", measured (`trainer.library.encoder_tuning`); the stored values are the same.
    """

    def __init__(self, spec: EncoderSpec, first_conv: str = "auto") -> None:
        super().__init__()
        spec.validate()
        self.spec = spec
        self.first_conv = check_first_conv(first_conv)
        blocks: list[nn.Module] = []
        rgb: list[int] | None = rgb_channels(spec.frame_stack)  # until the first conv
        geometry = spec.geometry()
        for g, after in zip(geometry, [*geometry[1:], None], strict=True):
            border = (0, 0)
            # The first conv pads the observation itself (in its channels-last copy).
            first_conv_after = rgb is not None and not isinstance(g.layer, ConvLayer)
            if isinstance(after.layer if after else None, ConvLayer) and not first_conv_after:
                border = one_sided_border(after.layer, after.in_height, after.in_width)
            if isinstance(g.layer, ConvLayer):
                blocks.append(MiniConvConv(g.layer, g.in_channels, g.in_height, g.in_width, rgb,
                                           border, first_conv))
                rgb = None
            else:
                blocks.append(MiniConvPool(g.layer, border))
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
