"""The joint optimisation's priors: values by hand."""

import numpy as np
import torch

from cari4d.joint.losses import rotation_prior, translation_prior


def _about(axis, deg):
    from cari4d.perception.object_pose import rotvec_to_matrix

    return torch.tensor(rotvec_to_matrix(np.radians(deg) * np.asarray(axis, float)))


def test_the_rotation_prior_is_two_minus_two_cosines_of_the_angle_averaged_over_frames():
    R0 = torch.stack([_about([0, 0, 1], 30.0), _about([1, 0, 0], -50.0)])
    R = torch.stack([_about([0, 0, 1], 40.0), R0[1] @ _about([0, 1, 0], 90.0)])  # 10 and 90 deg off
    want = (2 * (1 - np.cos(np.radians(10.0))) + 2 * (1 - np.cos(np.radians(90.0)))) / 2
    assert abs(float(rotation_prior(R, R0)) - want) < 1e-12
    small = rotation_prior(_about([0, 1, 0], 2.0)[None], torch.eye(3, dtype=torch.float64)[None])
    assert abs(float(small) / np.radians(2.0) ** 2 - 1) < 1e-3  # the squared angle for small turns
    assert float(rotation_prior(R0, R0)) == 0.0


def test_the_translation_prior_is_the_mean_squared_distance():
    t0 = torch.zeros(2, 3, dtype=torch.float64)
    t = torch.tensor([[0.03, 0.04, 0.0], [0.0, 0.0, 0.1]], dtype=torch.float64)
    assert abs(float(translation_prior(t, t0)) - (0.05 ** 2 + 0.1 ** 2) / 2) < 1e-15
