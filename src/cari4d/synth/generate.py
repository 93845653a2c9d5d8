"""Synthetic sequence generator: object + scripted interaction + camera -> sequence folder with GT.

Writes the sequence folder layout of docs/formats.md via ``cari4d.io.sequence.write_sequence``: rgb/, depth/
(the simulated monocular estimate by default, or the true depth), masks/object, masks/human,
object_mesh.ply, camera.json, and gt/gt.npz (result schema, per-frame visibility under the schema key
``object_visibility`` from ``ObjectTrack.visibility``; extras:
``interaction``, ``object_family``, ``depth_scale``, ``depth_offset``) plus gt/depth/ (true depth).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from cari4d.synth.appearance import SensorConfig
from cari4d.synth.motion import FAMILY_INTERACTIONS, MotionConfig
from cari4d.synth.objects import FAMILIES
from cari4d.synth.render import CameraConfig, DepthNoiseConfig, MaskNoiseConfig

# Bumped whenever the generator's output changes for a given seed (recorded in gt/gt.npz).
GENERATOR_VERSION = 2


@dataclass
class SynthConfig:
    camera: CameraConfig = field(default_factory=CameraConfig)
    depth_noise: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)
    mask_noise: MaskNoiseConfig = field(default_factory=MaskNoiseConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    body_chunk: int = 50  # frames skinned per batch


_BODY = {}


def _body_model():
    from cari4d.body import load_body_model

    if "anny" not in _BODY:
        _BODY["anny"] = load_body_model("anny")
    return _BODY["anny"]


def _to_camera_params(body, params_w, ext: np.ndarray):
    """World-frame BodyParams -> camera-frame BodyParams for (T, 4, 4) world->camera ``ext``."""
    import roma
    import torch

    from cari4d.body.base import BodyParams

    R = torch.as_tensor(ext[:, :3, :3], dtype=body.dtype)
    t = torch.as_tensor(ext[:, :3, 3], dtype=body.dtype)
    Rg = roma.rotvec_to_rotmat(params_w.global_orient)
    go = roma.rotmat_to_rotvec(R @ Rg)
    tr = (R @ params_w.transl[..., None])[..., 0] + t
    return BodyParams(go, params_w.body_pose, params_w.shape, tr, params_w.hand_pose)


def _apply(P: np.ndarray, v: np.ndarray) -> np.ndarray:
    return v @ P[:3, :3].T + P[:3, 3]


def build_scene(frames: int, seed: int, family: str | None, interaction: str | None,
                cfg: SynthConfig):
    """Everything but the pixels: object, motion, camera, camera-frame GT arrays."""
    from cari4d.synth.appearance import Lighting, Sensor
    from cari4d.synth.motion import animate
    from cari4d.synth.objects import make_object
    from cari4d.synth.people import draw_shape
    from cari4d.synth.render import Background, place_camera

    rng = np.random.default_rng(seed)
    fam = family or str(rng.choice(FAMILIES))
    inter = interaction or str(rng.choice(FAMILY_INTERACTIONS[fam]))
    obj = make_object(fam, rng)
    body = _body_model()
    shape, stature = draw_shape(body, rng)
    mot = animate(obj, body, inter, frames, rng, replace(cfg.motion, fps=cfg.camera.fps), shape=shape)
    # Camera looks at the middle of the person's and the object's path at the grasp.
    obj_c = mot.object_pose[:, :3, 3]
    pel = mot.joints[:, 0]
    centre = np.r_[0.5 * (obj_c[:, :2].mean(0) + pel[:, :2].mean(0)), 0.0]
    d0 = obj_c[0, :2] - pel[0, :2]
    facing = float(np.arctan2(d0[1], d0[0]))  # the person initially faces the object
    held = np.flatnonzero(mot.contacts.any(1))
    focus = obj_c[held].mean(0) if len(held) else obj_c.mean(0)
    cam, ext, cam_motion = place_camera(rng, centre, facing, frames, cfg.camera, focus)
    eye = -ext[0, :3, :3].T @ ext[0, :3, 3]
    look = np.arctan2(centre[1] - eye[1], centre[0] - eye[0])
    background = Background.draw(rng, centre, float(look))
    statics = list(mot.statics)
    params_c = _to_camera_params(body, mot.body_params, ext)
    obj_pose_c = ext @ mot.object_pose
    from cari4d.synth.render import clothing_colors

    body_cols = clothing_colors(body.vertex_part_labels(), list(body.part_names), rng)
    return dict(rng=rng, family=fam, interaction=inter, obj=obj, body=body, motion=mot, camera=cam,
                ext=ext, statics=statics, background=background, params_c=params_c, obj_pose_c=obj_pose_c,
                body_colors=body_cols, stature=stature, camera_motion=cam_motion, view=cfg.camera.view,
                lighting=Lighting.draw(rng), sensor=Sensor.draw(rng, cfg.sensor))


def generate_sequence(out_dir, frames: int = 150, seed: int = 0, family: str | None = None,
                      interaction: str | None = None, width: int = 640, height: int = 480,
                      depth: str = "estimate", imperfect_masks: bool = False,
                      progress: Callable[[int, int], None] | None = None,
                      cfg: SynthConfig | None = None, template: str = "normalized",
                      view: str | None = None) -> Path:
    """Generate one synthetic sequence folder at ``out_dir``; deterministic per ``seed``.

    ``depth``: ``"estimate"`` writes the simulated monocular estimate to depth/ (true depth always
    goes to gt/depth/), ``"true"`` writes the true depth to depth/. ``template``: what goes to
    object_mesh.ply — ``"normalized"`` (default: the object scaled so that its longest half-extent
    is 1, as an image-to-3D model would give it, so the metric scale must be recovered),
    ``"metric"`` (the true mesh) or ``"none"`` (no template: the object is built from frame 0).
    ``view`` ("full", "upper", "arm"; default the config's) frames the whole person, the upper
    body or only the hand and the object. ``progress(done, total)`` is called after every frame.
    """
    from cari4d.geometry.render import render_object_poses
    from cari4d.io.images import write_depth
    from cari4d.io.results import save_result
    from cari4d.io.sequence import write_sequence
    from cari4d.synth.render import DepthNoise, estimate_depth, perturb_mask
    from cari4d.core.types import Frame

    if depth not in ("estimate", "true"):
        raise ValueError(f"depth must be 'estimate' or 'true', got {depth!r}")
    if template not in ("normalized", "metric", "none"):
        raise ValueError(f"template must be 'normalized', 'metric' or 'none', got {template!r}")

    cfg = cfg or SynthConfig()
    cfg = replace(cfg, camera=replace(cfg.camera, width=int(width), height=int(height),
                                      view=view or cfg.camera.view))
    sc = build_scene(frames, seed, family, interaction, cfg)
    rng, obj, body, cam, ext = sc["rng"], sc["obj"], sc["body"], sc["camera"], sc["ext"]
    T = frames
    noise = DepthNoise.draw(rng, cfg.depth_noise)
    noise_rng = np.random.default_rng([seed, 1])
    mask_rng = np.random.default_rng([seed, 2])
    sensor_rng = np.random.default_rng([seed, 3])
    light, sensor = sc["lighting"], sc["sensor"]
    out_dir = Path(out_dir)

    verts, joints = _skin(body, sc["params_c"], T, cfg.body_chunk)
    obj_pose = sc["obj_pose_c"]
    # Visibility: visible object pixels over the pixels of the object rendered alone.
    alone = render_object_poses(cam, obj.vertices, obj.faces, obj_pose, maps=("instance",)).instance == 0
    n_alone = alone.reshape(T, -1).sum(1)
    visibility = np.zeros(T)

    moving = not np.allclose(ext, ext[:1])

    def frame_iter():
        previous = None
        for t in range(T):
            r = _render_scene(sc, t, verts[t])
            hm, om = r.instance[0] == 0, r.instance[0] == 1
            visibility[t] = om.sum() / max(n_alone[t], 1)
            if t == 0 or moving:
                bg = sc["background"].render(cam, ext[t], light)
            fg = r.instance[0] >= 0
            clean = np.where(fg[..., None], r.rgb[0], bg[0])
            rgb = sensor.apply(clean, previous, sensor_rng)
            previous = clean
            d_true = np.where(fg, r.depth[0], bg[1])
            write_depth(out_dir / "gt" / "depth" / f"{t:06d}.png", d_true)
            d_out = d_true if depth == "true" else estimate_depth(d_true, noise, cfg.depth_noise, noise_rng)
            if imperfect_masks:
                hm = perturb_mask(hm, cfg.mask_noise, mask_rng)
                om = perturb_mask(om, cfg.mask_noise, mask_rng)
                if t > 0 and mask_rng.random() < cfg.mask_noise.miss_prob:
                    om = np.zeros_like(om)
            if progress is not None:
                progress(t + 1, T)
            yield Frame(t, rgb, d_out.astype(np.float32), om, hm)

    write_sequence(out_dir, cam, frame_iter(), gt=None, object_mesh=_template_mesh(obj, template))
    save_result(out_dir / "gt" / "gt.npz", _ground_truth(sc, verts, joints, visibility, noise, depth))
    return out_dir


def _render_scene(sc: dict, t: int, vertices: np.ndarray):
    """Frame ``t`` of the person (camera-frame ``vertices``), the object and the static props under
    the scene's light: a RenderOutput (instance 0 = person, 1 = object)."""
    from cari4d.geometry.render import MeshInstance, render

    obj, light = sc["obj"], sc["lighting"]
    meshes = [MeshInstance(vertices, sc["body"].faces, sc["body_colors"]),
              MeshInstance(_apply(sc["obj_pose_c"][t], obj.vertices), obj.faces, obj.vertex_colors)]
    for v, f, c in sc["statics"]:
        meshes.append(MeshInstance(_apply(sc["ext"][t], v), f, c))
    return render(sc["camera"], meshes, smooth=True, maps=("instance", "depth", "rgb"), ambient=light.ambient,
                  light=(light.direction, light.intensity))


def _skin(body, params, T: int, chunk: int):
    """(vertices (T, V, 3) float32, joints (T, J, 3) float64) of every frame, skinned in chunks."""
    import torch

    verts, joints = [], []
    with torch.no_grad():
        for s in range(0, T, chunk):
            o = body.forward(params.frames(slice(s, s + chunk)), vertices=True)
            verts.append(o.vertices.numpy().astype(np.float32))
            joints.append(o.joints.double().numpy())
    return np.concatenate(verts), np.concatenate(joints)


def _template_mesh(obj, template: str):
    """The object_mesh.ply of the sequence (None for ``template="none"``)."""
    import trimesh

    if template == "none":
        return None
    half = float((obj.vertices.max(0) - obj.vertices.min(0)).max() / 2)
    tpl_vertices = obj.vertices / half if template == "normalized" else obj.vertices
    return trimesh.Trimesh(tpl_vertices, obj.faces, vertex_colors=obj.vertex_colors, process=False)


def _ground_truth(sc: dict, verts, joints, visibility, noise, depth: str):
    """gt/gt.npz's track: the scene's object and body in the camera frame, contacts and the extras."""
    from cari4d.core.types import HOITrack, HumanTrack, ObjectTrack

    obj, body, mot = sc["obj"], sc["body"], sc["motion"]
    return HOITrack(
        frames=np.arange(len(verts)),
        object=ObjectTrack(obj.vertices, obj.faces, sc["obj_pose_c"], visibility=visibility.copy(),
                           vertex_colors=obj.vertex_colors, symmetry=obj.symmetry),
        human=HumanTrack(verts, body.faces, joints, list(body.joint_names), body.name,
                         params=body.params_to_numpy(sc["params_c"])),
        contacts=mot.contacts.astype(np.float64),
        extras={"interaction": np.asarray(sc["interaction"]),
                "object_family": np.asarray(sc["family"]), "depth_scale": np.asarray(noise.scale),
                "depth_offset": np.asarray(noise.offset), "hand_object_distance": mot.hand_dist,
                "camera_extrinsics_world": sc["ext"], "depth_source": np.asarray(depth),
                "camera_motion": np.asarray(sc["camera_motion"]), "camera_view": np.asarray(sc["view"]),
                "stature_m": np.asarray(sc["stature"]), "generator_version": np.asarray(GENERATOR_VERSION)},
    )


# Fixed benchmark split: every family and every interaction appears; seeds fixed. Generator
# version 2 (recorded motion, photographs, varied people, cameras and sensors) added 12 and 13.
SPLITS: dict[str, list[dict]] = {
    "synth-bench": [
        {"name": f"{i:02d}_{fam}_{inter}", "seed": 1000 + i, "family": fam, "interaction": inter,
         "frames": 150}
        for i, (fam, inter) in enumerate([
            ("box", "lift_carry"), ("crate", "lift_carry"), ("bottle", "one_hand"), ("bag", "one_hand"),
            ("stool", "rotate"), ("chair", "push"), ("table", "push"), ("board", "lift_carry"),
            ("ball", "one_hand"), ("bucket", "lift_carry"), ("irregular", "rotate"), ("box", "push"),
        ])
    ] + [
        # Partial views: only the upper body, or only the arm and the object, in the frame.
        {"name": "12_box_lift_carry_upper", "seed": 1012, "family": "box", "interaction": "lift_carry",
         "frames": 150, "view": "upper"},
        {"name": "13_bottle_one_hand_arm", "seed": 1013, "family": "bottle", "interaction": "one_hand",
         "frames": 150, "view": "arm"},
    ] + [
        # Turns (issue "Object rotation"): held in both hands and turned 90-180 degrees in 1-2 s
        # about the axis between them; 240 frames so that the turn fits after the lift.
        {"name": f"{i}_{fam}_turn", "seed": 1000 + i, "family": fam, "interaction": "turn", "frames": 240}
        for i, fam in ((14, "box"), (15, "crate"), (16, "irregular"))
    ],
    # Half turns of near-symmetric objects (issue "Object rotation"): after exactly 180 degrees
    # about the grasp axis a box's silhouette is its unturned one, so only texture and the track
    # through the turn tell the two apart.
    "synth-flip": [
        {"name": f"{i:02d}_{fam}_flip", "seed": 2000 + i, "family": fam, "interaction": "turn", "frames": 240,
         "turn_deg": 180.0}
        for i, fam in ((0, "box"), (1, "crate"), (2, "board"))
    ],
}


def generate_spec(spec: dict, out_dir, progress: Callable[[int, int], None] | None = None, **kwargs) -> Path:
    """Generate the sequence of one split entry ``spec`` (its seed, family, interaction, frames and,
    where it has them, view and turn angle) at ``out_dir``."""
    kw = {"frames": spec["frames"], **kwargs}
    if "view" in spec:
        kw["view"] = spec["view"]
    if "turn_deg" in spec:
        cfg = kw.get("cfg") or SynthConfig()
        kw["cfg"] = replace(cfg, motion=replace(cfg.motion, turn_deg=float(spec["turn_deg"])))
    return generate_sequence(out_dir, seed=spec["seed"], family=spec["family"], interaction=spec["interaction"],
                             progress=progress, **kw)


def generate_split(name: str, out_dir, progress: Callable[[str, int, int], None] | None = None,
                   **kwargs) -> list[Path]:
    """Generate every sequence of split ``name`` into ``out_dir/<sequence name>``."""
    if name not in SPLITS:
        raise ValueError(f"unknown split {name!r}; available: {', '.join(SPLITS)}")
    return [generate_spec(spec, Path(out_dir) / spec["name"],
                          None if progress is None else (lambda d, n, s=spec["name"]: progress(s, d, n)), **kwargs)
            for spec in SPLITS[name]]
