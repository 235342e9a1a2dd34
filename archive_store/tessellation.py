"""Tessellations of the descriptor space: a regular grid and a CVT (centroidal Voronoi tessellation)."""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import io
import json
import logging
import os

import numpy as np

from archive_store.journal import atomic_write

CVT_CACHE_ENV = "GACQD_CVT_CACHE"  # a folder: each CVT's centroids, computed once (`gacqd` sets it beside JAX's cache)
_log = logging.getLogger(__name__)


class Tessellation:
    """Maps descriptors in `[low, high]^D` to cell indices `0 .. num_cells - 1` (out-of-bounds: clipped)."""

    kind: str
    low: np.ndarray
    high: np.ndarray
    centroids: np.ndarray  # [num_cells, D]

    @property
    def num_cells(self) -> int:
        return len(self.centroids)

    @property
    def descriptor_size(self) -> int:
        return len(self.low)

    def clip(self, descriptors: np.ndarray) -> np.ndarray:
        return np.clip(descriptors, self.low, self.high)

    def prepare(self) -> None:
        """Build now what the first lookup (`cells`) would build: nothing here, a CVT's k-d tree."""

    def cells(self, descriptors: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def to_dict(self) -> dict:
        raise NotImplementedError

    @staticmethod
    def from_dict(d: dict) -> Tessellation:
        if d["kind"] == "grid":
            return Grid(d["cells_per_dim"], d["low"], d["high"])
        if d["kind"] == "cvt":
            return CVT.from_centroids(np.asarray(d["centroids"], np.float32), d["low"], d["high"], d["seed"],
                                      d.get("quality"))
        raise ValueError(f"tessellation kind must be 'grid' or 'cvt', got {d['kind']!r}")


def _bounds(low, high, descriptor_size: int) -> tuple[np.ndarray, np.ndarray]:
    low = np.broadcast_to(np.asarray(low, np.float32), (descriptor_size,)).copy()
    high = np.broadcast_to(np.asarray(high, np.float32), (descriptor_size,)).copy()
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high > low)):
        raise ValueError(f"descriptor bounds must be finite with high > low, got low={low}, high={high}")
    return low, high


class Grid(Tessellation):
    """`cells_per_dim[d]` equal bins per descriptor dimension; cell index in row-major (C) order."""

    kind = "grid"

    def __init__(self, cells_per_dim, low=0.0, high=1.0):
        self.cells_per_dim = np.asarray(cells_per_dim, np.int64).reshape(-1)
        if len(self.cells_per_dim) == 0 or np.any(self.cells_per_dim < 1):
            raise ValueError(f"cells_per_dim must be positive integers, got {list(cells_per_dim)}")
        self.low, self.high = _bounds(low, high, len(self.cells_per_dim))
        axes = [self.low[d] + (np.arange(n) + 0.5) * (self.high[d] - self.low[d]) / n
                for d, n in enumerate(self.cells_per_dim)]
        self.centroids = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(axes)).astype(np.float32)

    def cells(self, descriptors: np.ndarray) -> np.ndarray:
        unit = (self.clip(descriptors) - self.low) / (self.high - self.low)
        bins = np.minimum((unit * self.cells_per_dim).astype(np.int64), self.cells_per_dim - 1)
        return np.ravel_multi_index(tuple(bins.T), tuple(self.cells_per_dim)).astype(np.int64)

    def to_dict(self) -> dict:
        return {"kind": "grid", "cells_per_dim": self.cells_per_dim.tolist(), "low": self.low.tolist(),
                "high": self.high.tolist()}


