"""What the joint optimisation takes from the object track (`cari4d.run.stages`)."""

import numpy as np

from cari4d.joint.optimization import JointOptConfig
from cari4d.run.stages import textured_rotation_prior


def test_the_rotation_prior_weighs_by_the_share_of_frames_the_texture_tracked():
    cfg = JointOptConfig(w_rot_prior=100.0)
    # 3 of the 4 tracked frames followed the texture; registrations, rests and flips do not count
    src = np.array(["register", "flow", "flow", "rest", "rest", "track", "flow", "flip"], dtype=object)
    assert textured_rotation_prior(cfg, src).w_rot_prior == 75.0
    # a plain object: tracked by silhouette and depth alone, no prior on its rotation
    assert textured_rotation_prior(cfg, np.array(["register", "track", "hand", "rest"], dtype=object)).w_rot_prior == 0.0
    # nothing tracked, or no record: the setting as it is
    assert textured_rotation_prior(cfg, np.array(["register", "rest"], dtype=object)).w_rot_prior == 100.0
    assert textured_rotation_prior(cfg, None) is cfg
    assert cfg.w_rot_prior == 100.0  # not changed in place
