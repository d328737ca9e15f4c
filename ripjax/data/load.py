"""``load_log``: one file of any supported format and convention -> a validated :class:`Log`.

Conversion from the file's convention ``(th, a, v)`` (after the unit conversion
``angle_unit="deg"`` multiplies angles and angular velocities by ``pi/180``) to ripjax's:

* ``theta = sign_theta * th``, ``theta_dot = sign_theta * th_dot``;
* ``alpha_zero="down"`` (the file's ``a = 0`` hangs): ``alpha = sign_alpha * a``;
  ``alpha_zero="up"`` (the file's ``a = 0`` is upright): ``alpha = sign_alpha * a + pi``;
  in both ``alpha_dot = sign_alpha * a_dot``;
* ``voltage = sign_voltage * v``.

Choose ``sign_alpha`` so that positive ``alpha`` swings the bob towards the arm's
direction of positive motion (ripjax's convention, see ``README.md``) and ``sign_voltage``
so that a positive voltage accelerates ``theta`` positively.

Wrapped angles (values kept in a range of width ``2 pi``) are unwrapped with ``np.unwrap``
in radians: ``wrapped=None`` (default) unwraps an angle when some step between samples
exceeds ``pi`` (which is exactly where ``np.unwrap`` acts), ``wrapped=True`` unwraps,
``wrapped=False`` keeps the values as they are. Then ``alpha`` is shifted by ``2 pi k`` so
that ``alpha[0]`` lies in ``(-pi, pi]`` (a log that starts upright starts at ``+pi`` or near
``-pi``). ``theta`` is only unwrapped, not shifted.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping

import numpy as np

from .formats import Table, detect_format, read_table
from .log import SIGNALS, Log, LogError, _where, column_label, log_from_arrays

__all__ = ["load_log"]

_ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180.0}
_ALPHA_ZERO = ("down", "up")


def _is_number(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)


def _check_options(name, columns, angle_unit, alpha_zero, signs, dt, time_column, wrapped, min_duration):
    if columns is not None:
        if not isinstance(columns, Mapping):
            raise LogError(f"{name}: columns must be a mapping of ripjax names to file column names")
        for key, value in columns.items():
            if key not in SIGNALS:
                raise LogError(f"{name}: columns: unknown name {key!r}; allowed: {', '.join(SIGNALS)}")
            if not isinstance(value, str) or not value:
                raise LogError(f"{name}: columns[{key!r}] must be a non-empty column name, got {value!r}")
        seen = {}
        for key, value in columns.items():
            if value in seen:
                raise LogError(f"{name}: columns map both {seen[value]!r} and {key!r} to column {value!r}")
            seen[value] = key
    if angle_unit not in _ANGLE_UNITS:
        raise LogError(f"{name}: angle_unit must be one of {', '.join(_ANGLE_UNITS)}, got {angle_unit!r}")
    if alpha_zero not in _ALPHA_ZERO:
        raise LogError(f"{name}: alpha_zero must be one of {', '.join(_ALPHA_ZERO)}, got {alpha_zero!r}")
    for key, s in signs.items():
        if not _is_number(s) or s not in (1, -1):
            raise LogError(f"{name}: {key} must be 1 or -1, got {s!r}")
    if dt is not None:
        if not (_is_number(dt) and math.isfinite(dt) and dt > 0):
            raise LogError(f"{name}: dt must be a finite number > 0 [s], got {dt!r}")
    if time_column is not None and (not isinstance(time_column, str) or not time_column):
        raise LogError(f"{name}: time_column must be a column name or None, got {time_column!r}")
    if wrapped not in (None, True, False) or (wrapped is not None and not isinstance(wrapped, bool)):
        raise LogError(f"{name}: wrapped must be None (detect), True or False, got {wrapped!r}")
    if min_duration is not None:
        if not (_is_number(min_duration) and math.isfinite(min_duration) and min_duration >= 0):
            raise LogError(f"{name}: min_duration must be a finite number >= 0 [s], got {min_duration!r}")


def _numeric(name: str, table: Table, col: str, field: str) -> np.ndarray:
    """The file's column ``col`` (for ripjax's ``field``) as float64, or a LogError naming
    the first cell that is not a number."""
    raw = table.columns[col]
    label = column_label(col, field)
    if isinstance(raw, list):  # csv text cells
        try:
            return np.array(raw, dtype=np.float64)
        except (ValueError, TypeError, OverflowError):
            values = []
            for row, cell in enumerate(raw):
                try:
                    values.append(float(cell))
                except (ValueError, TypeError, OverflowError):
                    where = _where(row, table.lines)
                    shown = cell if len(cell) <= 40 else cell[:37] + "..."
                    raise LogError(f"{name}: {label}, {where}: not a number: {shown!r}") from None
            return np.array(values, dtype=np.float64)
    a = raw
    if isinstance(a, dict):
        raise LogError(f"{name}: {label} is a struct, not an array of samples")
    if a.ndim != 1:
        raise LogError(f"{name}: {label} has shape {a.shape}, expected 1-D (one value per sample)")
    if not (np.issubdtype(a.dtype, np.number) or a.dtype == bool) or np.iscomplexobj(a):
        raise LogError(f"{name}: {label} is not real numbers (dtype {a.dtype})")
    return a.astype(np.float64)


def _extra(raw, n: int):
    """A per-sample column kept in ``Log.extra`` (numbers where they parse), or None."""
    if isinstance(raw, list):
        try:
            return np.array(raw, dtype=np.float64)
        except (ValueError, TypeError, OverflowError):
            return np.array(raw, dtype=str)
    if isinstance(raw, np.ndarray) and raw.ndim == 1 and raw.shape[0] == n and raw.dtype != object:
        return raw
    return None


def _unwrap(a: np.ndarray, wrapped: bool | None) -> np.ndarray:
    if wrapped is False:
        return a
    return np.unwrap(a)  # acts only where a step exceeds pi: the same as detecting one first


def shift_to_principal(alpha: np.ndarray) -> np.ndarray:
    """``alpha - 2 pi k`` with ``k`` chosen so that ``alpha[0]`` lies in ``(-pi, pi]``."""
    k = math.ceil((float(alpha[0]) - math.pi) / (2 * math.pi))
    return alpha - 2 * math.pi * k if k else alpha


def convert_table(
    table: Table,
    name: str,
    *,
    columns: Mapping[str, str] | None = None,
    angle_unit: str = "rad",
    alpha_zero: str = "down",
    sign_theta: int = 1,
    sign_alpha: int = 1,
    sign_voltage: int = 1,
    dt: float | None = None,
    time_column: str | None = "t",
    wrapped: bool | None = None,
    min_duration: float | None = None,
) -> Log:
    """A read :class:`Table` -> :class:`Log` (the options of :func:`load_log`)."""
    signs = {"sign_theta": sign_theta, "sign_alpha": sign_alpha, "sign_voltage": sign_voltage}
    _check_options(name, columns, angle_unit, alpha_zero, signs, dt, time_column, wrapped, min_duration)
    columns = dict(columns or {})
    if "t" in columns and time_column not in ("t", None, columns["t"]):
        raise LogError(f"{name}: columns['t'] = {columns['t']!r} and time_column = {time_column!r} disagree")
    names = {}
    if dt is None:
        t_col = columns.get("t", time_column)
        if t_col is None:
            raise LogError(f"{name}: no time: give time_column (a column of the file) or dt (sample time)")
        names["t"] = t_col
    names.update({f: columns.get(f, f) for f in ("theta", "alpha", "voltage")})
    for f in ("theta_dot", "alpha_dot"):  # optional: used when mapped or present under ripjax's name
        if f in columns or f in table.columns:
            names[f] = columns.get(f, f)
    found = list(table.columns)
    for field, col in names.items():
        if col not in table.columns:
            shown = ", ".join(found) if len(found) <= 30 else ", ".join(found[:30]) + f", ... ({len(found)})"
            via = "" if col == field else f" (for {field})"
            hint = ""
            if len(found) == 1 and any(c in found[0] for c in ";\t|"):
                hint = " (columns must be separated by ',')"
            raise LogError(f"{name}: no column {col!r}{via}; columns found: {shown or 'none'}{hint}")
    arrays = {field: _numeric(name, table, col, field) for field, col in names.items()}
    lengths = {names[f]: a.shape[0] for f, a in arrays.items()}
    if len(set(lengths.values())) > 1:
        listing = ", ".join(f"{k}: {v}" for k, v in lengths.items())
        raise LogError(f"{name}: columns have unequal lengths ({listing})")
    n = arrays["theta"].shape[0]
    if dt is not None:
        arrays["t"] = float(dt) * np.arange(n, dtype=np.float64)
    # finiteness first (before unwrap/sign), so that the message names the file's value
    for field, a in arrays.items():
        bad = ~np.isfinite(a)
        if bad.any():
            row = int(np.argmax(bad))
            where = _where(row, table.lines)
            raise LogError(f"{name}: {column_label(names.get(field, field), field)}, {where}: value {a[row]} is not finite")

    scale = _ANGLE_UNITS[angle_unit]
    theta = sign_theta * _unwrap(scale * arrays["theta"], wrapped)
    alpha = sign_alpha * _unwrap(scale * arrays["alpha"], wrapped) + (math.pi if alpha_zero == "up" else 0.0)
    alpha = shift_to_principal(alpha) if n else alpha
    theta_dot = sign_theta * scale * arrays["theta_dot"] if "theta_dot" in arrays else None
    alpha_dot = sign_alpha * scale * arrays["alpha_dot"] if "alpha_dot" in arrays else None
    voltage = sign_voltage * arrays["voltage"]

    used = set(names.values())
    extra = {}
    for col, raw in table.columns.items():
        if col not in used:
            kept = _extra(raw, n)
            if kept is not None:
                extra[col] = kept
    return log_from_arrays(
        arrays["t"],
        theta,
        alpha,
        voltage,
        theta_dot,
        alpha_dot,
        extra,
        name,
        min_duration=min_duration,
        names=names,
        lines=table.lines,
    )


def load_log(
    path,
    *,
    columns: Mapping[str, str] | None = None,
    angle_unit: str = "rad",
    alpha_zero: str = "down",
    sign_theta: int = 1,
    sign_alpha: int = 1,
    sign_voltage: int = 1,
    dt: float | None = None,
    time_column: str | None = "t",
    wrapped: bool | None = None,
    min_duration: float | None = None,
    format: str | None = None,
) -> Log:
    """Read one rig log (CSV, NPZ, Parquet or MATLAB ``.mat``) into a validated :class:`Log`.

    Parameters
    ----------
    path : the file; its suffix gives the format unless ``format`` is given
        (``"csv"``, ``"npz"``, ``"parquet"``, ``"mat"``; see :mod:`ripjax.data.formats`).
    columns : ripjax name -> the file's column name, for any of ``t``, ``theta``, ``alpha``,
        ``voltage``, ``theta_dot``, ``alpha_dot``; unmapped names are looked up as they are.
        ``theta_dot``/``alpha_dot`` are optional (``None`` when absent and unmapped).
    angle_unit : ``"rad"`` or ``"deg"`` (angles and angular velocities of the file).
    alpha_zero : ``"down"`` (the file's pendulum angle is 0 hanging) or ``"up"`` (0 upright):
        ``alpha = sign_alpha * a`` or ``alpha = sign_alpha * a + pi``.
    sign_theta, sign_alpha, sign_voltage : ``1`` or ``-1``, multiply the file's values.
    dt : sample time [s]; when given, ``t = dt * arange(N)`` and no time column is read.
    time_column : the file's time column [s] (``columns["t"]`` says the same).
    wrapped : ``None`` unwraps an angle where a step exceeds ``pi``, ``True`` unwraps,
        ``False`` never.
    min_duration : refuse a log with ``t[-1] - t[0] < min_duration`` [s].

    The file's other per-sample columns are kept, unconverted, in ``Log.extra``. A file
    ``t,theta,alpha,voltage`` in SI units and ripjax's convention loads with no option.
    Every refusal is a one-line :class:`LogError` naming the file (and the column and row).
    """
    p = Path(path)
    signs = {"sign_theta": sign_theta, "sign_alpha": sign_alpha, "sign_voltage": sign_voltage}
    _check_options(p.name, columns, angle_unit, alpha_zero, signs, dt, time_column, wrapped, min_duration)
    fmt = detect_format(p, format)
    table = read_table(p, fmt)
    return convert_table(
        table,
        p.name,
        columns=columns,
        angle_unit=angle_unit,
        alpha_zero=alpha_zero,
        sign_theta=sign_theta,
        sign_alpha=sign_alpha,
        sign_voltage=sign_voltage,
        dt=dt,
        time_column=time_column,
        wrapped=wrapped,
        min_duration=min_duration,
    )
