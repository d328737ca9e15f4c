"""Loaders for the real-rig logs in ``../shared/realdata/`` (read there at run time, never
copied into the project; see that folder's ``README.md`` and each set's ``SOURCE.md``).

``qube2_swingup_samir`` (QUBE-Servo 2, closed-loop energy swing-up and balance; Ts = 2 ms,
5001 samples): a folder ``SwingUpDataN`` of header-less ``time,value`` CSV files ``theta``,
``alpha``, ``Vin``, ``thetadot``, ``alphadot``; ``alpha_log = 0`` upright, wrapped to
``[-pi, pi]``. Mapping: ``theta = theta_log``, ``alpha = unwrap(alpha_log) + pi`` shifted by
``2 pi k`` into ``(-pi, pi]`` at the start, ``voltage = -Vin``. The ``thetadot`` and
``alphadot`` files are high-pass-filtered angles (``s/(s+1)``), not velocities: they are
not read (``theta_dot = alpha_dot = None``).

``qube1_balance_decar`` (QUBE-Servo v1, closed-loop PD balance with PRBS excitation; Ts =
2 ms, 10000 samples): one CSV with header ``t, target_theta, target_alpha, theta, alpha,
control_output, feedforward, plant_input, saturation``; ``alpha_log = 0`` upright. Mapping:
``theta = theta_log``, ``alpha = pi - unwrap(alpha_log)`` (then in ``(-pi, pi]`` at the start:
a log starting at ``alpha_log = -0.086`` gives ``alpha[0] = -pi + 0.086``, upright),
``voltage = plant_input``; ``target_theta``, ``target_alpha``, ``control_output``,
``feedforward`` and ``saturation`` are kept in ``extra`` as logged (the log's convention).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .formats import Table, read_table
from .load import _numeric, convert_table, load_log
from .log import Log, LogError

__all__ = ["load_qube1_balance", "load_qube2_swingup", "shared_realdata_dir"]

_QUBE2_FILES = ("theta", "alpha", "Vin")


def shared_realdata_dir() -> Path | None:
    """The folder of real-rig logs: ``$RIPJAX_REALDATA`` if set, else ``../shared/realdata``
    next to the repository holding this package; ``None`` when that folder does not exist."""
    env = os.environ.get("RIPJAX_REALDATA")
    if env:
        p = Path(env).expanduser()
        return p if p.is_dir() else None
    p = Path(__file__).resolve().parents[3] / "shared" / "realdata"
    return p if p.is_dir() else None


def load_qube2_swingup(folder) -> Log:
    """One set of ``qube2_swingup_samir`` (the folder ``SwingUpDataN``) as a :class:`Log`
    (mapping in the module docstring). The three files must share their time column."""
    folder = Path(folder)
    if not folder.is_dir():
        raise LogError(f"{folder}: not a folder (expected a SwingUpDataN folder of theta, alpha, Vin files)")
    name = folder.name
    columns, lines, t_ref = {}, None, None
    for f in _QUBE2_FILES:
        path = folder / f
        if not path.is_file():
            raise LogError(f"{name}: no file {f!r} in {folder} (expected {', '.join(_QUBE2_FILES)})")
        tab = read_table(path, "csv", header=["time", "value"])
        label = f"{name}/{f}"
        t = _numeric(label, tab, "time", "time")
        if t_ref is None:
            t_ref, lines = t, tab.lines
        elif t.shape != t_ref.shape:
            raise LogError(f"{label}: {t.shape[0]} samples, {name}/{_QUBE2_FILES[0]} has {t_ref.shape[0]}")
        elif not np.array_equal(t, t_ref, equal_nan=True):
            row = int(np.argmax(~((t == t_ref) | (np.isnan(t) & np.isnan(t_ref)))))
            raise LogError(
                f"{label}: column 'time', row {row} (line {int(tab.lines[row])}): t = {t[row]!r}, "
                f"but {t_ref[row]!r} in {name}/{_QUBE2_FILES[0]}"
            )
        columns[f] = tab.columns["value"]
    columns["t"] = t_ref
    return convert_table(
        Table(columns, lines),
        name,
        columns={"voltage": "Vin"},
        alpha_zero="up",
        sign_alpha=1,
        sign_voltage=-1,
        wrapped=True,
    )


def load_qube1_balance(path) -> Log:
    """One ``qube1_balance_decar`` episode CSV as a :class:`Log` (mapping in the module
    docstring)."""
    return load_log(path, columns={"voltage": "plant_input"}, alpha_zero="up", sign_alpha=-1, wrapped=True,
                    format="csv")
