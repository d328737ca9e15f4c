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
import math

import numpy as np

from .lm import FitConfig, FitResult, fit, fit_joint, fit_multistart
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
    "check_identifiable",
    "fit_space",
    "identify",
    "identify_joint",
    "JointIdentification",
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


# Fields that the pendulum's motion identifies (all others need the arm to move).
_PENDULUM_FIELDS = ("J_p", "b_p", "c_p", "m_p", "l_1", "l_p")
_STILL_COUNTS = 4  # motion below 4 encoder counts (2048/rev) peak to peak identifies nothing


def _same_log(a, b) -> bool:
    return (a.n == b.n and np.array_equal(np.asarray(a.t), np.asarray(b.t)) and np.array_equal(np.asarray(a.theta), np.asarray(b.theta))
            and np.array_equal(np.asarray(a.alpha), np.asarray(b.alpha)) and np.array_equal(np.asarray(a.voltage), np.asarray(b.voltage)))


def check_identifiable(logs: Sequence, fields: Sequence[str], heldout: Sequence | None = None) -> None:
    """Refuse (:class:`IdentifyError`, one line naming the field or log) what cannot be
    identified: training logs whose arm or pendulum moves by under 4 encoder counts (then
    the fields that motion identifies are unknown), a held-out log that is also a training
    log (its errors would be fit errors)."""
    step = 2 * math.pi / 2048
    for ch, names in (("alpha", [f for f in fields if f in _PENDULUM_FIELDS]),
                      ("theta", [f for f in fields if f not in _PENDULUM_FIELDS])):
        if not names:
            continue
        ptp = max(float(np.ptp(np.asarray(getattr(lg, ch)))) for lg in logs)
        if ptp < _STILL_COUNTS * step:
            what = "pendulum" if ch == "alpha" else "arm"
            raise IdentifyError(
                f"--fit {names[0]}: the logs are too still to identify it: the {what} angle {ch} moves by at most "
                f"{ptp * 1e3:.2g} mrad (need >= {_STILL_COUNTS} encoder counts, {_STILL_COUNTS * step * 1e3:.1f} mrad); "
                f"excite the rig or leave {names[0]} out of --fit")
    for h in heldout or ():
        for lg in logs:
            if _same_log(h, lg):
                raise IdentifyError(f"--heldout {h.source}: the same log as the training log {lg.source}; "
                                    "a held-out log must not be fitted (its errors would be fit errors)")


def _check_intervals(res: FitResult, level: float = 0.95) -> None:
    """Refuse a fit whose interval overflows: the field is not identified by the logs. A field
    that ended on a bound is exempt: the fit reports it there (:meth:`FitResult.warnings`),
    and its interval, which says nothing, is reported as unbounded, not computed."""
    from scipy.stats import norm

    q = float(norm.ppf(0.5 + level / 2))
    on_bound = res.at_bound()
    for i, f in enumerate(res.space.fields):
        if on_bound[f]:
            continue
        se = float(res.se_z[i])
        hi = res.z[i] + q * se
        if not math.isfinite(se) or (res.space.scale[i] == "log" and hi > 700.0):
            raise IdentifyError(
                f"--fit {f}: the logs do not identify it: its 95 % interval overflows (standard error of ln {f} "
                f"= {se:.3g}, allowed < {(700.0 - res.z[i]) / q:.3g}); give longer or livelier logs or leave {f} out of --fit")


def identify(
    logs: Sequence,
    start: PlantParams,
    *,
    fields: Sequence[str] | str | None = None,
    bounds=None,
    heldout: Sequence | None = None,
    cfg: FitConfig = FitConfig(),
    horizons: Sequence[float] = HORIZONS,
    starts: int = 1,
    seed: int = 0,
) -> Identification:
    """Fit ``fields`` of ``start`` to ``logs``; evaluate both on ``heldout`` (or on
    ``logs`` if none: then the errors are fit errors, and the report says so).
    ``starts > 1``: multi-start (:func:`~ripjax.identify.lm.fit_multistart`, seeded)."""
    if not logs:
        raise IdentifyError("give at least one log to fit")
    ts = sample_time(list(logs) + list(heldout or []))
    h = int(round(cfg.horizon / ts))
    space = fit_space(start, fields, bounds=bounds, sample_time=ts)
    check_identifiable(logs, space.fields, heldout)
    seg = make_segments(logs, h)
    t0 = time.perf_counter()
    res = fit(space, seg, ts, cfg) if starts <= 1 else fit_multistart(space, seg, ts, cfg, n_starts=starts, seed=seed)
    seconds = time.perf_counter() - t0
    _check_intervals(res)
    evaluate = list(heldout) if heldout else list(logs)
    raw_s = prediction_errors(start, evaluate, ts, horizons=horizons, n_sub=res.n_sub)
    raw_f = prediction_errors(res.params, evaluate, ts, horizons=horizons, n_sub=res.n_sub)
    return Identification(
        fit=res, start=start, train=tuple(lg.source for lg in logs),
        heldout=tuple(lg.source for lg in heldout) if heldout else (),
        errors_start=summarize_errors(raw_s), errors_fit=summarize_errors(raw_f),
        raw_start=raw_s, raw_fit=raw_f, seconds=seconds,
    )  # fmt: skip




