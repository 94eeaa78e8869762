"""Exact moments: a mean and a standard deviation that are the same float64 numbers however
the values are grouped, which is what lets the tiled outlier filter's threshold equal the
untiled one's bit for bit."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
from numba import njit

from ..errors import DataError

_MOMENT_SHIFT = 1126  # 2**-1126 is the least unit of an int mantissa of any float64
_SUM_BLOCK = 1 << 30  # values per binning: the int64 bins' sums stay exact (below 2**36)


@njit(cache=True)
def _binned(x: np.ndarray) -> np.ndarray:
    """(4, 2, 2048) int64: per binary exponent, the sums of the high and low 26-bit halves of
    the integer mantissas of x, of h^2, of 2 h l and of l^2 (x = h + l, Veltkamp's split, each
    product exact in float64). A value is mant * 2**(e - 1075) with e its exponent field (the
    bin); the halves' sums stay exact in int64 below 2**36 values."""
    bins = np.zeros((4, 2, 2048), np.int64)
    for i in range(x.size):
        v = x[i]
        c = v * 134217729.0  # 2**27 + 1
        h = c - (c - v)
        low = v - h
        for t in range(4):
            if t == 0:
                w = v
            elif t == 1:
                w = h * h
            elif t == 2:
                w = 2.0 * h * low
            else:
                w = low * low
            bits = np.int64(np.float64(w).view(np.int64))
            e = (bits >> 52) & 0x7FF
            mant = bits & 0xFFFFFFFFFFFFF
            if e == 0:
                e = 1  # subnormal: mant * 2**(1 - 1075), no implicit bit
            else:
                mant |= 1 << 52
            if bits < 0:
                mant = -mant
            bins[t, 0, e] += mant >> 26
            bins[t, 1, e] += mant & ((1 << 26) - 1)
    return bins


def _scaled(hi: np.ndarray, lo: np.ndarray) -> int:
    """The exact sum of the binned halves as a Python int in units of 2**-1126."""
    total = 0
    for e in np.flatnonzero((hi != 0) | (lo != 0)).tolist():
        part = (int(hi[e]) << 26) + int(lo[e])
        total += part << (e - 1075 + _MOMENT_SHIFT)
    return total


class ExactMoments:
    """Count, exact sum and exact sum of squares of float64 values, accumulated in any grouping.

    The mean (correctly rounded) and the population standard deviation (the square root of the
    exact variance, to ~120 bits, then rounded) are therefore the same float64 numbers whatever
    the order or the tiles the values come in, and within ~1e-16 of numpy's ``mean`` and ``std``.
    Squares are split exactly (Veltkamp: x = h + l with 26-bit halves, x^2 = h^2 + 2hl + l^2, each
    term exact in float64); this holds for |x| between 2**-480 and 2**480 (distances in metres).
    """

    def __init__(self) -> None:
        self.n = 0
        self.s1 = 0  # units of 2**-1126
        self.s2 = 0

    def add(self, values: np.ndarray) -> None:
        x = np.asarray(values, np.float64).ravel()
        if x.size == 0:
            return
        if not np.all(np.isfinite(x)):
            raise DataError("outlier removal: a neighbour distance is not finite")
        self.n += int(x.size)
        for a in range(0, x.size, _SUM_BLOCK):
            bins = _binned(np.ascontiguousarray(x[a : a + _SUM_BLOCK]))
            self.s1 += _scaled(bins[0, 0], bins[0, 1])
            for t in (1, 2, 3):
                self.s2 += _scaled(bins[t, 0], bins[t, 1])

    def mean(self) -> float:
        if self.n == 0:
            return math.nan
        return float(Fraction(self.s1, self.n << _MOMENT_SHIFT))

    def std(self) -> float:
        if self.n == 0:
            return math.nan
        # var = s2 / n - (s1 / n)^2 with s = S * 2**-SHIFT: var = num / (n * 2**SHIFT)^2
        num = self.n * self.s2 * (1 << _MOMENT_SHIFT) - self.s1 * self.s1
        if num <= 0:
            return 0.0
        extra = max(0, 120 - num.bit_length() // 2)
        root = math.isqrt(num << (2 * extra))
        return float(Fraction(root, self.n << (_MOMENT_SHIFT + extra)))

    def threshold(self, std_multiplier: float) -> float:
        """Sec. 3.3's ``mu + m_sd * sigma``."""
        return float(self.mean() + float(std_multiplier) * self.std())
