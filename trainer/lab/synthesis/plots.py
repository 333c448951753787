"""The synthesis figures (thesis Figures 5.9-5.12) as PNGs.

- ``saliency_maps``: mean saliency per regime, one row per regime, one panel per channel.
- ``pca_projection``: the first two PCA components of the clustered feature, by regime.
- ``regime_labels``: per episode, the labels over time before and after smoothing.
- the call-trace timeline is ``trainer.library.graph.call_trace.plot_timeline``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

CHANNELS = ("object", "colour", "state")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def saliency_maps(sal: np.ndarray, labels: np.ndarray, k: int, out: Path) -> Path:
    """Mean saliency of each regime's frames; the agent is at the bottom centre of each view."""
    plt = _plt()
    fig, axes = plt.subplots(k, 3, figsize=(6, 2.0 * k + 0.4), squeeze=False)
    n = max(1, len(labels))
    for r in range(k):
        idx = labels == r
        mean = sal[idx].mean(axis=0) if idx.any() else np.zeros(sal.shape[1:])
        for c in range(3):
            ax = axes[r][c]
            ax.imshow(mean[:, :, c].T, cmap="magma", vmin=0.0, vmax=max(1e-6, mean.max()))
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(CHANNELS[c])
        axes[r][0].set_ylabel(f"regime {r}\n{100.0 * idx.sum() / n:.0f}%")
    fig.suptitle("mean action-conditioned saliency per regime")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def pca_projection(embedding: np.ndarray, labels: np.ndarray, out: Path,
                   max_points: int = 5000) -> Path:
    """Scatter of the first two PCA components coloured by (smoothed) regime."""
    plt = _plt()
    idx = np.random.default_rng(0).permutation(len(labels))[:max_points]
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    for r in np.unique(labels):
        sel = idx[labels[idx] == r]
        ax.scatter(embedding[sel, 0], embedding[sel, 1], s=4, alpha=0.5, color=f"C{r % 10}",
                   label=f"regime {r}")
    ax.set_xlabel("PC 1")
    ax.set_ylabel("PC 2")
    ax.legend(markerscale=3, fontsize=8)
    ax.set_title("PCA projection of the clustered feature")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def regime_labels(raw: np.ndarray, smoothed: np.ndarray, episode: np.ndarray, k: int, out: Path,
                  episodes: int = 6) -> Path:
    """Label strips per episode: raw K-means assignments above, smoothed labels below."""
    plt = _plt()
    from matplotlib.colors import ListedColormap

    eps = np.unique(episode)[:episodes]
    cmap = ListedColormap([f"C{i % 10}" for i in range(k)])
    fig, axes = plt.subplots(len(eps), 1, figsize=(9, 0.9 * len(eps) + 0.6), squeeze=False)
    for ax, ep in zip(axes[:, 0], eps, strict=True):
        idx = episode == ep
        ax.imshow(np.stack([raw[idx], smoothed[idx]]), aspect="auto", cmap=cmap, vmin=-0.5,
                  vmax=k - 0.5, interpolation="nearest")
        ax.set_yticks([0, 1], ["raw", "smoothed"])
        ax.set_ylabel(f"ep {ep}", rotation=0, labelpad=20)
    axes[-1, 0].set_xlabel("step")
    fig.suptitle("regime labels over time, before and after smoothing (colour: regime)")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
