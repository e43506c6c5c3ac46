"""The cleaning stage (paper 3.1, formulas 1-8) on hand-made arrays, one contract per test."""

import json

import numpy as np
import pytest

from armdata.cleaning import CleaningConfig, CleaningStats, OnlineCleaner, fit_cleaning
from armdata.errors import ConfigError

nan = np.nan


def fit(episodes, names=None, **cfg):
    names = names or [f"c{i}" for i in range(episodes[0].shape[1])]
    return fit_cleaning(CleaningConfig(**{"sigma_k": 0.0, **cfg}), [np.asarray(e, float) for e in episodes], names)


def raw_of(stats: CleaningStats, cleaned: np.ndarray) -> np.ndarray:
    """Undo formula 5, to check the values before normalisation."""
    return cleaned * (stats.max - stats.min) + stats.min


def test_formula1_single_gap_is_the_mean_of_both_neighbours():
    ep = np.array([[1.0], [nan], [3.0], [10.0]])
    stats, _ = fit([ep], outliers="keep")
    assert raw_of(stats, stats.transform(ep))[1, 0] == pytest.approx(2.0)


def test_formula1_generalised_to_runs_of_gaps_and_edge_gaps():
    ep = np.array([[nan], [nan], [0.0], [nan], [nan], [nan], [4.0], [nan]])
    stats, _ = fit([ep], outliers="keep", max_missing_ratio=1.0)
    out = raw_of(stats, stats.transform(ep))[:, 0]
    np.testing.assert_allclose(out, [0, 0, 0, 1, 2, 3, 4, 4], atol=1e-6)


def test_a_channel_missing_in_a_whole_episode_takes_the_dataset_median():
    a = np.array([[0.0, 1.0], [1.0, 2.0], [2.0, 9.0]])
    b = np.array([[0.0, nan], [1.0, nan], [2.0, nan]])
    stats, _ = fit([a, b], max_missing_ratio=0.6, outliers="keep")
    assert stats.median[1] == 2.0
    np.testing.assert_allclose(raw_of(stats, stats.transform(b))[:, 1], 2.0, atol=1e-6)


def test_formula2_drops_channels_whose_missing_ratio_exceeds_the_threshold():
    ep = np.array([[1.0, nan, 1.0], [2.0, nan, nan], [3.0, 5.0, 3.0], [4.0, nan, 4.0]])  # ratios 0, .75, .25
    stats, report = fit([ep], names=["a", "b", "c"], max_missing_ratio=0.3)
    assert stats.names_out == ["a", "c"]
    assert report.dropped == ["b"]
    assert [c.missing_ratio for c in report.channels] == [0.0, 0.75, 0.25]
    assert stats.transform(ep).shape == (4, 2)


def test_drop_leaves_channels_out_of_the_state_by_prefix():
    ep = np.array([[1.0, 2.0, 3.0], [2.0, 3.0, 4.0], [3.0, 5.0, 3.0]])
    stats, report = fit([ep], names=["joint_pos.j1", "joint_vel.j1", "goal_pos.x"], drop=["joint_vel"])
    assert stats.names_out == ["joint_pos.j1", "goal_pos.x"] and report.dropped == ["joint_vel.j1"]
    assert np.array_equal(stats.transform(ep), fit([ep[:, [0, 2]]])[0].transform(ep[:, [0, 2]]))


def test_formula2_threshold_is_inclusive_and_dropping_everything_is_an_error():
    ep = np.array([[1.0, nan], [2.0, 1.0]])  # channel 1: ratio 0.5
    assert fit([ep], max_missing_ratio=0.5)[0].names_out == ["c0", "c1"]
    with pytest.raises(ConfigError, match="max_missing_ratio"):
        fit([np.array([[nan], [1.0]])], max_missing_ratio=0.2)


def test_formulas3_4_iqr_bounds_and_the_three_outlier_modes():
    x = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 100.0])[:, None]
    q1, q3 = np.percentile(x, [25, 75])
    lo, hi = q1 - 1.5 * (q3 - q1), q3 + 1.5 * (q3 - q1)
    for mode in ("keep", "clip", "drop"):
        stats, report = fit([x], outliers=mode)
        assert stats.iqr_low[0] == pytest.approx(lo) and stats.iqr_high[0] == pytest.approx(hi)
        assert report.channels[0].iqr_outliers == 1
        out = raw_of(stats, stats.transform(x))[:, 0]
        expected = {"keep": 100.0, "clip": hi, "drop": 5.0}[mode]  # drop = missing, then filled from neighbours
        assert out[-1] == pytest.approx(expected)
        np.testing.assert_allclose(out[:5], [1, 2, 3, 4, 5], atol=1e-5)


def test_iqr_k_widens_the_bounds():
    x = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 12.0])[:, None]
    assert fit([x], iqr_k=1.5)[1].channels[0].iqr_outliers == 1
    assert fit([x], iqr_k=3.0)[1].channels[0].iqr_outliers == 0


def test_an_indicator_channel_with_zero_iqr_is_not_erased_by_the_outlier_rule():
    cue = np.zeros((40, 1))
    cue[3:6] = 1.0  # on 7.5 % of the time: Q1 = Q3 = 0
    stats, report = fit([cue], outliers="clip")
    assert report.channels[0].iqr_outliers == 0
    np.testing.assert_array_equal(stats.transform(cue)[:, 0], cue[:, 0])


