"""Monte Carlo robustness sweeps: for which share of plausible plants does a controller swing
up and balance, and how well.

- :mod:`ripjax.distributions`: the distribution file (what is sampled, and how);
- :mod:`ripjax.sweep.runner`: :func:`run_sweep`, chunked, sharded over local devices and
  ``jax.distributed`` processes, streaming;
- :mod:`ripjax.sweep.summary`: the online reduction (rates, intervals, quantiles, worst
  samples, sensitivity);
- :mod:`ripjax.sweep.writer`: the per-sample file (Parquet or CSV);
- :mod:`ripjax.sweep.replay`: samples simulated again with their trajectories (the best,
  median and worst, for ``ripjax sweep --rerun`` and ``ripjax viz``);
- :mod:`ripjax.sweep.stats`, :mod:`ripjax.sweep.plot`.

The command line is ``ripjax sweep`` (:mod:`ripjax.cli.sweep`); usage and measured
numbers are in ``docs/sweeps.md``.
"""

from .replay import replay_samples, save_best_median_worst
from .runner import METRIC_COLUMNS, SweepInterrupted, default_x0, plan_chunks, run_sweep
from .stats import wilson
from .summary import OnlineSummary
from .writer import SampleWriter, read_samples

__all__ = ["run_sweep", "SweepInterrupted", "replay_samples", "save_best_median_worst", "default_x0", "plan_chunks", "METRIC_COLUMNS",
           "wilson", "OnlineSummary", "SampleWriter", "read_samples"]  # fmt: skip
