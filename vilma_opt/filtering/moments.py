"""Exact moments: a mean and a standard deviation that are the same float64 numbers however
the values are grouped, which is what lets the tiled outlier filter's threshold equal the
untiled one's bit for bit."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np

from ..errors import DataError

_MOMENT_SHIFT = 1126  # 2**-1126 is the least unit of an int mantissa of any float64
_SUM_BLOCK = 1 << 22  # values per bincount: partial sums stay below 2**53, so they are exact


def _exact_sum_scaled(values: np.ndarray) -> int:
    """The exact sum of finite float64 values, as a Python int in units of 2**-1126."""
    total = 0
    flat = np.ascontiguousarray(values, np.float64).ravel()
    for a in range(0, flat.size, _SUM_BLOCK):
        v = flat[a : a + _SUM_BLOCK]
        frac, exp = np.frexp(v)
        mant = (frac * 9007199254740992.0).astype(np.int64)  # v = mant * 2**(exp - 53), exactly
        hi = mant >> 26
        lo = mant & ((1 << 26) - 1)  # mant = hi * 2**26 + lo, 0 <= lo < 2**26, |hi| < 2**27
        e = exp.astype(np.int64) - 53
        e0 = int(e.min()) if e.size else 0
        bins = e - e0
        sum_hi = np.bincount(bins, weights=hi.astype(np.float64))
        sum_lo = np.bincount(bins, weights=lo.astype(np.float64))
        for j in np.flatnonzero((sum_hi != 0) | (sum_lo != 0)):
            part = (int(sum_hi[j]) << 26) + int(sum_lo[j])
            total += part << (e0 + int(j) + _MOMENT_SHIFT)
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
        self.s1 += _exact_sum_scaled(x)
        for a in range(0, x.size, _SUM_BLOCK):
            v = x[a : a + _SUM_BLOCK]
            c = v * 134217729.0  # 2**27 + 1
            h = c - (c - v)
            low = v - h
            self.s2 += _exact_sum_scaled(h * h)
            self.s2 += _exact_sum_scaled(2.0 * h * low)
            self.s2 += _exact_sum_scaled(low * low)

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
