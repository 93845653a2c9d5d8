"""overlay.mp4: each input frame with the reconstruction drawn over it and a side view beside it.

Left half: the input frame, the body (blue) and the object (orange, whatever its own colours, so
that it stands out from the real one) rendered from the input camera and blended over it. Right
half: the same meshes (the object in its own colours) from a virtual camera that
orbits 90 degrees about the vertical (camera y) axis through the scene centre, at a distance that
keeps the whole track in view. Green rings mark the hands whose contact probability exceeds the
threshold, in both views; the hand stays visible inside them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cari4d.core.types import Camera, Frame, HOITrack
from cari4d.viz._common import (
    CONTACT_COLOR, HUMAN_COLOR, OBJECT_COLOR, body_is_stand_in, hand_positions, object_colors, pad_even,
    solid_colors,
)
from cari4d.viz.frame_pass import body_normals, draw_frames


@dataclass
class OverlayConfig:
    alpha: float = 0.6  # opacity of the rendered meshes over the input frame
    contact_threshold: float = 0.5  # a hand with contact probability above this gets a marker
    marker_radius_frac: float = 0.02  # marker ring radius as a fraction of the image diagonal
    side_angle_deg: float = 90.0  # orbit of the side camera about the vertical axis
    side_margin: float = 0.8  # the scene spans at most this fraction of the side view
    side_background: tuple[int, int, int] = (40, 40, 48)
    # The side view is drawn at this fraction of the frame's size and enlarged: it is there to
    # judge depth, not detail, and at half size its rays cost a quarter.
    side_scale: float = 0.5
    # libx264 "superfast" at crf 23 against "veryfast" at crf 20 on 90 overlay frames (640 x 480
    # input): 7.4 against 10.9 ms of CPU per frame, 447 against 389 kB, PSNR 40.8 against 41.0 dB.
    crf: int = 23  # H.264 quality (lower = better, larger)
    preset: str = "superfast"


@dataclass(frozen=True)
class SideView:
    """A rigid map of camera-frame points into the side camera's frame: X' = R (X - c) + o."""

    R: np.ndarray  # (3, 3)
    centre: np.ndarray  # (3,) scene centre c
    offset: np.ndarray  # (3,) where the centre lands in the side camera frame

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) -> (..., 3)"""
        return (np.asarray(points, np.float64) - self.centre) @ self.R.T + self.offset


