import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shaders.profiles import PROFILES, get_profile
from shaders.spec import PRESETS, ConvLayer, EncoderSpec, PoolLayer, get_preset
from shaders.weights import check_weights, random_weights

PI = get_profile("pi-zero-2w")


def spec_with(*layers, frame_stack=3, size=84):
    return EncoderSpec("t", size, size, frame_stack, tuple(layers))


def test_presets_fit_the_pi_and_give_the_documented_maps():
    assert get_preset("miniconv-4").output_shape == (4, 11, 11)
    assert get_preset("miniconv-16").output_shape == (16, 11, 11)
    for spec in PRESETS.values():
        spec.check_budget(PI)
        assert [g.out_height for g in spec.geometry()] == [42, 21, 11]


def test_budget_figures_follow_the_formula():
    g = spec_with(ConvLayer(8, kernel=4, stride=2), ConvLayer(4, kernel=3)).geometry()
    assert (g[0].textures_per_pass, g[0].samples_per_pass, g[0].passes) == (3, 48, 2)
    assert (g[1].textures_per_pass, g[1].samples_per_pass) == (2, 18)


def test_over_budget_names_layer_figure_and_limit():
    spec = spec_with(ConvLayer(8, kernel=5, stride=2))  # 3 textures * 25 = 75 > 64
    with pytest.raises(ValueError, match=r"layers\[0\].*75 texture samples.*limit of 64"):
        spec.check_budget(PI)
    wide = spec_with(ConvLayer(36, kernel=1), ConvLayer(4, kernel=1))  # 9 textures > 8
    with pytest.raises(ValueError, match=r"layers\[1\].*9 textures per pass.*limit of 8"):
        wide.check_budget(PI)


@settings(max_examples=200, deadline=None)
@given(frame_stack=st.integers(1, 8), hidden=st.sampled_from([4, 8, 16, 32, 64]),
       k=st.integers(1, 5))
def test_budget_check_refuses_exactly_the_specs_over_the_pi_budget(frame_stack, hidden, k):
    spec = spec_with(ConvLayer(hidden, kernel=k, stride=2), ConvLayer(4, kernel=k),
                     frame_stack=frame_stack)
    over = any(math.ceil(c / 4) > 8 or math.ceil(c / 4) * k * k > 64
               for c in (4 * frame_stack, hidden))
    assert spec.fits(PI) is (not over)


@pytest.mark.parametrize("layer, message", [
    (ConvLayer(6, kernel=3), r"out_channels = 6: must be a positive multiple of 4"),
    (ConvLayer(4, kernel=7), r"kernel = 7: must be an integer in 1..5"),
    (ConvLayer(4, kernel=3, stride=3), r"stride = 3: must be 1 or 2"),
    (ConvLayer(4, kernel=3, padding="full"), r"padding = 'full'"),
    (ConvLayer(4, kernel=3, activation="tanh"), r"activation = 'tanh'"),
    (ConvLayer(4, kernel=3, scale=-1.0), r"scale = -1.0"),
])
def test_bad_layers_are_refused_with_field_value_and_range(layer, message):
    with pytest.raises(ValueError, match=message):
        spec_with(layer).validate()


def test_pool_cannot_be_last_and_unknown_names_are_listed():
    with pytest.raises(ValueError, match="last layer must be a conv"):
        spec_with(ConvLayer(4, kernel=3), PoolLayer()).validate()
    with pytest.raises(ValueError, match="known presets: miniconv-16, miniconv-4"):
        get_preset("miniconv-99")
    with pytest.raises(ValueError, match="known profiles"):
        get_profile("pi-5")
    assert set(PROFILES) == {"pi-zero-2w", "jetson-nano", "llvmpipe"}


def test_json_round_trip_and_unknown_fields():
    spec = get_preset("miniconv-16")
    assert EncoderSpec.from_json(spec.to_json()) == spec
    data = spec.to_dict()
    data["colour"] = "blue"
    with pytest.raises(ValueError, match="unknown fields"):
        EncoderSpec.from_dict(data)


def test_weights_with_wrong_shapes_are_refused():
    spec = get_preset("miniconv-4")
    weights = random_weights(spec, np.random.default_rng(0))
    check_weights(spec, weights)
    weights["layers.1.weight"] = weights["layers.1.weight"][:, :4]
    with pytest.raises(ValueError, match=r"layers.1.weight.*shape \(8, 4, 3, 3\).*needs"):
        check_weights(spec, weights)
    del weights["layers.0.bias"]
    with pytest.raises(ValueError, match="missing"):
        check_weights(spec, weights)
