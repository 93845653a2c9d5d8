"""Hunyuan3D-2 adapter against stand-ins with hy3dgen's documented interface (hy3dgen is not run here)."""

import sys
import types
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")
trimesh = pytest.importorskip("trimesh")

from cari4d.core.errors import BackendUnavailable, InputError  # noqa: E402
from cari4d.core.types import Camera, Frame  # noqa: E402
from cari4d.perception.hunyuan3d import (  # noqa: E402
    HUNYUAN_TO_OPENCV,
    Hunyuan3DConfig,
    crop_square,
    default_postprocessors,
    hunyuan_to_camera,
    load_paint_pipeline,
    load_pipeline,
    mesh_from_hunyuan3d,
    object_crop,
    ray_rotation,
    to_object_mesh,
)

CAM = Camera.from_fov(320, 240, 60.0)  # principal point (159.5, 119.5)
COLOUR = (200, 40, 10)
# postprocess off: the stand-in tests do not need hy3dgen's (pymeshlab) postprocessors
CFG = Hunyuan3DConfig(image_side=128, postprocess=False, max_faces=None, steps=7, seed=99,
                      octree_resolution=64, num_chunks=123, guidance_scale=4.5)


def disc_frame(u=200, v=90, r=30, shape=(240, 320)):
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]]
    mask = (xx - u) ** 2 + (yy - v) ** 2 <= r * r
    rgb = np.zeros(shape + (3,), np.uint8)
    rgb[mask] = COLOUR
    return Frame(0, rgb, object_mask=mask)


def centred_frame():
    """A square mask whose bounding-box centre is the principal point (the ray is the optical axis)."""
    mask = np.zeros((240, 320), bool)
    mask[100:140, 140:180] = True
    return Frame(0, np.full((240, 320, 3), 90, np.uint8), object_mask=mask)


class StandIn:
    """``pipeline(image=..., num_inference_steps=..., generator=..., ...) -> [trimesh.Trimesh]``."""

    def __init__(self, mesh):
        self.mesh = mesh
        self.calls = []

    def __call__(self, image=None, **kwargs):
        self.calls.append(dict(kwargs, image=image))
        return [self.mesh.copy()] if isinstance(self.mesh, trimesh.Trimesh) else self.mesh


def cone_along(axis):
    """Cone (radius 0.3, height 2, apex on the +axis side) in Hunyuan3D's frame, off the origin."""
    cone = trimesh.creation.cone(radius=0.3, height=2.0, sections=64)  # apex at +z
    R = {"x": trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]),
         "y": trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]),
         "z": np.eye(4)}[axis]
    cone.apply_transform(R)
    cone.apply_translation([0.1, -0.05, 0.2])
    return cone


# ------------------------------------------------------------------------------------------- crop


def test_crop_alpha_is_the_resized_mask_centred_on_it():
    u, v, r, n, margin = 200, 90, 30, 128, 0.1
    img = object_crop(disc_frame(u, v, r), Hunyuan3DConfig(image_side=n, crop_margin=margin))
    assert img.mode == "RGBA" and img.size == (n, n)
    a = np.asarray(img)
    alpha = a[..., 3]
    assert set(np.unique(alpha)) == {0, 255}
    # Expected: the disc seen through the crop square, resampled to n x n (pixel centres).
    left, top, side = crop_square(disc_frame(u, v, r).object_mask, margin)
    s = n / side
    jj, ii = np.meshgrid(np.arange(n), np.arange(n))
    X, Y = left + (jj + 0.5) / s - 0.5, top + (ii + 0.5) / s - 0.5
    expected = (X - u) ** 2 + (Y - v) ** 2 <= r * r
    got = alpha > 0
    assert (got & expected).sum() / (got | expected).sum() >= 0.95
    ys, xs = np.nonzero(got)
    assert abs((xs.min() + xs.max()) / 2 - (n - 1) / 2) <= 1.0
    assert abs((ys.min() + ys.max()) / 2 - (n - 1) / 2) <= 1.0
    assert abs((xs.max() - xs.min() + 1) - n / (1 + 2 * margin)) <= 2.0
    # Colour: the object inside, white outside.
    inner = expected & (np.hypot(X - u, Y - v) < r - 3)
    assert np.abs(a[inner][:, :3].astype(int) - COLOUR).max() <= 2
    assert (a[~got & ~expected][:, :3] == 255).all()


