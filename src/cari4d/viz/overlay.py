"""overlay.mp4: each input frame with the reconstruction drawn over it and a side view beside it.

Left half: the input frame, the body (blue) and the object (orange, whatever its own colours, so
that it stands out from the real one) rendered from the input camera and blended over it. Right
half: the same meshes (the object in its own colours) from a virtual camera that
orbits 90 degrees about the vertical (camera y) axis through the scene centre, at a distance that
keeps the whole track in view. Green dots mark the hands whose contact probability exceeds the
threshold, in both views.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cari4d.core.types import Camera, Frame, HOITrack
from cari4d.viz._common import (
    CONTACT_COLOR, HUMAN_COLOR, OBJECT_COLOR, body_is_stand_in, hand_positions, input_rgb, object_colors, pad_even,
    solid_colors,
)


@dataclass
class OverlayConfig:
    alpha: float = 0.6  # opacity of the rendered meshes over the input frame
    contact_threshold: float = 0.5  # a hand with contact probability above this gets a marker
    marker_radius_frac: float = 0.012  # marker radius as a fraction of the image diagonal
    side_angle_deg: float = 90.0  # orbit of the side camera about the vertical axis
    side_margin: float = 0.8  # the scene spans at most this fraction of the side view
    side_background: tuple[int, int, int] = (40, 40, 48)
    crf: int = 20  # H.264 quality (lower = better, larger)
    # libx264 "veryfast": 2.8x less encoding CPU than its default "medium" on our overlays, and no
    # larger at this crf (measured on the demo: 0.85 vs 2.41 s, 332 vs 480 kB for 60 frames).
    preset: str = "veryfast"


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
    """Draws filled dots with a dark rim at pixel positions uv (K, 2) (NaN rows skipped)."""
    from PIL import Image, ImageDraw

    pil = Image.fromarray(img)
    draw = ImageDraw.Draw(pil)
    for u, v in uv:
        if np.isfinite(u) and np.isfinite(v):
            draw.ellipse((u - radius, v - radius, u + radius, v + radius), fill=CONTACT_COLOR,
                         outline=(0, 0, 0), width=max(1, int(radius / 4)))
    return np.asarray(pil)


def _contact_uv(camera: Camera, hands: np.ndarray, contacts: np.ndarray, threshold: float) -> np.ndarray:
    """(2, 3) hand positions, (2,) probabilities -> (k, 2) pixel positions of the hands in contact."""
    on = (contacts > threshold) & np.isfinite(hands).all(-1) & (hands[:, 2] > 1e-6)
    return camera.project(hands[on]) if on.any() else np.zeros((0, 2))


def _composite(base: np.ndarray, rendered, alpha: float) -> np.ndarray:
    fg = rendered.foreground[0][..., None]
    mix = (1.0 - alpha) * base.astype(np.float32) + alpha * rendered.rgb[0].astype(np.float32)
    return np.where(fg, mix.round().astype(np.uint8), base)


def overlay_frame(camera: Camera, rgb: np.ndarray, human_vertices: np.ndarray, human_faces: np.ndarray,
                  object_vertices: np.ndarray, object_faces: np.ndarray, object_rgb: np.ndarray,
                  hands: np.ndarray, contacts: np.ndarray, view: SideView,
                  cfg: OverlayConfig | None = None, body: bool = True) -> np.ndarray:
    """One overlay frame (H, 2W, 3) uint8 (before even-size padding).

    human_vertices (V, 3) and object_vertices (M, 3) camera frame; object_rgb (M, 3) uint8 (the side view's);
    hands (2, 3) left/right marker points; contacts (2,) probabilities; ``body`` False leaves the
    body out (the arm-only stand-in), markers kept.
    """
    from cari4d.geometry.render import MeshInstance, render

    cfg = cfg or OverlayConfig()
    H, W = camera.height, camera.width
    radius = max(2.0, cfg.marker_radius_frac * float(np.hypot(H, W)))
    human_rgb = solid_colors(len(human_vertices), HUMAN_COLOR)
    # Over the input the object is tinted in one colour: in its own colours a misplaced object
    # would blend into the real one and the alignment could not be judged.
    tinted = [MeshInstance(human_vertices, human_faces, human_rgb),
              MeshInstance(object_vertices, object_faces, solid_colors(len(object_vertices), OBJECT_COLOR))]
    meshes = [tinted[0], MeshInstance(object_vertices, object_faces, object_rgb)]
    if not body:
        tinted, meshes = tinted[1:], meshes[1:]
    maps = ("instance", "rgb")  # the only maps an overlay reads
    front = _composite(np.asarray(rgb, np.uint8), render(camera, tinted, smooth=True, maps=maps), cfg.alpha)
    front = _markers(front, _contact_uv(camera, hands, contacts, cfg.contact_threshold), radius)
    side_meshes = [MeshInstance(view.apply(m.vertices), m.faces, m.vertex_colors) for m in meshes]
    side_r = render(camera, side_meshes, smooth=True, maps=maps)
    side = np.where(side_r.foreground[0][..., None], side_r.rgb[0],
                    np.asarray(cfg.side_background, np.uint8)).astype(np.uint8)
    side = _markers(side, _contact_uv(camera, view.apply(hands), contacts, cfg.contact_threshold), radius)
    return np.concatenate([front, side], axis=1)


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
    picks = np.arange(0, track.num_frames, max(1, int(stride)))

    def counted(done: int, _total: int) -> None:
        if progress is not None:
            progress(done, len(picks))

    return write_overlay_chunks([track], reader, path, stride, counted, cfg, camera)


def write_overlay_chunks(chunks: Iterable[HOITrack], reader, path: str | Path, stride: int = 1,
                         progress: Callable[[int, int], None] | None = None, cfg: OverlayConfig | None = None,
                         camera: Camera | None = None) -> Path:
    """overlay.mp4 of a track given in consecutive pieces (a long video's, run/stitch.py), each
    piece in memory only while it is drawn: frames whose position in the whole track is a
    multiple of ``stride``; the side view is placed from the first piece and kept.
    ``progress(done, None)`` after each written frame."""
    from itertools import chain

    from cari4d.io.video import VideoWriter

    chunks = iter(chunks)
    first = next(chunks)
    chunks = chain([first], chunks)
    cfg = cfg or OverlayConfig()
    camera = camera or reader.camera
    path = Path(path)
    stride = max(1, int(stride))
    # One side camera for the whole track so that the side view does not jitter.
    picks = np.arange(0, first.num_frames, stride)
    scene = np.concatenate([first.human.vertices[picks, ::7].reshape(-1, 3),
                            first.object.posed_vertices()[picks].reshape(-1, 3)])
    view = side_view(camera, scene, cfg.side_angle_deg, cfg.side_margin)
    del first, scene  # the first piece is held only until it is drawn
    tmp = path.with_name(path.stem + ".partial" + path.suffix)
    try:
        with VideoWriter(tmp, fps=camera.fps / stride, crf=cfg.crf, preset=cfg.preset) as writer:
            done = seen = 0
            for track in chunks:
                obj, hands = track.object, hand_positions(track)
                body, obj_rgb = not body_is_stand_in(track), object_colors(track)
                for i in range((-seen) % stride, track.num_frames, stride):
                    rgb = input_rgb(reader, int(track.frames[i]))
                    img = overlay_frame(camera, rgb, track.human.vertices[i], track.human.faces,
                                        obj.posed_vertices(i), obj.faces, obj_rgb, hands[i], track.contacts[i], view,
                                        cfg, body=body)
                    writer.write(pad_even(img))
                    done += 1
                    if progress is not None:
                        progress(done, None)
                seen += track.num_frames
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
