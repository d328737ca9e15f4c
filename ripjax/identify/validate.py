r"""How well a model predicts a log it was not fitted to: k-step prediction errors.

For evaluation instants :math:`t_0` spread over a held-out log (every ``stride`` seconds),
the state at :math:`t_0` is estimated from the angles in :math:`[t_0 - W, t_0]` alone by a
causal local quadratic (angles and their slopes at :math:`t_0`; ``W = window``, default
20 ms): no data after :math:`t_0` is used, and the estimate is the same whichever model is
judged, so two parameter sets are compared on equal terms. The model then replays the
logged voltage from :math:`t_0`, and the prediction errors :math:`|\hat\theta - \theta|`,
:math:`|\hat\alpha - \alpha|` are read ``k`` seconds later (default 10, 50 and 100 ms).
(A model-based estimate of the state, fitted over the window, would let the model's own
error leak into its initial state.)
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..params import PlantParams
from .lm import default_n_sub, predict_segments, quadratic_states
from .segments import Segments, make_segments

__all__ = ["HORIZONS", "causal_states", "prediction_errors", "summarize_errors"]

HORIZONS = (0.01, 0.05, 0.1)


def causal_states(y_hist: np.ndarray, ts: float) -> np.ndarray:
    """States at the last sample of each history ``y_hist`` (S, W + 1, 2)."""
    return quadratic_states(y_hist, ts, at_end=True)


def prediction_errors(params: PlantParams, logs: Sequence, ts: float, *, horizons: Sequence[float] = HORIZONS,
                      window: float = 0.02, stride: float = 0.05, n_sub: int | None = None) -> dict:
    """Absolute prediction errors at each horizon, per channel: ``{h: (n, 2) array}`` [rad].

    Also returns, under ``"_segments"``, ``"_pred"`` and ``"_w"``, the evaluation segments
    (history of ``_w`` samples, then the predicted part) and the predictions, for figures.
    """
    n_sub = n_sub or default_n_sub(ts)
    w = max(2, int(round(window / ts)))
    k = max(1, int(round(max(horizons) / ts)))
    seg = make_segments(logs, w + k, stride=max(1, int(round(stride / ts))))
    ahead = Segments(v=seg.v[:, w:], y=seg.y[:, w:], log=seg.log, start=seg.start + w)
    x0 = causal_states(seg.y[:, : w + 1], ts)
    pred = predict_segments(params, ahead, x0, ts, n_sub)
    out: dict = {}
    for h in horizons:
        j = int(round(h / ts))
        out[h] = np.abs(pred[:, j, :] - ahead.y[:, j, :])
    out["_segments"], out["_pred"], out["_w"] = ahead, pred, 0
    return out


def summarize_errors(errors: dict) -> dict:
    """``{"10 ms": {"theta": {"median": .., "p90": ..}, "alpha": {...}}, ...}`` [rad]."""
    out = {}
    for h, e in errors.items():
        if isinstance(h, str):
            continue
        out[f"{h * 1e3:g} ms"] = {
            ch: {"median": float(np.median(e[:, i])), "p90": float(np.percentile(e[:, i], 90))}
            for i, ch in enumerate(("theta", "alpha"))
        }
        out[f"{h * 1e3:g} ms"]["n"] = int(e.shape[0])
    return out
