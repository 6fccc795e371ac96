"""The judging machinery on its own: the split gives both parts their share of the strong motion wherever it
is, and the noise floor is not fooled by a lightly damped high mode."""

from __future__ import annotations

import numpy as np
import pytest

from analysis.diagnose.compare import noise_sigma
from analysis.diagnose.noise import spectral_sigma
from analysis.diagnose.split import interleaved, leading


@pytest.mark.parametrize("where", ["early", "late", "middle"])
def test_interleaved_blocks_give_both_parts_their_share_of_the_strong_motion(where):
    dt_s, n = 0.002, 2500   # 5 s
    t = np.arange(n) * dt_s
    centre = {"early": 0.8, "late": 4.2, "middle": 2.5}[where]
    ground = np.exp(-((t - centre) / 0.6) ** 2) * np.sin(2 * np.pi * 1.7 * t)
    sp = interleaved(n, dt_s)
    share = sp.describe(dt_s, ground)["heldout_ground_energy_share"]
    assert 0.3 < share < 0.7, share
    assert not np.any(sp.fit & sp.held) and np.all(sp.fit | sp.held)
    if where == "early":  # what a fixed 60/40 split does to a record with a quiet coda
        assert leading(n, 0.6).describe(dt_s, ground)["heldout_ground_energy_share"] < 0.01


def test_noise_floor_ignores_a_lightly_damped_high_mode():
    fs, n, sigma = 500.0, 4000, 0.01
    rng = np.random.default_rng(4)
    t = np.arange(n) / fs
    mode = 0.2 * np.sin(2 * np.pi * 84.0 * t) * np.exp(-0.002 * 2 * np.pi * 84.0 * (t % 2.0))
    x = sigma * rng.standard_normal(n) + mode
    assert spectral_sigma(x, fs, f_lo=15.0) == pytest.approx(sigma, rel=0.15)
    assert noise_sigma(x) > 2 * sigma   # the second-difference estimate counts the mode as noise
