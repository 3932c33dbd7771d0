"""Intervals beside every headline figure: a success rate over cases is a binomial.

``wilson`` is the 95% Wilson score interval of k successes in n episodes: unlike the normal
approximation it stays inside [0, 1] and is honest near 100%, where the chain's cells sit
(599 of 600 is 99.1-100.0%, not 99.5-100.2%).
"""

from __future__ import annotations

import math


def wilson(succeeded: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The 95% Wilson interval of a success rate (``z`` 1.96), containing the rate itself."""
    if n <= 0:
        raise ValueError("an interval needs at least one episode")
    p = succeeded / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return min(p, centre - half), max(p, centre + half)  # p itself, whatever the rounding
