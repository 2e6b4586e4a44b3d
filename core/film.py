"""The film: per-pixel sums of radiance samples over the render region.

Pixel (row 0 = top) sums and sample counts are accumulated in float64 so thousands of
passes average without drift.  Non-finite or negative samples never reach the sums: they
are counted and dropped (and the count is reported in the render stats), so a render that
discarded samples says so instead of hiding it.

**The film's own noise estimate** (the noise target, core.render).  Whole passes are dealt
alternately to two halves, A and B (by core.qmc.pass_sequence: the halves are the two
sequences whose scrambled Sobol points the path tracer and pm sample, so that within a half
the passes stratify each other and the halves stay independent); the film keeps B's sums
beside the totals, so A = total - B.  The halves are independent estimates of the same
image, and for a pixel (one channel) with per-pass variance s^2 and k_A, k_B passes in the
halves (k = k_A + k_B; with stratified passes s^2 / k_A stands for half A's variance):

    E[(A - B)^2] = s^2 / k_A + s^2 / k_B = s^2 k / (k_A k_B),   Var(I) = s^2 / k,
    so  Var(I) = E[(A - B)^2] k_A k_B / k^2      (= E[(A - B)^2] / 4 for equal halves).

The weights come from the per-pixel sample counts (camera samples) and from the splat pass
counts (light-tracing splats); the two are combined as one difference, which is exact when
every pass adds the same share to both (all integrators here).

The estimated relMSE is mean(Var(I) / (q + RELMSE_EPS)) over pixels and channels: SPEC.md's
relMSE (what ``kaustika report`` measures against a reference r), with q standing in for r^2.
q = I^2 would grow with the pixel's own noise: a firefly in one half inflates (A - B)^2 and
I^2 alike, which caps its term near 1 and hides most of its error (measured: 3x low on a
point-lit box at 8 passes).  The mean of the 3 x 3 neighbourhood dilutes a pixel's own
noise 9-fold; q is the smaller of its square and I^2, so a dark pixel beside a bright one
(an edge, a lamp) keeps its own value.  Measured against a 256-pass reference's r^2 in the
same formula (10 seeds, 16 x 16 boxes): pt 8 passes 0.0446 vs 0.0440, point-lit 32 passes
0.066 vs 0.070 (I^2: 0.045), bpt 16 passes 0.0118 vs 0.0110, lt 8 passes 0.49 vs 0.45.
The estimate sees noise only, never bias (a photon map's blur): for pm and pppm it is the
noise of their estimate, not its distance from the converged image.  Nor does it see paths
that no pass has found yet: pt's caustic through a glass block (found only by BSDF samples
that hit the lamp through the glass) is absent from both halves of the first passes, and
the estimate is then far too low (16 x 16, 4 seeds: passes x estimate 0.3-1.0 at 4 passes,
5-6 at 128); use an algorithm that finds those paths (pppm, vcm) or a tighter target.

The progressive estimate of sppm and ppm (``progressive``) is one running estimate refined
by every pass (radius, photon count and flux carry over), so it cannot be dealt to halves;
:meth:`relmse_estimate` returns None for such a film rather than an estimate of the noise
of its camera samples alone, which would miss the photon noise it shows.
"""
from __future__ import annotations

import numpy as np

from . import light_passes, path_kernels as PK, qmc

# relMSE's epsilon, as engine/metrics.py (what ``kaustika report`` measures) and tests/stats.py:
# mean((x - r)^2 / (r^2 + RELMSE_EPS)).  tests/core/test_noise_target.py checks they agree.
RELMSE_EPS = 0.01



class _Half:
    """The sums of the passes dealt to half B."""

    def __init__(self, n: int):
        self.sum = np.zeros((n, 3), np.float64)
        self.splat = np.zeros((n, 3), np.float64)
        self.samples = np.zeros(n, np.float64)
        self.splat_passes = 0


