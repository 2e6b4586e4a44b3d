"""Low-discrepancy sample vectors for camera paths: Owen-scrambled Sobol points, shuffled
per query (Burley 2020, "Practical Hash-based Owen Scrambling", JCGT 9(4); Cycles'
sobol_burley sampler).

A path tracer's image is a per-pixel integral over the path's random numbers.  With
independent numbers every sample is a fresh draw and the error falls as 1/sqrt(N); with the
first dimensions of each vertex (the pixel filter, the light sample, the BSDF sample) taken
from a scrambled Sobol sequence, a pixel's N samples stratify those dimensions and the error
of their smooth parts falls faster (Owen 1997: randomised nets are unbiased, and their
variance is never worse than independent sampling's by more than a constant; BENCHMARKS.md
section 4 has what a sample's variance is beside Cycles', which samples this way).

Each query (a camera ray's 4 dimensions, a bounce's light or BSDF sample) is its own 1-4
dimensional Sobol set: the pixel's sample index is shuffled by a nested uniform scramble
seeded by (pixel, render seed, query), then each dimension of the Sobol point is
Owen-scrambled with its own seed (Burley's shuffled_scrambled_sobol4d).  Queries are thus
decorrelated from each other, as padding with independent permutations does (Kollig and
Keller 2002), while a query's dimensions 0 and 1 (the pair Sobol makes a (0, 2)-sequence:
the 2-D warps take them) stay a (0, m, 2)-net over a pixel's first 2^m samples.
"""
from __future__ import annotations

import numpy as np

from .jit import device, kernel

MASK = 0xFFFFFFFF
# Sobol direction numbers of the first four dimensions: dimension 0 is van der Corput's
# radical inverse; 1-3 from Joe and Kuo's primitive polynomials (new-joe-kuo-6.21201,
# their dimensions 2-4: degree s, coefficients a, initial m).
_JOE_KUO = ((1, 0, (1,)), (2, 1, (1, 3)), (3, 1, (1, 3, 1)))


def sobol_directions() -> np.ndarray:
    """(4, 32) int64 of 32-bit values: direction number v[d, bit] is XORed into dimension
    d's value for each set bit of the index (Bratley and Fox 1988)."""
    v = [[1 << (31 - bit) for bit in range(32)]]
    for s, a, m in _JOE_KUO:
        row = [m[k] << (31 - k) for k in range(s)]
        for k in range(s, 32):
            x = row[k - s] ^ (row[k - s] >> s)
            for j in range(1, s):
                if (a >> (s - 1 - j)) & 1:
                    x ^= row[k - j]
            row.append(x)
        v.append(row)
    return np.array(v, np.int64)


def sobol_byte_tables(directions: np.ndarray) -> np.ndarray:
    """(dimensions, 4, 256): entry [d, b, v] is the XOR of dimension d's direction numbers of
    the set bits of byte value v in byte b of the index, so a point is four lookups."""
    dims = directions.shape[0]
    table = np.zeros((dims, 4, 256), np.int64)
    for b in range(4):
        for v in range(256):
            for bit in range(8):
                if (v >> bit) & 1:
                    table[:, b, v] ^= directions[:, 8 * b + bit]
    return table


DIRECTIONS = sobol_directions()
DIMENSIONS = DIRECTIONS.shape[0]
_TABLES = sobol_byte_tables(DIRECTIONS)


@device
def reverse_bits(x):
    x = ((x >> 1) & 0x55555555) | ((x & 0x55555555) << 1)
    x = ((x >> 2) & 0x33333333) | ((x & 0x33333333) << 2)
    x = ((x >> 4) & 0x0F0F0F0F) | ((x & 0x0F0F0F0F) << 4)
    x = ((x >> 8) & 0x00FF00FF) | ((x & 0x00FF00FF) << 8)
    return ((x >> 16) | (x << 16)) & MASK


@device
def hash_u32(x):
    """A 32-bit integer hash (Wellons' lowbias32)."""
    x = (x ^ (x >> 16)) & MASK
    x = (x * 0x7FEB352D) & MASK
    x = (x ^ (x >> 15)) & MASK
    x = (x * 0x846CA68B) & MASK
    return (x ^ (x >> 16)) & MASK


def hash_u32_py(x: int) -> int:
    """hash_u32 in Python, for set-up."""
    x = (x ^ (x >> 16)) & MASK
    x = (x * 0x7FEB352D) & MASK
    x = (x ^ (x >> 15)) & MASK
    x = (x * 0x846CA68B) & MASK
    return (x ^ (x >> 16)) & MASK


@device
def hash_combine(seed, v):
    return (seed ^ (v + 0x9E3779B9 + ((seed << 6) & MASK) + (seed >> 2))) & MASK


@device
def nested_uniform_scramble(x, seed):
    """Owen scrambling of the bits of x (Burley 2020, eq. 1: a Laine-Karras permutation of
    the reversed bits; every bit flipped by a hash of the bits above it)."""
    x = reverse_bits(x)
    x = (x + seed) & MASK
    x ^= (x * 0x6C50B47C) & MASK
    x ^= (x * 0xB82F1E52) & MASK
    x ^= (x * 0xC7AFE638) & MASK
    x ^= (x * 0x8D22F6E6) & MASK
    return reverse_bits(x & MASK)


@device
def sobol(tables, index, d):
    return (tables[d, 0, index & 255] ^ tables[d, 1, (index >> 8) & 255] ^ tables[d, 2, (index >> 16) & 255]
            ^ tables[d, 3, (index >> 24) & 255])


