r"""How well a model predicts a log it was not fitted to: k-step prediction errors.

For evaluation instants :math:`t_0` spread over a held-out log (every ``stride`` seconds),
the state at :math:`t_0 - W` is estimated from the angles in :math:`[t_0 - W, t_0]` alone
(the model's own least-squares fit over a window of ``W = window`` seconds: no data after
:math:`t_0` is used), the model then replays the logged voltage, and the prediction errors
:math:`|\hat\theta - \theta|`, :math:`|\hat\alpha - \alpha|` are read ``k`` seconds after
:math:`t_0` (default 10, 50 and 100 ms). Each model estimates its own initial states, so
two parameter sets are compared on equal terms.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..params import PlantParams
from .fit import default_n_sub, fit_states, predict_segments
from .segments import Segments, make_segments

__all__ = ["HORIZONS", "prediction_errors", "summarize_errors"]

HORIZONS = (0.01, 0.05, 0.1)


def _windows(logs: Sequence, ts: float, window: float, horizon: float, stride: float) -> tuple[Segments, int]:
    w = max(2, int(round(window / ts)))
    k = max(1, int(round(horizon / ts)))
    seg = make_segments(logs, w + k, stride=max(1, int(round(stride / ts))))
    return seg, w


def prediction_errors(params: PlantParams, logs: Sequence, ts: float, *, horizons: Sequence[float] = HORIZONS,
                      window: float = 0.05, stride: float = 0.05, n_sub: int | None = None) -> dict:
    """Absolute prediction errors at each horizon, per channel: ``{h: (n, 2) array}`` [rad].

    Also returns (under ``"_segments"``, ``"_pred"``, ``"_w"``) the windows and the
    predictions, for figures.
    """
    n_sub = n_sub or default_n_sub(ts)
    seg, w = _windows(logs, ts, window, max(horizons), stride)
    head = Segments(v=seg.v[:, : w + 1], y=seg.y[:, : w + 1], log=seg.log, start=seg.start)
    X = fit_states(params, head, ts, n_sub=n_sub)
    pred = predict_segments(params, seg, X, ts, n_sub)
    out: dict = {}
    for h in horizons:
        k = w + int(round(h / ts))
        out[h] = np.abs(pred[:, k, :] - seg.y[:, k, :])
    out["_segments"], out["_pred"], out["_w"] = seg, pred, w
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