class CVT(Tessellation):
    """Centroids of a k-means over uniform samples of the descriptor space, as QDax computes them
    (scikit-learn's `KMeans`: k-means++ seeding, up to 300 Lloyd iterations; 50,000 samples, or 25 per
    cell if that is more), deterministic for a seed, computed once and stored with the archive. Where
    $GACQD_CVT_CACHE names a folder, the centroids are also kept there, so another archive of the same cells,
    bounds and seed does not compute them again (1,024 cells in 4 dimensions: 4.5 s on a 2-core CPU).

    `quality` records how well the centroids cover the space: `mean_distance` (the mean Euclidean distance
    of the samples to their nearest centroid), `samples` and `iterations` (Lloyd iterations run).
    """

    kind = "cvt"

    def __init__(self, num_cells: int, descriptor_size: int, low=0.0, high=1.0, seed: int = 0,
                 samples: int | None = None, iterations: int = 300):
        if num_cells < 1:
            raise ValueError(f"num_cells must be >= 1, got {num_cells}")
        low, high = _bounds(low, high, descriptor_size)
        samples = samples or max(50_000, 25 * num_cells)
        if num_cells > samples:
            raise ValueError(f"a CVT of {num_cells} cells needs at least as many samples, got {samples}")
        folder = os.environ.get(CVT_CACHE_ENV)
        path = _cache_path(folder, num_cells, low, high, seed, samples, iterations) if folder else None
        found = _read_centroids(path, (num_cells, descriptor_size)) if path else None
        centroids, quality = found or _kmeans(num_cells, low, high, seed, samples, iterations)
        if path and not found:
            _write_centroids(path, centroids, quality)
        self._init(centroids, low, high, seed, quality)

    @classmethod
    def from_centroids(cls, centroids: np.ndarray, low, high, seed: int, quality: dict | None = None) -> CVT:
        cvt = cls.__new__(cls)
        cvt._init(np.asarray(centroids, np.float32), *_bounds(low, high, centroids.shape[1]), seed, quality)
        return cvt

    def _init(self, centroids: np.ndarray, low: np.ndarray, high: np.ndarray, seed: int,
              quality: dict | None) -> None:
        self.centroids, self.low, self.high, self.seed, self.quality = centroids, low, high, seed, quality

    @functools.cached_property
    def _tree(self):
        """The centroids' k-d tree, built at the first lookup (SciPy loads then: a served archive listens first)."""
        from scipy.spatial import cKDTree

        return cKDTree(self.centroids)

    def prepare(self) -> None:
        self._tree  # noqa: B018 (built and cached)

    def cells(self, descriptors: np.ndarray) -> np.ndarray:
        return self._tree.query(self.clip(descriptors))[1].astype(np.int64)

    def to_dict(self) -> dict:
        d = {"kind": "cvt", "centroids": self.centroids, "low": self.low.tolist(), "high": self.high.tolist(),
             "seed": self.seed}
        if self.quality is not None:
            d["quality"] = self.quality
        return d


def _kmeans(num_cells: int, low: np.ndarray, high: np.ndarray, seed: int, samples: int,
            iterations: int) -> tuple[np.ndarray, dict]:
    from scipy.spatial import cKDTree
    from sklearn.cluster import KMeans

    points = np.random.default_rng(seed).uniform(low, high, (samples, len(low)))
    kmeans = KMeans(num_cells, init="k-means++", n_init=1, max_iter=iterations, random_state=seed).fit(points)
    centroids = kmeans.cluster_centers_.astype(np.float32)
    distances = cKDTree(centroids).query(points)[0]
    return centroids, {"mean_distance": float(np.mean(distances)), "samples": samples,
                       "iterations": int(kmeans.n_iter_)}


def _cache_path(folder: str, *args) -> str:
    """The cache file of a CVT: named by its arguments and the versions that compute it."""
    versions = [importlib.metadata.version(name) for name in ("numpy", "scikit-learn")]
    text = repr([[a.tolist() if isinstance(a, np.ndarray) else a for a in args], versions])
    return os.path.join(folder, f"{hashlib.sha256(text.encode()).hexdigest()[:32]}.npz")


def _read_centroids(path: str, shape: tuple[int, int]) -> tuple[np.ndarray, dict] | None:
    try:
        with np.load(path) as f:
            centroids, quality = f["centroids"], json.loads(str(f["quality"]))
        if centroids.shape != shape or centroids.dtype != np.float32:
            raise ValueError(f"centroids {centroids.dtype} {list(centroids.shape)}, expected float32 {list(shape)}")
        return centroids, quality
    except FileNotFoundError:
        return None
    except Exception as err:  # noqa: BLE001 -- a torn or foreign file is computed again and rewritten
        _log.warning("CVT cache file %s unreadable (%s: %s): computing it again", path, type(err).__name__, err)
        return None


def _write_centroids(path: str, centroids: np.ndarray, quality: dict) -> None:
    """Atomically (`atomic_write`); a failure costs only the cache."""
    buffer = io.BytesIO()
    np.savez(buffer, centroids=centroids, quality=json.dumps(quality))
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        atomic_write(path, buffer.getvalue())
    except OSError as err:
        _log.warning("CVT centroids not kept in %s (%s)", os.path.dirname(path), err)


def parse_tessellation(grid: str | None, cvt: int | None, descriptor_size: int, low=0.0, high=1.0,
                       seed: int = 0) -> Tessellation:
    """From CLI-style arguments: `grid="10x10x10x10"` or `cvt=1024` (exactly one)."""
    if (grid is None) == (cvt is None):
        raise ValueError("give exactly one of grid (e.g. '10x10x10x10') or cvt (number of cells)")
    if cvt is not None:
        return CVT(int(cvt), descriptor_size, low, high, seed)
    try:
        cells = [int(n) for n in grid.lower().split("x")]
    except ValueError:
        raise ValueError(f"grid must look like '10x10x10x10', got {grid!r}") from None
    if len(cells) == 1:
        cells = cells * descriptor_size
    if len(cells) != descriptor_size:
        raise ValueError(f"grid {grid!r} has {len(cells)} dimensions, the descriptor has {descriptor_size}")
    return Grid(cells, low, high)