@kernel
def scrambled_sobol(tables, pixel_seed, index, query, last_first, out):
    """out[i, :count] (count = out.shape[1] <= 4): point ``index[i]`` of query ``query``'s
    Sobol set for the pixel seeded ``pixel_seed[i]``, shuffled and Owen-scrambled, in [0, 1).
    With ``last_first`` the columns are the dimensions count-1, 0, 1, ...: a 3-D query's
    last two columns (a BSDF's or a light's 2-D warp, after its 1-D choice) are then Sobol's
    dimensions 0 and 1, the pair that is a (0, 2)-sequence."""
    count = out.shape[1]
    for i in range(len(index)):
        seed = hash_combine(pixel_seed[i], query)
        j = nested_uniform_scramble(index[i] & MASK, hash_u32(seed))
        for d in range(count):
            x = nested_uniform_scramble(sobol(tables, j, d), hash_u32(hash_combine(seed, d)))
            # 24 bits: the largest value stays below 1 in float64 and float32 alike.
            col = (d + 1) % count if last_first else d
            out[i, col] = (x >> 8) * (1.0 / 16777216.0)


@kernel
def pixel_seeds(pixels, seed, out):
    for i in range(len(pixels)):
        out[i] = hash_u32(hash_combine(hash_u32(seed & MASK), pixels[i] & MASK))


# Queries per vertex of a camera path, after the camera's own (query 0).
LIGHT, BSDF, ROULETTE, GATHER = 0, 1, 2, 3
PER_BOUNCE = 4


def pass_sequence(pass_index: int) -> tuple[int, int]:
    """(sequence, ordinal) of a pass: a render's passes are two interleaved sequences, the
    even and the odd passes, each with its own scramble, one per half of the film's noise
    estimate (core.film), so that the halves stay independent estimates (two halves of one
    scrambled sequence are negatively correlated, and their difference would overstate the
    noise).  Farm parts render passes by their global index
    (core.parts), so their merged samples are the whole render's."""
    return int(pass_index) % 2, int(pass_index) // 2


class PathSampler:
    """The sample vectors of a wavefront of camera paths: path i is sample ``index[i]`` of
    its pixel.  A query is named by its bounce and purpose; its rows by the paths' numbers
    (the walk's ``path``), so paths that ended take none."""

    def __init__(self, pixels: np.ndarray, index: np.ndarray, seed: int):
        pixels = np.ascontiguousarray(pixels, np.int64)
        self.pixel_seed = np.empty(len(pixels), np.int64)
        pixel_seeds(pixels, int(seed) & MASK, self.pixel_seed)
        self.index = np.ascontiguousarray(index, np.int64)

    @classmethod
    def for_pass(cls, pixels: np.ndarray, sample: np.ndarray, pass_index: int, samples_per_pass: int,
                 settings) -> "PathSampler":
        """The sampler of pass ``pass_index``'s camera paths: entry i is sample ``sample[i]``
        (0 ... samples_per_pass - 1) of pixel ``pixels[i]``; the pass's place in its sequence
        (pass_sequence) gives the sample indices, the sequence the scramble."""
        sequence, ordinal = pass_sequence(pass_index)
        seed = hash_u32_py((int(settings.seed) & MASK) ^ (0x5BD1E995 * (sequence + 1) & MASK))
        return cls(pixels, ordinal * int(samples_per_pass) + np.asarray(sample, np.int64), seed)

    @staticmethod
    def _points(query: int, seeds, index, count: int, last_first: bool) -> np.ndarray:
        if count > DIMENSIONS:
            raise ValueError(f"a query has at most {DIMENSIONS} dimensions, not {count}")
        out = np.empty((len(index), count))
        scrambled_sobol(_TABLES, np.ascontiguousarray(seeds), np.ascontiguousarray(index), query, last_first, out)
        return out

    def camera(self, count: int) -> np.ndarray:
        """Every path's camera sample (pixel filter, then lens)."""
        return self._points(0, self.pixel_seed, self.index, count, False)

    def bounce(self, k: int, purpose: int, paths: np.ndarray, count: int) -> np.ndarray:
        """The vertex-k query ``purpose`` (LIGHT, BSDF, ROULETTE) of the paths ``paths``: the
        first column chooses (a light, a lobe), the next two warp."""
        paths = np.asarray(paths, np.int64)
        return self._points(1 + k * PER_BOUNCE + purpose, self.pixel_seed[paths], self.index[paths], count, True)

    def many(self, k: int, purpose: int, paths: np.ndarray, per_path: int) -> np.ndarray:
        """``per_path`` samples of the vertex-k query ``purpose`` for each of the paths,
        (len(paths) * per_path, 3), each path's consecutive: a pixel's samples of it over
        all its camera samples are one Sobol set (camera sample s's j-th is its point
        s per_path + j).  pm's final-gather rays (GATHER) and light samples (LIGHT)."""
        paths = np.asarray(paths, np.int64)
        index = (self.index[paths] * per_path)[:, None] + np.arange(per_path)
        seeds = np.repeat(self.pixel_seed[paths], per_path)
        return self._points(1 + k * PER_BOUNCE + purpose, seeds, index.reshape(-1), 3, True)


def warm_up() -> None:
    s = PathSampler(np.arange(2), np.arange(2), 1)
    s.camera(2)
    s.bounce(0, BSDF, np.arange(2), 3)