def test_crop_past_the_image_border_is_transparent_there():
    frame = disc_frame(u=5, v=120, r=20)  # the disc is cut by the left edge
    img = np.asarray(object_crop(frame, Hunyuan3DConfig(image_side=96)))
    left, top, side = crop_square(frame.object_mask, Hunyuan3DConfig().crop_margin)
    assert left < 0
    outside = int(np.floor(-left * 96 / side)) - 1  # crop columns left of the image
    assert (img[:, :outside, 3] == 0).all()
    assert (img[..., 3] > 0).sum() > 0


@pytest.mark.parametrize("mask", [None, np.zeros((240, 320), bool)])
def test_missing_or_empty_mask_is_an_input_error(mask):
    frame = Frame(0, np.zeros((240, 320, 3), np.uint8), object_mask=mask)
    with pytest.raises(InputError, match="object mask"):
        object_crop(frame)
    stand_in = StandIn(cone_along("z"))
    with pytest.raises(InputError, match="object mask"):
        mesh_from_hunyuan3d(frame, CAM, CFG, pipeline=stand_in)
    assert stand_in.calls == []


# ------------------------------------------------------------------------------ call and output


def test_pipeline_gets_the_documented_arguments():
    stand_in = StandIn(trimesh.creation.box(extents=(0.4, 0.8, 1.2)))
    mesh_from_hunyuan3d(disc_frame(), CAM, CFG, pipeline=stand_in)
    (call,) = stand_in.calls
    assert call["num_inference_steps"] == 7 and call["octree_resolution"] == 64
    assert call["num_chunks"] == 123 and call["guidance_scale"] == 4.5
    assert call["output_type"] == "trimesh"
    assert isinstance(call["generator"], torch.Generator) and call["generator"].initial_seed() == 99
    assert call["image"].mode == "RGBA" and call["image"].size == (128, 128)


def test_output_is_normalised_with_extents_kept_on_their_axes():
    box = trimesh.creation.box(extents=(0.4, 0.8, 1.2))
    box.apply_translation([0.3, -0.2, 0.1])
    out = mesh_from_hunyuan3d(centred_frame(), CAM, CFG, pipeline=StandIn(box))
    assert out.normalized and out.frame0_pose is None and out.vertex_colors is None
    assert out.vertices.dtype == np.float64 and out.faces.dtype == np.int64
    lo, hi = out.vertices.min(0), out.vertices.max(0)
    assert abs(out.half_extent - 1.0) <= 1e-9
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-12)
    # diag(1, -1, -1) keeps each extent on its axis: Hunyuan x, y (up), z (front) -> x, y, z.
    np.testing.assert_allclose((hi - lo) / 2, [1 / 3, 2 / 3, 1.0], atol=1e-9)


@pytest.mark.parametrize("axis, expected", [
    ("x", [-0.5, 0.0, 0.0]),  # apex to the right (+x) in both frames
    ("y", [0.0, 0.5, 0.0]),  # apex up (Hunyuan +y) -> OpenCV -y: the base, and the centre of mass, below
    ("z", [0.0, 0.0, 0.5]),  # apex towards the viewer (Hunyuan +z) -> OpenCV -z
])
def test_axis_signs_follow_the_documented_convention(axis, expected):
    out = mesh_from_hunyuan3d(centred_frame(), CAM, CFG, pipeline=StandIn(cone_along(axis)))
    # A cone's centre of mass lies a quarter of its height above the base: 0.5 from the bbox centre
    # towards the base after normalisation (a 64-gon base: within 1e-2).
    np.testing.assert_allclose(out.to_trimesh().center_mass, expected, atol=1e-2)


