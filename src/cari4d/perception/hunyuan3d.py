"""Object mesh from frame 0's masked crop by Tencent's Hunyuan3D-2 (``hy3dgen``), the paper's shape model.

NOT RUN FOR REAL in this project: hy3dgen needs a CUDA GPU and its weights come from the Hugging
Face hub (``tencent/Hunyuan3D-2``), neither of which our machines have. The adapter follows the
interface documented in the public repository github.com/Tencent/Hunyuan3D-2 (read at commit
2ee4770, May 2025) and is tested against a stand-in pipeline with that interface.

What the repository documents (file: lines at that commit):

- Install (``README.md`` "Install Requirements", l. 165-178): PyTorch first, then in a clone of the
  repository ``pip install -r requirements.txt`` and ``pip install -e .``; the texture stage also
  needs ``python3 setup.py install`` in ``hy3dgen/texgen/custom_rasterizer`` and
  ``hy3dgen/texgen/differentiable_renderer``.
- Import and loading (``README.md`` l. 187-191, ``examples/shape_gen.py``):
  ``from hy3dgen.shapegen import Hunyuan3DDiTFlowMatchingPipeline``;
  ``Hunyuan3DDiTFlowMatchingPipeline.from_pretrained(model_path, device='cuda', dtype=torch.float16,
  use_safetensors=True, variant='fp16', subfolder='hunyuan3d-dit-v2-0')``
  (``hy3dgen/shapegen/pipelines.py`` l. 195-227). The weights are looked up in
  ``$HY3DGEN_MODELS/<model_path>/<subfolder>`` (default ``~/.cache/hy3dgen``) and otherwise
  downloaded with ``huggingface_hub.snapshot_download`` (``hy3dgen/shapegen/utils.py``
  ``smart_load_model``, l. 89-126).
- Call (``pipelines.py`` l. 677-695, ``Hunyuan3DDiTFlowMatchingPipeline.__call__``):
  ``pipeline(image=PIL image | path, num_inference_steps=50, guidance_scale=5.0, generator=None,
  box_v=1.01, octree_resolution=384, mc_level=0.0, num_chunks=8000, output_type='trimesh')``;
  ``examples/shape_gen.py`` passes ``num_inference_steps=50, octree_resolution=380,
  num_chunks=20000, generator=torch.manual_seed(12345), output_type='trimesh'`` and
  ``gradio_app.py`` (l. 216-225) a ``torch.Generator().manual_seed(seed)``.
- Return: a list with one ``trimesh.Trimesh`` per input image (``export_to_trimesh``, ``pipelines.py``
  l. 94-109; README: "The output mesh is a trimesh object"); an entry is ``None`` where surface
  extraction failed (``hy3dgen/shapegen/models/autoencoders/surface_extractors.py`` l. 50-64). The mesh
  has no colours; its vertices lie in the cube ``[-box_v, box_v]^3`` (marching cubes on that grid,
  ``surface_extractors.py`` l. 68-76), not necessarily centred or touching it.
- Input image (``hy3dgen/shapegen/preprocessors.py``, ``ImageProcessorV2``, l. 35-117): a PIL image is
  converted to RGBA, cropped to the bounding box of its non-zero alpha, rescaled so that the longer
  side is ``(1 - border_ratio)`` of the square (``border_ratio`` 0.15), centred, composited on white
  with the alpha, and resized to ``size`` (class default 512). The pipeline does no background
  removal itself: ``minimal_demo.py`` and ``gradio_app.py`` (l. 205-207) run
  ``hy3dgen.rembg.BackgroundRemover()(image)`` (``hy3dgen/rembg.py``, rembg with a transparent
  background) on RGB inputs first. We hand it the masked object as RGBA (alpha = mask), already
  cropped and centred the way its own recentring would, so that step is close to the identity.
- Postprocessors (``hy3dgen/shapegen/postprocessors.py`` l. 118-157, exported by
  ``hy3dgen/shapegen/__init__.py``; pymeshlab): ``FloaterRemover()(mesh)``,
  ``DegenerateFaceRemover()(mesh)``, ``FaceReducer()(mesh, max_facenum=40000)``, each trimesh in,
  trimesh out; ``api_server.py`` (l. 216-218) applies them in that order.
- Texture (``README.md`` l. 199-208, ``hy3dgen/texgen/pipelines.py`` l. 53-86 and 188-239):
  ``from hy3dgen.texgen import Hunyuan3DPaintPipeline``;
  ``Hunyuan3DPaintPipeline.from_pretrained(model_path, subfolder='hunyuan3d-paint-v2-0-turbo')``;
  ``paint(mesh, image=image)`` returns the mesh with a UV texture.

Axes. Nothing states the output frame in words; it follows from the texture stage, which renders
the mesh from the input image's viewpoint: the reference view is azimuth 0, elevation 0
(``hy3dgen/texgen/pipelines.py`` l. 40-42, weight 1). ``MeshRender.set_mesh`` maps a mesh point
``(x, y, z)`` to ``(-x, z, -y)`` (``hy3dgen/texgen/differentiable_renderer/mesh_render.py`` l. 249-250),
``get_mv_matrix(0, 0)`` puts that camera at ``(0, d, 0)`` with up ``+z``
(``differentiable_renderer/camera_utils.py`` l. 37-71), i.e. at mesh ``+Z``, and the rasteriser writes
clip-space ``y = -1`` into row 0 (``custom_rasterizer/lib/custom_rasterizer_kernel/rasterizer.cpp``
l. 87-89). Together: in the view that matches the input image, mesh ``+X`` is to the right, ``+Y`` up
and ``+Z`` towards the viewer (the glTF convention of its ``.glb`` output). We assume the generated
object is seen in the input crop that way and map it to OpenCV camera axes (x right, y down, z
forward) by ``HUNYUAN_TO_OPENCV = diag(1, -1, -1)`` (a rotation by 180 degrees about x). The crop of
an off-centre object is, approximately, the image of a camera turned towards it, so with
``ray_correction`` the mesh is further turned by the smallest rotation taking the optical axis to the
ray through the mask's bounding-box centre. The result's axes match the frame-0 camera's up to
what the model cannot know: the camera's elevation (the model assumes a side view) and its own
errors; its position and scale are unknown (``frame0_pose`` stays None), so the pose search still
runs, but an identity rotation is a good first guess.

Our convention (as the template backend's normalised meshes, docs/method.md section 1): centred at
the bounding-box centre and scaled so that the longest half-extent is 1, ``normalized=True``.
"""

