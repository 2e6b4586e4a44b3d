"""The film: per-pixel sums of radiance samples over the render region.

Pixel (row 0 = top) sums and sample counts are accumulated in float64 so thousands of
passes average without drift.  Non-finite or negative samples never reach the sums: they
are counted and dropped (and the count is reported in the render stats), so a render that
discarded samples says so instead of hiding it.
"""
from __future__ import annotations

import numpy as np


class Film:
    def __init__(self, width: int, height: int):
        self.width = int(width)
        self.height = int(height)
        n = self.width * self.height
        self.sum = np.zeros((n, 3), np.float64)
        # Light-tracing splats are normalised by the number of light paths, not by
        # the pixel's own sample count, so they have their own buffer.
        self.splat = np.zeros((n, 3), np.float64)
        self.samples = np.zeros(n, np.float64)
        self.splat_passes = 0
        # Progressive photon mapping keeps its own per-pixel estimate (tau / (N_e pi R^2));
        # it is added on top of the averaged samples (emission and direct light).
        self.progressive = None
        self.dropped = 0

    def _finite(self, values: np.ndarray) -> np.ndarray:
        ok = np.all(np.isfinite(values), axis=1) & np.all(values >= 0.0, axis=1)
        bad = int(ok.size - np.count_nonzero(ok))
        if bad:
            self.dropped += bad
        return ok

    def add_samples(self, pixel: np.ndarray, radiance: np.ndarray) -> None:
        """Add one sample per entry: ``pixel`` flat indices (row-major, top row first)."""
        ok = self._finite(radiance)
        self.samples += np.bincount(pixel, minlength=self.samples.size)  # dropped still count as a sample
        pixel, radiance = pixel[ok], radiance[ok]
        for c in range(3):
            self.sum[:, c] += np.bincount(pixel, weights=radiance[:, c], minlength=self.samples.size)

    def add_splats(self, pixel: np.ndarray, radiance: np.ndarray) -> None:
        ok = self._finite(radiance)
        pixel, radiance = pixel[ok], radiance[ok]
        for c in range(3):
            self.splat[:, c] += np.bincount(pixel, weights=radiance[:, c], minlength=self.samples.size)

    def sums(self) -> dict:
        """What another film of the same size adds up with (a worker process's passes,
        core.processes): the sums, sample counts, splat passes and dropped samples."""
        return {"sum": self.sum, "splat": self.splat, "samples": self.samples,
                "splat_passes": self.splat_passes, "dropped": self.dropped}

    def add_sums(self, sums: dict) -> None:
        """Add another film's ``sums()`` to this one."""
        self.sum += sums["sum"]
        self.splat += sums["splat"]
        self.samples += sums["samples"]
        self.splat_passes += int(sums["splat_passes"])
        self.dropped += int(sums["dropped"])

    def image(self) -> np.ndarray:
        """Current estimate as float32 RGBA, shape (height, width, 4), row 0 at the top."""
        rgb = self.sum / np.maximum(self.samples, 1.0)[:, None]
        if self.splat_passes:
            rgb = rgb + self.splat / self.splat_passes
        if self.progressive is not None:
            # The progressive estimate passes the same check as every sample.
            ok = np.all(np.isfinite(self.progressive), axis=1) & np.all(self.progressive >= 0.0, axis=1)
            rgb = rgb + np.where(ok[:, None], self.progressive, 0.0)
            self.progressive_dropped = int(ok.size - np.count_nonzero(ok))
        out = np.ones((self.height, self.width, 4), np.float32)
        out[..., :3] = rgb.reshape(self.height, self.width, 3)
        return out
