import numpy as np
import pytest
import torch

from cari4d.coconet.data import align_depth_mad, perturb_window, PerturbConfig
from cari4d.coconet.model import CoCoNet, CoCoNetConfig, matrix_to_rot6d, rot6d_to_matrix
from cari4d.coconet.targets import (
    apply_body_pose_delta, apply_object_deltas, body_pose_delta_6d, nearest_symmetric_truth, rotation_delta_6d,
)
from cari4d.coconet.train import LossWeights, losses

SMALL = CoCoNetConfig(crop=32, dim=32, heads=2, ffn=64, num_body_joints=3, num_shape=2)


def _inputs(b=1, t=4, s=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, t, 8, s, s, generator=g), torch.randn(b, t, 8, s, s, generator=g)


def test_output_shapes_and_identity_at_initialisation():
    net = CoCoNet(SMALL).eval()
    obs, ren = _inputs(2, 5)
    out = net(obs, ren)
    assert out["obj_rot6d"].shape == (2, 5, 6) and out["body_rot6d"].shape == (2, 5, 3, 6)
    assert out["contact_logits"].shape == (2, 5, 2) and out["shape"].shape == (2, 5, 2)
    # zero-initialised heads: "no correction" until trained
    eye = torch.eye(3).expand(2, 5, 3, 3)
    assert torch.allclose(rot6d_to_matrix(out["obj_rot6d"]), eye, atol=1e-6)
    assert out["obj_transl"].abs().max() == 0


def test_padding_frames_do_not_influence_real_frames():
    torch.manual_seed(0)
    net = CoCoNet(SMALL).eval()
    for p in net.heads.parameters():  # non-zero heads so that outputs depend on features
        torch.nn.init.normal_(p, std=0.1)
    for blk in net.blocks:
        blk.blend_logit.data.fill_(2.0)  # mostly temporal
    obs, ren = _inputs(1, 4)
    mask = torch.tensor([[False, False, False, True]])
    a = net(obs, ren, mask)["obj_transl"][:, :3]
    obs2 = obs.clone()
    obs2[:, 3] = 100.0
    b = net(obs2, ren, mask)["obj_transl"][:, :3]
    assert torch.allclose(a, b, atol=1e-5)
    c = net(obs2, ren)["obj_transl"][:, :3]  # without the mask the padded frame does leak in
    assert not torch.allclose(a, c, atol=1e-4)


def test_blend_factor_is_in_unit_interval():
    blk = CoCoNet(SMALL).blocks[0]
    for v in (-50.0, 0.0, 50.0):
        blk.blend_logit.data.fill_(v)
        assert 0.0 <= float(blk.blend.detach()) <= 1.0
    blk.blend_logit.data.fill_(0.0)
    assert float(blk.blend.detach()) == pytest.approx(0.5)


def test_rot6d_round_trip():
    import roma

    R = roma.random_rotmat(10).double()
    assert torch.allclose(rot6d_to_matrix(matrix_to_rot6d(R)), R, atol=1e-10)


def test_deltas_take_a_pose_to_its_target():
    import roma

    rng = np.random.default_rng(0)
    poses = np.tile(np.eye(4), (6, 1, 1))
    poses[:, :3, :3] = roma.random_rotmat(6).double().numpy()
    poses[:, :3, 3] = rng.normal(size=(6, 3))
    target = poses.copy()
    target[:, :3, :3] = roma.random_rotmat(6).double().numpy()
    target[:, :3, 3] += 0.1
    d6 = rotation_delta_6d(target[:, :3, :3], poses[:, :3, :3])
    dt = (target[:, :3, 3] - poses[:, :3, 3]) / 0.9
    np.testing.assert_allclose(apply_object_deltas(poses, d6, dt, 0.9), target, atol=1e-6)
    cur, tgt = torch.randn(6, 4, 3).double() * 0.5, torch.randn(6, 4, 3).double() * 0.5
    back = apply_body_pose_delta(cur, body_pose_delta_6d(tgt, cur))
    assert torch.allclose(roma.rotvec_to_rotmat(back), roma.rotvec_to_rotmat(tgt), atol=1e-6)


