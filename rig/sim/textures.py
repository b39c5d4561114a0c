"""Procedural solid textures: colours as functions of rest-pose 3D position, evaluated only at hit points.

A solid texture maps points (K, 3) in metres (a subject's rest pose, so the pattern moves with the cloth) to
linear RGB (K, 3) float32 in [0, 1]. Fabrics (stripes, checks, plaid, mottled noise) carry a fine weave on
top; skin has a gentle mottle. Everything is seeded and deterministic; palettes are written in sRGB (as a
person would pick them) and converted to linear once.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

#: Rest-pose points (K, 3) metres -> linear RGB (K, 3) float32.
SolidTexture = Callable[[F32], F32]

Unit = Annotated[float, Field(ge=0.0, le=1.0)]
RGB = tuple[Unit, Unit, Unit]


def srgb_to_linear(srgb: npt.ArrayLike) -> F32:
    """sRGB in [0, 1] to linear RGB (the IEC 61966-2-1 curve)."""
    c = np.clip(np.asarray(srgb, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def _srgb8(r: int, g: int, b: int) -> tuple[float, float, float]:
    lin = srgb_to_linear(np.array([r, g, b]) / 255.0)
    return (float(lin[0]), float(lin[1]), float(lin[2]))


# ---------------------------------------------------------------------------------------------- noise


@dataclass(frozen=True, slots=True)
class WaveNoise:
    """Smooth band-limited noise in [-1, 1]: a normalised sum of random plane waves (cheap, vectorised, C-inf).

    ``scale_m`` is the typical feature size; ``anisotropy`` > 0 tilts the wave directions toward z, which makes
    ring-like bands around limbs (cloth folds).
    """

    directions: F64  # (n, 3) wave vectors (radians per metre)
    phases: F64  # (n,)
    amplitudes: F64  # (n,)

    @classmethod
    def create(
        cls,
        rng: np.random.Generator,
        scale_m: float,
        octaves: int = 3,
        waves: int = 6,
        anisotropy: float = 0.0,
    ) -> WaveNoise:
        dirs, amps = [], []
        for octave in range(octaves):
            d = rng.normal(size=(waves, 3))
            d[:, 2] *= 1.0 + anisotropy
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            freq = 2.0 * np.pi / scale_m * (2.0**octave) * rng.uniform(0.8, 1.25, size=(waves, 1))
            dirs.append(d * freq)
            amps.append(np.full(waves, 0.5**octave))
        amplitudes = np.concatenate(amps)
        return cls(np.concatenate(dirs), rng.uniform(0.0, 2.0 * np.pi, amplitudes.size), amplitudes)

    def __call__(self, points_m: npt.NDArray[np.floating]) -> F64:
        waves = np.sin(np.asarray(points_m, dtype=np.float64) @ self.directions.T + self.phases)
        # The sum of n unit-variance-ish sines: divide by its RMS scale and squash into [-1, 1].
        rms = np.sqrt(0.5 * np.sum(self.amplitudes**2))
        return np.asarray(np.tanh((waves @ self.amplitudes) / (1.5 * rms)), dtype=np.float64)


# -------------------------------------------------------------------------------------------- patterns


def _mix(a: F64, b: F64, w: F64) -> F64:
    """Per-point blend (K, 3) of colours (3,) or per-point colours (K, 3) by weights (K,)."""
    a2 = a if a.ndim == 2 else a[None, :]
    b2 = b if b.ndim == 2 else b[None, :]
    return np.asarray(a2 * (1.0 - w[:, None]) + b2 * w[:, None], dtype=np.float64)


def _finish(colour: F64, points: F64, weave: Weave | None) -> F32:
    """The last step of every fabric: the weave's fine shading (if any), clipped to [0, 1], as float32."""
    if weave is not None:
        colour = colour * weave.factor(points)[:, None]
    return np.asarray(np.clip(colour, 0.0, 1.0), dtype=np.float32)


def _band(phase: F64, duty: float, softness: float) -> F64:
    """A soft square wave in [0, 1] of a phase in cycles: 1 on the first ``duty`` of each cycle."""
    f = phase - np.floor(phase)
    edge = max(softness, 1e-4)
    rise = np.clip(f / edge, 0.0, 1.0)
    fall = np.clip((duty - f) / edge + 1.0, 0.0, 1.0)
    return np.minimum(rise, fall)


