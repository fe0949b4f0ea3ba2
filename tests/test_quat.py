"""Quaternion sign canonicalisation: same rotation, no sign jumps, zeros kept."""

import numpy as np

from ragdp.quat import QuaternionCanonicalizer


def test_flipped_quaternions_land_on_one_hemisphere():
    rng = np.random.default_rng(0)
    base = np.array([0.38, 0.92, 0.015, 0.04])
    q = base + 0.05 * rng.standard_normal((500, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    signs = rng.choice([-1.0, 1.0], size=(500, 1))
    obs = np.concatenate([rng.standard_normal((500, 3)), q * signs, np.zeros((500, 1))], axis=1)
    obs[7] = 0.0                                            # a zero pose (reset)
    c = QuaternionCanonicalizer.fit(obs, [3])
    out = c.apply(obs)
    canon = out[:, 3:7]
    keep = np.arange(500) != 7
    assert (canon[keep] @ c.refs[0] > 0).all()
    # the same rotation: equal up to sign, and the rest of the observation untouched
    np.testing.assert_allclose(np.abs(canon), np.abs(obs[:, 3:7]), rtol=1e-6)
    np.testing.assert_array_equal(out[:, :3], obs[:, :3].astype(np.float32))
    np.testing.assert_array_equal(out[7], 0)
    # consecutive samples no longer jump across the sphere
    assert (np.sum(canon[1:][keep[1:] & keep[:-1]] * canon[:-1][keep[1:] & keep[:-1]], 1) > 0).all()
    # windows (any leading shape) and the JSON form
    back = QuaternionCanonicalizer.from_dict(c.to_dict())
    np.testing.assert_array_equal(back.apply(obs.reshape(250, 2, 8)), out.reshape(250, 2, 8))