from __future__ import annotations

import importlib
import logging
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from cari4d.core.errors import BackendUnavailable, InputError
from cari4d.core.types import Camera, Frame
from cari4d.perception.object_mesh import ObjectMesh

log = logging.getLogger(__name__)

# Hunyuan3D's canonical axes (x right, y up, z towards the viewer) -> OpenCV camera axes.
HUNYUAN_TO_OPENCV = np.diag([1.0, -1.0, -1.0])

_INSTALL = ("clone github.com/Tencent/Hunyuan3D-2, install PyTorch with CUDA, then run "
            "'pip install -r requirements.txt' and 'pip install -e .' in the clone")


@dataclass
class Hunyuan3DConfig:
    model_path: str = "tencent/Hunyuan3D-2"  # hub repository or a folder under $HY3DGEN_MODELS
    subfolder: str = "hunyuan3d-dit-v2-0"  # from_pretrained's default (pipelines.py)
    device: str = "cuda"
    dtype: str = "float16"  # a torch dtype name; from_pretrained's default is torch.float16
    variant: str | None = "fp16"  # weight file model.<variant>.safetensors
    steps: int = 50  # num_inference_steps
    guidance_scale: float = 5.0
    octree_resolution: int = 384  # marching-cubes grid: the pipeline's default
    num_chunks: int = 20000  # decoder batch (memory vs speed), as in examples/shape_gen.py
    seed: int = 1234  # gradio_app.py's default seed
    # Added on each side, x the mask's longer bbox side: 0.075 / 0.85 makes the object fill 85 % of
    # the square, which is what the pipeline's own recentring (border_ratio 0.15) produces.
    crop_margin: float = 0.075 / 0.85
    image_side: int = 512  # ImageProcessorV2's default size
    postprocess: bool = True  # FloaterRemover, DegenerateFaceRemover, FaceReducer (api_server.py)
    max_faces: int | None = 20000  # FaceReducer's target, else trimesh decimation where available
    ray_correction: bool = True  # turn the mesh towards the ray through the object (see module doc)
    texture: bool = False  # run Hunyuan3DPaintPipeline for vertex colours (needs its compiled renderers)
    paint_subfolder: str = "hunyuan3d-paint-v2-0-turbo"


