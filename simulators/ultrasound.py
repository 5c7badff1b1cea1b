"""B-mode images of the gel phantom for the probe on the UR5: a convolution model on the CPU.

What a linear-array scanner shows, built the way the textbooks' convolution model builds it
(Bamber & Dickinson; Jensen's "Field"-style simulators reduced to a separable PSF):

1. **Scatterers.** Tissue is sub-resolution scatterers of random strength, fixed *in the
   phantom*: each 0.15 mm voxel of the phantom's frame holds a complex Gaussian amplitude drawn
   from a hash of its index (nothing stored, the same voxel always the same value), so the
   speckle moves with the phantom and decorrelates as the plane slides in elevation, as a real
   one does. Each pixel sums the voxels of three planes across the slice thickness, weighted by
   the elevation beam profile. (Three planes, not one per voxel across the slice: the speckle
   decorrelates over a voxel of elevation motion rather than over the slice's thickness, the
   price of a moving probe's frame in ≈ 20 ms. Nothing here tracks speckle.)
2. **Echogenicity.** The scatterers' strength by what they are in: gel 1, the silicone tube's
   wall 4 (bright), its water-filled lumen 0.03 (anechoic), nothing above the phantom's
   surface; the catheter's tip a strong coherent reflector (×8, in phase: ≈ +30 dB over the
   gel) where its body crosses the slice.
3. **PSF.** The complex scatterer map convolved with the pulse-echo point-spread function at
   baseband (IQ): a Gaussian of the axial pulse length and of the lateral beam width — separable,
   so two 1-D filters. The modulus of the result is the envelope the scanner's detector takes of
   the RF line (what a Hilbert transform of the RF gives); the speckle of a uniform region is then
   Rayleigh-distributed (its mean/std → 1.91: tested).
4. **Attenuation.** Round trip ``exp(−2 α f z)`` (α in dB/cm/MHz), less a time-gain compensation
   that makes up ``tgc`` of it (as an operator sets the TGC sliders); an acoustic shadow under
   the tip (its echo takes the pulse's energy): the columns it covers are dimmed below it.
5. **Log compression.** ``20 log10`` of the envelope over a ``dynamic_range_db`` window, to 8
   bits, plus the electronic noise floor.

Pixel (u, v) — column, row — lies at ``ImageToProbe · (u, v, 0, 1)`` in the probe's frame (mm;
its z the beam's direction into the tissue, its x along the array), the calibration PLUS calls
ImageToProbe: the simulator places its pixels with the same matrix the daemon maps detections
with. Poses are 4×4 in {G}, metres; image geometry in mm, as its field names say.

The tissue's scatter field is kept while the probe and the phantom hold still relative to each
other (the speckle of a still probe is still); a frame then costs the tip, the PSF and the
compression (bench/ultrasound.py has the figures, still and moving).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import gaussian_filter1d

SPEED_OF_SOUND_MM_US = 1.54


@dataclass(frozen=True)
class ProbeImaging:
    """The scanner's settings and its image's geometry."""

    columns: int = 256
    rows: int = 320
    width_mm: float = 38.0  # the linear array's aperture: the image's lateral extent
    depth_mm: float = 50.0
    frequency_mhz: float = 7.5
    axial_fwhm_mm: float = 0.35  # the pulse-echo PSF's full widths at half maximum
    lateral_fwhm_mm: float = 0.8
    slice_fwhm_mm: float = 1.2  # the elevation beam width (slice thickness)
    attenuation_db_cm_mhz: float = 0.5
    tgc: float = 0.8  # the fraction of the attenuation the time-gain compensation makes up
    dynamic_range_db: float = 60.0
    noise_floor_db: float = -52.0  # electronic noise, relative to the gel's mean echo
    gain_db: float = 0.0

    @property
    def pixel_mm(self) -> tuple[float, float]:
        """(lateral, axial) size of a pixel, mm."""
        return self.width_mm / self.columns, self.depth_mm / self.rows

    def image_to_probe(self) -> np.ndarray:
        """The default ImageToProbe (4×4, mm per pixel): the image centred on the array, row 0 at
        the probe's face, rows along the probe's z."""
        sx, sz = self.pixel_mm
        T = np.eye(4)
        T[0, 0], T[0, 3] = sx, -0.5 * self.width_mm + 0.5 * sx
        T[1, 1] = 0.0
        T[2, 1], T[2, 3] = sz, 0.5 * sz
        T[1, 2] = 1.0  # the image's third axis (unused by pixels, which have w = 0) along the probe's y
        T[2, 2] = 0.0
        return T


@dataclass(frozen=True)
class Phantom:
    """A gel block with a silicone tube through it, in its own frame (mm): the block spans
    ``size_mm`` centred on the origin in x and y, from z = 0 (bottom) to z = size_mm[2] (its top
    surface); the tube runs along x at ``tube_center_mm`` (y, z)."""

    size_mm: tuple[float, float, float] = (120.0, 80.0, 60.0)
    tube_center_mm: tuple[float, float] = (0.0, 40.0)  # (y, z): 20 mm under the surface
    tube_inner_radius_mm: float = 2.5
    tube_wall_mm: float = 1.0
    seed: int = 7
    echogenicity: dict[str, float] = field(default_factory=lambda: {
        "gel": 1.0, "wall": 4.0, "lumen": 0.03, "tip": 8.0})


@dataclass(frozen=True)
class Tip:
    """The catheter's tip in {G} (m): the magnet's centre, the unit direction it points, its
    length and radius (the bright body the echo comes from)."""

    position: np.ndarray
    direction: np.ndarray
    length_mm: float = 5.0
    radius_mm: float = 1.0


_VOXEL_MM = 0.15
_ELEVATION_SAMPLES = (-1.0, 0.0, 1.0)  # in units of the slice's σ


def _mix(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser: a well-spread 64-bit hash of each element."""
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def scatterers(points_mm: np.ndarray, seed: int) -> np.ndarray:
    """The complex amplitude (unit variance) of the voxel holding each point (…, 3) of the phantom."""
    k = np.floor(points_mm * (1.0 / _VOXEL_MM)).astype(np.int64).view(np.uint64)
    with np.errstate(over="ignore"):
        key = (k[..., 0] * np.uint64(0x9E3779B97F4A7C15) + k[..., 1] * np.uint64(0xC2B2AE3D27D4EB4F)
               + k[..., 2] * np.uint64(0x165667B19E3779F9) + np.uint64(seed))
        h = _mix(key)
    u1 = ((h >> np.uint64(40)).astype(np.float32) + np.float32(0.5)) * np.float32(1.0 / (1 << 24))
    u2 = (h & np.uint64(0xFFFFFF)).astype(np.float32) * np.float32(2.0 * np.pi / (1 << 24))
    r = np.sqrt(-np.log(u1))  # Box–Muller: a complex Gaussian of unit variance (each part ½)
    out = np.empty(u1.shape, dtype=np.complex64)
    out.real = r * np.cos(u2)
    out.imag = r * np.sin(u2)
    return out


