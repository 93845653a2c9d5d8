"""Camera placement, scene dressing (floor, wall, clothing colours) and depth/mask simulation.

Depth estimate model (``DepthNoiseConfig``), applied to the true z-depth D of a frame:
    D_est = s * (D + warp(u, v) * D) + o, blurred across edges, with holes (0 = invalid),
where s is a per-sequence global scale (|s - 1| <= scale_error), o a per-sequence offset and
warp a smooth low-frequency field (a few cosines) of relative amplitude ``warp_amplitude``. This is
what a monocular metric-depth network gets wrong: global scale, a bias, slow distortions, and
mixed foreground/background depths at object edges.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from cari4d.core.types import Camera


@dataclass
class CameraConfig:
    width: int = 640
    height: int = 480
    fps: float = 30.0
    hfov_deg: tuple[float, float] = (45.0, 75.0)
    distance: tuple[float, float] = (1.5, 5.0)  # from the interaction centre, metres (full view)
    height_m: tuple[float, float] = (0.8, 2.0)
    move_prob: float = 0.25  # chance of a slowly moving (dolly) camera
    move_max: float = 0.4  # metres over the sequence
    handheld_prob: float = 0.25  # chance of a handheld camera: slow sway of position and aim
    handheld_m: float = 0.03  # its position sway (metres, per axis, at most)
    handheld_deg: float = 1.5  # its aim sway (degrees, at most)
    view: str = "full"  # "full" (the whole person), "upper" (upper body) or "arm" (hand and object)


VIEWS = ("full", "upper", "arm")
# Height of the band each view keeps in the vertical field of view (metres) and its aim height.
_VIEW_BAND = {"full": (2.2, 0.9), "upper": (1.1, None), "arm": (0.55, None)}


@dataclass
class DepthNoiseConfig:
    scale_error: float = 0.10  # |s - 1| <= this, uniform
    offset: float = 0.05  # |o| <= this metres, uniform
    warp_amplitude: float = 0.03  # relative depth error of the low-frequency warp (max)
    warp_waves: int = 3
    edge_blur_px: float = 1.5  # Gaussian sigma mixing depths across discontinuities
    hole_fraction: float = 0.01  # fraction of pixels in random invalid blobs
    frame_jitter: float = 0.005  # per-frame relative scale jitter (temporal flicker)


@dataclass
class MaskNoiseConfig:
    boundary_px: int = 2  # max erosion/dilation of a mask boundary
    blob_prob: float = 0.3  # chance of a spurious/missing blob on the boundary per frame
    miss_prob: float = 0.03  # chance that a later frame's object mask is missing (empty)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) world -> camera transform (OpenCV axes) of a camera at ``eye`` looking at ``target``
    in a z-up world."""
    d = target - eye
    d = d / np.linalg.norm(d)
    right = np.cross(d, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(d, right)
    R_wc = np.stack([right, down, d], -1)
    T = np.eye(4)
    T[:3, :3] = R_wc.T
    T[:3, 3] = -R_wc.T @ eye
    return T


def place_camera(rng, centre: np.ndarray, facing: float, T: int, cfg: CameraConfig,
                 focus: np.ndarray | None = None):
    """Intrinsics, (T, 4, 4) world->camera extrinsics and the camera's motion ("static", "dolly",
    "handheld"), looking at ``centre`` from the side the person faces (``facing``: heading of the
    person at the interaction) within +-60 degrees. ``focus`` (3,): the point a partial view
    ("upper", "arm") frames (the hands at the grasp)."""
    if cfg.view not in VIEWS:
        raise ValueError(f"camera view must be one of {', '.join(VIEWS)}, got {cfg.view!r}")
    cam = Camera.from_fov(cfg.width, cfg.height, rng.uniform(*cfg.hfov_deg), cfg.fps)
    az = facing + rng.uniform(-1.05, 1.05)  # in front of the person, the object in between
    band, aim = _VIEW_BAND[cfg.view]
    # Distance at which the view's band fills the vertical field of view; farther and mediapipe
    # starts missing the (then < 200 px tall) person.
    hfov = 2 * np.arctan(cfg.width / 2 / cam.fx)
    need = band / 2 / np.tan(min(hfov, 2 * np.arctan(cfg.height / 2 / cam.fy)) / 2)
    lo, hi = cfg.distance if cfg.view == "full" else (0.5, cfg.distance[1])
    dist = float(np.clip(need * rng.uniform(1.0, 1.25), lo, hi))
    target = np.array([centre[0], centre[1], 0.9])
    if cfg.view != "full" and focus is not None:
        target = np.asarray(focus, float).copy()
    h = rng.uniform(*cfg.height_m) if cfg.view == "full" else target[2] + rng.uniform(0.1, 0.5)
    eye0 = target + dist * np.array([np.cos(az), np.sin(az), 0.0])
    eye0[2] = h
    s = np.linspace(0, 1, T)[:, None]
    eyes, targets, motion = eye0 + 0 * s, target + 0 * s, "static"
    u = rng.random()
    if u < cfg.move_prob:
        a = rng.uniform(0, 2 * np.pi)
        eyes = eye0 + s * rng.uniform(0.1, cfg.move_max) * np.array([np.cos(a), np.sin(a), 0.0])
        motion = "dolly"
    elif u < cfg.move_prob + cfg.handheld_prob:
        t = np.arange(T)[:, None] / cfg.fps
        eyes = eye0 + _sway(rng, t, cfg.handheld_m)
        # Aim sway as a shift of the target at its distance.
        targets = target + _sway(rng, t, np.tan(np.radians(cfg.handheld_deg)) * dist)
        motion = "handheld"
    ext = np.stack([look_at(e, g) for e, g in zip(eyes, targets)])
    return cam, ext, motion


def _sway(rng, t: np.ndarray, amp: float) -> np.ndarray:
    """(T, 3) smooth random displacement of at most ``amp`` per axis: a few slow sines (0.1-0.6
    Hz, how a hand holding a phone drifts)."""
    k = 3
    f = rng.uniform(0.1, 0.6, (k, 3))
    ph = rng.uniform(0, 2 * np.pi, (k, 3))
    a = rng.uniform(0.3, 1.0, (k, 3))
    a *= amp / a.sum(0)
    return (a[None] * np.sin(2 * np.pi * f[None] * t[:, :, None] + ph[None])).sum(1)


def clothing_colors(part_labels: np.ndarray, part_names: list[str], rng) -> np.ndarray:
    """(V,) body part labels -> (V, 3) uint8: skin, shirt, trousers and shoes of random colours."""
    skin = np.array([[224, 180, 150], [198, 140, 105], [160, 110, 80], [110, 75, 55], [240, 200, 170]])
    sk = skin[rng.integers(len(skin))] * rng.uniform(0.92, 1.05)
    shirt = rng.uniform(30, 230, 3)
    trousers = rng.uniform(20, 160, 3)
    shoes = rng.uniform(10, 90, 3)
    long_sleeves = rng.random() < 0.5
    table = {}
    for i, n in enumerate(part_names):
        base = n.split(".")[0]
        if base in ("head", "hand"):
            table[i] = sk
        elif base in ("torso", "upperarm"):
            table[i] = shirt
        elif base == "forearm":
            table[i] = shirt if long_sleeves else sk
        elif base in ("thigh", "shin"):
            table[i] = trousers
        else:
            table[i] = shoes
    lut = np.stack([table[i] for i in range(len(part_names))])
    col = lut[part_labels]
    col = col * (1 + 0.03 * rng.standard_normal((len(col), 1)))
    return np.clip(col, 0, 255).astype(np.uint8)


@dataclass
class Background:
    """A floor (z = 0, a ``size`` m square around ``centre``) and a back wall, textured with tiled
    photographs (the wall perhaps with a framed photograph, ``poster``: a scene texture and its
    rectangle u0, v0, u1, v1 in wall metres), slightly out of focus (``defocus_px``, the Gaussian
    sigma: the camera focuses on the person), and ray-cast in closed form: they fill most of the
    image, and intersecting two
    planes per pixel is far cheaper than putting them into the BVH (the mesh renderer then only
    casts the person's and objects' bounding window)."""

    centre: np.ndarray  # (3,) world
    floor: "Texture"
    wall: "Texture"
    wall_point: np.ndarray  # (3,) a point of the wall plane (world)
    wall_dir: np.ndarray  # (3,) horizontal unit normal pointing away from the scene
    poster: "Texture | None" = None
    poster_rect: tuple = (0.0, 0.0, 0.0, 0.0)
    defocus_px: float = 0.0
    size: float = 16.0
    wall_width: float = 12.0
    wall_height: float = 6.0
    ambient: float = 0.3

    @classmethod
    def draw(cls, rng, centre: np.ndarray, view_dir: float) -> "Background":
        """Random photographs and wall distance; ``view_dir``: horizontal angle camera -> centre."""
        from cari4d.synth.appearance import Texture

        d = np.array([np.cos(view_dir), np.sin(view_dir), 0.0])
        floor, wall = Texture.draw(rng, "floor"), Texture.draw(rng, "wall")
        poster, rect = None, (0.0, 0.0, 0.0, 0.0)
        if rng.random() < 0.5:
            poster = Texture.draw(rng, "poster")
            w = rng.uniform(1.0, 2.0)
            u0, v0 = rng.uniform(-3.0, 3.0 - w), rng.uniform(0.8, 1.3)
            rect = (u0, v0, u0 + w, v0 + w * 0.7)
            poster.period = w
        return cls(np.asarray(centre, float), floor, wall, centre + d * rng.uniform(2.5, 4.0), d, poster=poster,
                   poster_rect=rect, defocus_px=float(rng.uniform(0.5, 1.5)))

    def render(self, camera: Camera, world_to_cam: np.ndarray, light=None) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 3) uint8 shaded colour and (H, W) float32 z-depth (0 where nothing is hit);
        ``light``: an ``appearance.Lighting`` (default: the light at the camera)."""
        R, t = world_to_cam[:3, :3], world_to_cam[:3, 3]
        eye = (-R.T @ t).astype(np.float32)
        d = _rays32(camera) @ R.astype(np.float32)  # world directions; z-depth = ray parameter
        dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t_f = -eye[2] / dz
            fx, fy = eye[0] + t_f * dx, eye[1] + t_f * dy
            in_f = (t_f > 0) & (np.abs(fx - self.centre[0]) <= self.size / 2) & \
                (np.abs(fy - self.centre[1]) <= self.size / 2)
            wd = self.wall_dir.astype(np.float32)
            denom = dx * wd[0] + dy * wd[1]
            t_w = float((self.wall_point - eye) @ self.wall_dir) / denom
            side = np.array([-wd[1], wd[0]], np.float32)
            rel = (eye[0] - self.wall_point[0] + t_w * dx) * side[0] + (eye[1] - self.wall_point[1] + t_w * dy) * side[1]
            wz = eye[2] + t_w * dz
            in_w = (t_w > 0) & (np.abs(rel) <= self.wall_width / 2) & (wz >= 0) & (wz <= self.wall_height)
        t_f = np.where(in_f, t_f, np.inf)
        t_w = np.where(in_w, t_w, np.inf)
        floor = t_f <= t_w
        depth = np.minimum(t_f, t_w)
        hit = np.isfinite(depth)
        col = np.where(floor[..., None], self.floor.sample(fx, fy), self.wall.sample(rel, wz - self.wall_height))
        if self.poster is not None:
            u0, v0, u1, v1 = self.poster_rect
            on = ~floor & (rel >= u0) & (rel <= u1) & (wz >= v0) & (wz <= v1)
            col = np.where(on[..., None], self.poster.sample(rel - u0, wz - v1), col)
        norm = np.sqrt(dx * dx + dy * dy + dz * dz)
        if light is None:  # Lambert with the light at the camera, as the mesh renderer shades
            cos, gain, amb = np.where(floor, np.abs(dz), np.abs(denom)) / norm, 1.0, self.ambient
        else:
            to_light = R.T @ np.asarray(light.direction, float)  # world frame
            n_floor, n_wall = np.array([0.0, 0.0, 1.0]), -self.wall_dir
            cos = np.where(floor, max(float(n_floor @ to_light), 0.0), max(float(n_wall @ to_light), 0.0))
            gain, amb = light.intensity, light.ambient
        rgb = col * ((amb + (1 - amb) * cos) * gain)[..., None]
        rgb = np.where(hit[..., None], np.clip(rgb + 0.5, 0, 255), 0).astype(np.uint8)
        if self.defocus_px > 0:
            import cv2

            rgb = cv2.GaussianBlur(rgb, (0, 0), self.defocus_px)
        return rgb, np.where(hit, depth, 0.0).astype(np.float32)


@functools.lru_cache(maxsize=8)
def _rays32(camera: Camera) -> np.ndarray:
    return camera.pixel_rays().astype(np.float32)


@dataclass
class DepthNoise:
    """The per-sequence draw of the depth-estimate error model."""

    scale: float
    offset: float
    warp_coef: np.ndarray  # (K,) amplitudes
    warp_freq: np.ndarray  # (K, 2) cycles per image
    warp_phase: np.ndarray  # (K,)

    @classmethod
    def draw(cls, rng, cfg: DepthNoiseConfig) -> "DepthNoise":
        k = cfg.warp_waves
        coef = rng.uniform(-1, 1, k)
        coef *= cfg.warp_amplitude / max(np.abs(coef).sum(), 1e-9)  # |warp| <= amplitude
        return cls(1.0 + rng.uniform(-cfg.scale_error, cfg.scale_error), rng.uniform(-cfg.offset, cfg.offset),
                   coef, rng.uniform(0.2, 1.2, (k, 2)) * rng.choice([-1, 1], (k, 2)), rng.uniform(0, 2 * np.pi, k))

    def warp(self, H: int, W: int) -> np.ndarray:
        """(H, W) relative depth warp (cached per image size: it is fixed for a sequence)."""
        cache = self.__dict__.setdefault("_warp_cache", {})
        if (H, W) not in cache:
            cache[(H, W)] = self._warp(H, W)
        return cache[(H, W)]

    def _warp(self, H: int, W: int) -> np.ndarray:
        v, u = np.mgrid[0:H, 0:W]
        arg = (self.warp_freq[:, 0, None, None] * u / W + self.warp_freq[:, 1, None, None] * v / H) * 2 * np.pi
        return (self.warp_coef[:, None, None] * np.cos(arg + self.warp_phase[:, None, None])).sum(0)


def estimate_depth(depth: np.ndarray, noise: DepthNoise, cfg: DepthNoiseConfig, rng) -> np.ndarray:
    """(H, W) true depth (0 = background/invalid) -> (H, W) float32 simulated monocular estimate."""
    import cv2

    H, W = depth.shape
    valid = depth > 0
    s = noise.scale * (1 + rng.uniform(-cfg.frame_jitter, cfg.frame_jitter))
    est = s * depth * (1 + noise.warp(H, W)) + noise.offset
    if cfg.edge_blur_px > 0:
        # Blur a filled copy so edges mix foreground and background depths, as networks do.
        filled = np.where(valid, est, est[valid].max() if valid.any() else 0).astype(np.float32)
        est = cv2.GaussianBlur(filled, (0, 0), cfg.edge_blur_px)
    est = np.where(valid, est, 0.0)
    if cfg.hole_fraction > 0:
        n_blobs = max(1, int(cfg.hole_fraction * H * W / 60))
        holes = np.zeros((H, W), np.uint8)
        cx, cy = rng.integers(0, W, n_blobs), rng.integers(0, H, n_blobs)
        r = rng.integers(2, 7, n_blobs)
        for x, y, rr in zip(cx, cy, r):
            cv2.circle(holes, (int(x), int(y)), int(rr), 1, -1)
        est[holes > 0] = 0.0
    return np.maximum(est, 0).astype(np.float32)


def perturb_mask(mask: np.ndarray, cfg: MaskNoiseConfig, rng) -> np.ndarray:
    """A segmenter-like imperfect copy of a (H, W) bool mask (boundary noise, spurious blobs)."""
    import cv2

    m = mask.astype(np.uint8)
    if m.sum() == 0:
        return mask.copy()
    k = int(rng.integers(0, cfg.boundary_px + 1))
    if k > 0:
        ker = np.ones((2 * k + 1, 2 * k + 1), np.uint8)
        m = cv2.dilate(m, ker) if rng.random() < 0.5 else cv2.erode(m, ker)
    if rng.random() < cfg.blob_prob:
        ys, xs = np.nonzero(mask)
        i = rng.integers(len(xs))
        r = int(max(2, 0.1 * np.sqrt(mask.sum())))
        cv2.circle(m, (int(xs[i]), int(ys[i])), r, int(rng.random() < 0.5), -1)
    return m > 0