class JointIdentification(NamedTuple):
    """One fit over several groups of logs (:func:`identify_joint`)."""

    fit: FitResult  # fields named ``f`` (shared) or ``f@label`` (one group's own)
    start: PlantParams
    labels: tuple[str, ...]
    params: tuple[PlantParams, ...]  # each group's fitted plant
    shared: PlantParams  # the shared fields fitted, each group's own ones at their start values
    errors_start: dict  # {label: k-step errors on the group's held-out logs, starting parameters}
    errors_fit: dict  # {label: the same, the group's fitted parameters}
    seconds: float

    def group_fit(self, label: str) -> FitResult:
        """The fit as group ``label`` sees it: its fields (the shared ones and its own, named
        as plant fields), their values and covariance block, ``params`` its plant; for
        :func:`~ripjax.identify.report.posterior_toml` and the other one-group reports."""
        if label not in self.labels:
            raise IdentifyError(f"group_fit: no group {label!r} (groups: {', '.join(self.labels)})")
        sp = self.fit.space
        idx = [i for i, f in enumerate(sp.fields) if "@" not in f or f.endswith("@" + label)]
        names = tuple(sp.fields[i].split("@")[0] for i in idx)
        sub = FitSpace(fields=names, scale=tuple(sp.scale[i] for i in idx), unit=tuple(sp.unit[i] for i in idx),
                       lower=tuple(sp.lower[i] for i in idx), upper=tuple(sp.upper[i] for i in idx),
                       base=self.params[self.labels.index(label)])
        ix = np.ix_(idx, idx)
        return self.fit._replace(space=sub, z=self.fit.z[idx], params=self.params[self.labels.index(label)],
                                 cov_z=self.fit.cov_z[ix], cov_z_model=self.fit.cov_z_model[ix],
                                 cov_z_sandwich=self.fit.cov_z_sandwich[ix], groups=None)


def identify_joint(
    groups: Sequence[Sequence],
    start: PlantParams,
    *,
    labels: Sequence[str],
    fields: Sequence[str] | str | None = None,
    own: Sequence[str] = ("delay",),
    weights: Sequence[float] | None = None,
    heldout: Sequence[Sequence] | None = None,
    cfg: FitConfig = FitConfig(),
    horizons: Sequence[float] = HORIZONS,
) -> JointIdentification:
    """Fit ``fields`` of ``start`` to several groups of logs at once (several units of a rig,
    or one rig in several set-ups): every field in ``fields`` is shared by all groups except
    those in ``own``, which each group gets for itself (by default the input delay: it
    belongs to a set-up's loop, not to the plant). Each group has its own sample time and
    noise scale; ``weights``: each group's weight in the cost (default 1: every residual
    counts the same, so the group with the most data dominates). ``heldout``: per group,
    logs to score it on (default: its training logs, then the errors are fit errors).

    The shared plant is a model of the *rig type*: what predicts a unit that was not
    measured is judged by scoring it on each group (``docs/identification.md``).
    """
    if len(groups) != len(labels) or not groups:
        raise IdentifyError(f"identify_joint: give one label per group ({len(groups)} groups, {len(labels)} labels)")
    if len(set(labels)) != len(labels) or any("@" in lab or not lab for lab in labels):
        raise IdentifyError(f"identify_joint: labels must be distinct, non-empty and free of '@', got {list(labels)}")
    if heldout is not None and len(heldout) != len(groups):
        raise IdentifyError(f"identify_joint: heldout needs one list per group ({len(groups)}), got {len(heldout)}")
    names = list(fit_space(start, fields).fields)
    for f in own:
        if f not in names:
            raise IdentifyError(f"identify_joint: own field {f!r} is not among the fitted fields ({','.join(names)})")
    shared = [f for f in names if f not in own]
    parts, joint = [], dict(fields=[], scale=[], unit=[], lower=[], upper=[], z0=[])

    def add(name, sp, i):
        joint["fields"].append(name)
        for key in ("scale", "unit", "lower", "upper"):
            joint[key].append(getattr(sp, key)[i])
        joint["z0"].append(sp.z0()[i])
        return len(joint["fields"]) - 1

    tss = []
    for g, (logs, lab) in enumerate(zip(groups, labels)):
        if not logs:
            raise IdentifyError(f"identify_joint: group {lab!r} has no logs")
        ts = sample_time(list(logs) + list(heldout[g] if heldout else []))
        sp = fit_space(start, names, sample_time=ts)
        check_identifiable(logs, sp.fields, heldout[g] if heldout else None)
        idx = []
        for i, f in enumerate(sp.fields):
            if f in own:
                idx.append(add(f"{f}@{lab}", sp, i))
            elif g == 0:
                idx.append(add(f, sp, i))
            else:
                idx.append(joint["fields"].index(f))
        parts.append((sp, make_segments(logs, int(round(cfg.horizon / ts))), ts, np.array(idx)))
        tss.append(ts)
    z0 = np.array(joint.pop("z0"))
    space = FitSpace(**{k: tuple(v) for k, v in joint.items()}, base=start)
    t0 = time.perf_counter()
    res = fit_joint(space, parts, cfg, z0=z0, weights=weights)
    seconds = time.perf_counter() - t0
    _check_intervals(res)
    e_s, e_f = {}, {}
    for g, lab in enumerate(labels):
        ev = list(heldout[g]) if heldout else list(groups[g])
        e_s[lab] = summarize_errors(prediction_errors(start, ev, tss[g], horizons=horizons))
        e_f[lab] = summarize_errors(prediction_errors(res.groups[g], ev, tss[g], horizons=horizons))
    vals = res.values()
    return JointIdentification(
        fit=res, start=start, labels=tuple(labels), params=res.groups,
        shared=start._replace(**{f: vals[f] for f in shared}), errors_start=e_s, errors_fit=e_f, seconds=seconds,
    )  # fmt: skip
