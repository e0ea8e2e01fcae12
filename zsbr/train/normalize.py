"""Observation statistics: count-weighted merges of per-chunk mean and variance, and the normaliser.

Merging per-chunk moments (Chan et al.) gives the statistics of all the data without holding it
all at once. As in robomimic, the std used for normalising has 1e-3 added so constant dimensions
stay finite.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

STD_EPSILON = 1e-3


@dataclass
class Moments:
    count: int
    mean: np.ndarray  # float64
    m2: np.ndarray  # sum of squared deviations from the mean

    @classmethod
    def of(cls, values: np.ndarray) -> Moments:
        values = np.asarray(values, dtype=np.float64)
        mean = values.mean(axis=0)
        return cls(len(values), mean, ((values - mean) ** 2).sum(axis=0))

    def merge(self, other: Moments) -> Moments:
        count = self.count + other.count
        delta = other.mean - self.mean
        mean = self.mean + delta * (other.count / count)
        m2 = self.m2 + other.m2 + delta**2 * (self.count * other.count / count)
        return Moments(count, mean, m2)

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.m2 / self.count)


class ObsNormalizer:
    """(x - mean) / (std + 1e-3) per obs key; the identity when built without stats."""

    def __init__(self, stats: dict[str, dict[str, list[float]]] | None = None):
        self.stats = stats or {}
        self._arrays = {
            k: (np.asarray(s["mean"], np.float32), np.asarray(s["std"], np.float32) + np.float32(STD_EPSILON))
            for k, s in self.stats.items()
        }

    @classmethod
    def from_moments(cls, moments: dict[str, Moments]) -> ObsNormalizer:
        return cls({k: {"mean": m.mean.tolist(), "std": m.std.tolist()} for k, m in moments.items()})

    def __call__(self, key: str, values: np.ndarray) -> np.ndarray:
        if key not in self._arrays:
            return np.asarray(values, np.float32)
        mean, std = self._arrays[key]
        return ((np.asarray(values, np.float32) - mean) / std).astype(np.float32)