# ------------------------------------------------------------------------------------------- crop


def _mask_of(frame: Frame) -> np.ndarray:
    mask = None if frame.object_mask is None else np.asarray(frame.object_mask, bool)
    if mask is None or not mask.any():
        raise InputError("The hunyuan3d object shape backend needs a non-empty object mask in frame 0; "
                         "give an object mask (or a template mesh).")
    return mask


def crop_square(mask: np.ndarray, margin: float) -> tuple[int, int, int]:
    """(left, top, side) in pixels of the square centred on the mask's bounding box, whose side is
    the box's longer side x (1 + 2 margin). It may reach past the image."""
    ys, xs = np.nonzero(mask)
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1  # pixel edges
    side = int(np.ceil(max(x1 - x0, y1 - y0) * (1.0 + 2.0 * margin)))
    left = int(round((x0 + x1 - side) / 2.0))
    top = int(round((y0 + y1 - side) / 2.0))
    return left, top, side


def object_crop(frame: Frame, cfg: Hunyuan3DConfig | None = None):
    """Frame's masked object as a square PIL RGBA image of ``cfg.image_side`` pixels: alpha = mask
    (0 / 255), colour outside the mask white, the mask's bounding box centred with ``cfg.crop_margin``."""
    from PIL import Image

    cfg = cfg or Hunyuan3DConfig()
    mask = _mask_of(frame)
    rgb = np.asarray(frame.rgb)[..., :3].astype(np.uint8)
    if rgb.shape[:2] != mask.shape:
        raise InputError(f"Frame 0's object mask is {mask.shape[1]}x{mask.shape[0]} but its image is "
                         f"{rgb.shape[1]}x{rgb.shape[0]}; give a mask of the image's size.")
    left, top, side = crop_square(mask, cfg.crop_margin)
    H, W = mask.shape
    canvas = np.full((side, side, 3), 255, np.uint8)
    alpha = np.zeros((side, side), np.uint8)
    sx0, sy0, sx1, sy1 = max(left, 0), max(top, 0), min(left + side, W), min(top + side, H)
    dst = (slice(sy0 - top, sy1 - top), slice(sx0 - left, sx1 - left))
    m = mask[sy0:sy1, sx0:sx1]
    canvas[dst] = np.where(m[..., None], rgb[sy0:sy1, sx0:sx1], 255)
    alpha[dst] = m * np.uint8(255)
    n = int(cfg.image_side)
    colour = np.asarray(Image.fromarray(canvas).resize((n, n), Image.BICUBIC))
    # The area-weighted mask, thresholded at one half: a binary alpha (the pipeline crops to alpha > 0).
    inside = np.asarray(Image.fromarray(alpha).resize((n, n), Image.BILINEAR)) >= 128
    rgba = np.concatenate([np.where(inside[..., None], colour, 255), 255 * inside[..., None]], -1)
    return Image.fromarray(rgba.astype(np.uint8), "RGBA")


# -------------------------------------------------------------------------------------- loading


def _import(module: str, what: str):
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise BackendUnavailable(
            f"The hunyuan3d object shape backend needs Tencent's hy3dgen package for {what} ({err}): "
            f"{_INSTALL}; the weights download from the Hugging Face hub 'tencent/Hunyuan3D-2' on first "
            "use (or use another object shape backend).") from err


def require_hy3dgen() -> None:
    """BackendUnavailable (one sentence, how to install) unless hy3dgen's shape generation imports:
    checked when a run starts, before minutes of other stages."""
    _import("hy3dgen.shapegen", "shape generation")


def load_pipeline(cfg: Hunyuan3DConfig | None = None):
    """``Hunyuan3DDiTFlowMatchingPipeline.from_pretrained`` with ``cfg``'s model, subfolder, device, dtype."""
    cfg = cfg or Hunyuan3DConfig()
    shapegen = _import("hy3dgen.shapegen", "shape generation")
    import torch

    try:
        return shapegen.Hunyuan3DDiTFlowMatchingPipeline.from_pretrained(
            cfg.model_path, subfolder=cfg.subfolder, device=cfg.device, dtype=getattr(torch, cfg.dtype),
            use_safetensors=True, variant=cfg.variant)
    except Exception as err:  # missing weights, no network, no CUDA: all end the same way for the user
        raise BackendUnavailable(
            f"Could not load the Hunyuan3D-2 model '{cfg.model_path}' (subfolder '{cfg.subfolder}', "
            f"device '{cfg.device}'): {err}; put its weights under $HY3DGEN_MODELS/{cfg.model_path} "
            "or allow the download from the Hugging Face hub.") from err