@dataclass(frozen=True, slots=True)
class Weave:
    """A fine woven texture: thread-scale brightness variation multiplying a pattern."""

    pitch_m: float = 0.0015
    contrast: float = 0.04

    def factor(self, p: F64) -> F64:
        k = 2.0 * np.pi / self.pitch_m
        warp = np.sin(k * (p[:, 0] + p[:, 1])) * np.sin(k * p[:, 2])
        out: F64 = 1.0 + self.contrast * warp
        return out


@dataclass(frozen=True, slots=True)
class Solid:
    colour: F64
    weave: Weave | None = None

    def __call__(self, points: F32) -> F32:
        p = np.asarray(points, dtype=np.float64)
        out = np.broadcast_to(self.colour, (p.shape[0], 3)).copy()
        return _finish(out, p, self.weave)


@dataclass(frozen=True, slots=True)
class Stripes:
    """Parallel bands cycling through ``colours`` along ``direction`` (e.g. z for horizontal stripes)."""

    colours: F64  # (n, 3)
    period_m: float
    direction: F64  # (3,) unit
    softness: float = 0.04
    weave: Weave | None = None

    def __call__(self, points: F32) -> F32:
        p = np.asarray(points, dtype=np.float64)
        n = self.colours.shape[0]
        cycle = (p @ self.direction) / self.period_m  # one period holds all n colours
        band = cycle * n
        index = np.floor(band).astype(np.int64)
        frac = band - index
        # Soft edges: blend into the next colour over the last ``softness`` of each band.
        w = np.clip((frac - (1.0 - self.softness)) / max(self.softness, 1e-4), 0.0, 1.0)
        a = self.colours[index % n]
        b = self.colours[(index + 1) % n]
        out = a * (1.0 - w[:, None]) + b * w[:, None]
        return _finish(out, p, self.weave)


@dataclass(frozen=True, slots=True)
class Checks:
    """A 3D checkerboard (gingham-like on a body), squares of ``period_m``."""

    colour_a: F64
    colour_b: F64
    period_m: float
    weave: Weave | None = None

    def __call__(self, points: F32) -> F32:
        p = np.asarray(points, dtype=np.float64)
        cells = np.floor(p / self.period_m).astype(np.int64)
        odd = (cells.sum(axis=1) % 2).astype(np.float64)
        out = _mix(self.colour_a, self.colour_b, odd)
        return _finish(out, p, self.weave)


@dataclass(frozen=True, slots=True)
class Plaid:
    """Tartan: crossing bands of two colours over a base, darker where they cross."""

    base: F64
    colour_a: F64
    colour_b: F64
    period_m: float
    band_fraction: float = 0.3
    weave: Weave | None = None

    def __call__(self, points: F32) -> F32:
        p = np.asarray(points, dtype=np.float64)
        vertical = _band((p[:, 0] + p[:, 1]) / self.period_m, self.band_fraction, 0.05)
        horizontal = _band(p[:, 2] / self.period_m, self.band_fraction, 0.05)
        thin = _band((p[:, 2] / self.period_m) * 3.0 + 0.5, 0.12, 0.05) * (1.0 - horizontal)
        out = _mix(self.base, self.colour_a, horizontal)
        out = _mix(out, self.colour_b, 0.6 * vertical)
        out = _mix(out, self.colour_b, 0.8 * thin)
        out *= (1.0 - 0.25 * horizontal * vertical)[:, None]
        return _finish(out, p, self.weave)


@dataclass(frozen=True, slots=True)
class Mottled:
    """Two colours blended by smooth noise (heather, camouflage-ish, or skin with ``contrast`` small)."""

    colour_a: F64
    colour_b: F64
    noise: WaveNoise
    contrast: float = 1.0
    weave: Weave | None = None

    def __call__(self, points: F32) -> F32:
        p = np.asarray(points, dtype=np.float64)
        w = 0.5 + 0.5 * self.contrast * self.noise(p)
        out = _mix(self.colour_a, self.colour_b, w)
        return _finish(out, p, self.weave)


# --------------------------------------------------------------------------------------------- configs


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SolidTextureConfig(_Frozen):
    """One colour with a fine weave."""

    kind: Literal["solid"] = Field("solid", description="a plain colour")
    colour: RGB = Field(description="linear RGB in [0, 1]")