def test_symmetric_truth_is_the_equivalent_nearest_the_initialisation():
    import roma

    R_true = np.eye(3)[None]
    spin = roma.rotvec_to_rotmat(torch.tensor([[0.0, 0.0, 2.0]])).double().numpy()  # 115 deg about z
    chosen = nearest_symmetric_truth(R_true, spin, "continuous:z")
    # the truth spun to within 5 deg (the 10 deg discretisation) of the initial spin about z
    ang = np.degrees(np.arccos((np.trace(chosen[0] @ spin[0].T) - 1) / 2))
    assert ang < 5.1
    assert np.allclose(nearest_symmetric_truth(R_true, spin, "none"), R_true)
    half = roma.rotvec_to_rotmat(torch.tensor([[0.0, 0.0, 3.0]])).double().numpy()
    chosen = nearest_symmetric_truth(R_true, half, "discrete:2:z")
    assert np.allclose(chosen[0], np.diag([-1.0, -1.0, 1.0]), atol=1e-9)


def test_depth_alignment_recovers_scale_and_shift():
    rng = np.random.default_rng(0)
    true = rng.uniform(1.5, 3.0, (40, 50)).astype(np.float32)
    est = (true - 0.2) / 1.1
    mask = np.ones_like(true, bool)
    np.testing.assert_allclose(align_depth_mad(est, true, mask), true, atol=1e-4)


def test_perturbation_sizes_match_the_configuration():
    rng = np.random.default_rng(1)
    cfg = PerturbConfig(obj_rot_deg=10.0, obj_transl_m=0.04, body_transl_m=0.05, body_pose_rad=0.08, jitter_fraction=0.0)
    poses = np.tile(np.eye(4), (2, 1, 1))
    body = {"transl": np.zeros((2, 3)), "body_pose": np.zeros((2, 5, 3)), "shape": np.zeros((1, 4))}
    dt, dr = [], []
    for _ in range(400):
        p, b = perturb_window(rng, poses, body, cfg)
        dt.append(p[0, :3, 3])
        dr.append(np.degrees(np.arccos(np.clip((np.trace(p[0, :3, :3]) - 1) / 2, -1, 1))))
        assert np.allclose(p[0], p[1])  # no jitter: one offset per window
    assert np.std(dt) == pytest.approx(0.04, rel=0.1)
    # the angle of an isotropic rotation vector with per-axis sigma s has mean s * sqrt(8 / pi)
    assert np.mean(dr) == pytest.approx(10.0 * np.sqrt(8 / np.pi), rel=0.1)


def test_a_few_steps_overfit_one_batch():
    torch.manual_seed(0)
    net = CoCoNet(SMALL)
    obs, ren = _inputs(2, 4)
    g = torch.Generator().manual_seed(1)
    target = {
        "obj_rot6d": torch.tensor([1.0, 0, 0, 0, 1, 0]) + 0.2 * torch.randn(2, 4, 6, generator=g),
        "obj_transl": 0.3 * torch.randn(2, 4, 3, generator=g),
        "body_rot6d": torch.tensor([1.0, 0, 0, 0, 1, 0]) + 0.2 * torch.randn(2, 4, 3, 6, generator=g),
        "body_transl": 0.3 * torch.randn(2, 4, 3, generator=g),
        "contacts": (torch.rand(2, 4, 2, generator=g) > 0.5).float(),
    }
    opt = torch.optim.AdamW(net.parameters(), lr=3e-3)
    first = None
    for _ in range(150):
        loss = sum(losses(net(obs, ren), target, LossWeights(contacts=1.0)).values())
        first = first if first is not None else float(loss.detach())
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < first / 5


def test_fused_input_carries_the_signed_offset_between_branches():
    from cari4d.coconet.model import DIFF_XYZ_GAIN, fuse_inputs

    obs = torch.zeros(1, 1, 8, 8, 8)
    ren = torch.zeros(1, 1, 8, 8, 8)
    obs[..., 7, 2:5, 3:6] = 1.0  # observed object 3 x 3 pixels, one pixel right of the render
    ren[..., 7, 2:5, 2:5] = 1.0
    obs[..., 5, :, :] = 0.03  # observed surface 0.03 units behind the rendered one
    fused = fuse_inputs(obs, ren)
    assert fused.shape == (1, 1, 21, 8, 8)
    dmask = fused[0, 0, 20]
    assert dmask[2:5, 5].eq(1).all() and dmask[2:5, 2].eq(-1).all() and dmask.abs().sum() == 6
    dz = fused[0, 0, 18]
    overlap = (obs[0, 0, 7] > 0) & (ren[0, 0, 7] > 0)
    assert torch.allclose(dz[overlap], torch.tensor(0.03 * DIFF_XYZ_GAIN))
    assert dz[~overlap].eq(0).all()  # no xyz difference where only one branch sees a surface


