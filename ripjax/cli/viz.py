"""``ripjax viz`` and the ``--rerun FILE.rrd`` / ``--spawn`` options of other subcommands.

::

    ripjax viz FILE.npz [--out FILE.rrd] [--preset NAME | --params FILE] [--e-ref J] [--spawn]
    ripjax viz DIR      [--out FILE.rrd] [--preset NAME | --params FILE] [--spawn]

``FILE.npz``: a trajectory saved by ``ripjax simulate --out``. The plant (for the drawn
geometry and the energy) is ``--preset``/``--params``, else the ``.npz``'s own ``params``
entry (a JSON object of :class:`~ripjax.PlantParams` fields) or ``preset`` entry if it has
one, else ``qube2``.

``DIR``, by what it holds:

- ``result.json`` (a ``ripjax tune`` output): the best and mean fitness per generation
  (see :func:`ripjax.viz.recording.fitness_history`) and the best candidate's rollout:
  ``best.npz`` if present, else re-simulated from the tuner's files (``result.json``'s
  ``controller``, ``preset`` and ``best`` settings over ``closed_loop.toml``, the nominal
  plant and the fitness horizon and ``x0`` of ``run.json``), else fitness only;
- ``summary.json`` (a ``ripjax sweep`` output): the samples ``best.npz``, ``median.npz``,
  ``worst.npz`` (those present), labelled with their rows of
  ``summary["best_median_worst"]`` (:func:`sweep_sample`);
- otherwise every ``*.npz`` trajectory in it, one entity tree each, named by file stem.

The plant of a DIR: ``--preset``/``--params``, else the sweep's nominal plant
(``summary["setup"]["nominal_plant"]``; each sample is drawn with its sampled fields over
it), or a ``preset`` name or a full ``params`` object in the JSON file, else ``qube2``. The recording goes to ``--out`` (default:
``FILE.rrd`` beside the ``.npz``, or ``DIR/recording.rrd``). No viewer is opened unless
``--spawn`` is given.

The recording itself is :func:`ripjax.cli._common.record_source`, which ``ripjax tune
--rerun`` uses on its output folder too; ``--rerun``/``--spawn`` on other subcommands are
:func:`~ripjax.cli._common.add_recording_args` and :func:`~ripjax.cli._common.recording_path`.

Only the standard library is imported here at import time; rerun is imported when a
recording is written.
"""

from __future__ import annotations

from ._common import add_plant_args
from ._common import record_source as run  # the recording of FILE.npz or DIR


def add_parser(subparsers):
    p = subparsers.add_parser("viz", help="turn a saved trajectory (.npz) or a tune/sweep output into a Rerun recording")
    p.add_argument("source", metavar="FILE.npz|DIR", help="a simulate --out trajectory, or a tune/sweep output folder")
    add_plant_args(p)
    p.add_argument("--out", default=None, metavar="FILE.rrd", help="recording to write (default beside the source)")
    p.add_argument("--e-ref", type=float, default=None, metavar="J", help="energy reference to draw [J] (default E_up)")
    p.add_argument("--spawn", action="store_true", help="open the Rerun viewer on the recording afterwards")
    p.set_defaults(func=run)
    return p
