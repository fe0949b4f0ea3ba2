"""Window cutting against a hand-built episode, and the normalisers."""

import numpy as np
import pytest
import torch

from ragdp.normalize import Normalizer
from ragdp.windows import WindowSpec, cut_all, cut_windows


def test_windows_of_a_hand_built_episode():
    # obs value = 10 * step, action value = step, so every entry names its source step
    n = 12
    obs = (10 * np.arange(n, dtype=np.float32))[:, None]
    act = np.arange(n, dtype=np.float32)[:, None]
    spec = WindowSpec(n_obs_steps=2, horizon=6, n_action_steps=3)
    w = cut_windows(obs, act, spec, demo=4)
    # starts -1 .. n - 6 + 2 = 8: ten windows
    assert len(w) == 10
    np.testing.assert_array_equal(w.step, np.arange(0, 10))
    np.testing.assert_array_equal(w.demo, 4)
    # first window: observation [o0, o0] (edge padded), actions a0 a0 a1 a2 a3 a4
    np.testing.assert_array_equal(w.obs[0, :, 0], [0, 0])
    np.testing.assert_array_equal(w.actions[0, :, 0], [0, 0, 1, 2, 3, 4])
    # a middle window
    np.testing.assert_array_equal(w.obs[5, :, 0], [40, 50])
    np.testing.assert_array_equal(w.actions[5, :, 0], [4, 5, 6, 7, 8, 9])
    # last window: observation [o8, o9], actions run past the end and repeat a11
    np.testing.assert_array_equal(w.obs[-1, :, 0], [80, 90])
    np.testing.assert_array_equal(w.actions[-1, :, 0], [8, 9, 10, 11, 11, 11])
    # the executed actions of a window start at its last observed step
    np.testing.assert_array_equal(w.actions[5, spec.action_slice, 0], [5, 6, 7])


def test_cut_all_concatenates_and_skips_too_short_demos():
    spec = WindowSpec(2, 16, 8)
    demos = [(np.zeros((30, 3)), np.zeros((30, 2))), (np.zeros((5, 3)), np.zeros((5, 2))),
             (np.ones((20, 3)), np.ones((20, 2)))]
    w = cut_all(demos, spec)
    assert len(w) == (30 - 7) + (20 - 7)
    assert set(w.demo.tolist()) == {0, 2}


def test_window_spec_is_validated():
    with pytest.raises(ValueError):
        WindowSpec(n_obs_steps=2, horizon=8, n_action_steps=8)


def test_minmax_maps_the_data_range_to_unit_interval_and_back():
    x = np.random.default_rng(0).uniform([-5, 0, 3], [5, 1, 3], size=(500, 3))
    n = Normalizer.fit(x, "minmax")
    y = n.normalize(x)
    np.testing.assert_allclose(y[:, :2].min(0), -1, atol=1e-6)
    np.testing.assert_allclose(y[:, :2].max(0), 1, atol=1e-6)
    np.testing.assert_allclose(y[:, 2], 0)   # a constant dimension is centred, not blown up
    np.testing.assert_allclose(n.unnormalize(y), x, rtol=1e-5, atol=1e-5)
    t = n.normalize(torch.as_tensor(x, dtype=torch.float32))
    np.testing.assert_allclose(t.numpy(), y, atol=1e-5)


def test_zscore_and_json_round_trip():
    x = np.random.default_rng(1).normal([1, -2], [3, 0.5], size=(1000, 2))
    n = Normalizer.fit(x, "zscore")
    y = n.normalize(x)
    np.testing.assert_allclose(y.mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(y.std(0), 1, atol=1e-4)
    back = Normalizer.from_dict(n.to_dict())
    np.testing.assert_array_equal(back.offset, n.offset)
    np.testing.assert_array_equal(back.scale, n.scale)
    with pytest.raises(ValueError, match="malformed normaliser"):
        Normalizer.from_dict({**n.to_dict(), "scale": [0.0, 1.0]})
    with pytest.raises(ValueError, match="NaN or infinity"):
        Normalizer.fit(np.array([[np.nan, 1.0]]), "zscore")