def _segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    t = np.clip(((points - a) @ d) / max(float(d @ d), 1e-12), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[..., None] * d), axis=-1)


class BModeSimulator:
    """Images of ``phantom`` (placed at ``phantom_pose``, 4×4 in {G}, m) seen by ``imaging``."""

    def __init__(self, imaging: ProbeImaging | None = None, phantom: Phantom | None = None,
                 image_to_probe: np.ndarray | None = None) -> None:
        self.imaging = imaging or ProbeImaging()
        self.phantom = phantom or Phantom()
        self.image_to_probe = self.imaging.image_to_probe() if image_to_probe is None else np.asarray(image_to_probe)
        im = self.imaging
        v, u = np.mgrid[0:im.rows, 0:im.columns].astype(float)
        pixels = np.stack([u, v, np.zeros_like(u), np.ones_like(u)], axis=-1)
        self._pixels_probe = pixels @ self.image_to_probe.T  # (rows, columns, 4), mm in the probe's frame
        sx, sz = im.pixel_mm
        fwhm = 2.0 * math.sqrt(2.0 * math.log(2.0))
        self._sigma_px = (im.axial_fwhm_mm / fwhm / sz, im.lateral_fwhm_mm / fwhm / sx)
        self._slice_sigma_mm = im.slice_fwhm_mm / fwhm
        weights = np.exp(-0.5 * np.square(_ELEVATION_SAMPLES))
        self._elevation_weights = weights / np.sqrt(np.sum(weights ** 2))  # unit variance after the sum
        depth_mm = self._pixels_probe[..., 2]
        loss_db = 2.0 * im.attenuation_db_cm_mhz * im.frequency_mhz * depth_mm / 10.0 * (1.0 - im.tgc)
        self._attenuation = (10.0 ** (-loss_db / 20.0)).astype(np.float32)
        self._tissue_cache: tuple[bytes, np.ndarray] | None = None
        self._pixels_probe = self._pixels_probe.astype(np.float32)

    def _echogenicity(self, points: np.ndarray) -> np.ndarray:
        """The scatterers' strength at each phantom point (…, 3), mm: gel, the tube's wall and lumen."""
        ph = self.phantom
        e = ph.echogenicity
        sx, sy, sz = ph.size_mm
        x, y, z = points[..., 0], points[..., 1], points[..., 2]
        inside = (np.abs(x) <= sx / 2) & (np.abs(y) <= sy / 2) & (z >= 0.0) & (z <= sz)
        r = np.hypot(y - ph.tube_center_mm[0], z - ph.tube_center_mm[1])
        strength = np.where(inside, np.float32(e["gel"]), np.float32(0.0))
        strength[inside & (r <= ph.tube_inner_radius_mm + ph.tube_wall_mm)] = e["wall"]
        strength[inside & (r < ph.tube_inner_radius_mm)] = e["lumen"]
        return strength

    def _tissue(self, probe_in_phantom: np.ndarray) -> np.ndarray:
        """The tissue's complex scatter field in the image (before the PSF): the speckle's source,
        the same for the same pose (a probe held still shows still speckle, as a real one does)."""
        key = np.round(probe_in_phantom, 4).tobytes()  # 0.1 µm, 1e-4 of a radian
        if self._tissue_cache is not None and self._tissue_cache[0] == key:
            return self._tissue_cache[1]
        base = (self._pixels_probe @ probe_in_phantom.T)[..., :3]  # (rows, columns, 3), phantom frame, mm
        elevation_axis = probe_in_phantom[:3, 1]
        field_iq = np.zeros(base.shape[:2], dtype=np.complex64)
        for k, w in zip(_ELEVATION_SAMPLES, self._elevation_weights, strict=True):
            field_iq += (w * scatterers(base + (k * self._slice_sigma_mm) * elevation_axis, self.phantom.seed)
                         ).astype(np.complex64)
        field_iq *= self._echogenicity(base)  # the tube's geometry from the slice's middle
        self._tissue_cache = (key, field_iq)
        return field_iq

    def _tip_echo(self, probe_in_phantom: np.ndarray, tip_mm: tuple[np.ndarray, np.ndarray, float]
                  ) -> tuple[np.ndarray, tuple[slice, slice]] | None:
        """The tip's coherent echo where its body crosses the slice, on the pixels around it only."""
        a, b, radius = tip_mm
        to_probe = np.linalg.inv(probe_in_phantom)
        reach = radius + 2.0 * self._slice_sigma_mm
        ends = [(to_probe @ np.append(p, 1.0))[:3] for p in (a, b)]
        if min(e[1] for e in ends) > reach or max(e[1] for e in ends) < -reach:
            return None  # the tip is wholly on one side of the slice
        pixel_of = np.linalg.inv(self.image_to_probe)
        corners = np.array([(pixel_of @ np.append(e, 1.0))[:2] for e in ends])
        sx, sz = self.imaging.pixel_mm
        margin = np.array([reach / sx, reach / sz]) + 2
        lo = np.maximum(np.floor(corners.min(axis=0) - margin).astype(int), 0)
        hi = np.minimum(np.ceil(corners.max(axis=0) + margin).astype(int) + 1,
                        [self.imaging.columns, self.imaging.rows])
        if np.any(hi <= lo):
            return None
        window = (slice(lo[1], hi[1]), slice(lo[0], hi[0]))
        base = (self._pixels_probe[window] @ probe_in_phantom.T)[..., :3]
        elevation_axis = probe_in_phantom[:3, 1]
        echo = np.zeros(base.shape[:2])
        tip = self.phantom.echogenicity["tip"]
        for k, w in zip(_ELEVATION_SAMPLES, self._elevation_weights, strict=True):
            points = base + (k * self._slice_sigma_mm) * elevation_axis
            echo += w * np.where(_segment_distance(points, a, b) <= radius, tip, 0.0)
        if not np.any(echo > 0):
            return None
        return echo, window

    def image(self, probe_pose: np.ndarray, phantom_pose: np.ndarray, tip: Tip | None = None) -> np.ndarray:
        """The B-mode frame (rows × columns, uint8) with the probe at ``probe_pose`` (4×4 in {G},
        m: the frame ImageToProbe maps into)."""
        return self.compress(self.envelope(probe_pose, phantom_pose, tip))

    def envelope(self, probe_pose: np.ndarray, phantom_pose: np.ndarray, tip: Tip | None = None) -> np.ndarray:
        """The detected envelope before log compression (linear: the gel's speckle has unit mean power
        at the face, a Rayleigh envelope of mean √π/2)."""
        to_phantom = np.linalg.inv(_mm(phantom_pose))
        probe_in_phantom = to_phantom @ _mm(probe_pose)
        field_iq = self._tissue(probe_in_phantom).copy()
        if tip is not None:
            centre = (to_phantom @ np.append(np.asarray(tip.position) * 1e3, 1.0))[:3]
            direction = to_phantom[:3, :3] @ np.asarray(tip.direction, dtype=float)
            direction /= max(float(np.linalg.norm(direction)), 1e-12)
            half = 0.5 * tip.length_mm * direction
            echo = self._tip_echo(probe_in_phantom, (centre - half, centre + half, tip.radius_mm))
            if echo is not None:
                values, window = echo
                field_iq[window] += values  # in phase across it: one bright blob, not speckle
                columns = window[1]
                hit = np.zeros(field_iq.shape, dtype=bool)
                hit[window] = values > 0
                field_iq[:, columns] *= self._shadow(hit[:, columns])
        field_iq *= self._attenuation
        sigma_axial, sigma_lateral = self._sigma_px
        real = gaussian_filter1d(gaussian_filter1d(field_iq.real, sigma_axial, axis=0), sigma_lateral, axis=1)
        imag = gaussian_filter1d(gaussian_filter1d(field_iq.imag, sigma_axial, axis=0), sigma_lateral, axis=1)
        # normalised so that the gel's speckle has unit mean power whatever the PSF's size
        gain = math.sqrt(2.0 * math.sqrt(math.pi) * sigma_axial * 2.0 * math.sqrt(math.pi) * sigma_lateral)
        return gain * np.hypot(real, imag)

    @staticmethod
    def _shadow(hit: np.ndarray, transmitted: float = 0.15) -> np.ndarray:
        """Below the tip's echo, in the columns it covers, the pulse carries ``transmitted`` of its energy."""
        below = np.cumsum(hit, axis=0) > 0
        below &= ~hit
        return np.where(below, math.sqrt(transmitted), 1.0)

    def compress(self, envelope: np.ndarray) -> np.ndarray:
        im = self.imaging
        noise = 10.0 ** (im.noise_floor_db / 20.0)
        db = 20.0 * np.log10(np.hypot(envelope, noise) + 1e-12) + im.gain_db
        top = 30.0  # dB above the gel's mean echo at the window's top: the gel mid-grey, the tip white
        scaled = (db - (top - im.dynamic_range_db)) / im.dynamic_range_db
        return np.clip(np.round(255.0 * scaled), 0, 255).astype(np.uint8)

    def pixel_to_probe(self, u: float, v: float) -> np.ndarray:
        """A pixel's point in the probe's frame, mm."""
        return (self.image_to_probe @ np.array([u, v, 0.0, 1.0]))[:3]


def _mm(pose_m: np.ndarray) -> np.ndarray:
    T = np.array(pose_m, dtype=float)
    T[:3, 3] *= 1e3
    return T
