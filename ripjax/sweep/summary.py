"""The online reduction of a sweep: everything in ``summary.json`` but the timings.

:class:`OnlineSummary` is fed the per-sample rows chunk by chunk (in global index order)
and keeps bounded state: counts, log-binned histograms for quantiles, the ``k`` worst
samples, success counts binned along every sampled entry, and the first
``fit_samples`` accepted samples for the logistic-regression ranking.

It also picks three samples to look at (``summary["best_median_worst"]``, re-simulated
and recorded by ``ripjax sweep --rerun``): the **best** (the successful sample with the
smallest ``iae_alpha``; the completed one with the smallest when none succeeded), the
**median** (the completed sample whose ``iae_alpha`` is the lower median over the first
``median_pool`` completed samples: exact for sweeps up to that size, beyond it the
median of that i.i.d. subsample) and the **worst** (the first of the worst samples: diverged,
then failed, then the largest ``iae_alpha``). Ties go to the smaller index. "Completed"
is accepted and not diverged.
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from ..distributions import Choice, Grid, ResolvedSpec, is_log_scale, support
from .stats import LogHistogram, logistic_regression, mutual_information_bits, wilson

__all__ = ["OnlineSummary", "QUANTILE_METRICS", "QUANTILES", "jsonable"]

QUANTILE_METRICS = ("iae_alpha", "iae_theta", "swingup_time", "settling_time", "u_max", "theta_max")
QUANTILES = (0.05, 0.5, 0.95)
WORST_METRICS = ("success", "diverged", "iae_alpha", "iae_theta", "swingup_time", "settling_time", "u_max",
                 "theta_max", "t_diverged")  # fmt: skip


def jsonable(v):
    """Plain-JSON version of ``v``: numpy scalars to Python, non-finite floats to None."""
    if isinstance(v, Mapping):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return jsonable(v.tolist())
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return v if math.isfinite(v) else None
    return v


class _Binner:
    """Bins of one sampled entry: the values of a grid/choice, else ``bins`` equal bins
    (log-spaced for log-uniform/log-normal entries) over the distribution's support,
    the end bins open."""

    def __init__(self, dist, bins: int):
        self.log = is_log_scale(dist)
        if isinstance(dist, (Grid, Choice)):
            self.values = np.unique(np.asarray(dist.values, np.float64))
            self.edges = None
            m = len(self.values)
        else:
            lo, hi = support(dist)
            self.values = None
            self.edges = np.geomspace(lo, hi, bins + 1) if self.log else np.linspace(lo, hi, bins + 1)
            m = bins
        self.n = np.zeros(m, np.int64)  # accepted samples
        self.k = np.zeros(m, np.int64)  # successes
        self.rej = np.zeros(m, np.int64)  # rejected samples

    def index(self, v):
        if self.values is not None:
            i = np.searchsorted(self.values, v)
            i = np.clip(i, 0, len(self.values) - 1)
            j = np.clip(i - 1, 0, len(self.values) - 1)
            return np.where(np.abs(self.values[j] - v) < np.abs(self.values[i] - v), j, i)
        i = np.searchsorted(self.edges, v, side="right") - 1
        return np.clip(i, 0, len(self.edges) - 2)

    def add(self, v, accepted, success):
        ok = np.isfinite(v)
        i = self.index(np.where(ok, v, 0.0))
        np.add.at(self.n, i[accepted & ok], 1)
        np.add.at(self.k, i[accepted & ok & success], 1)
        np.add.at(self.rej, i[~accepted & ok], 1)

    def result(self) -> dict:
        rate = [None if n == 0 else k / n for n, k in zip(self.n, self.k)]
        out = {"scale": "log" if self.log else "linear"}
        if self.values is not None:
            out["values"] = self.values
        else:
            out["edges"] = self.edges
        out.update(
            n=self.n,
            success=self.k,
            rejected=self.rej,
            success_rate=rate,
            wilson95=[list(wilson(int(k), int(n))) for n, k in zip(self.n, self.k)],
            mutual_information_bits=mutual_information_bits(self.n, self.k),
        )
        return out


class OnlineSummary:
    """Reduce per-sample rows (dicts of equal-length arrays) into the sweep's summary."""

    def __init__(self, spec: ResolvedSpec, *, bins: int = 10, worst: int = 10, fit_samples: int = 20000,
                 median_pool: int = 20000):  # fmt: skip
        self.spec = spec
        self.n = 0
        self.accepted = 0
        self.success = 0
        self.diverged = 0
        self.rules = spec.rules()
        self.rejected_by = np.zeros(len(self.rules), np.int64)
        self.hist = {g: {m: LogHistogram() for m in QUANTILE_METRICS} for g in ("completed", "success")}
        self.varied = [n for n in spec.sampled]
        dists = spec.dists
        self.binners = {v: _Binner(dists[v], bins) for v in self.varied}
        self.k_worst = worst
        self.worst: dict[str, np.ndarray] | None = None
        self.fit_samples = fit_samples
        self.fit_x: list[np.ndarray] = []
        self.fit_y: list[np.ndarray] = []
        self.fit_n = 0
        self.median_pool = median_pool
        self.pool: dict[str, np.ndarray] | None = None  # first completed samples, for the median
        self.best: dict[str, np.ndarray] | None = None  # one row

    def update(self, rows: Mapping[str, np.ndarray]) -> None:
        acc = np.asarray(rows["accepted"], bool)
        succ = np.asarray(rows["success"], bool) & acc
        div = np.asarray(rows["diverged"], bool) & acc
        self.n += acc.size
        self.accepted += int(acc.sum())
        self.success += int(succ.sum())
        self.diverged += int(div.sum())
        codes = np.asarray(rows["rejected_code"])
        np.add.at(self.rejected_by, codes[codes >= 0], 1)
        done = acc & ~div
        for m in QUANTILE_METRICS:
            v = np.asarray(rows[m], np.float64)
            self.hist["completed"][m].add(v[done])
            self.hist["success"][m].add(v[succ])
        for v in self.varied:
            self.binners[v].add(np.asarray(rows[v], np.float64), acc, succ)
        self._update_worst(rows, acc, succ, div)
        self._update_best_median(rows, succ, done)
        if self.fit_n < self.fit_samples and self.varied:
            take = np.flatnonzero(acc)[: self.fit_samples - self.fit_n]
            if take.size:
                self.fit_x.append(np.stack([np.asarray(rows[v], np.float64)[take] for v in self.varied], 1))
                self.fit_y.append(succ[take])
                self.fit_n += take.size

    def _update_worst(self, rows, acc, succ, div) -> None:
        if self.k_worst <= 0:
            return
        keep = list(self.spec.columns) + list(WORST_METRICS)
        sel = np.flatnonzero(acc)
        cand = {"index": np.asarray(rows["index"])[sel], **{c: np.asarray(rows[c])[sel] for c in keep}}
        if self.worst is not None:
            cand = {c: np.concatenate([self.worst[c], cand[c]]) for c in cand}
        # worst first: diverged, then failed, then the largest pendulum IAE; ties by index
        severity = 2 * cand["diverged"].astype(int) + (~cand["success"].astype(bool)).astype(int)
        iae = np.nan_to_num(np.asarray(cand["iae_alpha"], np.float64), nan=np.inf)
        order = np.lexsort((cand["index"], -iae, -severity))[: self.k_worst]
        self.worst = {c: v[order] for c, v in cand.items()}

    def _row_columns(self) -> list[str]:
        return list(self.spec.columns) + list(WORST_METRICS)

    def _update_best_median(self, rows, succ, done) -> None:
        keep = self._row_columns()
        iae = np.asarray(rows["iae_alpha"], np.float64)
        # best: successful first, then the smallest IAE, then the smallest index
        cand = np.flatnonzero(done)
        if cand.size:
            order = np.lexsort((cand, iae[cand], ~succ[cand]))
            i = cand[order[0]]
            row = {"index": np.asarray(rows["index"])[i : i + 1], **{c: np.asarray(rows[c])[i : i + 1] for c in keep}}
            if self.best is None or (bool(row["success"][0]), -row["iae_alpha"][0]) > (
                bool(self.best["success"][0]), -float(self.best["iae_alpha"][0])
            ):  # fmt: skip
                self.best = row
        have = 0 if self.pool is None else self.pool["index"].size
        take = cand[: max(0, self.median_pool - have)]
        if take.size:
            part = {"index": np.asarray(rows["index"])[take], **{c: np.asarray(rows[c])[take] for c in keep}}
            self.pool = part if self.pool is None else {c: np.concatenate([self.pool[c], part[c]]) for c in part}

    def best_median_worst(self) -> dict:
        """``{"best": row, "median": row, "worst": row, "rule": ...}``, each row a dict of the
        sample's ``index``, sampled values and metrics (``None`` where there is no such
        sample: nothing completed, or no worst samples kept)."""

        def row(d, i):
            return {c: d[c][i] for c in d}

        out = {"best": None, "median": None, "worst": None}
        if self.best is not None:
            out["best"] = row(self.best, 0)
        if self.pool is not None and self.pool["index"].size:
            iae = np.asarray(self.pool["iae_alpha"], np.float64)
            order = np.lexsort((self.pool["index"], iae))
            out["median"] = row(self.pool, order[(order.size - 1) // 2])
        if self.worst is not None and self.worst["index"].size:
            out["worst"] = row(self.worst, 0)
        out["rule"] = (
            "best: the successful sample with the least iae_alpha (the completed one if none succeeded); "
            f"median: the lower median by iae_alpha of the first {self.median_pool} completed samples; "
            "worst: diverged, then failed, then the largest iae_alpha"
        )
        return out

    # ------------------------------------------------------------------ result
    def _logistic(self) -> dict:
        if not self.varied or not self.fit_x:
            return {"n": 0, "coef": None, "note": "nothing sampled"}
        x = np.concatenate(self.fit_x)
        y = np.concatenate(self.fit_y).astype(float)
        dists = self.spec.dists
        feats, names = [], []
        for j, v in enumerate(self.varied):
            col = x[:, j]
            if is_log_scale(dists[v]) and np.all(col > 0):
                col = np.log(col)
            sd = col.std()
            if sd > 0:
                feats.append((col - col.mean()) / sd)
                names.append(v)
        if not feats:
            return {"n": int(y.size), "coef": None, "note": "no entry varies"}
        fit = logistic_regression(np.stack(feats, 1), y)
        if fit is None:
            return {"n": int(y.size), "coef": None, "note": "all samples succeeded or all failed: no ranking"}
        w, b = fit
        return {
            "n": int(y.size),
            "features": "standardized value (standardized log value for loguniform/lognormal entries)",
            "intercept": b,
            "coef": dict(zip(names, w.tolist())),
        }

    def result(self) -> dict:
        rej = self.n - self.accepted
        qs = {
            g: {
                m: {f"p{round(q * 100)}": h.quantile(q) for q in QUANTILES} | {"n": h.n}
                for m, h in hs.items()
            }
            for g, hs in self.hist.items()
        }
        worst = []
        if self.worst is not None:
            for i in range(len(self.worst["index"])):
                worst.append({c: self.worst[c][i] for c in self.worst})
        bins = {v: b.result() for v, b in self.binners.items()}
        mi = {v: bins[v]["mutual_information_bits"] for v in self.varied}
        logit = self._logistic()
        ranking = sorted(self.varied, key=lambda v: -mi[v])
        return {
            "n": self.n,
            "accepted": self.accepted,
            "rejected": rej,
            "rejected_by_rule": {r: int(c) for r, c in zip(self.rules, self.rejected_by) if c},
            "diverged": self.diverged,
            "success": self.success,
            "success_rate": (self.success / self.accepted) if self.accepted else None,
            "success_wilson95": list(wilson(self.success, self.accepted)),
            "quantiles": qs,
            "worst": worst,
            "best_median_worst": self.best_median_worst(),
            "sensitivity": {
                "ranking_by_mutual_information": ranking,
                "mutual_information_bits": mi,
                "logistic_regression": logit,
                "ranking_by_logistic_coef": (
                    None if logit.get("coef") is None
                    else sorted(logit["coef"], key=lambda v: -abs(logit["coef"][v]))
                ),
                "bins": bins,
            },
        }
