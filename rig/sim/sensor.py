"""OAK-like sensor models: what the colour sensor and the stereo depth engine make of the noise-free render.

Colour: exposure and gain scale the radiance, shot and read noise are added in linear light, then the sRGB
curve and 8-bit quantisation (BGR, as OpenCV and depthai deliver it).

Depth (aligned to colour, in millimetres as StereoDepth outputs it): noise lives in disparity space, so the
depth error grows as z^2 / (f * B); disparity is quantised to the sub-pixel step, depth to whole millimetres.
Points that either stereo imager cannot see are holes (the occlusion shadow beside every depth edge); at the
edges themselves some pixels are lost and some "fly" between foreground and background; readings outside the
range limits are invalid (0), as on the device. A depth calibration error (scale, bias, a misalignment to
colour) can be injected: it applies to the measured depth, as on a real sensor with a miscalibrated pair.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from rig.sim.scene import F32

U8 = npt.NDArray[np.uint8]
U16 = npt.NDArray[np.uint16]

_LUT_SIZE = 4096


def _srgb_lut() -> U8:
    x = np.linspace(0.0, 1.0, _LUT_SIZE)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(srgb * 255.0).astype(np.uint8)


#: linear [0, 1] quantised to 12 bits -> 8-bit sRGB
_SRGB_LUT = _srgb_lut()

_BANK_LOCK = threading.Lock()
_bank: F32 = np.zeros(0, dtype=np.float32)


def gaussian_noise(shape: tuple[int, ...], rng: np.random.Generator) -> F32:
    """Standard normal noise of ``shape``, as a window at a random offset into a fixed bank of samples.

    Drawing 3 M fresh normals per colour frame was the sensor's largest cost; a window into a bank four times
    the frame size is Gaussian per pixel and independent across pixels, and the window offset (drawn from
    ``rng``) differs per frame and camera, so the result stays deterministic for a seed.
    """
    global _bank
    n = int(np.prod(shape))
    with _BANK_LOCK:
        if _bank.size < 4 * n:
            _bank = np.random.default_rng(0x5EED).standard_normal(4 * n, dtype=np.float32)
        bank = _bank
    offset = int(rng.integers(0, bank.size - n + 1))
    return bank[offset : offset + n].reshape(shape)


@dataclass(frozen=True, slots=True)
class ColourSensorModel:
    """Exposure, gain and noise of the colour imager."""

    exposure_us: float = 8000.0
    iso: int = 400
    #: exposure x ISO giving a radiance of 1.0 a full-scale signal
    reference_exposure_iso: float = 8000.0 * 400 * 1.15
    full_well_e: float = 6000.0  # electrons at full scale, at base ISO 100
    read_noise_e: float = 4.0
    enabled_noise: bool = True

    def capture(self, rgb_linear: F32, rng: np.random.Generator) -> U8:
        """Radiance (H, W, 3) linear -> 8-bit BGR image."""
        gain = np.float32(self.exposure_us * self.iso / self.reference_exposure_iso)
        if self.enabled_noise:
            # electrons collected scale with exposure (ISO is analogue gain after collection)
            electrons_full = np.float32(self.full_well_e * (100.0 / self.iso))
            e = rgb_linear * (gain * electrons_full)  # a new float32 array; the rest works in place
            np.maximum(e, 0.0, out=e)
            sigma = np.sqrt(e + np.float32(self.read_noise_e**2))
            sigma *= gaussian_noise(e.shape, rng)
            e += sigma
            e *= np.float32((_LUT_SIZE - 1) / electrons_full)
        else:
            e = rgb_linear * (gain * np.float32(_LUT_SIZE - 1))
        np.clip(e, 0.0, _LUT_SIZE - 1, out=e)
        e += np.float32(0.5)
        codes = e.astype(np.uint16)
        return np.ascontiguousarray(_SRGB_LUT[codes[..., ::-1]])


def shift_image(image: U16, shift_px: tuple[int, int]) -> U16:
    """``image`` with its content moved by (du, dv) whole pixels (right, down); uncovered pixels are 0."""
    du, dv = shift_px
    if du == 0 and dv == 0:
        return image
    h, w = image.shape
    out = np.zeros_like(image)
    if abs(du) < w and abs(dv) < h:
        out[max(dv, 0) : h + min(dv, 0), max(du, 0) : w + min(du, 0)] = image[
            max(-dv, 0) : h + min(-dv, 0), max(-du, 0) : w + min(-du, 0)
        ]
    return out


@dataclass(frozen=True, slots=True)
class StereoDepthModel:
    """The stereo pair and StereoDepth engine, as seen in the depth image aligned to colour."""

    baseline_m: float = 0.075
    stereo_focal_px: float = 441.0  # focal length of the stereo imagers at the depth resolution
    disparity_sigma_px: float = 0.06
    subpixel_fraction_bits: int = 3
    min_depth_m: float = 0.35
    max_depth_m: float = 8.0
    edge_jump_rel: float = 0.04  # relative depth jump that marks a depth edge
    edge_hole_prob: float = 0.35
    edge_flying_prob: float = 0.35
    random_hole_prob: float = 0.002
    enabled_noise: bool = True
    depth_scale: float = 1.0  # injected calibration error: measured = scale * depth + bias
    depth_bias_m: float = 0.0
    depth_shift_px: tuple[int, int] = (0, 0)  # (du, dv): the depth map's content moves right/down

    def sigma_z_m(self, z_m: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Standard deviation of depth at distance z (first order): z^2 sigma_d / (f B)."""
        z = np.asarray(z_m, dtype=np.float64)
        return z * z * self.disparity_sigma_px / (self.stereo_focal_px * self.baseline_m)

    def measure(self, z_m: F32, stereo_visible: npt.NDArray[np.bool_], rng: np.random.Generator) -> U16:
        """True z-depth (h, w) (inf where empty) and stereo visibility -> depth in mm (uint16, 0 = invalid)."""
        z = z_m.astype(np.float64)
        valid = np.isfinite(z) & stereo_visible
        fb = self.stereo_focal_px * self.baseline_m
        disparity = np.where(valid, fb / np.where(valid, z, 1.0), 0.0)
        if self.enabled_noise:
            disparity = disparity + rng.standard_normal(z.shape) * self.disparity_sigma_px
            step = 1.0 / (1 << self.subpixel_fraction_bits)
            disparity = np.round(disparity / step) * step
        valid &= disparity > 0
        depth = np.where(valid, fb / np.where(valid, disparity, 1.0), 0.0)
        if self.enabled_noise:
            depth, valid = self._edge_artefacts(depth, valid, z, rng)
            valid &= rng.random(z.shape) >= self.random_hole_prob
        if self.depth_scale != 1.0 or self.depth_bias_m != 0.0:
            depth = depth * self.depth_scale + self.depth_bias_m
        valid &= (depth >= self.min_depth_m) & (depth <= self.max_depth_m)
        mm = np.where(valid, np.round(depth * 1000.0), 0.0)
        return shift_image(np.clip(mm, 0, 65535).astype(np.uint16), self.depth_shift_px)

    def _edge_artefacts(
        self,
        depth: npt.NDArray[np.float64],
        valid: npt.NDArray[np.bool_],
        z_true: npt.NDArray[np.float64],
        rng: np.random.Generator,
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
        filled = np.where(np.isfinite(z_true), z_true, 1e3)
        near = ndimage.minimum_filter(filled, size=3)
        far = ndimage.maximum_filter(filled, size=3)
        edge = (far - near) > self.edge_jump_rel * near
        roll = rng.random(depth.shape)
        hole = edge & (roll < self.edge_hole_prob)
        # a flying pixel is a measurable one whose matching window straddled the edge
        flying = valid & edge & ~hole & (roll < self.edge_hole_prob + self.edge_flying_prob) & (far < 1e2)
        alpha = rng.random(depth.shape)
        depth = np.where(flying, near + alpha * (far - near), depth)
        valid = valid & ~hole
        return depth, valid