class StripesConfig(_Frozen):
    """Parallel stripes cycling through two or more colours."""

    kind: Literal["stripes"] = Field("stripes", description="stripes")
    colours: tuple[RGB, ...] = Field(min_length=2, max_length=6, description="linear RGB colours, in order")
    period_m: float = Field(0.04, gt=0.001, le=1.0, description="length of one cycle of all colours, metres")
    direction: Literal["horizontal", "vertical", "diagonal"] = Field(
        "horizontal", description="horizontal bands (across the body), vertical, or diagonal"
    )


class ChecksConfig(_Frozen):
    """A checkerboard of two colours."""

    kind: Literal["checks"] = Field("checks", description="checks (gingham)")
    colours: tuple[RGB, RGB] = Field(description="the two linear RGB colours")
    period_m: float = Field(0.02, gt=0.001, le=1.0, description="square size, metres")


class PlaidConfig(_Frozen):
    """Tartan: a base colour crossed by bands of two others."""

    kind: Literal["plaid"] = Field("plaid", description="plaid (tartan)")
    base: RGB = Field(description="background linear RGB colour")
    colours: tuple[RGB, RGB] = Field(description="horizontal and vertical band colours (linear RGB)")
    period_m: float = Field(0.08, gt=0.005, le=1.0, description="repeat of the pattern, metres")


class NoiseConfig(_Frozen):
    """Two colours mottled by smooth noise."""

    kind: Literal["noise"] = Field("noise", description="mottled noise (heather, camouflage)")
    colours: tuple[RGB, RGB] = Field(description="the two linear RGB colours blended")
    scale_m: float = Field(0.05, gt=0.001, le=2.0, description="typical blotch size, metres")


TextureConfig = Annotated[
    SolidTextureConfig | StripesConfig | ChecksConfig | PlaidConfig | NoiseConfig, Field(discriminator="kind")
]

_DIRECTIONS = {
    "horizontal": np.array([0.0, 0.0, 1.0]),
    "vertical": np.array([1.0, 0.0, 0.0]),
    "diagonal": np.array([0.5, 0.0, 0.5]) * np.sqrt(2.0),
}


def build_texture(config: TextureConfig, seed: int = 0) -> SolidTexture:
    """The solid texture a config describes (``seed`` drives the noise of noisy patterns)."""
    weave = Weave()
    if isinstance(config, SolidTextureConfig):
        return Solid(np.asarray(config.colour, dtype=np.float64), weave)
    if isinstance(config, StripesConfig):
        return Stripes(
            np.asarray(config.colours, dtype=np.float64),
            config.period_m,
            _DIRECTIONS[config.direction],
            weave=weave,
        )
    if isinstance(config, ChecksConfig):
        a, b = (np.asarray(c, dtype=np.float64) for c in config.colours)
        return Checks(a, b, config.period_m, weave)
    if isinstance(config, PlaidConfig):
        a, b = (np.asarray(c, dtype=np.float64) for c in config.colours)
        return Plaid(np.asarray(config.base, dtype=np.float64), a, b, config.period_m, weave=weave)
    a, b = (np.asarray(c, dtype=np.float64) for c in config.colours)
    noise = WaveNoise.create(np.random.default_rng(seed), config.scale_m)
    return Mottled(a, b, noise, weave=weave)


# -------------------------------------------------------------------------------------------- palettes

FABRIC_COLOURS = tuple(
    _srgb8(*c)
    for c in (
        (25, 35, 70),  # navy
        (30, 30, 32),  # black
        (225, 225, 220),  # off-white
        (128, 128, 130),  # grey
        (170, 30, 40),  # red
        (85, 95, 50),  # olive
        (60, 90, 140),  # denim blue
        (190, 170, 120),  # khaki
        (110, 25, 45),  # burgundy
        (215, 165, 40),  # mustard
        (20, 115, 115),  # teal
        (230, 150, 170),  # pink
        (70, 130, 70),  # green
        (240, 240, 235),  # white
    )
)
#: Skin tones from light to dark (sRGB), interpolated for each subject.
SKIN_TONES = tuple(
    _srgb8(*c)
    for c in ((247, 222, 204), (236, 196, 168), (214, 165, 130), (180, 126, 90), (136, 90, 62), (92, 60, 42))
)
HAIR_COLOURS = tuple(
    _srgb8(*c)
    for c in ((22, 18, 16), (55, 38, 28), (95, 66, 44), (140, 70, 40), (200, 165, 110), (165, 160, 155))
)
SHOE_COLOURS = tuple(
    _srgb8(*c) for c in ((20, 20, 22), (70, 45, 30), (235, 235, 235), (90, 90, 95), (40, 50, 90))
)
IRIS_COLOURS = tuple(_srgb8(*c) for c in ((70, 45, 25), (40, 25, 15), (80, 110, 140), (90, 110, 70)))


