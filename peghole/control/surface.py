"""Small geometry for the insertion skill: the surface plane fitted to the tip's path, the
minimum-jerk profile, the rotation between two directions."""

from __future__ import annotations

import math

import numpy as np

from peghole.spatial import so3_exp

try:  # coordinates and add as compiled kernels at 1 kHz (the same bits as the numpy lines they stand for)
    from peghole.control import kernels as _kernels
except ImportError:  # pragma: no cover - an install without numba
    _kernels = None


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) taking unit vector a onto unit vector b (not antiparallel)."""
    a, b = a / norm(a), b / norm(b)
    axis = np.cross(a, b)
    s, c = norm(axis), float(a @ b)
    if s < 1e-12:
        return np.eye(3)
    return so3_exp(axis / s * math.atan2(s, c))


def norm(v: np.ndarray) -> float:
    return math.sqrt(float(v @ v))


def min_jerk(s: float) -> tuple[float, float]:
    """Minimum-jerk profile on [0, 1]: (position, d/ds) at s."""
    s = min(max(s, 0.0), 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5, 30 * s**2 - 60 * s**3 + 30 * s**4


class SurfacePlane:
    """Least-squares plane through tip positions: height h = a + b x + c y along n̂ (into the
    surface) over the contact frame's (x, y), with a weak prior on the estimated plane (a = b =
    c = 0: through the contact point, normal n̂) so that it is defined from the first sample."""

    def __init__(self, origin: np.ndarray, ex: np.ndarray, ey: np.ndarray, n_hat: np.ndarray,
                 prior_samples: float = 50.0, prior_spread_m: float = 1e-3) -> None:
        self.origin, self.E = np.array(origin, float), np.vstack([ex, ey, n_hat])  # (a copy: contiguous)
        self.A = np.diag([prior_samples, prior_samples * prior_spread_m**2, prior_samples * prior_spread_m**2])
        self.b = np.zeros(3)
        self.coef = np.zeros(3)
        self._n = 0
        self._lo, self._hi = np.full(2, np.inf), np.full(2, -np.inf)

    def coordinates(self, p: np.ndarray) -> tuple[float, float, float]:
        """(x, y, depth below the plane along n̂), metres."""
        if _kernels is not None and p.dtype == np.float64 and p.shape == (3,):
            return _kernels.plane_coordinates(self.E, self.origin, self.coef, p)
        return self._coordinates(p)

    def _coordinates(self, p: np.ndarray) -> tuple[float, float, float]:
        """``coordinates`` in numpy (the reference of ``kernels.plane_coordinates``)."""
        x, y, z = (self.E @ (p - self.origin)).tolist()
        a, b, c = self.coef.tolist()
        return x, y, z - (a + b * x + c * y)

    def add(self, p: np.ndarray) -> None:
        if _kernels is not None and p.dtype == np.float64 and p.shape == (3,):
            _kernels.plane_accumulate(self.E, self.origin, p, self._lo, self._hi, self.A, self.b)
        else:
            self._accumulate(p)
        self._n += 1
        if self._n % 50 == 0:
            self.coef = np.linalg.solve(self.A, self.b)

    def _accumulate(self, p: np.ndarray) -> None:
        """``add``'s sums in numpy (the reference of ``kernels.plane_accumulate``)."""
        x, y, z = (self.E @ (p - self.origin)).tolist()
        self._lo = np.minimum(self._lo, (x, y))
        self._hi = np.maximum(self._hi, (x, y))
        phi = np.array([1.0, x, y])
        self.A += np.outer(phi, phi)
        self.b += phi * z

    def well_posed(self, min_samples: int = 300, min_spread_m: float = 0.002) -> bool:
        """Enough samples, spread over at least ``min_spread_m`` in both x and y, to trust the tilt."""
        return self._n >= min_samples and bool(np.all(self._hi - self._lo >= min_spread_m))

    def normal(self) -> np.ndarray:
        """Unit normal of the fitted plane (pointing into the surface, like n̂), base frame."""
        _, b, c = self.coef
        n = self.E.T @ np.array([-b, -c, 1.0])
        return n / np.linalg.norm(n)
