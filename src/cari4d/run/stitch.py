"""One result from a long video's windows (run/windows.py): cross-faded over each overlap and
streamed key by key into ``OUT/result.npz``, then one ``OUT/overlay.mp4``; at most two windows'
arrays are in memory at a time.

Over an overlap of n frames the later window's weight rises linearly, (i + 1) / (n + 1) at its
i-th frame: rotations (the object's, the body's joints) are interpolated on the sphere,
everything else that is a number linearly, and flags are taken from the window that weighs more
(an object pose is reliable only where both windows call it so). The body's meshes and joints of
those frames are re-skinned from the blended parameters, so that they stay what the body model
gives for ``body_params_*``.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
from numpy.lib import format as npy

from cari4d.core.types import WORLD_CAMERA_KEY

# keys that are the same for the whole video: written once, from the first window
CONSTANT_KEYS = ("schema_version", "object_vertices", "object_faces", "object_symmetry", "object_vertex_colors",
                 "human_faces", "joint_names", "body_model", "camera_K", "image_size", "fps", "object_scale")
ROTATION_KEYS = ("body_params_global_orient", "body_params_body_pose", "body_params_hand_pose")
# The stitched result is evaluated against the ground truth up to this many frames (the
# evaluation holds both whole tracks); beyond, run.json says how to evaluate it.
EVAL_MAX_FRAMES = 3000


def _result(folder: Path):
    return np.load(folder / "result.npz", allow_pickle=False)


def _slerp_rotvec(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Axis-angle rotations (n, ..., 3) interpolated from ``a`` (w = 0) to ``b`` (w = 1) per frame."""
    from scipy.spatial.transform import Rotation

    shape = a.shape
    qa = Rotation.from_rotvec(a.reshape(-1, 3)).as_quat()
    qb = Rotation.from_rotvec(b.reshape(-1, 3)).as_quat()
    dot = (qa * qb).sum(1, keepdims=True)
    qb, dot = np.where(dot < 0, -qb, qb), np.abs(dot)
    ww = np.repeat(np.asarray(w, np.float64), int(np.prod(shape[1:-1], dtype=int)))[:, None]
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-6  # (almost) the same rotation: the linear blend is exact enough
    sin = np.where(small, 1.0, np.sin(theta))
    ka = np.where(small, 1 - ww, np.sin((1 - ww) * theta) / sin)
    kb = np.where(small, ww, np.sin(ww * theta) / sin)
    q = ka * qa + kb * qb
    return Rotation.from_quat(q / np.linalg.norm(q, axis=1, keepdims=True)).as_rotvec().reshape(shape)


