"""ESIM-style event generation with the sensor non-idealities of v2e and Prophesee's simulator.

Per pixel a reference log level; every crossing of reference +- C between two renders emits an
event at the linearly interpolated crossing time and moves the reference. Options: per-pixel
threshold mismatch, different ON/OFF thresholds, a first-order photoreceptor low-pass whose
bandwidth falls with intensity, a refractory period (the event is dropped, the reference still
moves), leak events, shot noise and hot pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evvo.tools.simulate.config import EventSensorSpec

LOG_EPS = 1e-3


def log_intensity(image: np.ndarray) -> np.ndarray:
    """ESIM's ``L = log(eps + I)`` for I in [0, 1], float32."""
    return np.log(LOG_EPS + image.astype(np.float32))


@dataclass
class SensorParams:
    """One sequence's event sensor (drawn once per sequence)."""

    threshold_on: np.ndarray  # (H, W) float32, log units
    threshold_off: np.ndarray  # (H, W) float32
    refractory_us: float
    lowpass_hz: float  # 0 = no low-pass
    leak_hz: float
    shot_hz: float
    hot_pixels: np.ndarray  # (K,) flat pixel indices
    hot_rate_hz: float

    @property
    def is_ideal(self) -> bool:
        return (
            self.refractory_us == 0
            and self.lowpass_hz == 0
            and self.leak_hz == 0
            and self.shot_hz == 0
            and len(self.hot_pixels) == 0
            and float(np.ptp(self.threshold_on)) == 0
        )

    def summary(self) -> dict:
        return {
            "threshold_on_mean": float(self.threshold_on.mean()),
            "threshold_off_mean": float(self.threshold_off.mean()),
            "threshold_sigma": float(self.threshold_on.std()),
            "refractory_us": self.refractory_us,
            "lowpass_hz": self.lowpass_hz,
            "leak_hz": self.leak_hz,
            "shot_hz": self.shot_hz,
            "num_hot_pixels": len(self.hot_pixels),
        }


def draw_sensor(
    rng: np.random.Generator, spec: EventSensorSpec, shape: tuple[int, int], clean: bool
) -> SensorParams:
    """Draw the non-idealities within the spec's ranges; ``clean`` gives the ideal sensor."""
    h, w = shape
    c_on = float(rng.uniform(*spec.threshold))
    if clean:
        on = np.full(shape, c_on, np.float32)
        return SensorParams(on, on.copy(), 0.0, 0.0, 0.0, 0.0, np.zeros(0, np.int64), 0.0)
    c_off = c_on * float(rng.uniform(*spec.off_ratio))
    sigma = float(rng.uniform(*spec.mismatch_sigma))
    on = np.clip(rng.normal(c_on, sigma, shape), 0.03, None).astype(np.float32)
    off = np.clip(rng.normal(c_off, sigma, shape), 0.03, None).astype(np.float32)
    n_hot = int(rng.uniform(*spec.hot_pixel_fraction) * h * w)
    hot = rng.choice(h * w, size=n_hot, replace=False) if n_hot else np.zeros(0, np.int64)
    return SensorParams(
        threshold_on=on,
        threshold_off=off,
        refractory_us=float(rng.uniform(*spec.refractory_us)),
        lowpass_hz=float(rng.uniform(*spec.lowpass_hz)),
        leak_hz=float(rng.uniform(*spec.leak_hz)),
        shot_hz=float(rng.uniform(*spec.shot_hz)),
        hot_pixels=np.asarray(hot, np.int64),
        hot_rate_hz=float(rng.uniform(50, 500)) if n_hot else 0.0,
    )


