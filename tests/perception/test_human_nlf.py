"""NLF adapter against a stand-in with NLF's documented TorchScript contract (NLF is not run here)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from cari4d.core.errors import BackendUnavailable  # noqa: E402
from cari4d.perception.factory import make_human_estimator  # noqa: E402
from cari4d.perception.nlf import SMPL_TO_MEDIAPIPE, NLFConfig, NLFHumanEstimator  # noqa: E402
from cari4d.core.types import Camera, Frame  # noqa: E402

CAM = Camera.from_fov(160, 120, 60.0)


def person(x, z):
    """24 SMPL joints (mm) of a stick person standing at (x, ., z) metres."""
    j = np.zeros((24, 3))
    j[:, 1] = np.linspace(-0.8, 0.9, 24)
    j[1], j[2] = [0.1, 0.0, 0.0], [-0.1, 0.0, 0.0]  # hips
    return (j + [x, 0.0, z]) * 1000.0


class StandIn:
    """detect_smpl_batched(frames (N,3,H,W) uint8, intrinsic_matrix (N,3,3), ...) -> dict of lists."""

    def __init__(self, people_per_frame):
        self.people = people_per_frame
        self.calls = []

    def detect_smpl_batched(self, frames, intrinsic_matrix=None, model_name="smpl", detector_threshold=0.3):
        assert frames.dtype == torch.uint8 and frames.shape[1] == 3
        assert intrinsic_matrix.shape == (frames.shape[0], 3, 3)
        self.calls.append(frames.shape[0])
        out = {k: [] for k in ("boxes", "pose", "betas", "trans", "joints3d", "joint_uncertainties")}
        for i in range(frames.shape[0]):
            ppl = self.people[len(out["joints3d"]) + sum(self.calls[:-1])]
            n = len(ppl)
            out["joints3d"].append(torch.tensor(np.array(ppl).reshape(n, 24, 3), dtype=torch.float32))
            out["boxes"].append(torch.ones(n, 5))
            out["pose"].append(torch.arange(n * 72, dtype=torch.float32).reshape(n, 72))
            out["betas"].append(torch.zeros(n, 10))
            out["trans"].append(torch.tensor(np.array([p[0] / 1000.0 for p in ppl]), dtype=torch.float32).reshape(n, 3))
            out["joint_uncertainties"].append(torch.full((n, 24), 50.0))
        return out


def test_adapter_converts_units_layout_and_picks_the_person_at_the_object():
    near, far = person(0.5, 3.0), person(-0.8, 3.0)
    stand_in = StandIn([[far, near], [near, far], [], [far, near]])
    obj = np.zeros((120, 160), bool)
    u = int(round(CAM.fx * 0.5 / 3.0 + CAM.cx))
    obj[50:60, u - 3:u + 3] = True  # the object is in the near person's hands
    frames = [Frame(t, np.zeros((120, 160, 3), np.uint8), object_mask=obj) for t in range(4)]
    est = NLFHumanEstimator(NLFConfig(batch_size=3), model=stand_in)
    obs = est.estimate(frames, CAM)
    assert stand_in.calls == [3, 1]
    assert list(obs.detected) == [True, True, False, True]
    # Absolute joints in metres, landmarks in the mediapipe layout, hip-centred 3D.
    lw = SMPL_TO_MEDIAPIPE[15]
    np.testing.assert_allclose(obs.extras["pose3d_cam"][0, 15], near[lw] / 1000.0, atol=1e-6)
    np.testing.assert_allclose(obs.pose3d[0, 23], [0.1, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(obs.pose2d[0, 15], CAM.project(near[lw] / 1000.0), atol=1e-4)
    assert obs.pose_conf[0, 15] == pytest.approx(np.exp(-1.0)) and obs.pose_conf[0, 1] == 0  # no SMPL eye
    # Frame 2 had no one: filled from its neighbours at reduced confidence.
    assert obs.interpolated[2] and obs.pose_conf[2, 15] == pytest.approx(0.5 * np.exp(-1.0))
    np.testing.assert_allclose(obs.extras["smpl_pose"][1], np.arange(72))  # person 0 of frame 1


def test_missing_model_file_is_backend_unavailable(tmp_path):
    with pytest.raises(BackendUnavailable, match="nlf_l_multi.torchscript"):
        make_human_estimator("nlf", NLFConfig(model_path=str(tmp_path / "nlf_l_multi.torchscript")))
