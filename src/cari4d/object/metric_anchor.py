"""The object's metric scale without object depth: the hands are the ruler (docs/monocular.md).

Silhouettes alone cannot tell a small near object from a large far one: scaling an object and
its translation by the same factor about the camera centre leaves its image unchanged. An
RGB-only track at a provisional scale is therefore exact up to one factor k for the whole video
(one camera, one rigid object), and the factor comes from where the object meets the metric body:

1. ``provisional_scale`` (frame 0, before tracking): the silhouette-registered depth of the mesh
   set to the depth of a hand touching the object in the image, else of the person's body (the
   object is being handled, so it is within an arm's reach or a step of the person; ~30 % off on
   our synthetic sequences, well inside what the tracker tolerates);
2. ``contact_factor`` (after tracking): in every frame where a hand's image falls on the tracked
   object's image, the ratio of the hand's metric depth to the object surface's depth at the
   hand's pixels; k is the median over those frames (robust to frames where the hand only passes
   in front of the object).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cari4d.core.types import Camera


@dataclass
class MetricAnchorConfig:
    # A hand touches the object's image where object surface samples project within this radius
    # (metres at the hand's depth) of the hand centre's pixel.
    contact_radius: float = 0.06
    min_samples: int = 15  # object samples near the hand for a frame to count
    min_frames: int = 5  # hand-frames needed; fewer keep the provisional scale
    max_factor: float = 2.0  # |log k| beyond log(max_factor) is implausible: keep the provisional scale
    # Object surface samples: at least this many per m^2 so that a hand-sized disc holds
    # min_samples on a large object too, between the two bounds
    sample_density: float = 4000.0
    sample_bounds: tuple[int, int] = (3000, 40000)
    seed: int = 0


def surface_samples(mesh, cfg: MetricAnchorConfig) -> np.ndarray:
    """(N, 3) object-frame surface samples for the hand ruler, N by the mesh's area."""
    from cari4d.geometry.sampling import sample_surface

    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces)
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=-1).sum()
    n = int(np.clip(area * cfg.sample_density, *cfg.sample_bounds))
    return sample_surface(v, f, n, seed=cfg.seed)[0]


def _radius_px(camera: Camera, radius: float, depth: float) -> float:
    """``radius`` metres at ``depth`` in pixels."""
    return radius * 0.5 * (camera.fx + camera.fy) / max(depth, 1e-3)


def _near_hand(points: np.ndarray, hand: np.ndarray, camera: Camera, radius: float) -> np.ndarray:
    """(N,) bool: camera-frame points whose pixel lies within ``radius`` metres (at the hand's
    depth) of the hand's pixel."""
    r_px = _radius_px(camera, radius, hand[2])
    uv = camera.project(points)
    return np.linalg.norm(uv - camera.project(hand[None])[0], axis=-1) < r_px


def hand_depth_ratios(poses: np.ndarray, samples: np.ndarray, hands: np.ndarray, camera: Camera,
                      cfg: MetricAnchorConfig, frames=None) -> np.ndarray:
    """(K,) hand depth / object depth at the hand's pixels, one per hand-frame whose hand falls on
    the object's image. poses (T, 4, 4) at the provisional scale, samples (N, 3) object frame,
    hands (T, 2, 3) metric hand centres (NaN where unknown); ``frames`` the frames to use."""
    out = []
    for t in (range(len(poses)) if frames is None else frames):
        pts = samples @ poses[t, :3, :3].T + poses[t, :3, 3]
        for hand in hands[t]:
            if not np.all(np.isfinite(hand)) or hand[2] <= 0:
                continue
            near = _near_hand(pts, hand, camera, cfg.contact_radius)
            if near.sum() >= cfg.min_samples:
                out.append(hand[2] / np.median(pts[near, 2]))
    return np.asarray(out, np.float64)


def contact_factor(poses: np.ndarray, samples: np.ndarray, hands: np.ndarray, camera: Camera,
                   cfg: MetricAnchorConfig, frames=None) -> tuple[float, dict]:
    """(k, info): the factor taking the provisional-scale track to metric, 1.0 with the reason in
    ``info["kept"]`` when too few hand-frames exist or the factor is implausible."""
    ratios = hand_depth_ratios(poses, samples, hands, camera, cfg, frames)
    info = {"hand_frames": int(len(ratios))}
    if len(ratios) < cfg.min_frames:
        info["kept"] = f"only {len(ratios)} hand-frames touch the object's image (need {cfg.min_frames})"
        return 1.0, info
    k = float(np.median(ratios))
    info["spread"] = float(np.subtract(*np.percentile(ratios, [75, 25])))
    if abs(np.log(k)) > np.log(cfg.max_factor):
        info["kept"] = f"factor {k:.2f} outside [1/{cfg.max_factor:g}, {cfg.max_factor:g}]"
        return 1.0, info
    return k, info


def anchor_depth(object_mask: np.ndarray, hands0: np.ndarray, person_depth0: float, camera: Camera,
                 cfg: MetricAnchorConfig) -> tuple[float, str]:
    """(depth, source) the object's depth in frame 0: of a hand on the object's mask, else the
    person's. hands0 (2, 3) metric hand centres, NaN where unknown."""
    from scipy.ndimage import distance_transform_edt

    dist = distance_transform_edt(~np.asarray(object_mask, bool))
    touching = []
    for hand in hands0:
        if not np.all(np.isfinite(hand)) or hand[2] <= 0:
            continue
        u, v = np.rint(camera.project(hand[None])[0]).astype(int)
        r_px = _radius_px(camera, cfg.contact_radius, hand[2])
        if 0 <= v < dist.shape[0] and 0 <= u < dist.shape[1] and dist[v, u] <= r_px:
            touching.append(hand[2])
    if touching:
        return float(np.median(touching)), "hand"
    return float(person_depth0), "person"


def provisional_scale(frame0, camera: Camera, mesh, generator, hands0: np.ndarray, person_depth0: float,
                      cfg: MetricAnchorConfig) -> tuple[float, dict]:
    """(scale, info) of a normalised mesh in frame 0 from its silhouette and the anchor depth.

    A first guess from the mask's size at the anchor depth brings the mesh near a plausible
    depth; the generator registers it on the silhouette (RGB only); scaling that registration
    about the camera centre until the mesh centre sits at the anchor depth keeps its image."""
    from cari4d.core.errors import InputError
    from cari4d.perception.object_pose import PoseObservation

    mask = np.asarray(frame0.object_mask, bool)
    anchor, source = anchor_depth(mask, hands0, person_depth0, camera, cfg)
    ys, xs = np.nonzero(mask)
    mask_diag = float(np.hypot(np.ptp(xs) + 1, np.ptp(ys) + 1))
    unit_diag = float(np.linalg.norm(np.ptp(np.asarray(mesh.vertices), axis=0)))
    guess = anchor * mask_diag / (0.5 * (camera.fx + camera.fy) * unit_diag)
    scaled = mesh.scaled(guess)
    obs = PoseObservation.from_frame(frame0, camera, use_depth=False)
    hyps = generator.register(obs, scaled)
    if len(hyps) == 0:
        raise InputError("The object could not be registered on frame 0's mask; check masks/object/000000.png "
                         "(it must cover the object) or give depth/.")
    centre = np.asarray(scaled.vertices).mean(0)
    z = float((hyps.poses[0][:3, :3] @ centre + hyps.poses[0][:3, 3])[2])
    scale = float(guess * anchor / max(z, 1e-6))
    return scale, {"anchor": source, "anchor_depth": anchor, "guess": guess, "registered_depth": z}
