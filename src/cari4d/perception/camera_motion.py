"""The camera's own motion, from the static background (docs/camera_motion.md).

A resting object keeps still in the world, not in the camera: under a dollying or panning camera
the object track must move a held pose with the camera. Background corners (neither person nor
object, with valid depth) are lifted to 3D in a keyframe, followed frame to frame by optical
flow, and each frame's camera is placed against them by PnP with RANSAC. The keyframe is renewed
when too few corners survive. Without depth outside the person (RGB alone, the ``body`` depth
source) nothing is estimated and the camera is taken as still.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cari4d.core.types import Camera


@dataclass(frozen=True)
class CameraMotionConfig:
    enabled: bool = True
    max_corners: int = 600
    corner_quality: float = 0.01
    corner_distance: int = 6  # px between corners
    mask_margin: int = 15  # px: the person's and the object's masks grow by this before corners are taken
    min_points: int = 30  # fewer inliers than this: the frame keeps the previous frame's camera
    rekey_fraction: float = 0.5  # fewer than this share of a keyframe's corners left: a new keyframe
    flow_check_px: float = 1.0  # forward-backward flow disagreement above this drops a corner
    ransac_px: float = 2.0
    blur: float = 1.5  # px, Gaussian sigma before corners and flow
    # the estimated motion never moves frame 0's background by more than this (median): a still
    # camera (exactly the identity, so a static shot keeps its held poses bit for bit)
    static_px: float = 0.5


@dataclass
class CameraMotion:
    """``extrinsics`` (T, 4, 4): frame 0's camera frame -> frame t's. ``valid`` (T,): estimated on
    that frame (else carried from the frame before). ``method``: "background", "static" (the
    background never moved) or "none" (no background depth: taken as still)."""

    extrinsics: np.ndarray
    valid: np.ndarray
    method: str
    info: dict = field(default_factory=dict)

    def between(self, a: int, t: int) -> np.ndarray:
        """(4, 4) frame a's camera frame -> frame t's."""
        return self.extrinsics[t] @ np.linalg.inv(self.extrinsics[a])

    @property
    def moving(self) -> bool:
        return self.method == "background"

    @classmethod
    def still(cls, T: int, method: str = "none", info: dict | None = None) -> "CameraMotion":
        return cls(np.tile(np.eye(4), (T, 1, 1)), np.zeros(T, bool), method, info or {})


def _gray(rgb: np.ndarray, blur: float = 0.0) -> np.ndarray:
    import cv2

    g = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    return cv2.GaussianBlur(g, (0, 0), blur) if blur > 0 else g


def background_mask(frame, cfg: CameraMotionConfig) -> np.ndarray:
    """(H, W) uint8: where corners may be taken (valid depth, away from the person and the object)."""
    import cv2

    depth = frame.depth
    ok = np.isfinite(depth) & (depth > 0)
    fore = np.zeros(depth.shape, np.uint8)
    for m in (frame.human_mask, frame.object_mask):
        if m is not None:
            fore |= np.asarray(m, np.uint8)
    if cfg.mask_margin > 0 and fore.any():
        k = 2 * cfg.mask_margin + 1
        fore = cv2.dilate(fore, np.ones((k, k), np.uint8))
    return (ok & (fore == 0)).astype(np.uint8) * 255


def _corners(frame, camera: Camera, cfg: CameraMotionConfig):
    """(N, 2) float32 corners of the frame's background and (N, 3) their points in its camera frame."""
    import cv2

    pts = cv2.goodFeaturesToTrack(_gray(frame.rgb, cfg.blur), cfg.max_corners, cfg.corner_quality, cfg.corner_distance,
                                  mask=background_mask(frame, cfg))
    if pts is None:
        return np.zeros((0, 2), np.float32), np.zeros((0, 3))
    uv = pts.reshape(-1, 2).astype(np.float32)
    z = frame.depth[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)].astype(np.float64)
    return uv, camera.lift(uv[:, 0], uv[:, 1], z)