def load_paint_pipeline(cfg: Hunyuan3DConfig | None = None):
    """``Hunyuan3DPaintPipeline.from_pretrained(cfg.model_path, subfolder=cfg.paint_subfolder)``."""
    cfg = cfg or Hunyuan3DConfig()
    texgen = _import("hy3dgen.texgen", "texturing")
    try:
        return texgen.Hunyuan3DPaintPipeline.from_pretrained(cfg.model_path, subfolder=cfg.paint_subfolder)
    except Exception as err:
        raise BackendUnavailable(
            f"Could not load the Hunyuan3D-2 texture model '{cfg.model_path}' (subfolder "
            f"'{cfg.paint_subfolder}'): {err}; download its weights or set texture=False.") from err


def default_postprocessors(cfg: Hunyuan3DConfig | None = None) -> list[Callable]:
    """hy3dgen's FloaterRemover, DegenerateFaceRemover and FaceReducer (to ``cfg.max_faces``), in
    api_server.py's order; none when ``cfg.postprocess`` is off."""
    cfg = cfg or Hunyuan3DConfig()
    if not cfg.postprocess:
        return []
    shapegen = _import("hy3dgen.shapegen", "mesh post-processing")
    steps = [shapegen.FloaterRemover(), shapegen.DegenerateFaceRemover()]
    if cfg.max_faces:
        reducer = shapegen.FaceReducer()
        steps.append(lambda mesh: reducer(mesh, max_facenum=int(cfg.max_faces)))
    return steps


# ----------------------------------------------------------------------------------- conversion


def _first_mesh(outputs):
    """The first mesh of the pipeline's output (a list of trimesh meshes, entries None on failure)."""
    if isinstance(outputs, (list, tuple)):
        if len(outputs) == 0:
            raise InputError("Hunyuan3D-2 returned no mesh for frame 0's object crop; check the object "
                             "mask or use another object shape backend.")
        outputs = outputs[0]
    if outputs is None:
        raise InputError("Hunyuan3D-2 found no surface in frame 0's object crop; check the object mask "
                         "or use another object shape backend.")
    return _as_trimesh(outputs, "Hunyuan3D-2's pipeline")


def _as_trimesh(mesh, who: str):
    import trimesh

    if isinstance(mesh, trimesh.Scene):
        mesh = mesh.to_geometry() if hasattr(mesh, "to_geometry") else mesh.dump(concatenate=True)
    if not (hasattr(mesh, "vertices") and hasattr(mesh, "faces")):
        raise BackendUnavailable(f"{who} returned a {type(mesh).__name__} instead of a trimesh mesh; use a "
                                 "hy3dgen version whose pipeline returns trimesh meshes (output_type='trimesh').")
    if len(mesh.faces) == 0 or len(mesh.vertices) < 3:
        raise InputError("Hunyuan3D-2 made an empty mesh from frame 0's object crop; check the object mask "
                         "or use another object shape backend.")
    return mesh


def _limit_faces(mesh, max_faces: int | None):
    """Quadric decimation to ``max_faces`` by trimesh when it can (fast_simplification installed)."""
    if not max_faces or len(mesh.faces) <= max_faces:
        return mesh
    try:
        return mesh.simplify_quadric_decimation(face_count=int(max_faces))
    except ImportError:
        log.info("hunyuan3d: %d faces kept (max_faces %d needs fast_simplification or postprocess=True)",
                 len(mesh.faces), max_faces)
        return mesh


def _vertex_colors(mesh) -> np.ndarray | None:
    """(V, 3) uint8 vertex colours from vertex colours or a texture, else None."""
    visual = getattr(mesh, "visual", None)
    kind = getattr(visual, "kind", None)
    if kind is None:
        return None
    try:
        vc = np.asarray((visual if kind == "vertex" else visual.to_color()).vertex_colors)
    except Exception:  # a texture without an image or UVs: no colours
        return None
    return vc[:, :3].astype(np.uint8) if vc.ndim == 2 and vc.shape[0] == len(mesh.vertices) else None