def test_off_centre_objects_turn_towards_their_ray():
    frame = disc_frame(u=290, v=40, r=20)
    out = mesh_from_hunyuan3d(frame, CAM, CFG, pipeline=StandIn(cone_along("z")))
    d = np.array([(290 - CAM.cx) / CAM.fx, (40 - CAM.cy) / CAM.fy, 1.0])
    d /= np.linalg.norm(d)
    tm = out.to_trimesh()
    apex = out.vertices[np.argmax(np.linalg.norm(out.vertices - tm.center_mass, axis=1))]
    axis = apex - tm.center_mass
    np.testing.assert_allclose(axis / np.linalg.norm(axis), -d, atol=1e-6)  # the front faces the camera
    off = mesh_from_hunyuan3d(frame, CAM, replace(CFG, ray_correction=False),
                              pipeline=StandIn(cone_along("z")))
    np.testing.assert_allclose(off.to_trimesh().center_mass, [0, 0, 0.5], atol=1e-2)


def test_rotations():
    np.testing.assert_allclose(ray_rotation(CAM, CAM.cx, CAM.cy), np.eye(3))
    R = ray_rotation(CAM, 10.0, 230.0)
    d = np.array([(10.0 - CAM.cx) / CAM.fx, (230.0 - CAM.cy) / CAM.fy, 1.0])
    np.testing.assert_allclose(R @ [0, 0, 1], d / np.linalg.norm(d), atol=1e-12)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert np.linalg.det(HUNYUAN_TO_OPENCV) == pytest.approx(1.0)
    np.testing.assert_allclose(hunyuan_to_camera(), HUNYUAN_TO_OPENCV)


@pytest.mark.parametrize("outputs, error", [
    ([], InputError),
    ([None], InputError),  # surface extraction failed
    ([trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), int))], InputError),
    (["not a mesh"], BackendUnavailable),
])
def test_empty_or_foreign_output_is_reported(outputs, error):
    with pytest.raises(error, match="Hunyuan3D-2|hy3dgen"):
        mesh_from_hunyuan3d(disc_frame(), CAM, CFG, pipeline=StandIn(outputs))


def test_postprocessors_then_paint_give_vertex_colours():
    order = []

    def step(name):
        def run(mesh):
            order.append(name)
            return mesh
        return run

    painted = []

    def paint(mesh, image=None):
        painted.append(image)
        m = mesh.copy()
        m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=np.tile([10, 20, 30, 255], (len(m.vertices), 1)))
        return m

    cfg = replace(CFG, texture=True)
    out = mesh_from_hunyuan3d(disc_frame(), CAM, cfg, pipeline=StandIn(cone_along("y")),
                              postprocessors=[step("floater"), step("degenerate")], paint_pipeline=paint)
    assert order == ["floater", "degenerate"]
    assert painted[0].mode == "RGBA"
    assert out.vertex_colors.dtype == np.uint8 and out.vertex_colors.shape == (len(out.vertices), 3)
    assert (out.vertex_colors == [10, 20, 30]).all()


def test_face_limit_uses_trimesh_decimation_when_postprocessing_is_off(monkeypatch):
    asked = []

    def decimate(self, percent=None, face_count=None, aggression=None):
        asked.append(face_count)
        return trimesh.creation.icosphere(1)

    monkeypatch.setattr(trimesh.Trimesh, "simplify_quadric_decimation", decimate)
    cfg = replace(CFG, max_faces=100)
    out = mesh_from_hunyuan3d(disc_frame(), CAM, cfg, pipeline=StandIn(trimesh.creation.icosphere(3)))
    assert asked == [100] and len(out.faces) == 80


# ---------------------------------------------------------------------------- hy3dgen itself


