"""Paired statistics across seeds: the t-test and the sim-to-real gap."""

from __future__ import annotations

import pytest
from scipy.stats import ttest_rel

from trainer.lab.calf.evaluate import compare_regimes, gap_stats


def test_paired_t_matches_scipy() -> None:
    a, b = [0.84, 0.78, 0.70], [0.24, 0.16, 0.20]
    t = compare_regimes(a, b)
    want = ttest_rel(a, b)
    assert t["t"] == pytest.approx(want.statistic)
    assert t["p"] == pytest.approx(want.pvalue)


def test_no_t_when_every_seed_differs_alike_up_to_rounding() -> None:
    # 0.84 - 0.24, 0.76 - 0.16 and 0.68 - 0.08 are 0.6 only up to the last bit
    assert compare_regimes([0.84, 0.76, 0.68], [0.24, 0.16, 0.08]) == {}
    assert compare_regimes([500.0, 480.0], [20.0, 0.0]) == {}


def test_no_t_with_one_seed() -> None:
    assert compare_regimes([0.9], [0.1]) == {}


def test_gap_per_seed_and_its_test() -> None:
    stats = gap_stats([1.0, 0.5, 0.8], [0.5, 0.5, 0.2])
    assert stats["gap_mean"] == pytest.approx((0.5 + 0.0 + 0.75) / 3)
    assert stats["t"] == pytest.approx(ttest_rel([1.0, 0.5, 0.8], [0.5, 0.5, 0.2]).statistic)
    assert gap_stats([0.0, 1.0], [0.0, 1.0]) == {"gap_mean": 0.0, "gap_std": 0.0}
