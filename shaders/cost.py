"""The cost model of a compiled bundle: what each pass writes, samples and computes, and what a
frame costs against the profile's limits and assumed rates.
"""

from __future__ import annotations

from dataclasses import dataclass

from shaders.bundle import Bundle
from shaders.glsl import SAMPLE_OPS
from shaders.profiles import DeviceProfile, get_profile

BYTES_PER_TEXEL = 4


@dataclass(frozen=True)
class PassCost:
    name: str
    texels: int
    samples: int
    textures: int
    macs: int

    @property
    def texel_samples(self) -> int:
        return self.texels * self.samples

    @property
    def bytes_read(self) -> int:
        return self.texel_samples * BYTES_PER_TEXEL

    @property
    def bytes_written(self) -> int:
        return self.texels * BYTES_PER_TEXEL


@dataclass(frozen=True)
class FrameCost:
    profile: DeviceProfile
    passes: list[PassCost]
    feature_bytes: int
    frame_height: int
    frame_width: int

    @property
    def macs(self) -> int:
        return sum(p.macs for p in self.passes)

    @property
    def texel_samples(self) -> int:
        return sum(p.texel_samples for p in self.passes)

    @property
    def bytes_read(self) -> int:
        return sum(p.bytes_read for p in self.passes)

    @property
    def bytes_written(self) -> int:
        return sum(p.bytes_written for p in self.passes)

    @property
    def raw_frame_bytes(self) -> int:
        return self.frame_height * self.frame_width * BYTES_PER_TEXEL

    @property
    def sample_seconds(self) -> float:
        """Assumed cost of one texel sample beyond its MACs: the shaders' byte recovery
        (`glsl.SAMPLE_OPS` scalar operations) at the profile's MAC rate."""
        return SAMPLE_OPS / self.profile.macs_per_second

    @property
    def predicted_seconds(self) -> float:
        """MACs and per-sample work at the assumed rate plus a fixed cost per pass; an
        estimate, not a measurement."""
        return self.macs / self.profile.macs_per_second \
            + self.texel_samples * self.sample_seconds \
            + len(self.passes) * self.profile.pass_overhead_s

    def report(self) -> str:
        p = self.profile
        lines = [f"cost model for profile {p.name} ({p.description})",
                 f"{'pass':<22}{'texels':>9}{'samples':>9}{'textures':>10}{'MACs':>12}"]
        for c in self.passes:
            lines.append(f"{c.name:<22}{c.texels:>9}{c.samples:>5}/{p.max_samples:<3}"
                         f"{c.textures:>6}/{p.max_textures:<3}{c.macs:>12,}")
        ratio = self.raw_frame_bytes / self.feature_bytes
        lines += [
            f"per frame: {self.macs:,} multiply-adds, {self.bytes_read:,} bytes read, "
            f"{self.bytes_written:,} bytes written in {len(self.passes)} passes",
            f"sent: {self.feature_bytes:,} feature-map bytes vs {self.raw_frame_bytes:,} for a raw "
            f"{self.frame_width}x{self.frame_height} RGBA frame ({ratio:.1f}x less)",
            f"predicted on {p.name}: {self.predicted_seconds * 1e3:.2f} ms/frame "
            f"(assuming {p.macs_per_second / 1e6:.0f} M MAC/s, "
            f"{self.sample_seconds * 1e9:.1f} ns per texel sample for "
            f"{self.texel_samples:,} samples and {p.pass_overhead_s * 1e3:.2f} ms per pass)",
        ]
        return "\n".join(lines)


def frame_cost(bundle: Bundle, profile: DeviceProfile | str | None = None,
               frame_size: tuple[int, int] | None = None) -> FrameCost:
    """Cost of one frame of `bundle` (on its own profile unless another is named).

    `frame_size` (height, width) is the captured frame; by default the encoder input size.
    """
    m = bundle.parsed_manifest()
    prof = get_profile(profile or m.profile) if not isinstance(profile, DeviceProfile) \
        else profile
    costs = [PassCost(p.name, p.viewport[2] * p.viewport[3], p.samples, p.textures, p.macs)
             for p in m.passes]
    h, w = frame_size or (m.input.height, m.input.width)
    return FrameCost(prof, costs, m.output.bytes, h, w)