def side_view(camera: Camera, points: np.ndarray, angle_deg: float = 90.0, margin: float = 0.8) -> SideView:
    """The side camera for a scene whose points (N, 3) (camera frame, the whole track) must stay in
    view: rotate by ``angle_deg`` about the camera's y axis through the points' centre, then move
    the centre onto the optical axis at the depth where every rotated point projects inside
    ``margin`` of the image."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(1)]
    lo, hi = pts.min(0), pts.max(0)
    c = 0.5 * (lo + hi)
    a = np.radians(angle_deg)
    R = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    q = (pts - c) @ R.T
    # |x| fx / (D + z) <= margin W / 2  <=>  D >= |x| fx / (margin W / 2) - z (same for y).
    need_x = np.abs(q[:, 0]) * camera.fx / (0.5 * margin * camera.width) - q[:, 2]
    need_y = np.abs(q[:, 1]) * camera.fy / (0.5 * margin * camera.height) - q[:, 2]
    near = 0.05 + np.max(-q[:, 2])  # every point stays in front of the camera
    D = float(max(need_x.max(), need_y.max(), near, c[2]))
    return SideView(R, c, np.array([0.0, 0.0, D]))


def _markers(img: np.ndarray, uv: np.ndarray, radius: float) -> np.ndarray:
    """Draws a green ring with dark edges around each pixel position uv (K, 2) (NaN rows skipped), in
    place. A ring rather than a dot, so that the hand and the grasp stay visible inside the marker.
    Each ring is drawn by PIL on its own patch of the image: converting the whole frame to PIL and
    back cost more than the rest of the compositing."""
    from PIL import Image, ImageDraw

    H, W = img.shape[:2]
    width = max(2, int(round(radius / 4)))
    pad = int(np.ceil(radius)) + 2
    for u, v in uv:
        if not (np.isfinite(u) and np.isfinite(v)):
            continue
        x0, y0 = max(0, int(np.floor(u)) - pad), max(0, int(np.floor(v)) - pad)
        x1, y1 = min(W, int(np.floor(u)) + pad + 1), min(H, int(np.floor(v)) + pad + 1)
        if x1 <= x0 or y1 <= y0:
            continue
        patch = Image.fromarray(np.ascontiguousarray(img[y0:y1, x0:x1]))
        draw = ImageDraw.Draw(patch)
        box = (u - x0 - radius, v - y0 - radius, u - x0 + radius, v - y0 + radius)
        draw.ellipse(box, outline=(0, 0, 0), width=width + 2)  # the dark edges: visible on any input
        draw.ellipse((box[0] + 1, box[1] + 1, box[2] - 1, box[3] - 1), outline=CONTACT_COLOR, width=width)
        img[y0:y1, x0:x1] = np.asarray(patch)
    return img


def _contact_uv(camera: Camera, hands: np.ndarray, contacts: np.ndarray, threshold: float) -> np.ndarray:
    """(2, 3) hand positions, (2,) probabilities -> (k, 2) pixel positions of the hands in contact."""
    on = (contacts > threshold) & np.isfinite(hands).all(-1) & (hands[:, 2] > 1e-6)
    return camera.project(hands[on]) if on.any() else np.zeros((0, 2))


def _composite(base: np.ndarray, rendered, alpha: float) -> np.ndarray:
    """The rendering blended over ``base`` where it has a surface."""
    import cv2

    out = base.copy()
    # OpenCV's blend and masked copy: the same pixels as NumPy's, a twentieth of the time.
    mixed = cv2.addWeighted(base, 1.0 - alpha, rendered.rgb[0], alpha, 0.0)
    cv2.copyTo(mixed, rendered.foreground[0].view(np.uint8), out)
    return out


def _scaled(camera: Camera, scale: float) -> Camera:
    """The camera's whole image at ``scale`` of its size."""
    if scale >= 1.0:
        return camera
    size = (max(1, round(camera.height * scale)), max(1, round(camera.width * scale)))
    return camera.crop((0, 0, camera.width, camera.height), size)


def overlay_frame(camera: Camera, rgb: np.ndarray, human_vertices: np.ndarray, human_faces: np.ndarray,
                  object_vertices: np.ndarray, object_faces: np.ndarray, object_rgb: np.ndarray,
                  hands: np.ndarray, contacts: np.ndarray, view: SideView,
                  cfg: OverlayConfig | None = None, body: bool = True,
                  human_normals: np.ndarray | None = None) -> np.ndarray:
    """One overlay frame (H, 2W, 3) uint8 (before even-size padding).

    human_vertices (V, 3) and object_vertices (M, 3) camera frame; object_rgb (M, 3) uint8 (the side view's);
    hands (2, 3) left/right marker points; contacts (2,) probabilities; ``body`` False leaves the
    body out (the arm-only stand-in), markers kept; ``human_normals`` (V, 3) the body's vertex
    normals when the caller has them.
    """
    import cv2

    from cari4d.geometry.render import MeshInstance, View, render_views

    cfg = cfg or OverlayConfig()
    H, W = camera.height, camera.width
    radius = max(4.0, cfg.marker_radius_frac * float(np.hypot(H, W)))
    # Over the input the object is tinted in one colour: in its own colours a misplaced object
    # would blend into the real one and the alignment could not be judged. The side view shows
    # its own colours.
    meshes = [MeshInstance(human_vertices, human_faces, solid_colors(len(human_vertices), HUMAN_COLOR),
                           human_normals),
              MeshInstance(object_vertices, object_faces, solid_colors(len(object_vertices), OBJECT_COLOR))]
    if not body:
        meshes = meshes[1:]
    side_colors = np.concatenate([m.vertex_colors for m in meshes[:-1]] + [object_rgb])
    side_view = View(_scaled(camera, cfg.side_scale), view.R, view.offset - view.R @ view.centre, side_colors)
    front_r, side_r = render_views([View(camera), side_view], meshes, smooth=True, maps=("instance", "rgb"))
    front = _composite(np.ascontiguousarray(rgb, np.uint8), front_r, cfg.alpha)
    front = _markers(front, _contact_uv(camera, hands, contacts, cfg.contact_threshold), radius)
    side = np.broadcast_to(np.asarray(cfg.side_background, np.uint8), side_r.rgb[0].shape).copy()
    cv2.copyTo(side_r.rgb[0], side_r.foreground[0].view(np.uint8), side)
    if side.shape[:2] != (H, W):
        side = cv2.resize(side, (W, H), interpolation=cv2.INTER_LINEAR)
    side = _markers(side, _contact_uv(camera, view.apply(hands), contacts, cfg.contact_threshold), radius)
    return np.concatenate([front, side], axis=1)


