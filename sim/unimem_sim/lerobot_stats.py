"""LeRobot statistics math (re-implemented, no lerobot import).

Reproduces, operation for operation, lerobot's `compute_stats.py`:

- v3.0 (lerobot >= 0.4): per episode a `RunningQuantileStats` fed with one batch (mean / mean of
  squares / min / max in the input dtype promoted to >= float32, a 5000-bin histogram per dimension
  with edges `linspace(min - 1e-10, max + 1e-10)`, quantiles by linear interpolation inside a bin),
  std = sqrt(max(0, E[x^2] - E[x]^2)); fewer than 2 samples: plain numpy stats, quantiles = mean.
- v2.1 (lerobot 0.3.x): per episode numpy min / max / mean / std over axis 0, no quantiles.
- Aggregation over episodes: element-wise min/max, count-weighted mean, parallel variance;
  quantiles either count-weighted mean (lerobot 0.6.1, "weighted") or the min/max envelope
  (lerobot HEAD, "envelope": min for q <= 50, max above).
- Images (C,H,W uint8 after sampling): reduced over (N,H,W) per channel, divided by 255, shaped
  (3,1,1); frames sampled with `sample_indices`, downsampled when max(H,W) >= 300.
"""
from __future__ import annotations

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QKEYS = tuple(f"q{int(q * 100):02d}" for q in QUANTILES)
NUM_BINS = 5000


def _quantile_from_hist(hist: np.ndarray, edges: np.ndarray, target: float):
    # Returns numpy scalars on purpose: lerobot's edge cases return the (float32) edge itself while
    # interpolated values are float64, and np.array() of the mix decides the final precision.
    cum = np.cumsum(hist)
    idx = int(np.searchsorted(cum, target))
    if idx == 0:
        return edges[0]
    if idx >= len(cum):
        return edges[-1]
    before = cum[idx - 1]
    inside = cum[idx] - before
    if inside == 0:
        return edges[idx]
    frac = (target - before) / inside
    return edges[idx] + frac * (edges[idx + 1] - edges[idx])


def running_quantile_stats(batch: np.ndarray) -> dict[str, np.ndarray]:
    """One-batch RunningQuantileStats: batch is (N, D). Returns min/max/mean/std/count/q**."""
    batch = batch.reshape(-1, batch.shape[-1])
    batch = batch.astype(np.result_type(batch.dtype, np.float32), copy=False)
    n, d = batch.shape
    mean = np.mean(batch, axis=0)
    msq = np.mean(batch**2, axis=0)
    mn = np.min(batch, axis=0)
    mx = np.max(batch, axis=0)
    # lerobot's first update sets the mean, then applies the running update once more with weight 1
    bm = np.mean(batch, axis=0)
    bmsq = np.mean(batch**2, axis=0)
    mean = mean + (bm - mean) * (n / n)
    msq = msq + (bmsq - msq) * (n / n)
    var = msq - mean**2
    out = {
        "min": mn.copy(),
        "max": mx.copy(),
        "mean": mean.copy(),
        "std": np.sqrt(np.maximum(0, var)),
        "count": np.array([n]),
    }
    hists, edges = [], []
    for i in range(d):
        # float32 min/max give float32 edges (NumPy 2 weak python-float promotion), as in lerobot
        e = np.linspace(mn[i] - 1e-10, mx[i] + 1e-10, NUM_BINS + 1)
        h, _ = np.histogram(batch[:, i], bins=e)
        hists.append(np.zeros(NUM_BINS) + h)
        edges.append(e)
    for q, key in zip(QUANTILES, QKEYS):
        target = q * n
        out[key] = np.array([_quantile_from_hist(h, e, target) for h, e in zip(hists, edges)])
    return out


def _basic_stats(arr: np.ndarray, count: int) -> dict[str, np.ndarray]:
    out = {
        "min": np.min(arr, axis=0),
        "max": np.max(arr, axis=0),
        "mean": np.mean(arr, axis=0),
        "std": np.std(arr, axis=0),
        "count": np.array([count]),
    }
    for key in QKEYS:
        out[key] = out["mean"].copy()
    return out


