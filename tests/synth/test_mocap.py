"""Recorded motion: the retargeting reproduces the clip's bone directions, the gait cycle is
seamless, and a generated interaction moves like the recording (acceleration statistics)."""

import numpy as np
import pytest

from cari4d.synth import mocap


@pytest.fixture(scope="module")
def body():
    from cari4d.body import load_body_model

    return load_body_model("anny")


@pytest.fixture(scope="module")
def rig(body):
    from cari4d.synth.motion import _Rig

    return _Rig(body, np.array([[0.5, 0.6, 0.5, 0.5, 0.5, 0.5]]))


def test_retargeted_bones_point_where_the_clip_bones_point(body, rig):
    from cari4d.synth.motion import _mat_to_rotvec

    rt = mocap.Retarget(body.joint_names, body.pose_joint_names, rig.rest_joints(), abduction=0.0)
    clip = mocap.load_clip("walk")
    go, pose, pos = mocap.play(clip, rt)
    J = rig.joints(_mat_to_rotvec(go), pose, pos)
    R = clip.rot
    for s in "LR":
        arm = R["root"] @ R["chest"] @ R[f"shoulder.{s}"]
        leg = R["root"] @ R[f"hip.{s}"]
        for G, a, b in ((arm, "upperarm01", "lowerarm01"), (arm @ R[f"elbow.{s}"], "lowerarm01", "wrist"),
                        (leg, "upperleg01", "lowerleg01"), (leg @ R[f"knee.{s}"], "lowerleg01", "foot")):
            want = (G @ np.array([0.0, -1.0, 0.0])) @ mocap.W.T  # the clip's bone, in the world
            got = J[:, rig.j[f"{b}.{s}"]] - J[:, rig.j[f"{a}.{s}"]]
            got /= np.linalg.norm(got, axis=-1, keepdims=True)
            assert np.degrees(np.arccos(np.clip((got * want).sum(-1), -1, 1))).max() < 0.5, (s, a)
    # The root follows the recording, scaled by the ratio of leg lengths.
    np.testing.assert_allclose(J[:, rig.j["root"]], clip.root_pos @ mocap.W.T * rt.leg_scale, atol=1e-6)


def test_gait_cycle_is_seamless_and_amplitude_zero_is_the_rest_pose():
    cyc = mocap.gait_cycle("walk")
    rot, off = mocap.gait(cyc, np.array([1.0 - 1e-6, 0.0, 0.5]), np.ones(3))
    for j, R in rot.items():
        assert np.linalg.norm(R[0] - R[1]) < 1e-4, j
    np.testing.assert_allclose(off[0], off[1], atol=1e-6)
    rest, off0 = mocap.gait(cyc, np.array([0.3]), np.zeros(1))
    for R in rest.values():
        np.testing.assert_allclose(R[0], np.eye(3), atol=1e-12)
    assert np.abs(off0).max() == 0
    # About 1.24 m per cycle of 38 frames: the recording's 1 m/s walk.
    assert 1.1 < cyc.stride < 1.4 and len(cyc.root_offset) == 38


def test_generated_interaction_accelerates_like_the_recording(body, rig):
    from cari4d.synth.motion import _mat_to_rotvec, animate
    from cari4d.synth.objects import make_object

    m = animate(make_object("box", 7), body, "lift_carry", 150, seed=7, shape=rig.shape.numpy())
    gen = mocap.joint_acceleration_stats(m.joints)
    rt = mocap.Retarget(body.joint_names, body.pose_joint_names, rig.rest_joints())
    go, pose, pos = mocap.play(mocap.load_clip("walk"), rt)
    ref = mocap.joint_acceleration_stats(rig.joints(_mat_to_rotvec(go), pose, pos))
    assert 0.6 < ref["mean"] < 1.5  # cm/frame^2 at 30 fps: everyday walking
    assert ref["mean"] / 1.5 < gen["mean"] < ref["mean"] * 1.5, (gen, ref)
    assert gen["p95"] < ref["p95"] * 1.5, (gen, ref)
    # No frame jumps: the worst frame's mean joint acceleration stays within walking's range.
    a = np.linalg.norm(m.joints[2:] - 2 * m.joints[1:-1] + m.joints[:-2], axis=-1).mean(1) * 100
    assert a.max() < 3 * ref["p95"], a.max()
    feet = m.joints[:, rig.feet, 2].min(1)
    assert np.abs(feet).max() < 0.015


def test_unknown_clip_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown motion clip"):
        mocap.load_clip("moonwalk")
