"""Phase labelling of a map and per-phase creep compliance (pure numpy).

Pixels are clustered by k-means on (log10 instantaneous modulus, log10 relaxed modulus),
standardised; the initial centres are the quantiles of the instantaneous modulus, so the
result is deterministic. Labels are ordered by stiffness: 0 = the softest phase.
"""

from __future__ import annotations

import numpy as np


def label_phases(instantaneous: np.ndarray, relaxed: np.ndarray, k: int = 2,
                 iterations: int = 100) -> np.ndarray:
    """Phase label per pixel (same shape as the inputs, float: 0..k-1, NaN where a pixel has
    no valid moduli). instantaneous, relaxed: moduli in Pa."""
    e0 = np.asarray(instantaneous, dtype=float)
    e1 = np.asarray(relaxed, dtype=float)
    if k < 1:
        raise ValueError(f"--phases {k}: must be >= 1")
    ok = np.isfinite(e0) & np.isfinite(e1) & (e0 > 0) & (e1 > 0)
    labels = np.full(e0.shape, np.nan)
    if ok.sum() < k:
        return labels
    x = np.column_stack([np.log10(e0[ok]), np.log10(e1[ok])])
    scale = x.std(axis=0)
    x = (x - x.mean(axis=0)) / np.where(scale > 0, scale, 1.0)
    order = np.argsort(x[:, 0], kind="stable")
    centres = np.array([x[order[int((i + 0.5) * len(order) / k)]] for i in range(k)])
    assign = np.zeros(len(x), dtype=int)
    for _ in range(iterations):
        d = ((x[:, None, :] - centres[None, :, :]) ** 2).sum(axis=2)
        new = np.argmin(d, axis=1)
        if np.array_equal(new, assign) and _ > 0:
            break
        assign = new
        for i in range(k):
            if np.any(assign == i):
                centres[i] = x[assign == i].mean(axis=0)
    # order by stiffness (mean log instantaneous modulus): 0 = softest
    stiff = [np.mean(np.log10(e0[ok])[assign == i]) if np.any(assign == i) else np.inf
             for i in range(k)]
    rank = np.argsort(np.argsort(stiff))
    labels[ok] = rank[assign]
    return labels


def phase_creep(labels: np.ndarray, creep: np.ndarray) -> list[np.ndarray]:
    """Median J(t) (1/Pa) of each phase: labels (NY x NX), creep (NY x NX x n_t)."""
    labels = np.asarray(labels, dtype=float)
    k = int(np.nanmax(labels)) + 1 if np.any(np.isfinite(labels)) else 0
    out = []
    for i in range(k):
        rows = creep[labels == i]
        rows = rows[np.all(np.isfinite(rows), axis=1)]
        out.append(np.median(rows, axis=0) if len(rows) else np.full(creep.shape[-1], np.nan))
    return out
