"""How well a score separates two classes: AUROC by the rank statistic."""

from __future__ import annotations

import numpy as np


def auroc(scores, labels) -> float:
    """Area under the ROC curve of ``scores`` for positives ``labels`` (True = positive).

    Mann-Whitney U with average ranks for ties: AUROC = P(s_pos > s_neg) + 0.5 P(s_pos = s_neg).
    (sklearn is not a dependency; scipy's rankdata does the ranking.) NaN if a class is empty.
    """
    from scipy.stats import rankdata

    s = np.asarray(scores, dtype=np.float64).ravel()
    y = np.asarray(labels).astype(bool).ravel()
    if s.shape != y.shape:
        raise ValueError(f"auroc: {s.size} scores but {y.size} labels")
    n_pos = int(y.sum())
    n_neg = int(y.size - n_pos)
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(s)  # average ranks, 1-based
    u = ranks[y].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u / (n_pos * n_neg))