class Film:
    def __init__(self, width: int, height: int, lighting=(), part_count: int = 1):
        """``lighting``: names of core.light_passes' passes to keep beside Combined (their
        per-sample values in ``light_sum``, averaged by the camera sample counts).
        ``part_count``: the farm parts the render's passes are dealt to (core.parts), for
        the halves a pass goes to (half_of)."""
        self.width = int(width)
        self.height = int(height)
        self.part_count = int(part_count)
        n = self.width * self.height
        self.sum = np.zeros((n, 3), np.float64)
        self.light_passes = tuple(lighting)
        self.light_sum = np.zeros((n, len(self.light_passes), 3), np.float64) if self.light_passes else None
        # Light-tracing splats are normalised by the number of light paths, not by
        # the pixel's own sample count, so they have their own buffer.
        self.splat = np.zeros((n, 3), np.float64)
        # ... and their lighting passes (made at the first splat that brings them): Color
        # entries there sum the albedos of the light vertices splatted, of which
        # splat_vertices counts the pixel's (light_pass_images).
        self.light_splat = None
        self.splat_vertices = None
        self.samples = np.zeros(n, np.float64)
        self.splat_passes = 0
        # Progressive photon mapping keeps its own per-pixel estimate (tau / (N_e pi R^2));
        # it is added on top of the averaged samples (emission and direct light).
        self.progressive = None
        # ... and its share in each lighting pass (n, len(light_passes), 3; Color entries 0).
        self.progressive_light = None
        self.dropped = 0
        # The two halves of the noise estimate: passes dealt to each, B's sums (made when a
        # first pass goes to B), the half the pass being rendered adds to (None: no pass is
        # open, as in a worker's one-pass film) and the splat passes counted when it opened.
        self.half_passes = [0, 0]
        self._half_b = None
        self._open_half = None
        self._splat_mark = 0

    def _b(self) -> _Half:
        if self._half_b is None:
            self._half_b = _Half(self.samples.size)
        return self._half_b

    def _settle_splat_passes(self) -> None:
        """Count the splat passes added since the open pass began (integrators add them to
        ``splat_passes`` directly) towards its half."""
        if self._open_half == 1:
            self._b().splat_passes += self.splat_passes - self._splat_mark
        self._splat_mark = self.splat_passes

    def half_of(self, pass_index: int | None) -> int:
        """The half pass ``pass_index`` goes to: its sequence (core.qmc.pass_sequence), whose
        scramble the two halves must not share.  A part of an even count renders one sequence
        only: its halves are then the parity of its own passes, two interleaved sets of it (an
        estimate of the noise on the safe side).  Without an index (the viewport's passes, a
        test's) the half with fewer passes."""
        if pass_index is None:
            return 0 if self.half_passes[0] <= self.half_passes[1] else 1
        if self.part_count % 2:
            return qmc.pass_sequence(pass_index)[0]
        return (int(pass_index) // self.part_count) % 2

    def begin_pass(self, pass_index: int | None = None) -> None:
        """What is added from now on is pass ``pass_index``, dealt to its half (half_of)."""
        self.end_pass()
        half = self.half_of(pass_index)
        self.half_passes[half] += 1
        self._open_half = half
        self._splat_mark = self.splat_passes

    def end_pass(self) -> None:
        self._settle_splat_passes()
        self._open_half = None

    def add_samples(self, pixel: np.ndarray, radiance: np.ndarray, passes: np.ndarray | None = None) -> None:
        """Add one sample per entry: ``pixel`` flat indices (row-major, top row first)
        (core.path_kernels.add_to_film); ``passes`` (N, len(light_passes), 3) their lighting
        passes, kept for the samples Combined keeps (a dropped sample drops its passes too,
        so they still add up to Combined)."""
        self._add(pixel, radiance, "sum", count_samples=True)
        if passes is not None and self.light_sum is not None:
            PK.add_passes_to_film(np.asarray(pixel, np.int64), np.ascontiguousarray(radiance, np.float64),
                                  self._checked(passes, pixel), self.light_sum)

    def add_splats(self, pixel: np.ndarray, radiance: np.ndarray, passes: np.ndarray | None = None,
                   vertices: np.ndarray | None = None) -> None:
        """Light-tracing splats; ``passes`` as add_samples', their Color entries the summed
        albedos of the ``vertices`` light vertices splatted into each entry's pixel."""
        self._add(pixel, radiance, "splat", count_samples=False)
        if passes is not None and self.light_passes:
            self._splat_buffers()
            PK.add_passes_to_film(np.asarray(pixel, np.int64), np.ascontiguousarray(radiance, np.float64),
                                  self._checked(passes, pixel), self.light_splat)
            np.add.at(self.splat_vertices, np.asarray(pixel, np.int64), vertices)

    def _checked(self, passes, pixel) -> np.ndarray:
        """``passes`` as the kernel reads them, refused unless (len(pixel), len(light_passes),
        3): the kernel does not check bounds, and a wider array would write past the film."""
        passes = np.ascontiguousarray(passes, np.float64)
        if passes.shape != (len(pixel), len(self.light_passes), 3):
            raise ValueError(f"lighting passes of shape {passes.shape} for {len(pixel)} samples of a film keeping "
                             f"{len(self.light_passes)} passes")
        return passes

    def _splat_buffers(self) -> None:
        if self.light_splat is None:
            self.light_splat = np.zeros_like(self.light_sum)
            self.splat_vertices = np.zeros(len(self.light_sum))

    def _add(self, pixel, radiance, name: str, count_samples: bool) -> None:
        half = self._b() if self._open_half == 1 else None
        spare = np.zeros((1, 3)), np.zeros(1)       # stand-ins for half B's arrays
        self.dropped += PK.add_to_film(np.asarray(pixel, np.int64), np.ascontiguousarray(radiance, np.float64),
                                       getattr(self, name), getattr(half, name) if half else spare[0],
                                       half is not None, self.samples, half.samples if half else spare[1],
                                       count_samples)

    def sums(self) -> dict:
        """What another film of the same size adds up with (a worker process's passes,
        core.processes, or a part, core.parts): the sums, sample counts, splat passes and
        dropped samples, and when passes were dealt to halves, the halves too."""
        out = {"sum": self.sum, "splat": self.splat, "samples": self.samples,
               "splat_passes": self.splat_passes, "dropped": self.dropped}
        if self.light_sum is not None:
            out["light_sum"] = self.light_sum
        if self.light_splat is not None:
            out.update(light_splat=self.light_splat, splat_vertices=self.splat_vertices)
        if any(self.half_passes):
            self._settle_splat_passes()
            b = self._b()
            out.update(half_passes=list(self.half_passes), b_sum=b.sum, b_splat=b.splat,
                       b_samples=b.samples, b_splat_passes=b.splat_passes)
        return out

    def add_sums(self, sums: dict, pass_index: int | None = None) -> None:
        """Add another film's ``sums()`` to this one.  A film without halves (a worker's
        one-pass film) is pass ``pass_index``, dealt to its half (half_of); halves add up."""
        self._settle_splat_passes()
        self.sum += sums["sum"]
        self.splat += sums["splat"]
        self.samples += sums["samples"]
        self.splat_passes += int(sums["splat_passes"])
        self.dropped += int(sums["dropped"])
        if self.light_sum is not None and "light_sum" in sums:
            self.light_sum += sums["light_sum"]
        if self.light_sum is not None and "light_splat" in sums:
            self._splat_buffers()
            self.light_splat += sums["light_splat"]
            self.splat_vertices += sums["splat_vertices"]
        if "half_passes" in sums:
            b = self._b()
            self.half_passes = [h + int(k) for h, k in zip(self.half_passes, sums["half_passes"])]
            b.sum += sums["b_sum"]
            b.splat += sums["b_splat"]
            b.samples += sums["b_samples"]
            b.splat_passes += int(sums["b_splat_passes"])
        else:
            half = self.half_of(pass_index)
            self.half_passes[half] += 1
            if half == 1:
                b = self._b()
                b.sum += sums["sum"]
                b.splat += sums["splat"]
                b.samples += sums["samples"]
                b.splat_passes += int(sums["splat_passes"])
        self._splat_mark = self.splat_passes

    def _rgb(self) -> np.ndarray:
        rgb = self.sum / np.maximum(self.samples, 1.0)[:, None]
        if self.splat_passes:
            rgb = rgb + self.splat / self.splat_passes
        if self.progressive is not None:
            ok = self._progressive_kept()
            rgb = rgb + np.where(ok[:, None], self.progressive, 0.0)
            self.progressive_dropped = int(ok.size - np.count_nonzero(ok))
        return rgb

    def _progressive_kept(self) -> np.ndarray:
        """The pixels whose progressive estimate passes the same check as every sample."""
        return np.all(np.isfinite(self.progressive), axis=1) & np.all(self.progressive >= 0.0, axis=1)

    def image(self) -> np.ndarray:
        """Current estimate as float32 RGBA, shape (height, width, 4), row 0 at the top."""
        out = np.ones((self.height, self.width, 4), np.float32)
        out[..., :3] = self._rgb().reshape(self.height, self.width, 3)
        return out

    def light_pass_images(self) -> dict:
        """{name: (height, width, 3) float32} the lighting passes as Cycles writes them
        (core.light_passes.images: Direct and Indirect divided by their Color)."""
        if self.light_sum is None:
            return {}
        averages = self.light_sum / np.maximum(self.samples, 1.0)[:, None, None]
        if self.light_splat is not None and self.splat_passes:
            # Splats (the light tracer's, normalised by the passes) add to the light; the
            # Color stays the camera samples' first-hit albedo, as pt's, but where those saw
            # no albedo of a lobe that splats lit (the pixel's edge: splats are box-filtered,
            # camera samples follow the pixel filter) it is the mean albedo of the light
            # vertices splatted there, so that the passes still add up to Combined.
            colour = np.array([name.endswith(" Color") for name in self.light_passes])
            averages[:, ~colour] += self.light_splat[:, ~colour] / self.splat_passes
            seen = averages[:, colour]
            splatted = self.light_splat[:, colour] / np.maximum(self.splat_vertices, 1.0)[:, None, None]
            averages[:, colour] = np.where(seen > 0.0, seen, splatted)
        if self.progressive_light is not None:
            # Where Combined drops the progressive estimate, its passes drop it too.
            averages = averages + np.where(self._progressive_kept()[:, None, None], self.progressive_light, 0.0)
        return {name: value.reshape(self.height, self.width, 3).astype(np.float32)
                for name, value in light_passes.images(self.light_passes, averages).items()}

    def variance_estimate(self) -> np.ndarray | None:
        """Per-pixel, per-channel variance of the current image (n, 3) from the two halves
        (module docstring), or None: fewer than one pass in a half, or a progressive film."""
        if self.progressive is not None or min(self.half_passes) == 0:
            return None
        self._settle_splat_passes()
        b = self._b()
        n_b = b.samples
        n_a = self.samples - n_b
        # (A - B) sqrt(k_A k_B) / k per pixel: 0 where a half has no sample (n_a n_b = 0).
        # A - B = sum / n_a - sum_b (1 / n_a + 1 / n_b), in place: 1080p takes ~0.1 s.
        inv_a, inv_b = 1.0 / np.maximum(n_a, 1.0), 1.0 / np.maximum(n_b, 1.0)
        difference = self.sum * inv_a[:, None]
        difference -= b.sum * (inv_a + inv_b)[:, None]
        difference *= (np.sqrt(n_a * n_b) / np.maximum(self.samples, 1.0))[:, None]
        s_b = b.splat_passes
        s_a = self.splat_passes - s_b
        if s_a > 0 and s_b > 0:
            splat = self.splat * (1.0 / s_a)
            splat -= b.splat * (1.0 / s_a + 1.0 / s_b)
            splat *= np.sqrt(s_a * s_b) / self.splat_passes
            difference += splat
        difference *= difference
        return difference

    def relmse_estimate(self, eps: float = RELMSE_EPS) -> float | None:
        """The estimated relMSE of the current image (module docstring), or None where the
        film cannot tell (see :meth:`variance_estimate`)."""
        variance = self.variance_estimate()
        if variance is None:
            return None
        rgb = self._rgb()
        square = _box3(rgb, self.width, self.height)
        square *= square
        np.minimum(square, rgb * rgb, out=square)
        square += eps
        variance /= square
        return float(np.mean(variance))


def _box3(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    """Mean of each pixel's 3 x 3 neighbourhood (edge pixels repeated), (n, 3) as ``rgb``:
    three columns summed, then three rows of those sums."""
    image = np.pad(rgb.reshape(height, width, 3), ((0, 0), (1, 1), (0, 0)), mode="edge")
    rows = image[:, :-2] + image[:, 1:-1]
    rows += image[:, 2:]
    rows = np.pad(rows, ((1, 1), (0, 0), (0, 0)), mode="edge")
    total = rows[:-2] + rows[1:-1]
    total += rows[2:]
    total *= 1.0 / 9.0
    return total.reshape(-1, 3)