def ray_rotation(camera: Camera, u: float, v: float) -> np.ndarray:
    """(3, 3) smallest rotation taking the optical axis (0, 0, 1) to the ray through pixel (u, v)."""
    d = np.array([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, 1.0])
    d /= np.linalg.norm(d)
    k = np.cross([0.0, 0.0, 1.0], d)
    s2, c = float(k @ k), float(d[2])
    if s2 < 1e-24:
        return np.eye(3)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + K + K @ K * ((1.0 - c) / s2)


def hunyuan_to_camera(camera: Camera | None = None, mask: np.ndarray | None = None,
                      ray_correction: bool = True) -> np.ndarray:
    """(3, 3) rotation from Hunyuan3D's canonical axes to the frame-0 camera's (see module doc):
    ``HUNYUAN_TO_OPENCV``, then turned towards the ray through the mask's bounding-box centre."""
    if not ray_correction or camera is None or mask is None or not np.any(mask):
        return HUNYUAN_TO_OPENCV.copy()
    ys, xs = np.nonzero(mask)
    u, v = (xs.min() + xs.max()) / 2.0, (ys.min() + ys.max()) / 2.0  # pixel centres
    return ray_rotation(camera, u, v) @ HUNYUAN_TO_OPENCV


def to_object_mesh(mesh, rotation: np.ndarray = HUNYUAN_TO_OPENCV) -> ObjectMesh:
    """A Hunyuan3D trimesh rotated by ``rotation``, centred at its bbox centre, longest half-extent 1."""
    mesh = _as_trimesh(mesh, "The mesh")
    V = np.asarray(mesh.vertices, np.float64) @ np.asarray(rotation, np.float64).T
    lo, hi = V.min(0), V.max(0)
    half = float((hi - lo).max()) / 2.0
    if not np.isfinite(half) or half <= 0.0:
        raise InputError("Hunyuan3D-2 made a mesh without extent from frame 0's object crop; check the "
                         "object mask or use another object shape backend.")
    V = (V - (lo + hi) / 2.0) / half
    return ObjectMesh(V, np.asarray(mesh.faces, np.int64), _vertex_colors(mesh), normalized=True)


def _generator(seed: int):
    import torch

    return torch.Generator().manual_seed(int(seed))


def mesh_from_hunyuan3d(frame0: Frame, camera: Camera, cfg: Hunyuan3DConfig | None = None, pipeline=None,
                        postprocessors: Sequence[Callable] | None = None, paint_pipeline=None) -> ObjectMesh:
    """Normalised object mesh generated by Hunyuan3D-2 from frame 0's masked object crop.

    ``pipeline`` (else :func:`load_pipeline`) is called with the documented arguments; the first mesh
    goes through ``postprocessors`` (else :func:`default_postprocessors`), a face limit, the paint
    pipeline when ``cfg.texture``, and :func:`to_object_mesh` with :func:`hunyuan_to_camera`.
    """
    cfg = cfg or Hunyuan3DConfig()
    image = object_crop(frame0, cfg)
    pipeline = pipeline if pipeline is not None else load_pipeline(cfg)
    outputs = pipeline(image=image, num_inference_steps=int(cfg.steps), guidance_scale=float(cfg.guidance_scale),
                       generator=_generator(cfg.seed), octree_resolution=int(cfg.octree_resolution),
                       num_chunks=int(cfg.num_chunks), output_type="trimesh")
    mesh = _first_mesh(outputs)
    for step in default_postprocessors(cfg) if postprocessors is None else postprocessors:
        mesh = _as_trimesh(step(mesh), "A Hunyuan3D-2 postprocessor")
    mesh = _limit_faces(mesh, cfg.max_faces)
    if cfg.texture:
        paint = paint_pipeline if paint_pipeline is not None else load_paint_pipeline(cfg)
        mesh = _as_trimesh(paint(mesh, image=image), "Hunyuan3D-2's paint pipeline")
    rotation = hunyuan_to_camera(camera, _mask_of(frame0), cfg.ray_correction)
    return to_object_mesh(mesh, rotation)