class EventGenerator:
    """Turns a sequence of renders (log intensity at increasing times) into events."""

    def __init__(self, params: SensorParams, first_image: np.ndarray, t0_us: float, seed: int):
        self.params = params
        self.shape = first_image.shape
        self.rng = np.random.default_rng(seed)
        level = log_intensity(first_image).ravel()
        self.filtered = level.copy()  # photoreceptor output (log)
        self.reference = level.copy()
        if not params.is_ideal:
            # A real sensor starts in an arbitrary state: any reference that fires no event on
            # a static image, i.e. L - ref in (-C_off, C_on).
            on, off = params.threshold_on.ravel(), params.threshold_off.ravel()
            u = self.rng.uniform(0, 1, level.shape).astype(np.float32)
            self.reference = (level - on + u * (on + off)).astype(np.float32)
        self.last_event_us = np.full(level.shape, -np.inf)
        self.t_us = float(t0_us)
        self._on = params.threshold_on.ravel()
        self._off = params.threshold_off.ravel()

    def _lowpass(self, level: np.ndarray, intensity: np.ndarray, dt_s: float) -> np.ndarray:
        p = self.params
        if p.lowpass_hz <= 0:
            return level
        # bandwidth scales with intensity: about 7 % of f3dB at black (v2e)
        f = p.lowpass_hz * (0.07 + 0.93 * np.clip(intensity, 0, 1))
        alpha = 1.0 - np.exp(-2 * np.pi * f * dt_s)
        return (self.filtered + alpha * (level - self.filtered)).astype(np.float32)

    def step(self, image: np.ndarray, t_us: float) -> tuple[np.ndarray, ...]:
        """Events between the previous render and this one: (x, y, t_us float64, p) unsorted."""
        dt_us = t_us - self.t_us
        intensity = image.ravel()
        new = self._lowpass(log_intensity(intensity), intensity, dt_us / 1e6)
        old = self.filtered
        if self.params.leak_hz > 0:  # leak: the reference drifts down, ON events appear
            self.reference -= self._on * np.float32(self.params.leak_hz * dt_us / 1e6)
        idx, times, pol = self._crossings(old, new, dt_us)
        self.filtered = new
        t_prev = self.t_us
        self.t_us = t_us
        noise = self._noise(intensity, t_prev, dt_us)
        if noise is not None:
            idx = np.concatenate([idx, noise[0]])
            times = np.concatenate([times, noise[1]])
            pol = np.concatenate([pol, noise[2]])
        keep = self._refractory(idx, times)  # signal and noise events alike
        idx, times, pol = idx[keep], times[keep], pol[keep]
        w = self.shape[1]
        return (idx % w).astype(np.uint16), (idx // w).astype(np.uint16), times, pol

    def _crossings(
        self, old: np.ndarray, new: np.ndarray, dt_us: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ref = self.reference
        up = np.floor((new - ref) / self._on).astype(np.int64)
        down = np.floor((ref - new) / self._off).astype(np.int64)
        counts = np.where(up > 0, up, np.where(down > 0, -down, 0))
        active = np.flatnonzero(counts)
        if len(active) == 0:
            return np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int8)
        n = np.abs(counts[active])
        sign = np.sign(counts[active]).astype(np.float32)
        step = np.where(sign > 0, self._on[active], -self._off[active])
        # every crossing k = 1..n of pixel i: level ref + k * step
        pix = np.repeat(active, n)
        k = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n) + 1
        level = ref[pix] + k * np.repeat(step, n)
        span = new[pix] - old[pix]
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = (level - old[pix]) / span
        # crossings without a brightness change (leak drift) get a random time in the interval
        flat = ~np.isfinite(frac)
        frac[flat] = self.rng.uniform(0, 1, int(flat.sum()))
        times = self.t_us + np.clip(frac, 0.0, 1.0) * dt_us
        pol = (np.repeat(sign, n) > 0).astype(np.int8)
        self.reference[active] = ref[active] + n * step
        return pix, times, pol

    def _refractory(self, pix: np.ndarray, times: np.ndarray) -> np.ndarray:
        """Drop events within the refractory period of the pixel's previous emitted event.

        Exact: the crossings of each pixel are visited in time order, one rank at a time
        (vectorised over pixels; a render interval holds only a few crossings per pixel).
        """
        r = self.params.refractory_us
        if r <= 0 or len(pix) == 0:
            if len(pix):
                np.maximum.at(self.last_event_us, pix, times)
            return np.ones(len(pix), bool)
        order = np.lexsort((times, pix))
        pix_o, t_o = pix[order], times[order]
        uniq, start, local = np.unique(pix_o, return_index=True, return_inverse=True)
        rank = np.arange(len(pix_o)) - start[local]
        last = self.last_event_us[uniq].copy()
        kept_o = np.zeros(len(pix_o), bool)
        for k in range(int(rank.max()) + 1):
            sel = np.flatnonzero(rank == k)
            ok = t_o[sel] - last[local[sel]] >= r
            kept_o[sel] = ok
            last[local[sel[ok]]] = t_o[sel[ok]]
        self.last_event_us[uniq] = last
        keep = np.zeros(len(pix), bool)
        keep[order] = kept_o
        return keep

    def _noise(self, intensity: np.ndarray, t_prev: float, dt_us: float):
        p = self.params
        parts = []
        n_pix = intensity.size
        if p.shot_hz > 0:
            # rate per pixel p.shot_hz * (1 - 0.75 I): draw at the peak rate, thin by the ratio
            n = self.rng.poisson(p.shot_hz * n_pix * dt_us / 1e6)
            if n:
                idx = self.rng.integers(0, n_pix, n)
                keep = self.rng.random(n) < 1 - 0.75 * np.clip(intensity[idx], 0, 1)
                parts.append(idx[keep])
        if len(p.hot_pixels):
            n = self.rng.poisson(p.hot_rate_hz * len(p.hot_pixels) * dt_us / 1e6)
            if n:
                parts.append(self.rng.choice(p.hot_pixels, size=n))
        if not parts:
            return None
        idx = np.concatenate(parts).astype(np.int64)
        times = t_prev + self.rng.uniform(0, dt_us, len(idx))
        pol = self.rng.integers(0, 2, len(idx)).astype(np.int8)
        self.reference[idx] = self.filtered[idx]  # a noise event resets the pixel's level
        return idx, times, pol
