"""Simulated sensor imperfections (paper 3.1.1): Gaussian noise, dropped readings (NaN) and spikes.

The env builds a clean reading vector from the simulation (position sensor, accelerometer and gyroscope at the
TCP, joint encoders); `SensorModel` corrupts the physical channels per `SensorConfig`, with its own generator
seeded from the episode seed so that a dirty dataset is as reproducible as a clean one. Task channels that are not
physical sensors (goal and target coordinates, the cue, the go signal) stay exact: the cleaning stage must not be
able to erase the memory task's cue.
"""

from __future__ import annotations

import numpy as np

from armdata.config import SensorConfig


class SensorModel:
    def __init__(self, cfg: SensorConfig, names: list[str], scales: np.ndarray, noisy: np.ndarray):
        self.cfg = cfg
        self.names = names
        self.scales = np.asarray(scales, dtype=np.float64)  # (D,) typical magnitude per channel
        self.noisy = np.asarray(noisy, dtype=bool)  # (D,) which channels are physical sensors
        self.dead = np.array([any(n.startswith(p) for p in cfg.dead_channels) for n in names], dtype=bool)
        self._rng = np.random.default_rng(0)
        self._burst_left = np.zeros(len(names), dtype=np.int64)

    def reset(self, seed: int) -> None:
        # SeedSequence spawn keeps the sensor stream independent of the env's own randomness
        self._rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(7,)))
        self._burst_left[:] = 0

    def __call__(self, clean: np.ndarray) -> np.ndarray:
        out = np.array(clean, dtype=np.float64, copy=True)
        if self.cfg.clean:
            return out.astype(np.float32)
        c, rng, mask = self.cfg, self._rng, self.noisy
        if c.noise_std > 0:
            out[mask] += rng.normal(0.0, c.noise_std, mask.sum()) * self.scales[mask]
        if c.spike_prob > 0:
            spikes = mask & (rng.random(len(out)) < c.spike_prob)
            out[spikes] += rng.choice([-1.0, 1.0], spikes.sum()) * c.spike_scale * self.scales[spikes]
        if c.dropout_prob > 0:
            start = mask & (self._burst_left == 0) & (rng.random(len(out)) < c.dropout_prob / c.dropout_burst)
            self._burst_left[start] = rng.geometric(1.0 / c.dropout_burst, start.sum())
        dropped = self._burst_left > 0
        self._burst_left[dropped] -= 1
        dead = self.dead & (rng.random(len(out)) < 0.9)
        out[dropped | dead] = np.nan
        return out.astype(np.float32)
