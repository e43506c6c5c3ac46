"""The one continuous <-> discrete command mapping, and the simulated sensor faults."""

import numpy as np
import pytest

from armdata.actions import ActionConfig, CommandCodec
from armdata.config import SensorConfig
from armdata.sensors import SensorModel


@pytest.mark.parametrize("spacing", ["geometric", "linear"])
def test_bins_are_symmetric_with_an_exact_zero_in_the_middle(spacing):
    c = CommandCodec(ActionConfig(bins=9, spacing=spacing))
    assert len(c.deltas) == 9 and c.deltas[4] == 0.0
    np.testing.assert_allclose(c.deltas, -c.deltas[::-1])
    assert np.all(np.diff(c.deltas) > 0) and c.deltas[-1] == pytest.approx(0.06)


def test_encode_decode_round_trip_on_bin_values_and_nearest_bin_elsewhere():
    c = CommandCodec(ActionConfig())
    for k, v in enumerate(c.deltas):
        a = c.encode(np.full(6, v), gripper_closed=True)
        assert np.all(a[:6] == k) and a[6] == 1
        d, g = c.decode(a)
        np.testing.assert_array_equal(d, np.full(6, v)) and g
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.1, 0.1, (200, 6))
    for row in x:
        d, _ = c.decode(c.encode(row, False))
        best = c.deltas[np.abs(row[:, None] - c.deltas[None]).argmin(1)]
        np.testing.assert_array_equal(d, best)


def test_tracking_never_accumulates_quantisation_error():
    c = CommandCodec(ActionConfig())
    t = np.linspace(0, 1, 200)[:, None]
    desired = 0.3 * np.sin(2 * np.pi * t) * np.arange(1, 7)  # smooth, under the max bin per step
    cmd = np.zeros(6)
    errs = []
    for q in desired:
        cmd = cmd + c.decode(c.encode_tracking(q, cmd, False))[0]
        errs.append(np.abs(cmd - q).max())
    assert max(errs[20:]) < 0.06 and np.mean(errs) < 0.01


def test_decode_rejects_out_of_range_actions():
    c = CommandCodec(ActionConfig(bins=5))
    with pytest.raises(ValueError, match="out of range"):
        c.decode(np.array([5, 0, 0, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match="shape"):
        c.decode(np.zeros(6, int))


def test_codec_dict_round_trip():
    c = CommandCodec(ActionConfig(bins=7, max_delta=0.05, min_delta=0.004))
    c2 = CommandCodec.from_dict(c.to_dict())
    np.testing.assert_array_equal(c.deltas, c2.deltas)


def _model(cfg, n=6):
    return SensorModel(cfg, [f"c{i}" for i in range(n)], np.ones(n), np.array([True] * (n - 1) + [False]))


def test_clean_sensors_are_exact_and_dirty_ones_have_gaps_noise_and_spikes():
    x = np.linspace(0, 1, 6)
    clean = _model(SensorConfig())
    clean.reset(0)
    assert np.array_equal(clean(x), x.astype(np.float32))
    dirty = _model(SensorConfig(noise_std=0.01, dropout_prob=0.2, dropout_burst=3, spike_prob=0.02))
    dirty.reset(0)
    out = np.array([dirty(x) for _ in range(3000)])
    nan = np.isnan(out)
    assert 0.1 < nan[:, :5].mean() < 0.3  # the dropout rate asked for, roughly
    assert not nan[:, 5].any() and np.all(out[:, 5] == np.float32(x[5]))  # exact task channel
    edges = np.flatnonzero(np.diff(np.r_[0, nan[:, 0].astype(int), 0]))  # run starts and ends, alternating
    runs = edges[1::2] - edges[0::2]
    assert runs.mean() > 1.5  # bursts, not isolated gaps
    dev = np.abs(out[:, :5] - x[:5])
    assert np.nanmax(dev) > 5  # spikes
    assert 0.005 < np.nanmedian(dev) < 0.02  # noise


def test_dead_channel_reads_mostly_nan():
    m = SensorModel(SensorConfig(dead_channels=["c2"]), [f"c{i}" for i in range(4)], np.ones(4), np.ones(4, bool))
    m.reset(1)
    out = np.array([m(np.zeros(4)) for _ in range(500)])
    assert np.isnan(out[:, 2]).mean() > 0.8 and not np.isnan(out[:, 0]).any()
