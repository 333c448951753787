"""Hypothesis strategies shared by the shader and executor tests: random valid encoder specs."""

from __future__ import annotations

from hypothesis import assume
from hypothesis import strategies as st

from shaders.profiles import get_profile
from shaders.spec import ConvLayer, EncoderSpec, PoolLayer

conv_layers = st.builds(
    ConvLayer,
    out_channels=st.sampled_from([4, 8, 12]),
    kernel=st.integers(1, 5),
    stride=st.sampled_from([1, 2]),
    padding=st.sampled_from(["valid", "same"]),
    activation=st.sampled_from(["relu", "clamp"]),
    scale=st.sampled_from([0.5, 1.0, 2.0]),
)
pool_layers = st.builds(PoolLayer, mode=st.sampled_from(["max", "avg"]), kernel=st.integers(2, 3))


@st.composite
def encoder_specs(draw, profile: str = "llvmpipe") -> EncoderSpec:
    """A random spec that passes validation and fits `profile`."""
    body = draw(st.lists(st.one_of(conv_layers, pool_layers), min_size=0, max_size=2))
    last = draw(conv_layers)
    spec = EncoderSpec(
        name="random",
        height=draw(st.integers(6, 40)),
        width=draw(st.integers(6, 40)),
        frame_stack=draw(st.integers(1, 3)),
        layers=(*body, last),
    )
    try:
        spec.validate()
    except ValueError:
        assume(False)
    assume(spec.fits(get_profile(profile)))
    return spec


def random_spec(rng, profile: str = "llvmpipe", max_tries: int = 1000) -> EncoderSpec:
    """A seeded random spec (valid and within `profile`), for deterministic aggregate checks."""
    for _ in range(max_tries):
        def conv() -> ConvLayer:
            return ConvLayer(int(rng.choice([4, 8, 12])), int(rng.integers(1, 6)),
                             int(rng.choice([1, 2])), str(rng.choice(["valid", "same"])),
                             str(rng.choice(["relu", "clamp"])), float(rng.choice([0.5, 1, 2])))

        body = [conv() if rng.random() < 0.5 else
                PoolLayer(str(rng.choice(["max", "avg"])), int(rng.integers(2, 4)))
                for _ in range(int(rng.integers(0, 3)))]
        spec = EncoderSpec("random", int(rng.integers(6, 41)), int(rng.integers(6, 41)),
                           int(rng.integers(1, 4)), (*body, conv()))
        try:
            spec.validate()
        except ValueError:
            continue
        if spec.fits(get_profile(profile)):
            return spec
    raise RuntimeError("no valid random spec found")


def tolerated_mismatches(elements: int) -> int:
    """Bytes that may differ by one in a single small map while the aggregate stays >= 99.9%
    exact: float summation order can flip a value lying exactly on a rounding boundary."""
    return max(1, elements // 1000)