def _flow(g_key, g, uv_key, uv_guess, cfg: CameraMotionConfig):
    """Corners ``uv_key`` of the keyframe's image found in image g, starting from ``uv_guess``
    (where the previous frame had them), and which survived the forward-backward check. Each frame
    is matched to the keyframe itself: frame-to-frame flow would add up its sub-pixel errors."""
    import cv2

    if len(uv_key) == 0:
        return uv_guess, np.zeros(0, bool)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(g_key, g, uv_key.reshape(-1, 1, 2), uv_guess.reshape(-1, 1, 2).copy(),
                                         flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    p0, st0, _ = cv2.calcOpticalFlowPyrLK(g, g_key, p1, None)
    back = np.linalg.norm(p0.reshape(-1, 2) - uv_key, axis=1)
    ok = (st.ravel() == 1) & (st0.ravel() == 1) & (back <= cfg.flow_check_px)
    return p1.reshape(-1, 2), ok


def _place(X, uv, camera: Camera, guess: np.ndarray, cfg: CameraMotionConfig):
    """(4, 4) keyframe -> this frame from 3D-2D matches, or None (too few inliers)."""
    import cv2

    if len(X) < cfg.min_points:
        return None
    K = np.array([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1]], np.float64)
    rvec, _ = cv2.Rodrigues(guess[:3, :3])
    tvec = guess[:3, 3].reshape(3, 1).copy()
    ok, rvec, tvec, inl = cv2.solvePnPRansac(X, uv.astype(np.float64), K, None, rvec, tvec, True,
                                             200, cfg.ransac_px, 0.999, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or inl is None or len(inl) < cfg.min_points:
        return None
    inl = inl.ravel()
    for _ in range(2):  # the inliers of the refined pose, not of RANSAC's sample: steadier frame to frame
        rvec, tvec = cv2.solvePnPRefineLM(X[inl], uv[inl].astype(np.float64), K, None, rvec, tvec)
        proj = cv2.projectPoints(X, rvec, tvec, K, None)[0].reshape(-1, 2)
        inl = np.nonzero(np.linalg.norm(proj - uv, axis=1) <= cfg.ransac_px)[0]
        if len(inl) < cfg.min_points:
            return None
    E = np.eye(4)
    E[:3, :3] = cv2.Rodrigues(rvec)[0]
    E[:3, 3] = tvec.ravel()
    return E


def _image_motion(E: np.ndarray, X: np.ndarray, camera: Camera) -> float:
    """Median pixel distance that frame 0's background points ``X`` (N, 3) move under ``E``: the
    estimated motion's own effect on the image (a person crossing the view moves corners but not
    the fitted camera)."""
    if len(X) == 0:
        return 0.0
    d = camera.project(X @ E[:3, :3].T + E[:3, 3]) - camera.project(X)
    return float(np.median(np.linalg.norm(d, axis=1)))


def estimate_camera_motion(frames, camera: Camera, cfg: CameraMotionConfig = CameraMotionConfig(),
                           progress=None) -> CameraMotion:
    """The camera of every frame relative to frame 0's (`CameraMotion`). ``frames``: a sequence of
    frames with ``rgb``, ``depth`` (None without depth), ``human_mask`` and ``object_mask``."""
    T = len(frames)
    first = frames[0]
    if not cfg.enabled or T < 2:
        return CameraMotion.still(T, "none", {"reason": "off" if not cfg.enabled else "one frame"})
    if first.depth is None or not (background_mask(first, cfg) > 0).any():
        return CameraMotion.still(T, "none", {"reason": "no background depth"})
    E = np.tile(np.eye(4), (T, 1, 1))
    valid = np.zeros(T, bool)
    valid[0] = True
    key, (uv_key, X) = 0, _corners(first, camera, cfg)
    X0, n_key, uv = X, len(uv_key), uv_key.copy()
    g_key, rekeys = _gray(first.rgb, cfg.blur), 0
    alive = np.ones(len(uv), bool)
    for t in range(1, T):
        f = frames[t]
        g = _gray(f.rgb, cfg.blur)
        uv, ok = _flow(g_key, g, uv_key, uv, cfg)
        alive &= ok
        rel = _place(X[alive], uv[alive], camera, E[t - 1] @ np.linalg.inv(E[key]), cfg)
        if rel is not None:
            E[t], valid[t] = rel @ E[key], True
        else:
            E[t] = E[t - 1]
        if alive.sum() < cfg.rekey_fraction * max(n_key, 1) and f.depth is not None:
            key, (uv_key, X) = t, _corners(f, camera, cfg)
            n_key, uv, alive, rekeys = len(uv_key), uv_key.copy(), np.ones(len(uv_key), bool), rekeys + 1
            g_key = g
        if progress is not None:
            progress(t + 1, T)
    shift = max(_image_motion(E[t], X0, camera) for t in range(T))
    info = {"keyframes": rekeys + 1, "estimated": int(valid.sum()), "max_shift_px": round(shift, 3)}
    if shift <= cfg.static_px:
        return CameraMotion.still(T, "static", info)
    return CameraMotion(E, valid, "background", info)
