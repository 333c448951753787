"""Regime discovery: PCA (95% of variance), K-means over K in 2..6 chosen by silhouette, and
per-episode temporal smoothing (majority filter W = 5, then minimum-segment merge L_min = 3).

The feature clustered is the saliency map by default; the thesis's baselines cluster raw
observations or teacher hidden states instead, assign labels at random, skip the smoothing,
or segment PCA-embedded observation sequences with a Gaussian HMM (hmmlearn).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

K_RANGE = (2, 6)
WINDOW = 5
MIN_SEGMENT = 3
VARIANCE = 0.95
SILHOUETTE_SAMPLE = 4000


def check_k(k: int | str) -> int | str:
    """``"auto"`` or an int in K_RANGE; ValueError naming the value and the limit otherwise."""
    if k == "auto":
        return k
    if isinstance(k, bool) or not isinstance(k, int) or not K_RANGE[0] <= k <= K_RANGE[1]:
        raise ValueError(f"k={k!r} is outside the allowed range [{K_RANGE[0]}, {K_RANGE[1]}] "
                         "(or 'auto')")
    return k


@dataclass
class Regimes:
    """Labels before and after smoothing, the PCA embedding (N, components), the selection."""

    raw: np.ndarray
    smoothed: np.ndarray
    embedding: np.ndarray
    k: int
    silhouette: dict[int, float]
    components: int
    explained: float


def embed(features: np.ndarray, seed: int) -> tuple[np.ndarray, int, float]:
    """PCA keeping VARIANCE of the variance: (embedding, components, variance explained)."""
    from sklearn.decomposition import PCA

    x = features.reshape(len(features), -1).astype(np.float64)
    n_max = min(x.shape)
    if n_max < 2 or np.allclose(x.var(axis=0).sum(), 0.0):
        raise ValueError(f"features: {len(x)} samples with no variance cannot be clustered")
    pca = PCA(n_components=VARIANCE, svd_solver="full", random_state=seed).fit(x)
    z = pca.transform(x)
    if z.shape[1] < 2:  # keep two axes for the projection figure
        pca = PCA(n_components=2, random_state=seed).fit(x)
        z = pca.transform(x)
    return z, int(z.shape[1]), float(pca.explained_variance_ratio_.sum())


def kmeans_sweep(z: np.ndarray, ks: list[int], seed: int) -> dict[int, tuple[float, np.ndarray]]:
    """K-means for each K: {K: (silhouette, labels)}."""
    from sklearn.cluster import KMeans
    from sklearn.metrics import silhouette_score

    out = {}
    for k in ks:
        labels = KMeans(n_clusters=k, n_init=4, random_state=seed).fit_predict(z)
        if len(np.unique(labels)) < 2:
            out[k] = (-1.0, labels)
            continue
        sample = min(SILHOUETTE_SAMPLE, len(z))
        out[k] = (float(silhouette_score(z, labels, sample_size=sample, random_state=seed)),
                  labels)
    return out


def hmm_labels(z: np.ndarray, episode: np.ndarray, k: int, seed: int) -> np.ndarray:
    """Viterbi states of a diagonal Gaussian HMM fitted to per-episode embedding sequences."""
    from hmmlearn.hmm import GaussianHMM

    lengths = np.diff(np.flatnonzero(np.r_[True, episode[1:] != episode[:-1], True]))
    model = GaussianHMM(n_components=k, covariance_type="diag", n_iter=50, random_state=seed)
    model.fit(z, lengths)
    return model.predict(z, lengths)


def majority_filter(labels: np.ndarray, window: int = WINDOW) -> np.ndarray:
    """Centred majority vote over ``window`` steps (ties keep the step's own label)."""
    n, half = len(labels), window // 2
    out = labels.copy()
    for t in range(n):
        seg = labels[max(0, t - half):t + half + 1]
        counts = np.bincount(seg)
        best = np.flatnonzero(counts == counts.max())
        out[t] = labels[t] if labels[t] in best else best[0]
    return out


def merge_short(labels: np.ndarray, min_len: int = MIN_SEGMENT) -> np.ndarray:
    """Merge runs shorter than ``min_len`` into the longer neighbouring run (repeat to fixpoint)."""
    out = labels.copy()
    while True:
        starts = np.flatnonzero(np.r_[True, out[1:] != out[:-1]])
        ends = np.r_[starts[1:], len(out)]
        lens = ends - starts
        short = [i for i in range(len(starts)) if lens[i] < min_len]
        if not short or len(starts) == 1:
            return out
        i = min(short, key=lambda j: lens[j])
        left = lens[i - 1] if i > 0 else -1
        right = lens[i + 1] if i + 1 < len(starts) else -1
        source = i - 1 if left >= right else i + 1
        out[starts[i]:ends[i]] = out[starts[source]]


def smooth(labels: np.ndarray, episode: np.ndarray) -> np.ndarray:
    """Majority filter then minimum-segment merge, independently within each episode."""
    out = labels.copy()
    for ep in np.unique(episode):
        idx = episode == ep
        out[idx] = merge_short(majority_filter(labels[idx]))
    return out


def discover(features: np.ndarray, episode: np.ndarray, k: int | str, seed: int, *,
             method: str = "kmeans", smoothing: bool = True) -> Regimes:
    """Regimes of ``features`` (N, ...) grouped by ``episode``.

    ``method``: kmeans (silhouette over K_RANGE when ``k`` is "auto"), hmm, or random (uniform
    labels at ``k``, which must then be given or is 2).
    """
    check_k(k)
    z, comps, explained = embed(features, seed)
    sil: dict[int, float] = {}
    if method == "kmeans":
        ks = list(range(K_RANGE[0], K_RANGE[1] + 1)) if k == "auto" else [int(k)]
        sweep = kmeans_sweep(z, ks, seed)
        sil = {kk: s for kk, (s, _) in sweep.items()}
        chosen = max(sweep, key=lambda kk: sweep[kk][0]) if k == "auto" else int(k)
        raw = sweep[chosen][1]
    elif method == "hmm":
        chosen = 2 if k == "auto" else int(k)
        raw = hmm_labels(z, episode, chosen, seed)
    elif method == "random":
        chosen = 2 if k == "auto" else int(k)
        raw = np.random.default_rng(seed).integers(0, chosen, len(z))
    else:
        raise ValueError(f"method={method!r} is not one of kmeans, hmm, random")
    raw = np.asarray(raw, dtype=np.int64)
    smoothed = smooth(raw, episode) if smoothing else raw.copy()
    return Regimes(raw, smoothed, z.astype(np.float32), int(chosen), sil, comps, explained)


def statistics(reg: Regimes, actions: np.ndarray, t: np.ndarray, episode: np.ndarray
               ) -> list[dict[str, Any]]:
    """Table 5.3 rows: size %, frames, per-regime silhouette, dominant action, mean position."""
    lengths = np.bincount(episode)[episode].astype(np.float64)
    pos = t / np.maximum(1.0, lengths - 1)
    per_sil = _per_regime_silhouette(reg.embedding, reg.smoothed)
    rows = []
    n = len(reg.smoothed)
    for k in range(reg.k):
        idx = reg.smoothed == k
        frames = int(idx.sum())
        acts = np.bincount(actions[idx], minlength=1) if frames else np.zeros(1, int)
        rows.append({"regime": k, "size_pct": 100.0 * frames / max(1, n), "frames": frames,
                     "silhouette": per_sil.get(k), "dominant_action": int(acts.argmax()),
                     "dominant_action_pct": 100.0 * float(acts.max()) / max(1, frames),
                     "mean_position": float(pos[idx].mean()) if frames else None})
    return rows


def _per_regime_silhouette(z: np.ndarray, labels: np.ndarray) -> dict[int, float]:
    from sklearn.metrics import silhouette_samples

    if len(np.unique(labels)) < 2:
        return {}
    rng = np.random.default_rng(0)
    idx = rng.choice(len(z), min(SILHOUETTE_SAMPLE, len(z)), replace=False)
    if len(np.unique(labels[idx])) < 2:
        return {}
    s = silhouette_samples(z[idx], labels[idx])
    return {int(k): float(s[labels[idx] == k].mean()) for k in np.unique(labels[idx])}
