"""recording.rrd: the input and the reconstruction over time, for the rerun viewer (`cari4d view`).

Entities (timelines ``frame`` = input frame index and ``time`` = seconds):

    world                      OpenCV axes (RDF: x right, y down, z forward), static: frame 0's
                               camera frame when the result has the camera's motion
                               (``camera_extrinsics_world``), else each frame's camera frame
    world/camera               the input camera (pinhole), static at the origin, or moved per frame
                               by the camera's motion
    world/camera/image         input colour (JPEG-compressed)
    world/camera/depth         input depth, metres (when the sequence has depth)
    world/camera/masks         input masks: 1 = object, 2 = human (when the sequence has masks)
    world/human                body mesh per frame
    world/object               object mesh (static, object frame) moved by a per-frame transform
    world/hands/left|right     hand marker point, green while in contact
    contacts/left|right        contact probability (scalar plot)
    object/visibility          fraction of the object not hidden (when present)

rerun-sdk is an optional dependency (``pip install 'cari4d[viz]'``).
"""

from __future__ import annotations

import os
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np

from cari4d.core.errors import BackendUnavailable, InputError
from cari4d.core.types import HOITrack
from cari4d.geometry.render import vertex_normals
from cari4d.viz._common import (
    CONTACT_COLOR, HUMAN_COLOR, OBJECT_COLOR, SIDES, body_is_stand_in, hand_positions, object_colors,
)
from cari4d.viz.frame_pass import body_normals, draw_frames

RECORDING_NAME = "recording.rrd"
_IDLE_HAND = (200, 200, 200)


def _import_rerun():
    try:
        import rerun as rr
    except ImportError as exc:
        if getattr(exc, "name", None) in ("rerun", "rerun_sdk"):
            raise BackendUnavailable("The rerun recording needs rerun-sdk, which is not installed: "
                                     "pip install 'cari4d[viz]'.") from None
        raise BackendUnavailable(f"rerun-sdk is installed but cannot be imported ({exc}); reinstall it "
                                 "with pip install 'cari4d[viz]' (numpy < 2 needs pyarrow < 26).") from None
    return rr


def write_rerun_recording(track: HOITrack, reader=None, path: str | Path = RECORDING_NAME, stride: int = 1,
                          fps: float | None = None, jpeg_quality: int = 85, depth: bool = False) -> Path:
    """Write the rerun recording of ``track`` (entities in the module docstring) and return its path.

    ``reader`` (a SequenceReader, or a list of Frames with ``.camera``) adds the input images,
    masks and the camera (and each frame's depth map with ``depth``: it is most of the file's size);
    without it only the 3D tracks and the contact plots are logged.
    Frames ``0, stride, ...`` of the track are logged. ``fps`` defaults to the camera's (else 30).
    The file is written under a temporary name and renamed when complete.
    """
    sink = RerunSink(path, getattr(reader, "camera", None), fps, jpeg_quality, depth, inputs=reader is not None)
    draw_frames([track], reader, [sink], stride)
    return Path(path)


