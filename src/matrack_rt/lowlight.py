"""A low-light camera model: turns a daytime BGR uint8 frame into a plausible night frame.

Steps, in the order a camera applies them: scene darkening (a gamma that crushes shadows, then
a gain), a colour cast of the light source (sodium orange, LED blue, ...), motion blur, shot noise
(Poisson, via a full-well count) plus read noise (Gaussian), quantization and JPEG compression.
Used by the synthetic benchmark, the training augmentation and the darkened real-sequence checks.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .errors import ConfigError


@dataclass(frozen=True)
class LowLightParams:
    """Args:
        gain: brightness multiplier in (0, 1]; night footage is ~0.05-0.35 of day.
        gamma: >= 1 darkens mid-tones further (out = in ** gamma).
        cast: per-channel BGR multipliers of the illuminant (1, 1, 1 = neutral).
        full_well: photo-electrons at white; smaller = stronger shot noise.
        read_noise: std of the Gaussian read noise, in units of full scale.
        blur_length: motion-blur kernel length in pixels (0 or 1 = none).
        blur_angle: motion direction in degrees.
        jpeg_quality: 1..100, or 0 for no compression.
    """

    gain: float = 0.2
    gamma: float = 1.5
    cast: tuple[float, float, float] = (1.0, 1.0, 1.0)
    full_well: float = 200.0
    read_noise: float = 0.01
    blur_length: int = 0
    blur_angle: float = 0.0
    jpeg_quality: int = 0

    def __post_init__(self) -> None:
        if not 0 < self.gain <= 1:
            raise ConfigError(f"gain must be in (0, 1], got {self.gain}")
        if not self.gamma > 0:
            raise ConfigError(f"gamma must be > 0, got {self.gamma}")
        if len(self.cast) != 3 or min(self.cast) < 0:
            raise ConfigError(f"cast must be 3 non-negative multipliers, got {self.cast}")
        if not self.full_well > 0 or self.read_noise < 0:
            raise ConfigError("full_well must be > 0 and read_noise >= 0")
        if self.blur_length < 0 or not 0 <= self.jpeg_quality <= 100:
            raise ConfigError("blur_length must be >= 0 and jpeg_quality in 0..100")


def sample_low_light(rng: np.random.Generator, strength: float = 1.0) -> LowLightParams:
    """Random night conditions; ``strength`` 0 = mild dusk, 1 = the full nighttime range."""
    s = float(np.clip(strength, 0.0, 1.0))
    gain = float(rng.uniform(0.5 - 0.4 * s, 0.8 - 0.45 * s))
    casts = ((1.0, 1.0, 1.0), (0.55, 0.85, 1.15), (1.15, 0.95, 0.7), (0.9, 1.05, 0.8))
    cast = np.array(casts[rng.integers(len(casts))]) * rng.uniform(0.9, 1.1, 3)
    return LowLightParams(
        gain=gain,
        gamma=float(rng.uniform(1.0, 1.0 + 1.0 * s)),
        cast=tuple(float(c) for c in cast),
        full_well=float(np.exp(rng.uniform(np.log(60.0), np.log(1000.0)))),
        read_noise=float(rng.uniform(0.002, 0.002 + 0.02 * s)),
        blur_length=int(rng.integers(0, 2 + int(6 * s))),
        blur_angle=float(rng.uniform(0, 180)),
        jpeg_quality=int(rng.integers(35, 95)) if rng.random() < 0.7 else 0,
    )


def _motion_kernel(length: int, angle: float) -> np.ndarray:
    k = np.zeros((length, length), np.float32)
    k[length // 2, :] = 1.0
    rot = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), angle, 1.0)
    k = cv2.warpAffine(k, rot, (length, length))
    return k / max(k.sum(), 1e-6)


def apply_low_light(frame: np.ndarray, params: LowLightParams, rng: np.random.Generator) -> np.ndarray:
    """Degrade a BGR uint8 frame (H, W, 3); returns a new uint8 frame. Pure given ``rng``'s state."""
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise ConfigError("apply_low_light expects an (H, W, 3) uint8 BGR array")
    img = frame.astype(np.float32) * (1.0 / 255.0)
    img = params.gain * np.power(img, params.gamma) * np.asarray(params.cast, np.float32)
    if params.blur_length > 1:
        img = cv2.filter2D(img, -1, _motion_kernel(params.blur_length, params.blur_angle))
    img = np.clip(img, 0.0, 1.0)
    # Shot noise: Poisson with mean img * full_well, in its Gaussian form (variance = mean), which
    # is what Poisson-Gaussian sensor models use above a few electrons and 10x faster than poisson.
    sigma = np.sqrt(img * (1.0 / params.full_well) + params.read_noise ** 2)
    img = img + sigma * rng.standard_normal(img.shape, dtype=np.float32)
    out = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if params.jpeg_quality:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, params.jpeg_quality])
        out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return out