def _blend_poses(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(n, 4, 4) rigid poses: rotation on the sphere, translation linearly."""
    from scipy.spatial.transform import Rotation

    out = np.array(a, np.float64)
    ra, rb = Rotation.from_matrix(a[:, :3, :3]).as_rotvec(), Rotation.from_matrix(b[:, :3, :3]).as_rotvec()
    out[:, :3, :3] = Rotation.from_rotvec(_slerp_rotvec(ra, rb, w)).as_matrix()
    out[:, :3, 3] = (1 - w)[:, None] * a[:, :3, 3] + w[:, None] * b[:, :3, 3]
    return out


def blend_key(key: str, a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Frames ``a`` (the earlier window's) and ``b`` (the later's) of one per-frame key, blended."""
    if key == "object_pose":
        return _blend_poses(a, b, w)
    if key in ROTATION_KEYS:
        return _slerp_rotvec(a, b, w).astype(a.dtype)
    if key == "object_reliable":
        return a & b
    if a.dtype.kind == "f":
        ww = w.reshape((-1,) + (1,) * (a.ndim - 1))
        return ((1 - ww) * a + ww * b).astype(a.dtype)
    return np.where((w >= 0.5).reshape((-1,) + (1,) * (a.ndim - 1)), b, a)


def _shapes(folder: Path) -> dict[str, tuple]:
    """Each array's shape in a window's result.npz, from the .npy headers (nothing decompressed
    beyond them)."""
    out = {}
    with zipfile.ZipFile(folder / "result.npz") as z:
        for name in z.namelist():
            with z.open(name) as f:
                version = npy.read_magic(f)
                read = npy.read_array_header_1_0 if version == (1, 0) else npy.read_array_header_2_0
                out[name.removesuffix(".npy")] = read(f)[0]
    return out


def frame_keys(folders: list[Path], spans) -> list[str]:
    """The keys the stitched result holds per frame: those with a row per frame in the first window,
    and a ``body_params_*`` key of one row (the shape) that differs between windows."""
    n0 = spans[0][1] - spans[0][0]
    shapes = _shapes(folders[0])
    keys = [k for k, sh in shapes.items()  # the camera's motion is chained instead (`world_cameras`)
            if k not in CONSTANT_KEYS and k != WORLD_CAMERA_KEY and len(sh) >= 1 and sh[0] == n0]
    single = [k for k, sh in shapes.items() if k.startswith("body_params_") and sh[:1] == (1,) and n0 > 1]
    with _result(folders[0]) as z0:
        first = {k: z0[k] for k in single}
    differ = set()
    for folder in folders[1:]:
        with _result(folder) as z:
            differ |= {k for k in single if not np.array_equal(z[k], first[k])}
    return keys + sorted(differ)


def _own_span(spans, k: int) -> tuple[int, int]:
    """(lo, hi) of window k's own frames, in its numbering: after its overlap with window k - 1,
    before its overlap with window k + 1."""
    start, stop = spans[k]
    lo = spans[k - 1][1] - start if k else 0
    return lo, (spans[k + 1][0] if k + 1 < len(spans) else stop) - start


def overlap_blend(folder_a: Path, folder_b: Path, span_a: tuple[int, int], span_b: tuple[int, int], body,
                  keys: list[str]) -> dict[str, np.ndarray]:
    """The blended frames of two consecutive windows' overlap, every per-frame key."""
    from cari4d.human.fit import make_track

    n = span_a[1] - span_b[0]
    w = np.arange(1, n + 1) / (n + 1.0)
    with _result(folder_a) as za, _result(folder_b) as zb:
        na, nb = span_a[1] - span_a[0], span_b[1] - span_b[0]
        out = {}
        for key in keys:
            a, b = _frames_of(za, key, na), _frames_of(zb, key, nb)
            out[key] = blend_key(key, a[na - n:], b[:n], w)
        # a shape all windows share is one row, as in each window's result
        params = {k.removeprefix("body_params_"): out[k] if k in out else za[k] for k in za.files
                  if k.startswith("body_params_")}
    track = make_track(body.params_from_numpy(params), body)
    out["human_vertices"], out["human_joints"] = track.vertices, track.joints.astype(out["human_joints"].dtype)
    return out


def _frames_of(z, key: str, n: int) -> np.ndarray:
    """Per-frame values of ``key``; a shape shared by all of a window's frames, repeated per frame."""
    v = z[key]
    return np.repeat(v, n, axis=0) if v.shape[0] == 1 and n > 1 else v


def world_cameras(folders: list[Path], spans) -> np.ndarray | None:
    """(T, 4, 4) the whole video's camera motion, frame 0's camera frame -> each frame's: each
    window's own (from its first frame) chained through the frame where it starts inside the window
    before, and cross-faded over the overlaps like the object's pose. None when a window has none
    (its camera motion was not estimated) or the windows do not overlap (nothing to chain by)."""
    parts = []
    for folder in folders:
        with _result(folder) as z:
            if WORLD_CAMERA_KEY not in z.files:
                return None
            parts.append(np.asarray(z[WORLD_CAMERA_KEY], np.float64))
    if any(spans[k + 1][0] >= spans[k][1] for k in range(len(spans) - 1)):
        return None
    world = [parts[0]]
    for k in range(1, len(spans)):  # window k's first frame, as window k - 1 saw it
        world.append(parts[k] @ world[k - 1][spans[k][0] - spans[k - 1][0]])
    out = np.empty((spans[-1][1], 4, 4))
    for k, (start, stop) in enumerate(spans):
        lo, hi = _own_span(spans, k)
        out[start + lo:start + hi] = world[k][lo:hi]
        if k + 1 < len(spans):
            n = stop - spans[k + 1][0]
            out[spans[k + 1][0]:stop] = _blend_poses(world[k][-n:], world[k + 1][:n], np.arange(1, n + 1) / (n + 1.0))
    return out


def stream_result(path: Path, folders: list[Path], spans, blends: list[dict], keys: list[str],
                  world: np.ndarray | None = None) -> None:
    """result.npz: the constant keys from the first window, then each per-frame key through all
    windows: window k's own frames, then its overlap with window k + 1 (``blends[k]``); and
    ``world`` (`world_cameras`) when given."""
    from cari4d.io.result_stream import ResultStream

    T = spans[-1][1]
    with ResultStream(path) as out, _result(folders[0]) as z0:
        n0 = spans[0][1] - spans[0][0]
        for key in z0.files:
            if key not in keys and key != WORLD_CAMERA_KEY:
                out.write(key, z0[key])
        if world is not None:
            out.write(WORLD_CAMERA_KEY, world)
        for key in keys:
            first = _frames_of(z0, key, n0)
            with out.member(key, (T,) + first.shape[1:], first.dtype) as put:
                for k, (folder, (start, stop)) in enumerate(zip(folders, spans)):
                    lo, hi = _own_span(spans, k)
                    if key == "frames":
                        put(np.arange(start + lo, start + hi))
                    else:
                        with _result(folder) as z:
                            put(_frames_of(z, key, stop - start)[lo:hi])
                    if k + 1 < len(spans):
                        put(np.arange(spans[k + 1][0], stop) if key == "frames" else blends[k][key])


def segments(folders: list[Path], spans, blends: list[dict], keys: list[str], world: np.ndarray | None = None):
    """The stitched track in consecutive pieces (HOITrack): each window's own frames, then its
    overlap with the next, with their rows of ``world`` (`world_cameras`) when given; one window's
    arrays in memory at a time."""
    from cari4d.io.results import arrays_to_track

    def piece(const, arrays, frames):
        rows = {} if world is None else {WORLD_CAMERA_KEY: world[frames]}
        return arrays_to_track({**const, **arrays, **rows, "frames": frames})

    for k, (folder, (start, stop)) in enumerate(zip(folders, spans)):
        lo, hi = _own_span(spans, k)
        with _result(folder) as z:
            const = {key: z[key] for key in z.files if key not in keys and key != WORLD_CAMERA_KEY}
            own = {key: _frames_of(z, key, stop - start)[lo:hi] for key in keys}
        yield piece(const, own, np.arange(start + lo, start + hi))
        if k + 1 < len(spans):
            yield piece(const, blends[k], np.arange(spans[k + 1][0], stop))
        del own


def combined_stages(folders: list[Path]) -> dict:
    """Each stage's record over all windows: seconds summed, the highest peak memory."""
    out: dict[str, dict] = {}
    for folder in folders:
        stages = json.loads((folder / "run.json").read_text())["stages"]
        for name, rec in stages.items():
            acc = out.setdefault(name, {"seconds": 0.0, "cpu_seconds": 0.0, "peak_rss_mb": 0.0, "cached_windows": 0})
            acc["seconds"] += rec.get("seconds", rec.get("computed_seconds", 0.0)) or 0.0
            acc["cpu_seconds"] += rec.get("cpu_seconds", rec.get("computed_cpu_seconds", 0.0)) or 0.0
            acc["peak_rss_mb"] = max(acc["peak_rss_mb"], rec.get("peak_rss_mb") or 0.0)
            acc["cached_windows"] += bool(rec.get("cached"))
    return {name: {k: round(v, 3) if isinstance(v, float) else v for k, v in rec.items()} for name, rec in out.items()}


def evaluate_stitched(reader, out: Path, cfg) -> tuple[dict | None, str | None]:
    """(metrics, None) against SEQ/gt/gt.npz, or (None, why not)."""
    gt_path = reader.ground_truth_path()
    if gt_path is None:
        return None, None
    if len(reader) > EVAL_MAX_FRAMES:
        return None, (f"not evaluated: {len(reader)} frames (more than {EVAL_MAX_FRAMES}) would hold both whole "
                      f"tracks in memory; run `cari4d eval {out / 'result.npz'} {gt_path}` on a machine with room")
    from cari4d.io.results import load_result
    from cari4d.run.outputs import metrics_against

    return metrics_against(load_result(out / "result.npz"), gt_path, cfg.eval), None
