"""Per-view camera effects on a rendered image: blur, exposure, white balance, sensor noise, JPEG.

Applied to the image alone: depth, normals and poses stay exact. The rendered image is taken as
sRGB-encoded; the effects act in linear intensity, in the order of a camera's pipeline::

    I = srgb_to_linear(image)                  # IEC 61966-2-1 decoding
    I = I * k                                  # blur: defocus (Gaussian) and motion (a line)
    I = I * exposure * white_balance[c]        # per-channel gains
    I = I + sqrt(shot * I) n1 + read n2        # n1, n2 ~ N(0, 1): variance shot * I + read^2
    out = round(255 * linear_to_srgb(clip(I, 0, 1)))

then JPEG at ``jpeg_quality`` when writing the frame (:func:`encode_jpeg`). The exposure of a
data set's view is an auto-exposure (:func:`auto_exposure`: the gain bringing the view's mean
linear intensity to a target drawn per scene from :data:`BRIGHTNESS`) times a per-view jitter.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
from PIL import Image

# Draw ranges of :func:`random_photometry`: mild effects, as in hand-held indoor captures.
# Blur lengths are pixels at a width of 320 and scale with the width.
_EXPOSURE = (0.75, 1.33)          # jitter about the auto-exposure, log-uniform
# Auto-exposure targets, mean linear intensity, log-uniform: the two DeMoN samples have 0.10
# (SUN3D) and 0.28 (MVS).
BRIGHTNESS = (0.08, 0.3)
_AUTO_GAIN = (0.25, 8.0)          # the range of an auto-exposure's gain
_WHITE_BALANCE = (0.85, 1.15)     # red and blue gains against green, log-uniform
_SHOT = (1e-4, 2e-3)              # variance per unit linear intensity, log-uniform
_READ = (5e-4, 5e-3)              # standard deviation, linear, log-uniform
_DEFOCUS = (0.0, 0.8)             # Gaussian sigma, uniform
_MOTION = (0.0, 2.0)              # line length, uniform
_JPEG = (60, 95)                  # quality, uniform integers


@dataclass(frozen=True)
class Photometry:
    """The camera effects of one view (module docstring); the defaults change nothing."""

    exposure: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    shot_noise: float = 0.0
    read_noise: float = 0.0
    defocus: float = 0.0          # Gaussian sigma, pixels
    motion: float = 0.0           # motion-blur length, pixels
    motion_angle: float = 0.0     # radians, from the image x axis
    jpeg_quality: int | None = None

    def __post_init__(self):
        if not self.exposure > 0:
            raise ValueError(f"exposure must be > 0, got {self.exposure}")
        if len(self.white_balance) != 3 or not all(g > 0 for g in self.white_balance):
            raise ValueError(f"white_balance must be 3 gains > 0, got {self.white_balance}")
        for name in ("shot_noise", "read_noise", "defocus", "motion"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.jpeg_quality is not None and not 1 <= self.jpeg_quality <= 95:
            raise ValueError(f"jpeg_quality must be None or in 1..95, got {self.jpeg_quality}")


def random_photometry(rng: np.random.Generator, width: int) -> Photometry:
    """Effects drawn from the ranges above, for an image ``width`` pixels wide."""
    def log_uniform(low_high):
        return float(np.exp(rng.uniform(*np.log(low_high))))

    scale = width / 320
    red, blue = log_uniform(_WHITE_BALANCE), log_uniform(_WHITE_BALANCE)
    return Photometry(exposure=log_uniform(_EXPOSURE), white_balance=(red, 1.0, blue),
                      shot_noise=log_uniform(_SHOT), read_noise=log_uniform(_READ),
                      defocus=float(rng.uniform(*_DEFOCUS)) * scale,
                      motion=float(rng.uniform(*_MOTION)) * scale,
                      motion_angle=float(rng.uniform(0, np.pi)),
                      jpeg_quality=int(rng.integers(_JPEG[0], _JPEG[1] + 1)))


def auto_exposure(image: np.ndarray, target: float) -> float:
    """The gain taking the mean linear intensity of an (H, W, 3) uint8 image to ``target``,
    limited to 1/4-8 (a camera's exposure range about its nominal setting)."""
    mean = float(srgb_to_linear(image.astype(np.float64) / 255.0).mean())
    return float(np.clip(target / max(mean, 1e-6), *_AUTO_GAIN))


def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(linear: np.ndarray) -> np.ndarray:
    return np.where(linear <= 0.0031308, 12.92 * linear,
                    1.055 * np.maximum(linear, 0.0031308) ** (1 / 2.4) - 0.055)


def blur_kernel(defocus: float, motion: float, angle: float) -> np.ndarray:
    """(k, k) kernel summing to 1: a Gaussian of sigma ``defocus`` swept along a line of
    ``motion`` pixels at ``angle`` (sigma at least 0.3 px, so a line of samples is smooth)."""
    sigma = max(defocus, 0.3)
    radius = int(np.ceil(3 * sigma + motion / 2))
    y, x = np.mgrid[-radius:radius + 1, -radius:radius + 1].astype(np.float64)
    kernel = np.zeros_like(x)
    for s in np.linspace(-motion / 2, motion / 2, max(1, int(np.ceil(motion * 2)) + 1)):
        cx, cy = s * np.cos(angle), s * np.sin(angle)
        kernel += np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma ** 2))
    return kernel / kernel.sum()


def blur(linear: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """(H, W, C) image convolved with ``kernel``, borders extended by their edge values."""
    radius = kernel.shape[0] // 2
    height, width = linear.shape[:2]
    padded = np.pad(linear, ((radius, radius), (radius, radius), (0, 0)), mode="edge")
    out = np.zeros_like(linear)
    for (i, j), weight in np.ndenumerate(kernel):
        if weight > 1e-6:
            out += weight * padded[i:i + height, j:j + width]
    return out / kernel[kernel > 1e-6].sum()


def add_sensor_noise(linear: np.ndarray, shot: float, read: float,
                     rng: np.random.Generator) -> np.ndarray:
    """Shot noise of variance ``shot * I`` plus read noise of deviation ``read`` (linear I)."""
    signal = np.maximum(linear, 0.0)
    return (linear + np.sqrt(shot * signal) * rng.standard_normal(linear.shape)
            + read * rng.standard_normal(linear.shape))


def develop(image: np.ndarray, photometry: Photometry, rng: np.random.Generator) -> np.ndarray:
    """Apply ``photometry`` (all but JPEG) to an (H, W, 3) uint8 image; ``rng`` draws the noise.

    Returns an (H, W, 3) uint8 image.
    """
    linear = srgb_to_linear(image.astype(np.float64) / 255.0)
    if photometry.defocus > 0 or photometry.motion > 0:
        linear = blur(linear, blur_kernel(photometry.defocus, photometry.motion,
                                          photometry.motion_angle))
    linear = linear * photometry.exposure * np.asarray(photometry.white_balance)
    if photometry.shot_noise > 0 or photometry.read_noise > 0:
        linear = add_sensor_noise(linear, photometry.shot_noise, photometry.read_noise, rng)
    return np.round(255 * linear_to_srgb(np.clip(linear, 0.0, 1.0))).astype(np.uint8)


def encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    """The JPEG file of an (H, W, 3) uint8 image at ``quality`` (4:2:0 chroma, as cameras do)."""
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="JPEG", quality=int(quality), subsampling=2)
    return buffer.getvalue()
