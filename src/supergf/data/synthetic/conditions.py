"""Appearance conditions of a traversal: lighting and season in the shader, then the sensor
(exposure, motion blur, noise, 8-bit quantisation) in numpy."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from supergf.data.synthetic.gl import MAX_LAMPS


def _sun(elevation_deg: float, azimuth_deg: float) -> tuple[float, float, float]:
    e, a = np.radians(elevation_deg), np.radians(azimuth_deg)
    return (float(np.cos(e) * np.cos(a)), float(np.cos(e) * np.sin(a)), float(np.sin(e)))


@dataclass(frozen=True)
class Condition:
    """Everything that changes the look of the same geometry.

    window_lit: fraction of windows (and shopfronts) that glow; lamp: street-lamp light strength;
    foliage_tint / foliage_mix: season colour of leaves; snow: cover of upward ground and roofs;
    noise: std of the sensor noise (fraction of full scale) before gain; blur_px: motion-blur length.
    """

    name: str
    ambient: tuple[float, float, float]
    sun_color: tuple[float, float, float]
    sun_dir: tuple[float, float, float]
    sky_top: tuple[float, float, float]
    sky_horizon: tuple[float, float, float]
    exposure: float = 1.0
    window_lit: float = 0.0
    window_glow: float = 0.0
    lamp: float = 0.0
    foliage_tint: tuple[float, float, float] = (0.3, 0.45, 0.2)
    foliage_mix: float = 0.0
    snow: float = 0.0
    fog: float = 0.002
    noise: float = 0.004
    gain: float = 1.0
    blur_px: float = 0.0

    def uniforms(self, lamp_positions: np.ndarray) -> dict[str, object]:
        """Shader uniforms; lamp_positions (L, 3), the lamps nearest the camera first."""
        lamps = np.zeros((MAX_LAMPS, 3))
        count = min(len(lamp_positions), MAX_LAMPS) if self.lamp > 0 else 0
        lamps[:count] = lamp_positions[:count]
        return {
            "u_ambient": self.ambient,
            "u_sun_dir": self.sun_dir,
            "u_sun_color": self.sun_color,
            "u_sky_top": self.sky_top,
            "u_sky_horizon": self.sky_horizon,
            "u_exposure": self.exposure,
            "u_window_lit": self.window_lit,
            "u_window_glow": self.window_glow,
            "u_lamp_pos": [tuple(map(float, p)) for p in lamps],
            "u_lamp_count": count,
            "u_lamp_color": (self.lamp, self.lamp * 0.8, self.lamp * 0.55),
            "u_lamp_glow": 1.5 * min(self.lamp, 1.0),
            "u_foliage_tint": self.foliage_tint,
            "u_foliage_mix": self.foliage_mix,
            "u_snow": self.snow,
            "u_fog_color": self.sky_horizon,
            "u_fog": self.fog,
        }

    def sensor(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The camera's 8-bit image (H, W, 3) of the rendered radiance rgb (H, W, 3) float in [0, 1]."""
        image = rgb
        if self.blur_px > 0:
            image = _motion_blur(image, self.blur_px, angle=float(rng.uniform(-0.3, 0.3)))
        # Signal-dependent (shot) plus constant (read) noise, then the gain amplifies both.
        sigma = np.sqrt(self.noise**2 + 0.5 * self.noise * image)
        image = (image + sigma * rng.standard_normal(image.shape, dtype=np.float32)) * self.gain
        return (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)


def _motion_blur(image: np.ndarray, length: float, angle: float) -> np.ndarray:
    size = int(np.ceil(length)) | 1
    kernel = np.zeros((size, size), np.float32)
    kernel[size // 2] = 1.0
    rotation = cv2.getRotationMatrix2D((size / 2 - 0.5, size / 2 - 0.5), np.degrees(angle), 1.0)
    kernel = cv2.warpAffine(kernel, rotation, (size, size))
    return cv2.filter2D(image, -1, kernel / kernel.sum())


CONDITIONS: dict[str, Condition] = {
    c.name: c
    for c in (
        Condition("day", ambient=(0.55, 0.58, 0.65), sun_color=(0.75, 0.7, 0.6), sun_dir=_sun(50, 30),
                  sky_top=(0.35, 0.55, 0.9), sky_horizon=(0.75, 0.82, 0.92)),
        Condition("overcast", ambient=(0.85, 0.85, 0.88), sun_color=(0.1, 0.1, 0.1), sun_dir=_sun(60, 0),
                  sky_top=(0.7, 0.72, 0.75), sky_horizon=(0.82, 0.83, 0.85), fog=0.008, noise=0.006),
        Condition("dusk", ambient=(0.3, 0.27, 0.36), sun_color=(0.55, 0.3, 0.12), sun_dir=_sun(6, 250),
                  sky_top=(0.2, 0.22, 0.45), sky_horizon=(0.9, 0.5, 0.3), exposure=1.3, window_lit=0.25,
                  window_glow=0.5, lamp=0.4, noise=0.008, gain=1.2),
        Condition("night", ambient=(0.008, 0.009, 0.018), sun_color=(0.0, 0.0, 0.0), sun_dir=_sun(-30, 0),
                  sky_top=(0.004, 0.005, 0.015), sky_horizon=(0.02, 0.02, 0.035), window_lit=0.4, window_glow=0.9,
                  lamp=0.7, fog=0.004, noise=0.03, gain=3.0, blur_px=5.0),
        Condition("autumn", ambient=(0.5, 0.5, 0.55), sun_color=(0.7, 0.6, 0.45), sun_dir=_sun(30, 200),
                  sky_top=(0.45, 0.55, 0.75), sky_horizon=(0.8, 0.8, 0.8), foliage_tint=(0.75, 0.35, 0.1), foliage_mix=0.8),
        Condition("winter", ambient=(0.65, 0.67, 0.72), sun_color=(0.45, 0.45, 0.45), sun_dir=_sun(20, 160),
                  sky_top=(0.6, 0.65, 0.72), sky_horizon=(0.85, 0.86, 0.88), foliage_tint=(0.4, 0.33, 0.25),
                  foliage_mix=0.7, snow=0.85, fog=0.006),
    )
}


def get_condition(name: str) -> Condition:
    if name not in CONDITIONS:
        raise ValueError(f"unknown condition {name!r}; choose one of {sorted(CONDITIONS)}")
    return CONDITIONS[name]
