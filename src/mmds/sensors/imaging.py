"""Sensor models of the RGB and depth cameras (what a condition changes after rendering).

The renderer gives the scene's linear radiance (MuJoCo's shading is linear in light
intensity and not gamma-encoded; 1.0 = a white surface fully lit by the stock lights).
:class:`RGBSensor` turns radiance into 8-bit pixels the way a camera does:

1. veiling glare: a fraction ``glare`` of the image, blurred by a Gaussian of
   ``glare_sigma`` x image width, scatters in the lens and adds to every pixel;
2. photon shot noise and read noise: with ``full_well`` electrons at full scale, a signal
   ``s`` holds ``s * full_well`` electrons with Poisson (normal-approximated) noise, plus a
   read noise of ``read_noise`` electrons; ``full_well = inf`` means noise-free;
3. analogue gain ``gain`` (ISO), then clipping to [0, 1] and 8-bit quantisation.

With the defaults the sensor is the identity on MuJoCo's 8-bit render.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class RGBSensor:
    """RGB camera: glare, shot / read noise, gain, clipping, 8-bit quantisation."""

    gain: float = 1.0
    full_well: float = math.inf  # electrons at full scale
    read_noise: float = 0.0  # electrons (std)
    glare: float = 0.0  # fraction of light scattered into veiling glare
    glare_sigma: float = 0.15  # glare blur std as a fraction of the image width

    @property
    def is_identity(self) -> bool:
        return self.gain == 1.0 and math.isinf(self.full_well) and self.read_noise == 0 and self.glare == 0

    def apply(self, radiance: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Linear radiance (H, W, 3) float -> RGB (H, W, 3) uint8."""
        s = np.asarray(radiance, dtype=np.float32)
        if self.glare > 0:
            sigma = self.glare_sigma * s.shape[1]
            from scipy.ndimage import gaussian_filter  # here: scipy costs every command importing sensors ~0.7 s

            s = (1.0 - self.glare) * s + self.glare * gaussian_filter(s, sigma=(sigma, sigma, 0), mode="nearest")
        if not math.isinf(self.full_well) or self.read_noise > 0:
            fw = self.full_well if not math.isinf(self.full_well) else 1e12
            electrons = np.maximum(s, 0.0) * fw
            std = np.sqrt(electrons + self.read_noise**2)
            s = (electrons + std * rng.standard_normal(s.shape, dtype=np.float32)) / fw
        if self.gain != 1.0:
            s = s * self.gain
        return np.rint(np.clip(s, 0.0, 1.0) * 255.0).astype(np.uint8)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class DepthSensor:
    """Depth camera: axial noise with std ``noise_coeff * z**2`` metres (structured-light model).

    Only depths inside the working range ``max_range`` get noise; farther pixels (horizon, sky)
    stay as rendered, since writers and encoders clip them to the task's ``depth_max`` anyway.
    """

    noise_coeff: float = 0.0  # 1/m

    @property
    def is_identity(self) -> bool:
        return self.noise_coeff == 0

    def apply(self, depth: np.ndarray, rng: np.random.Generator, max_range: float = np.inf) -> np.ndarray:
        """Metric depth (H, W) float32 -> noisy metric depth (H, W) float32, never negative."""
        if self.is_identity:
            return depth
        noise = self.noise_coeff * depth**2 * rng.standard_normal(depth.shape, dtype=np.float32)
        noisy = np.where(depth < max_range, depth + noise, depth)
        return np.maximum(noisy, 0.0).astype(np.float32)

    def to_dict(self) -> dict:
        return asdict(self)