def test_formulas6_8_clip_to_mu_plus_minus_k_sigma_before_min_max():
    x = np.array([0.0] * 9 + [10.0])[:, None]
    mu, sigma = x.mean(), x.std()
    stats, report = fit([x], outliers="keep", sigma_k=2.0)
    assert stats.clip_high[0] == pytest.approx(mu + 2 * sigma)
    assert stats.clip_low[0] == pytest.approx(mu - 2 * sigma)
    assert report.channels[0].sigma_clipped == 1
    # formula 5 uses the min and max recomputed after clipping, so the clipped spike maps to exactly 1
    assert stats.max[0] == pytest.approx(mu + 2 * sigma)
    np.testing.assert_allclose(stats.transform(x)[:, 0], [0.0] * 9 + [1.0], atol=1e-6)


def test_formula5_min_max_to_unit_interval_and_constant_channels_map_to_zero():
    ep = np.array([[2.0, 7.0], [4.0, 7.0], [6.0, 7.0]])
    stats, _ = fit([ep], outliers="keep")
    out = stats.transform(ep)
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, [[0.0, 0.0], [0.5, 0.0], [1.0, 0.0]])
    # live values beyond the fitted range stay in [0, 1]
    assert stats.transform(np.array([[100.0, 8.0], [-100.0, 6.0]])).tolist() == [[1.0, 0.0], [0.0, 0.0]]


def test_statistics_are_fitted_over_all_episodes_together():
    a, b = np.array([[0.0], [1.0]]), np.array([[3.0], [4.0]])
    stats, _ = fit([a, b], outliers="keep")
    assert (stats.min[0], stats.max[0]) == (0.0, 4.0)
    np.testing.assert_allclose(stats.transform(b)[:, 0], [0.75, 1.0])


def test_stats_round_trip_through_json():
    rng = np.random.default_rng(0)
    eps = [rng.normal(size=(50, 4)) for _ in range(3)]
    eps[0][5:9, 1] = nan
    eps[1][:, 3] = nan
    for sigma_k in (0.0, 3.0):
        stats, report = fit(eps, sigma_k=sigma_k, max_missing_ratio=0.5)
        again = CleaningStats.from_dict(json.loads(json.dumps(stats.to_dict(), allow_nan=False)))
        for ep in eps:
            np.testing.assert_array_equal(again.transform(ep), stats.transform(ep))
        assert again.names_out == stats.names_out


def test_online_cleaner_matches_offline_transform_with_causal_fill():
    rng = np.random.default_rng(1)
    eps = [rng.normal(size=(60, 3)) for _ in range(2)]
    eps[0][0:3, 0] = nan  # edge gap: median until the first reading
    eps[0][20:25, 1] = nan
    eps[1][10, 2] = 50.0  # an outlier
    stats, _ = fit(eps, interpolate=False, outliers="drop", sigma_k=3.0)
    online = OnlineCleaner(stats)
    for ep in eps:
        online.reset()
        live = np.stack([online(frame) for frame in ep])
        np.testing.assert_array_equal(live, stats.transform(ep))


def test_online_cleaner_holds_the_last_valid_value_and_resets_to_the_median():
    ep = np.array([[0.0], [4.0], [2.0], [nan]])
    stats, _ = fit([ep], outliers="keep")
    online = OnlineCleaner(stats)
    assert online(np.array([nan]))[0] == pytest.approx((2.0 - 0.0) / 4.0)  # median 2
    assert online(np.array([4.0]))[0] == 1.0
    assert online(np.array([nan]))[0] == 1.0
    online.reset()
    assert online(np.array([nan]))[0] == pytest.approx(0.5)


def test_wrong_widths_are_rejected_with_the_expected_channels():
    stats, _ = fit([np.ones((3, 2))], names=["a", "b"])
    with pytest.raises(ValueError, match="a, b"):
        stats.transform(np.ones((3, 3)))
    with pytest.raises(ValueError, match="expected"):
        fit_cleaning(CleaningConfig(), [np.ones((3, 3))], ["a", "b"])


@pytest.mark.parametrize("field,value", [("max_missing_ratio", 1.5), ("outliers", "remove"), ("iqr_k", 0),
                                         ("sigma_k", -1.0), ("interpolate", "yes"), ("drop", "joint_vel")])
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ConfigError, match=f"cleaning.{field}"):
        CleaningConfig(**{field: value})


def test_exempt_channels_skip_the_outlier_rules_but_are_still_filled_and_normalised():
    x = np.array([[1.0, 1.0], [2.0, 2.0], [3.0, nan], [4.0, 4.0], [5.0, 5.0], [100.0, 100.0]])
    stats, report = fit([x], names=["joint_pos.j1", "object_pos.z"], exempt=["object_pos"], sigma_k=1.0,
                        max_missing_ratio=0.5)
    assert [c.exempt for c in report.channels] == [False, True]
    assert report.channels[1].iqr_outliers == 0 and report.channels[1].sigma_clipped == 0
    out = raw_of(stats, stats.transform(x))
    assert out[5, 0] < 100.0  # clipped
    np.testing.assert_allclose(out[:, 1], [1, 2, 3, 4, 5, 100], atol=1e-4)  # filled (formula 1), not clipped