def test_late_fusion_variant_and_old_checkpoints_still_load(tmp_path):
    from dataclasses import asdict

    from cari4d.coconet.refine import load_coconet

    cfg = CoCoNetConfig(**{**asdict(SMALL), "fusion": "late"})
    net = CoCoNet(cfg).eval()
    obs, ren = _inputs(1, 3)
    assert net(obs, ren)["body_rot6d"].shape == (1, 3, 3, 6)
    old_config = {k: v for k, v in cfg.to_dict().items() if k != "fusion"}  # written before "fusion" existed
    torch.save({"model": net.state_dict(), "config": old_config}, tmp_path / "old.pt")
    loaded, _ = load_coconet(tmp_path / "old.pt")
    assert loaded.cfg.fusion == "late"
    assert torch.allclose(loaded(obs, ren)["contact_logits"], net(obs, ren)["contact_logits"])
    with pytest.raises(ValueError, match="fusion"):
        CoCoNet(CoCoNetConfig(**{**asdict(SMALL), "fusion": "middle"}))


def test_target_scales_make_every_pose_term_one_at_no_correction():
    from cari4d.coconet.train import target_scales

    g = torch.Generator().manual_seed(3)
    eye6 = torch.tensor([1.0, 0, 0, 0, 1, 0])
    data = {"obj_rot6d": eye6 + 0.05 * torch.randn(3, 4, 6, generator=g),
            "obj_transl": 0.04 * torch.randn(3, 4, 3, generator=g),
            "body_rot6d": eye6 + 0.1 * torch.randn(3, 4, 2, 6, generator=g),
            "body_transl": 0.07 * torch.randn(3, 4, 3, generator=g)}
    scales = target_scales({k: v.numpy() for k, v in data.items()})
    assert scales["obj_transl"] == pytest.approx(0.04 * np.sqrt(2 / np.pi), rel=0.25)
    zero = {"obj_rot6d": eye6.expand(3, 4, 6), "obj_transl": torch.zeros(3, 4, 3),
            "body_rot6d": eye6.expand(3, 4, 2, 6), "body_transl": torch.zeros(3, 4, 3),
            "contact_logits": torch.zeros(3, 4, 2)}
    w = LossWeights(obj_rot6d=1, obj_transl=1, body_rot6d=1, body_transl=1, contacts=1, huber=0.0)
    batch = {**data, "contacts": torch.zeros(3, 4, 2)}
    terms = losses(zero, batch, w, scales)
    for k in ("obj_rot6d", "obj_transl", "body_rot6d", "body_transl"):
        assert float(terms[k]) == pytest.approx(1.0, rel=1e-5)
    # smooth L1: quadratic below one target scale, L1 - 0.5 above
    big = {**zero, "obj_transl": -data["obj_transl"] * 100}
    near = {**zero, "obj_transl": data["obj_transl"] - 0.1 * scales["obj_transl"]}
    w.huber = 1.0
    assert float(losses(near, batch, w, scales)["obj_transl"]) == pytest.approx(0.5 * 0.01, rel=1e-4)
    assert float(losses(big, batch, w, scales)["obj_transl"]) == pytest.approx(101 - 0.5, rel=1e-3)  # a few tiny targets stay quadratic


def test_samples_from_a_real_initialisation_target_its_known_error(tmp_path):
    """An initialisation off the truth by a known shift gives that shift back as the target (draw 0),
    and extra draws are jittered around it."""
    from cari4d.body import load_body_model
    from cari4d.coconet.data import DataConfig, InitTrack, build_samples_from_init
    from cari4d.coconet.refine import body_diameter
    from cari4d.io.results import load_result
    from cari4d.synth import generate_sequence

    seq = generate_sequence(tmp_path / "s", frames=6, seed=4, width=128, height=96)
    gt = load_result(seq / "gt" / "gt.npz")
    shift = np.array([0.03, -0.02, 0.05])
    poses = gt.object.pose.copy()
    poses[:, :3, 3] += shift
    body = {k: np.asarray(v).copy() for k, v in gt.human.params.items()}
    body["transl"] = body["transl"] - shift
    init = InitTrack(poses, body, gt.object.vertices, gt.object.faces, [None] * 6)
    s = build_samples_from_init(seq, init, load_body_model("anny"), DataConfig(window=4, stride=4, draws=2, crop=16))
    half = body_diameter(gt.human.vertices[0]) / 2
    assert s["observed"].shape == (2, 4, 8, 16, 16)  # one window, two draws
    np.testing.assert_allclose(s["obj_transl"][0], np.tile(-shift / half, (4, 1)), atol=1e-5)
    np.testing.assert_allclose(s["body_transl"][0], np.tile(shift / half, (4, 1)), atol=1e-5)
    np.testing.assert_allclose(s["obj_rot6d"][0], np.tile([1.0, 0, 0, 0, 1, 0], (4, 1)), atol=1e-5)
    np.testing.assert_array_equal(s["contacts"][0], gt.contacts[:4] > 0.5)
    assert np.abs(s["obj_transl"][1] - s["obj_transl"][0]).max() > 1e-3