def vector_stats_v30(data: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of a numeric column (N,) or (N, D) as lerobot >= 0.4 computes them per episode."""
    arr = data.reshape(-1, 1) if data.ndim == 1 else data
    if arr.shape[0] < 2:
        st = _basic_stats(arr, data.shape[0])
    else:
        st = running_quantile_stats(arr)
        st["count"] = np.array([data.shape[0]])
    if data.ndim == 1:  # keepdims: (1,) shapes
        st = {k: (v if k == "count" else np.asarray(v).reshape(1)) for k, v in st.items()}
    return st


def vector_stats_v21(data: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of a numeric column as lerobot 0.3.x computes them per episode (no quantiles)."""
    keep = data.ndim == 1
    return {
        "min": np.min(data, axis=0, keepdims=keep),
        "max": np.max(data, axis=0, keepdims=keep),
        "mean": np.mean(data, axis=0, keepdims=keep),
        "std": np.std(data, axis=0, keepdims=keep),
        "count": np.array([len(data)]),
    }


def estimate_num_samples(n: int, min_samples: int = 100, max_samples: int = 10_000, power: float = 0.75) -> int:
    if n < min_samples:
        min_samples = n
    return max(min_samples, min(int(n**power), max_samples))


def sample_indices(n: int) -> list[int]:
    return np.round(np.linspace(0, n - 1, estimate_num_samples(n))).astype(int).tolist()


def _downsample(img_chw: np.ndarray, target: int = 150, threshold: int = 300) -> np.ndarray:
    _, h, w = img_chw.shape
    if max(w, h) < threshold:
        return img_chw
    f = int(w / target) if w > h else int(h / target)
    return img_chw[:, ::f, ::f]


def sampled_images_chw(frames_thwc: np.ndarray) -> np.ndarray:
    """The (S, C, H', W') uint8 stack lerobot reduces for an episode's camera."""
    idx = sample_indices(len(frames_thwc))
    return np.stack([_downsample(np.ascontiguousarray(frames_thwc[i].transpose(2, 0, 1))) for i in idx])


def image_stats(frames_thwc: np.ndarray, version: str) -> dict[str, np.ndarray]:
    """Per-channel camera stats, shaped (3,1,1), in [0,1]; `count` = number of sampled frames."""
    imgs = sampled_images_chw(frames_thwc)
    if version == "v2.1":
        st = {
            "min": np.min(imgs, axis=(0, 2, 3), keepdims=True),
            "max": np.max(imgs, axis=(0, 2, 3), keepdims=True),
            "mean": np.mean(imgs, axis=(0, 2, 3), keepdims=True),
            "std": np.std(imgs, axis=(0, 2, 3), keepdims=True),
            "count": np.array([len(imgs)]),
        }
    else:
        s, c, _, _ = imgs.shape
        flat = imgs.transpose(0, 2, 3, 1).reshape(-1, c)
        st = _basic_stats(flat, s) if flat.shape[0] < 2 else running_quantile_stats(flat)
        st["count"] = np.array([s])
        st = {k: (v if k == "count" else np.asarray(v).reshape(1, -1, 1, 1)) for k, v in st.items()}
    return {k: (v if k == "count" else np.squeeze(v / 255.0, axis=0)) for k, v in st.items()}


def aggregate_feature(stats_list: list[dict[str, np.ndarray]], quantile_agg: str = "weighted") -> dict[str, np.ndarray]:
    """lerobot `aggregate_feature_stats` over episodes (quantile_agg: weighted | envelope)."""
    means = np.stack([s["mean"] for s in stats_list])
    variances = np.stack([s["std"] ** 2 for s in stats_list])
    counts = np.stack([s["count"] for s in stats_list])
    total = counts.sum(axis=0)
    while counts.ndim < means.ndim:
        counts = np.expand_dims(counts, axis=-1)
    total_mean = (means * counts).sum(axis=0) / total
    delta = means - total_mean
    total_var = ((variances + delta**2) * counts).sum(axis=0) / total
    out = {
        "min": np.min(np.stack([s["min"] for s in stats_list]), axis=0),
        "max": np.max(np.stack([s["max"] for s in stats_list]), axis=0),
        "mean": total_mean,
        "std": np.sqrt(total_var),
        "count": total,
    }
    qkeys = [k for k in stats_list[0] if k.startswith("q") and k[1:].isdigit()]
    for k in qkeys:
        if not all(k in s for s in stats_list):
            continue
        qv = np.stack([s[k] for s in stats_list])
        if quantile_agg == "weighted":
            out[k] = (qv * counts).sum(axis=0) / total
        elif quantile_agg == "envelope":
            out[k] = np.min(qv, axis=0) if int(k[1:]) <= 50 else np.max(qv, axis=0)
        else:
            raise ValueError(f"unknown quantile aggregation {quantile_agg!r} (weighted | envelope)")
    return out


def aggregate(ep_stats: list[dict[str, dict[str, np.ndarray]]], quantile_agg: str = "weighted") -> dict:
    keys = []
    for st in ep_stats:
        for k in st:
            if k not in keys:
                keys.append(k)
    return {k: aggregate_feature([st[k] for st in ep_stats if k in st], quantile_agg) for k in keys}


def to_jsonable(stats: dict) -> dict:
    """numpy arrays -> nested lists (Python floats/ints), as lerobot's serialize_dict does."""
    out = {}
    for k, v in stats.items():
        if isinstance(v, dict):
            out[k] = to_jsonable(v)
        elif isinstance(v, np.ndarray):
            out[k] = v.tolist()
        elif isinstance(v, np.generic):
            out[k] = v.item()
        else:
            out[k] = v
    return out
