"""What the synthetic camera sees beyond geometry: real photographs as textures, the light, and
the sensor (noise, motion blur, compression).

Photographs (``cari4d/data/photos``, credits there) are CC0 / public-domain images from
scikit-image's sample data: three colour scenes (used whole, as a poster-like wall or an object's
print) and three greyscale surface textures (brick, gravel, grass; tinted and tiled on walls and
floors).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np

SCENES = ("coffee", "chelsea", "rocket")
SURFACES = ("brick", "gravel", "grass")
PHOTOS = SCENES + SURFACES


@lru_cache(maxsize=None)
def load_photo(name: str) -> np.ndarray:
    """(H, W, 3) float32 RGB in 0..255 of one shipped photograph."""
    from PIL import Image

    if name not in PHOTOS:
        raise ValueError(f"unknown photograph {name!r}; choose one of {', '.join(PHOTOS)}")
    with resources.files("cari4d").joinpath("data", "photos", f"{name}.jpg").open("rb") as f:
        im = Image.open(f).convert("RGB")
        out = np.asarray(im, np.float32)
    out.setflags(write=False)
    return out


@dataclass
class Texture:
    """A photograph tiled over a plane: ``period`` metres per repeat, tinted by ``tint`` (0..1)."""

    photo: str
    period: float
    tint: np.ndarray  # (3,)

    @classmethod
    def draw(cls, rng, kind: str) -> "Texture":
        """``kind``: "floor" or "wall" (a surface tiled every 1.2-3 m: bricks or stones of a few
        cm to a few dm), "poster" (a scene photograph; its size is the caller's)."""
        if kind == "poster":
            return cls(str(rng.choice(SCENES)), 1.0, np.ones(3))
        tint = rng.uniform(0.45, 1.0, 3)
        return cls(str(rng.choice(SURFACES)), float(rng.uniform(1.2, 3.0)), tint / tint.max())

    def sample(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(..., 3) float colours at plane coordinates ``u``, ``v`` (metres), tiled."""
        img = load_photo(self.photo)
        H, W = img.shape[:2]
        scale = max(H, W) / self.period
        u = np.where(np.isfinite(u) & (np.abs(u) < 1e6), u, 0.0)  # rays that miss the plane
        v = np.where(np.isfinite(v) & (np.abs(v) < 1e6), v, 0.0)
        x = np.mod(np.floor(u * scale), W).astype(np.int64)
        y = np.mod(np.floor(-v * scale), H).astype(np.int64)
        return img[y, x] * self.tint


def photo_vertex_colors(vertices: np.ndarray, normals: np.ndarray, rng) -> np.ndarray:
    """(M, 3) object-frame vertices and their normals -> (M, 3) uint8 colours printed from a
    photograph by a triplanar map: each vertex takes the pixel of its projection along the axis
    its normal is closest to, the photograph spanning about the object's largest extent."""
    ext = float((vertices.max(0) - vertices.min(0)).max())
    tex = Texture(str(rng.choice(PHOTOS)), ext * float(rng.uniform(0.8, 1.5)), np.ones(3))
    if tex.photo in SURFACES:
        tint = rng.uniform(0.3, 1.0, 3)
        tex.tint = tint / tint.max()
    p = vertices - vertices.min(0)
    axis = np.abs(normals).argmax(1)
    # The two in-plane coordinates of each projection (x: (y, z), y: (x, z), z: (x, y)).
    others = np.array([[1, 2], [0, 2], [0, 1]])[axis]
    rows = np.arange(len(p))
    col = tex.sample(p[rows, others[:, 0]], p[rows, others[:, 1]])
    return np.clip(col, 0, 255).astype(np.uint8)


@dataclass
class Lighting:
    """One directional light plus ambient: ``direction`` (3,) unit vector towards the light in the
    camera frame, ``intensity`` scales the shaded colour, ``ambient`` the floor on unlit sides."""

    direction: np.ndarray
    intensity: float
    ambient: float

    @classmethod
    def draw(cls, rng) -> "Lighting":
        # Light from the camera's side of the scene, from above, up to 60 degrees off the view axis.
        el, az = rng.uniform(0.1, 1.0), rng.uniform(-np.pi, np.pi)
        off = np.array([np.cos(az) * np.sin(el), -abs(np.sin(az)) * np.sin(el) - 0.2, -np.cos(el)])
        return cls(off / np.linalg.norm(off), float(rng.uniform(0.75, 1.25)), float(rng.uniform(0.2, 0.45)))


@dataclass
class SensorConfig:
    noise_std: tuple[float, float] = (1.0, 4.0)  # read noise, grey levels
    shot: tuple[float, float] = (0.0, 0.25)  # shot noise: std = shot * sqrt(level)
    blur: tuple[float, float] = (0.0, 0.35)  # weight of the previous instant (exposure overlap)
    jpeg_quality: tuple[int, int] = (55, 92)


@dataclass
class Sensor:
    """The per-sequence draw of the sensor model, applied frame by frame (``apply``)."""

    noise_std: float
    shot: float
    blur: float
    jpeg_quality: int

    @classmethod
    def draw(cls, rng, cfg: SensorConfig) -> "Sensor":
        return cls(float(rng.uniform(*cfg.noise_std)), float(rng.uniform(*cfg.shot)),
                   float(rng.uniform(*cfg.blur)), int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1)))

    def apply(self, rgb: np.ndarray, previous: np.ndarray | None, rng) -> np.ndarray:
        """(H, W, 3) uint8 clean render (and the previous frame's clean render) -> what the camera
        records: ``expose`` then ``compress``."""
        return self.compress(self.expose(rgb, previous, rng))

    def expose(self, rgb: np.ndarray, previous: np.ndarray | None, rng) -> np.ndarray:
        """The exposure overlaps the previous instant (motion blur), then photon and read noise:
        (H, W, 3) uint8."""
        x = rgb.astype(np.float32)
        if previous is not None and self.blur > 0:
            x = (1 - self.blur) * x + self.blur * previous.astype(np.float32)
        std = np.sqrt(self.noise_std ** 2 + self.shot ** 2 * np.maximum(x, 0))
        x = x + std * rng.standard_normal(x.shape).astype(np.float32)
        return np.clip(x + 0.5, 0, 255).astype(np.uint8)

    def compress(self, rgb: np.ndarray) -> np.ndarray:
        """JPEG at the sequence's quality: the blocks, ringing and chroma loss a video codec leaves."""
        import cv2

        ok, buf = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
