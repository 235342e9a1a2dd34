"""Archive heatmaps: one panel for 2-D descriptors, a grid of 2-D slices (max over the rest) otherwise."""

from __future__ import annotations

import itertools

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def plot_served_archive(client, path: str, title: str) -> tuple[str, int]:
    """Every elite of an archive service (`ArchiveClient`) as `plot_archive` draws them; (path, elites)."""
    info = client.info()
    low, high = info["descriptor_bounds"]
    rows = client.query(box=(low, high), limit=info["num_cells"])
    n = len(rows["cells"])
    plot_archive(np.asarray(rows["descriptors"]), np.asarray(rows["fitness"]), low, high, path,
                 title=f"{title}: {n} elites of {info['num_cells']} cells")
    return path, n


def plot_archive(descriptors: np.ndarray, fitness: np.ndarray, low, high, path: str, title: str = "",
                 bins: int = 20) -> str:
    """Write a PNG heatmap of the elites' best fitness per descriptor bin (pairs of dimensions). The PNG's
    metadata says how many elites it shows (`Elites`)."""
    fig = archive_figure(descriptors, fitness, low, high, title, bins)
    fig.savefig(path, dpi=100, metadata={"Title": title, "Elites": str(len(fitness))})
    plt.close(fig)
    return path


def archive_figure(descriptors: np.ndarray, fitness: np.ndarray, low, high, title: str = "",
                   bins: int = 20) -> plt.Figure:
    """The heatmaps' figure: a panel per pair of descriptor dimensions, laid out so that no panel's labels
    run into the next one (matplotlib's constrained layout)."""
    d = descriptors.shape[1] if descriptors.ndim == 2 else len(low)
    pairs = [(0, 1)] if d == 2 else list(itertools.combinations(range(d), 2)) if d > 2 else [(0, 0)]
    cols = min(3, len(pairs))
    rows = -(-len(pairs) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.6 * rows), squeeze=False, layout="constrained")
    finite = fitness[np.isfinite(fitness)]
    vmin, vmax = (float(finite.min()), float(finite.max())) if len(finite) else (0.0, 1.0)
    image = None
    for ax, (i, j) in zip(axes.flat, pairs):
        grid = np.full((bins, bins), np.nan)
        if len(fitness):
            unit = (descriptors - np.asarray(low)) / (np.asarray(high) - np.asarray(low))
            bi = np.clip((unit[:, i] * bins).astype(int), 0, bins - 1)
            bj = np.clip((unit[:, j] * bins).astype(int), 0, bins - 1) if d > 1 else np.zeros(len(bi), int)
            for a, b, f in zip(bi, bj, fitness):
                grid[b, a] = f if np.isnan(grid[b, a]) else max(grid[b, a], f)
        image = ax.imshow(grid, origin="lower", extent=(low[i], high[i], low[j], high[j]), aspect="auto",
                          vmin=vmin, vmax=vmax, cmap="viridis")
        ax.set_xlabel(f"descriptor {i}")
        ax.set_ylabel(f"descriptor {j}" if d > 1 else "")
    for ax in list(axes.flat)[len(pairs):]:
        ax.axis("off")
    fig.colorbar(image, ax=axes.ravel().tolist(), label="best fitness")
    fig.suptitle(title or f"{len(fitness)} elites")
    return fig