class OverlaySink:
    """overlay.mp4 as a frame sink (viz/frame_pass.py): frames are drawn as they come; the side
    camera is placed from the first piece and kept, so that the side view does not jitter. The
    video is written under a temporary name and renamed when complete. ``keep``: which video frames
    (0, 1, ... in the order drawn) to keep in ``stills`` (the report shows them)."""

    needs_masks = False
    needs_depth = False

    def __init__(self, path: str | Path, camera: Camera, stride: int = 1, cfg: OverlayConfig | None = None,
                 keep=()):
        self.path, self.camera, self.cfg = Path(path), camera, cfg or OverlayConfig()
        self.stride = max(1, int(stride))
        self.keep, self.stills, self._drawn = {int(k) for k in keep}, {}, 0
        self._tmp = self.path.with_name(self.path.stem + ".partial" + self.path.suffix)
        self._writer = self._view = self._piece = None

    def __enter__(self):
        from cari4d.io.video import VideoWriter

        self._writer = VideoWriter(self._tmp, fps=self.camera.fps / self.stride, crf=self.cfg.crf,
                                   preset=self.cfg.preset)
        return self

    def start_piece(self, track: HOITrack) -> None:
        if self._view is None:
            picks = np.arange(0, track.num_frames, self.stride)
            scene = np.concatenate([track.human.vertices[picks, ::7].reshape(-1, 3),
                                    track.object.posed_vertices()[picks].reshape(-1, 3)])
            self._view = side_view(self.camera, scene, self.cfg.side_angle_deg, self.cfg.side_margin)
        self._piece = (track, hand_positions(track), not body_is_stand_in(track), object_colors(track))

    def frame(self, i: int, frame: Frame | None, shared) -> None:
        track, hands, body, obj_rgb = self._piece
        obj = track.object
        normals = body_normals(shared, track, i) if body else None
        img = overlay_frame(self.camera, frame.rgb, track.human.vertices[i], track.human.faces, obj.posed_vertices(i),
                            obj.faces, obj_rgb, hands[i], track.contacts[i], self._view, self.cfg, body=body,
                            human_normals=normals)
        img = pad_even(img)
        self._writer.write(img)
        if self._drawn in self.keep:
            self.stills[self._drawn] = img
        self._drawn += 1

    def __exit__(self, exc_type, *_) -> None:
        self._piece = None
        try:
            self._writer.close()
            if exc_type is None:
                self._tmp.replace(self.path)
        finally:
            self._tmp.unlink(missing_ok=True)


def write_overlay_video(track: HOITrack, reader: Sequence[Frame], path: str | Path, stride: int = 1,
                        progress: Callable[[int, int], None] | None = None,
                        cfg: OverlayConfig | None = None, camera: Camera | None = None) -> Path:
    """Write overlay.mp4: frames ``0, stride, 2*stride, ...`` of the track, each (H', 2W') with H', 2W'
    the frame size rounded up to even, at ``fps / stride`` frames per second.

    ``reader[track.frames[i]]`` must give the input Frame of track frame i (a SequenceReader or a
    list of Frames); the camera is ``reader.camera`` unless given. ``progress(done, total)`` is
    called after each written frame. The file is written to a temporary name and renamed, so an
    interrupted call leaves no half-written video.
    """
    total = len(range(0, track.num_frames, max(1, int(stride))))
    sink = OverlaySink(path, camera or reader.camera, stride, cfg)
    draw_frames([track], reader, [sink], stride, None if progress is None else lambda done: progress(done, total))
    return Path(path)