def test_missing_initialisation_cache_is_one_clear_error(tmp_path):
    from cari4d.apps.real_init import load_init_from_cache
    from cari4d.core.errors import InputError

    with pytest.raises(InputError, match="stages before `refine`"):
        load_init_from_cache(tmp_path, reader=None)


def test_pose_first_steps_train_without_the_contact_loss(tmp_path):
    from cari4d.coconet.train import TrainConfig, train

    rng = np.random.default_rng(0)
    N, W, S, P = 3, 2, 16, 3
    eye6 = np.array([1.0, 0, 0, 0, 1, 0], np.float32)
    data = {"observed": rng.normal(size=(N, W, 8, S, S)).astype(np.float16),
            "rendered": rng.normal(size=(N, W, 8, S, S)).astype(np.float16),
            "obj_rot6d": np.tile(eye6, (N, W, 1)), "obj_transl": rng.normal(0, 0.1, (N, W, 3)).astype(np.float32),
            "body_rot6d": np.tile(eye6, (N, W, P, 1)), "body_transl": rng.normal(0, 0.1, (N, W, 3)).astype(np.float32),
            "contacts": (rng.random((N, W, 2)) > 0.5).astype(np.float32)}
    cfg = TrainConfig(steps=4, batch=2, pose_first=2, warmup=1, save_every=10, val_fraction=0.0,
                      model=CoCoNetConfig(dim=32, heads=2, ffn=64, num_shape=2))
    curve = train(data, tmp_path, cfg)
    assert curve["terms"]["contacts"][:2] == [0.0, 0.0]
    assert min(curve["terms"]["contacts"][2:]) > 0.1  # BCE of an untrained head is ~0.69


class _RunsCode:
    """Unpickling this creates a file: the proof that loading a checkpoint executed code."""

    marker = None

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_a_checkpoint_that_would_run_code_is_refused_unrun(tmp_path):
    from cari4d.coconet.refine import PACKAGED_CHECKPOINT, load_coconet
    from cari4d.core.errors import BackendUnavailable

    _RunsCode.marker = tmp_path / "CODE_RAN"
    net = CoCoNet(SMALL)
    torch.save({"model": net.state_dict(), "config": SMALL.to_dict(), "extra": _RunsCode()}, tmp_path / "evil.pt")
    with pytest.raises(BackendUnavailable, match="evil.pt cannot be loaded .*tensors and plain data only"):
        load_coconet(tmp_path / "evil.pt")
    assert not _RunsCode.marker.exists()
    (tmp_path / "cut.pt").write_bytes(PACKAGED_CHECKPOINT.read_bytes()[:1000])
    with pytest.raises(BackendUnavailable, match="cut.pt cannot be loaded"):
        load_coconet(tmp_path / "cut.pt")
    model, ckpt = load_coconet(PACKAGED_CHECKPOINT)  # the shipped file is weights-only loadable
    assert ckpt["config"]["encoder"] == "cnn" and not model.training


def test_training_resumes_from_its_checkpoint_loaded_weights_only(tmp_path):
    from dataclasses import replace

    from cari4d.coconet.train import TrainConfig, export_checkpoint, train

    g = np.random.default_rng(0)
    n, t = 6, 3
    data = {"observed": g.normal(size=(n, t, 8, 32, 32)), "rendered": g.normal(size=(n, t, 8, 32, 32)),
            "obj_rot6d": g.normal(size=(n, t, 6)), "obj_transl": g.normal(size=(n, t, 3)),
            "body_rot6d": g.normal(size=(n, t, 3, 6)), "body_transl": g.normal(size=(n, t, 3)),
            "contacts": (g.random((n, t, 2)) > 0.5).astype(float)}
    cfg = TrainConfig(steps=2, batch=2, save_every=1, normalise_targets=True,
                      model=replace(SMALL, num_body_joints=3))
    first = train(data, tmp_path, cfg)
    resumed = train(data, tmp_path, replace(cfg, steps=3))  # optimizer state, curve, scales: weights_only
    assert resumed["step"] == [1, 2, 3] and resumed["train"][:2] == first["train"]
    small = export_checkpoint(tmp_path / "checkpoint.pt", tmp_path / "small.pt")
    assert torch.load(small, weights_only=True)["step"] == 3