class RerunSink:
    """recording.rrd as a frame sink (viz/frame_pass.py). The static entities come from the first
    piece of the track; times count from its first frame. Raises BackendUnavailable at
    construction when rerun-sdk is missing."""

    needs_masks = True

    def __init__(self, path: str | Path, camera=None, fps: float | None = None, jpeg_quality: int = 85,
                 depth: bool = False, inputs: bool = True):
        self.rr = _import_rerun()
        self.path, self.camera = Path(path), camera
        self.fps = fps or (camera.fps if camera is not None else 30.0)
        self.jpeg_quality, self.needs_depth, self.inputs = jpeg_quality, depth, inputs
        self._tmp = self.path.with_name(f".{self.path.name}.{uuid.uuid4().hex[:8]}.tmp")
        self._rec = self._first_frame = self._piece = None

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rec = self.rr.new_recording("cari4d", recording_id=str(uuid.uuid4()), make_default=False)
        self._rec.save(str(self._tmp))
        return self

    def start_piece(self, track: HOITrack) -> None:
        if self._first_frame is None:
            self._first_frame = int(track.frames[0])
            _log_static(self.rr, self._rec, track, self.camera if self.inputs else None)
        self._piece = (track, hand_positions(track), not body_is_stand_in(track), track.camera_to_world())

    def frame(self, i: int, frame, shared) -> None:
        rr, rec = self.rr, self._rec
        track, hands, body, to_world = self._piece
        h, o = track.human, track.object
        t = int(track.frames[i])
        # the reconstruction is in each frame's camera frame: under a moving camera it is carried
        # to the world, so that a resting object stays put and the camera moves instead
        M = np.eye(4) if to_world is None else to_world[i]
        R, tr = M[:3, :3], M[:3, 3]
        rec.set_time_sequence("frame", t)
        rec.set_time_seconds("time", (t - self._first_frame) / float(self.fps))
        if to_world is not None:
            rec.log("world/camera", rr.Transform3D(translation=tr, mat3x3=R))
        if frame is not None and self.inputs:
            _log_inputs(rr, rec, frame, self.jpeg_quality, self.needs_depth)
        if body:
            rec.log("world/human", rr.Mesh3D.from_fields(
                vertex_positions=np.asarray(h.vertices[i] @ R.T + tr, np.float32),
                vertex_normals=np.asarray(body_normals(shared, track, i) @ R.T, np.float32)))
        pose = M @ o.pose[i]
        rec.log("world/object", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        for s, side in enumerate(SIDES):
            p = float(track.contacts[i, s])
            rec.log(f"contacts/{side}", rr.Scalar(p))
            if np.isfinite(hands[i, s]).all():
                color = CONTACT_COLOR if p > 0.5 else _IDLE_HAND
                rec.log(f"world/hands/{side}", rr.Points3D((hands[i, s] @ R.T + tr)[None], colors=[color], radii=0.02))
        if o.visibility is not None:
            rec.log("object/visibility", rr.Scalar(float(o.visibility[i])))

    def __exit__(self, exc_type, *_) -> None:
        self._piece = None
        try:
            if exc_type is None:
                self._rec.flush(blocking=True)
            self.rr.disconnect(recording=self._rec)
            if exc_type is None:
                os.replace(self._tmp, self.path)
        finally:
            if self._tmp.exists():
                self._tmp.unlink()


def _log_static(rr, rec, track: HOITrack, camera) -> None:
    rec.log("world", rr.ViewCoordinates.RDF, static=True)
    if camera is not None:
        rec.log("world/camera", rr.Pinhole(image_from_camera=camera.K, width=camera.width, height=camera.height,
                                           camera_xyz=rr.ViewCoordinates.RDF), static=True)
        rec.log("world/camera/masks", rr.AnnotationContext(
            [(0, "background", (0, 0, 0)), (1, "object", OBJECT_COLOR), (2, "human", HUMAN_COLOR)]), static=True)
    o = track.object
    rec.log("world/object", rr.Mesh3D(vertex_positions=np.asarray(o.vertices, np.float32),
                                      triangle_indices=np.asarray(o.faces, np.uint32),
                                      vertex_normals=vertex_normals(o.vertices, o.faces),
                                      vertex_colors=object_colors(track)), static=True)
    # The body's triangles and colour never change: logged once, only positions/normals per frame.
    if not body_is_stand_in(track):
        rec.log("world/human", rr.Mesh3D.from_fields(triangle_indices=np.asarray(track.human.faces, np.uint32),
                                                     albedo_factor=(*HUMAN_COLOR, 255)), static=True)
    for side in SIDES:
        rec.log(f"contacts/{side}", rr.SeriesLine(name=f"{side} hand contact"), static=True)


def _log_inputs(rr, rec, frame, jpeg_quality: int, depth: bool) -> None:
    import cv2

    # OpenCV's JPEG encoder: half the CPU of rerun's own `Image.compress` (PIL), the same archetype.
    bgr = cv2.cvtColor(np.ascontiguousarray(frame.rgb, np.uint8), cv2.COLOR_RGB2BGR)
    _, jpeg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    rec.log("world/camera/image", rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg"))
    if depth and frame.depth is not None:
        # millimetres as uint16, like the input's depth PNGs: half the size of float32 metres
        mm = np.clip(np.nan_to_num(frame.depth) * 1000.0 + 0.5, 0, 65535).astype(np.uint16)
        rec.log("world/camera/depth", rr.DepthImage(mm, meter=1000.0))
    if frame.object_mask is not None or frame.human_mask is not None:
        labels = np.zeros(frame.rgb.shape[:2], np.uint8)
        if frame.human_mask is not None:
            labels[frame.human_mask] = 2
        if frame.object_mask is not None:
            labels[frame.object_mask] = 1  # the object is usually in front of the hands holding it
        rec.log("world/camera/masks", rr.SegmentationImage(labels))


def resolve_recording(path: str | Path) -> Path:
    """An output folder, its result.npz or a .rrd file -> the recording's path (written from the
    result, without input images, when only result.npz exists)."""
    path = Path(path)
    if path.suffix == ".rrd":
        if not path.is_file():
            raise InputError(f"Recording {path} does not exist; `cari4d run SEQ --out OUT` writes OUT/{RECORDING_NAME}.")
        return path
    folder = path if path.is_dir() else path.parent
    rrd = folder / RECORDING_NAME
    if rrd.is_file():
        return rrd
    result = path if path.suffix == ".npz" else folder / "result.npz"
    if not result.is_file():
        raise InputError(f"{path} holds neither {RECORDING_NAME} nor result.npz; give the output folder of "
                         "`cari4d run SEQ --out OUT`.")
    from cari4d.io.results import load_result

    return write_rerun_recording(load_result(result), None, rrd)


def _has_display() -> bool:
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def viewer_command(rrd: Path) -> list[str]:
    """The command that opens ``rrd`` in the rerun viewer shipped with rerun-sdk."""
    return [sys.executable, "-m", "rerun", str(rrd)]


def view_cli(path: str | Path) -> Path:
    """`cari4d view`: open the recording of an output folder in the rerun viewer; without a display,
    print how to open it elsewhere. Returns the recording's path."""
    _import_rerun()
    rrd = resolve_recording(path)
    if not _has_display():
        print(f"No display here. Copy {rrd} to a machine with one and run `rerun {rrd.name}` "
              f"(pip install 'cari4d[viz]'), or serve it to a browser: rerun --web-viewer {rrd}")
        return rrd
    subprocess.Popen(viewer_command(rrd), start_new_session=True)
    print(f"Opening {rrd} in the rerun viewer.")
    return rrd