def fake_hy3dgen(monkeypatch, fail=None):
    """Modules 'hy3dgen', 'hy3dgen.shapegen', 'hy3dgen.texgen' with the documented class names."""
    calls = {}

    class Hunyuan3DDiTFlowMatchingPipeline:
        @classmethod
        def from_pretrained(cls, model_path, device="cuda", dtype=None, use_safetensors=True, variant="fp16",
                            subfolder="hunyuan3d-dit-v2-0", **kwargs):
            if fail:
                raise fail
            calls["from_pretrained"] = dict(model_path=model_path, device=device, dtype=dtype,
                                            variant=variant, subfolder=subfolder)
            return cls()

    class Hunyuan3DPaintPipeline:
        @classmethod
        def from_pretrained(cls, model_path, subfolder="hunyuan3d-paint-v2-0-turbo"):
            calls["paint"] = (model_path, subfolder)
            return cls()

    def tool(name):
        class Tool:
            def __call__(self, mesh, **kw):
                calls.setdefault("post", []).append((name, kw))
                return mesh
        return Tool

    shapegen = types.ModuleType("hy3dgen.shapegen")
    shapegen.Hunyuan3DDiTFlowMatchingPipeline = Hunyuan3DDiTFlowMatchingPipeline
    shapegen.FloaterRemover, shapegen.DegenerateFaceRemover, shapegen.FaceReducer = (
        tool("floater"), tool("degenerate"), tool("reduce"))
    texgen = types.ModuleType("hy3dgen.texgen")
    texgen.Hunyuan3DPaintPipeline = Hunyuan3DPaintPipeline
    monkeypatch.setitem(sys.modules, "hy3dgen", types.ModuleType("hy3dgen"))
    monkeypatch.setitem(sys.modules, "hy3dgen.shapegen", shapegen)
    monkeypatch.setitem(sys.modules, "hy3dgen.texgen", texgen)
    return calls


def test_missing_hy3dgen_is_backend_unavailable(monkeypatch):
    for name in ("hy3dgen", "hy3dgen.shapegen", "hy3dgen.texgen"):
        monkeypatch.setitem(sys.modules, name, None)  # import fails even where hy3dgen is installed
    for call in (load_pipeline, load_paint_pipeline, default_postprocessors,
                 lambda: mesh_from_hunyuan3d(disc_frame(), CAM, CFG)):
        with pytest.raises(BackendUnavailable, match="hy3dgen") as err:
            call()
        assert "pip install -e ." in str(err.value) and "tencent/Hunyuan3D-2" in str(err.value)
    assert default_postprocessors(Hunyuan3DConfig(postprocess=False)) == []


def test_load_pipeline_passes_model_subfolder_device_dtype(monkeypatch):
    calls = fake_hy3dgen(monkeypatch)
    load_pipeline(Hunyuan3DConfig(model_path="tencent/Hunyuan3D-2mini", subfolder="hunyuan3d-dit-v2-mini",
                                  device="cpu"))
    assert calls["from_pretrained"] == dict(model_path="tencent/Hunyuan3D-2mini", device="cpu",
                                            dtype=torch.float16, variant="fp16", subfolder="hunyuan3d-dit-v2-mini")
    load_paint_pipeline()
    assert calls["paint"] == ("tencent/Hunyuan3D-2", "hunyuan3d-paint-v2-0-turbo")


def test_failed_from_pretrained_names_the_model(monkeypatch):
    fake_hy3dgen(monkeypatch, fail=OSError("no weights and no network"))
    with pytest.raises(BackendUnavailable, match="tencent/Hunyuan3D-2") as err:
        load_pipeline()
    assert "no weights" in str(err.value)


def test_default_postprocessors_follow_the_api_servers_order(monkeypatch):
    calls = fake_hy3dgen(monkeypatch)
    cfg = replace(CFG, postprocess=True, max_faces=20000)
    mesh_from_hunyuan3d(disc_frame(), CAM, cfg, pipeline=StandIn(cone_along("z")))
    assert calls["post"] == [("floater", {}), ("degenerate", {}), ("reduce", {"max_facenum": 20000})]


def test_to_object_mesh_rejects_a_point():
    with pytest.raises(InputError, match="extent"):
        to_object_mesh(trimesh.Trimesh(np.zeros((3, 3)), [[0, 1, 2]], process=False))
