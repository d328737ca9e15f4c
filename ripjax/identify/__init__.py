r"""``ripjax.identify``: fit the plant to a real rig's logs, and say how well it predicts.

The method (``docs/identification.md``): logs are cut into short segments, each with its
own unknown initial state, and the chosen plant fields are fitted to all segments at once
by a robust (Huber) Levenberg-Marquardt with the initial states eliminated block by block
(:mod:`.lm`); the uncertainty is the larger of a model-based and a segment-clustered
sandwich covariance. A model is then judged on logs it was not fitted to: k-step
prediction errors (:mod:`.validate`) and, where the controller of a log is known, a
closed-loop replay (:mod:`.replay`).

>>> result = identify([log1, log2], ripjax.preset("qube2"), heldout=[log3])
>>> result.params                       # the fitted PlantParams
>>> write_outputs("out", result)        # params.json, report.json, report.md, posterior.toml
"""

from __future__ import annotations

import time
from typing import NamedTuple, Sequence

from ..params import PlantParams
from .lm import FitConfig, FitResult, fit
from .segments import make_segments, sample_time
from .space import DEFAULT_FIT, FitSpace, IdentifyError, fit_space
from .validate import HORIZONS, prediction_errors, summarize_errors

__all__ = [
    "DEFAULT_FIT",
    "FitConfig",
    "FitResult",
    "FitSpace",
    "Identification",
    "IdentifyError",
    "fit_space",
    "identify",
    "split_logs",
]


class Identification(NamedTuple):
    """Everything one identification produced (see :func:`identify`)."""

    fit: FitResult
    start: PlantParams
    train: tuple[str, ...]  # sources of the fitted logs
    heldout: tuple[str, ...]  # sources of the held-out logs ("" if none)
    errors_start: dict  # k-step errors on the held-out logs, starting parameters
    errors_fit: dict  # the same with the fitted parameters
    raw_start: dict
    raw_fit: dict
    seconds: float  # wall time of the fit

    @property
    def params(self) -> PlantParams:
        return self.fit.params


def split_logs(logs: Sequence, *, holdout: int | None = None, holdout_frac: float = 0.3):
    """``(train, heldout)``: with two or more logs the last ``holdout`` (default 1) whole
    logs are held out (a split by episode); one log is split in time, the last
    ``holdout_frac`` held out. ``holdout = 0`` holds nothing out."""
    logs = list(logs)
    if holdout is None:
        holdout = 1 if len(logs) >= 2 else 0
        if len(logs) == 1:
            lg = logs[0]
            k = int(round(lg.n * (1.0 - holdout_frac)))
            return [lg.segment(0, k)], [lg.segment(k, lg.n)]
    if holdout < 0 or holdout >= len(logs):
        raise IdentifyError(f"--holdout must be in [0, {len(logs) - 1}] for {len(logs)} logs, got {holdout}")
    return logs[: len(logs) - holdout], logs[len(logs) - holdout :]


def identify(
    logs: Sequence,
    start: PlantParams,
    *,
    fields: Sequence[str] | str | None = None,
    bounds=None,
    heldout: Sequence | None = None,
    cfg: FitConfig = FitConfig(),
    horizons: Sequence[float] = HORIZONS,
) -> Identification:
    """Fit ``fields`` of ``start`` to ``logs``; evaluate both on ``heldout`` (or on
    ``logs`` if none: then the errors are fit errors, and the report says so)."""
    if not logs:
        raise IdentifyError("give at least one log to fit")
    ts = sample_time(list(logs) + list(heldout or []))
    h = int(round(cfg.horizon / ts))
    space = fit_space(start, fields, bounds=bounds, sample_time=ts)
    seg = make_segments(logs, h)
    t0 = time.perf_counter()
    res = fit(space, seg, ts, cfg)
    seconds = time.perf_counter() - t0
    evaluate = list(heldout) if heldout else list(logs)
    raw_s = prediction_errors(start, evaluate, ts, horizons=horizons, n_sub=res.n_sub)
    raw_f = prediction_errors(res.params, evaluate, ts, horizons=horizons, n_sub=res.n_sub)
    return Identification(
        fit=res, start=start, train=tuple(lg.source for lg in logs),
        heldout=tuple(lg.source for lg in heldout) if heldout else (),
        errors_start=summarize_errors(raw_s), errors_fit=summarize_errors(raw_f),
        raw_start=raw_s, raw_fit=raw_f, seconds=seconds,
    )  # fmt: skip