def pick_colour(
    palette: Sequence[tuple[float, float, float]], rng: np.random.Generator, jitter: float = 0.08
) -> RGB:
    """A palette colour with a little random variation in brightness and hue (linear RGB)."""
    base = np.asarray(palette[int(rng.integers(len(palette)))], dtype=np.float64)
    c = (
        base
        * rng.uniform(1.0 - jitter, 1.0 + jitter)
        * rng.uniform(1.0 - jitter / 2, 1.0 + jitter / 2, size=3)
    )
    c = np.clip(c, 0.0, 1.0)
    return (float(c[0]), float(c[1]), float(c[2]))


def random_skin_tone(rng: np.random.Generator) -> RGB:
    """A skin tone anywhere along the light-to-dark range (linear RGB)."""
    tones = np.asarray(SKIN_TONES, dtype=np.float64)
    x = rng.uniform(0.0, len(tones) - 1.0)
    i = min(int(x), len(tones) - 2)
    c = tones[i] * (1.0 - (x - i)) + tones[i + 1] * (x - i)
    c = np.clip(c * rng.uniform(0.95, 1.05, size=3), 0.0, 1.0)
    return (float(c[0]), float(c[1]), float(c[2]))


def random_fabric(rng: np.random.Generator) -> TextureConfig:
    """A random garment fabric: mostly plain colours, sometimes stripes, checks, plaid or mottled."""
    kind = rng.choice(["solid", "solid", "stripes", "checks", "plaid", "noise"])
    a = pick_colour(FABRIC_COLOURS, rng)
    b = pick_colour(FABRIC_COLOURS, rng)
    if kind == "solid":
        return SolidTextureConfig(colour=a)
    if kind == "stripes":
        return StripesConfig(
            colours=(a, b),
            period_m=float(rng.uniform(0.01, 0.08)),
            direction=rng.choice(["horizontal", "horizontal", "vertical", "diagonal"]).item(),
        )
    if kind == "checks":
        return ChecksConfig(colours=(a, b), period_m=float(rng.uniform(0.008, 0.03)))
    if kind == "plaid":
        return PlaidConfig(
            base=a, colours=(b, pick_colour(FABRIC_COLOURS, rng)), period_m=float(rng.uniform(0.05, 0.12))
        )
    return NoiseConfig(colours=(a, b), scale_m=float(rng.uniform(0.02, 0.1)))


def skin_texture(tone: RGB, seed: int) -> SolidTexture:
    """Skin: the tone with a gentle, slightly redder mottle."""
    base = np.asarray(tone, dtype=np.float64)
    flushed = np.clip(base * np.array([1.06, 0.92, 0.9]), 0.0, 1.0)
    return Mottled(base, flushed, WaveNoise.create(np.random.default_rng(seed), 0.04), contrast=0.6)


def hair_texture(colour: RGB, seed: int) -> SolidTexture:
    """Hair: fine strands of slightly varying brightness."""
    base = np.asarray(colour, dtype=np.float64)
    noise = WaveNoise.create(np.random.default_rng(seed), 0.004, octaves=2, anisotropy=-0.8)
    return Mottled(base * 0.75, np.clip(base * 1.25, 0.0, 1.0), noise, contrast=0.8)


@dataclass(frozen=True, slots=True)
class Eyes:
    """Eyeballs: white sclera, a coloured iris and a black pupil facing -y (the rest pose looks ahead)."""

    centres_m: F64  # (2, 3) eyeball centres, rest pose
    iris: F64  # (3,) linear RGB

    def __call__(self, points: F32) -> F32:
        p = np.asarray(points, dtype=np.float64)
        d0 = p - self.centres_m[0]
        d1 = p - self.centres_m[1]
        d = np.where((np.sum(d0 * d0, 1) < np.sum(d1 * d1, 1))[:, None], d0, d1)
        ahead = -d[:, 1] / np.maximum(np.linalg.norm(d, axis=1), 1e-9)  # cosine of the angle off the gaze
        sclera = np.array([0.75, 0.72, 0.68])
        out = np.where((ahead > 0.87)[:, None], self.iris[None], sclera[None])
        out = np.where((ahead > 0.975)[:, None], 0.01, out)
        return out.astype(np.float32)
