"""Readers of the four log formats: each turns a file into named columns.

=========  ===========================  ============================================
format     suffixes                     what a column is
=========  ===========================  ============================================
``csv``    ``.csv``, ``.txt``           a header row of names, then one row per sample;
                                        ``,`` separated, spaces around values allowed,
                                        blank lines and lines starting with ``#`` skipped
``npz``    ``.npz``                     each array (``np.savez(path, t=..., ...)``)
``parquet`` ``.parquet``, ``.pq``       each column of the table (read with pyarrow)
``mat``    ``.mat``                     each variable (MATLAB ``-v7`` or older, read with
                                        ``scipy.io.loadmat``), or, when the file holds one
                                        struct only, each field of that struct
=========  ===========================  ============================================

A reader returns a :class:`Table`: CSV columns are lists of the text cells (converted to
numbers later, so that a bad cell is reported with its row and line), the other formats'
columns are NumPy arrays. An unreadable file raises a one-line :class:`LogError` with the
reason, never a traceback.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .log import LogError

__all__ = ["FORMATS", "Table", "detect_format", "read_table"]

FORMATS = {"csv": (".csv", ".txt"), "npz": (".npz",), "parquet": (".parquet", ".pq"), "mat": (".mat",)}


class Table(NamedTuple):
    columns: dict  # name -> list[str] (csv) or np.ndarray
    lines: np.ndarray | None  # file line (from 1) of each row, csv only


def detect_format(path: Path, format: str | None) -> str:
    """``format`` if given (checked), else the one the suffix names."""
    if format is not None:
        if format not in FORMATS:
            raise LogError(f"{path.name}: unknown format {format!r}; allowed: {', '.join(FORMATS)}")
        return format
    suffix = path.suffix.lower()
    for name, suffixes in FORMATS.items():
        if suffix in suffixes:
            return name
    allowed = ", ".join(s for ss in FORMATS.values() for s in ss)
    raise LogError(
        f"{path.name}: cannot tell the format from the suffix {suffix!r} ({allowed}); pass format="
    )


def _reason(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    text = text[0] if text else ""
    text = text[:200]
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def read_table(path: Path, fmt: str, *, header: list[str] | None = None) -> Table:
    """Read ``path`` as ``fmt`` (see the module docstring). ``header`` gives the column
    names of a CSV file without a header row."""
    if not path.exists():
        raise LogError(f"{path}: no such file")
    if path.is_dir():
        raise LogError(f"{path}: is a folder, not a log file")
    reader = {"csv": _read_csv, "npz": _read_npz, "parquet": _read_parquet, "mat": _read_mat}[fmt]
    try:
        return reader(path, header) if fmt == "csv" else reader(path)
    except LogError:
        raise
    except Exception as err:  # any failure of a third-party reader is a refused file
        raise LogError(f"{path.name}: cannot read as {fmt}: {_reason(err)}") from err


def _read_csv(path: Path, header: list[str] | None) -> Table:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as err:
        raise LogError(f"{path.name}: not a text (UTF-8) file: byte {err.start} cannot be decoded") from err
    if "\x00" in text:
        raise LogError(f"{path.name}: not a text file (contains NUL bytes)")
    rows = csv.reader(io.StringIO(text), skipinitialspace=True, strict=True)
    names = None if header is None else list(header)
    trailing = False
    cells: list[list[str]] = []
    lines: list[int] = []
    for row in rows:
        if not row or all(not c.strip() for c in row) or row[0].lstrip().startswith("#"):
            continue
        row = [c.strip() for c in row]
        if names is None:
            trailing = len(row) > 1 and row[-1] == ""  # "t,theta,alpha,voltage," (a trailing comma)
            names = row[:-1] if trailing else row
            bad = [c for c in names if not c]
            if bad:
                raise LogError(f"{path.name}: line {rows.line_num}: empty column name in the header")
            dup = sorted({c for c in names if names.count(c) > 1})
            if dup:
                raise LogError(f"{path.name}: line {rows.line_num}: column name(s) {', '.join(dup)} repeated")
            continue
        if trailing and len(row) == len(names) + 1 and row[-1] == "":
            row = row[:-1]
        if len(row) != len(names):
            raise LogError(
                f"{path.name}: row {len(cells)} (line {rows.line_num}): {len(row)} fields, "
                f"the header has {len(names)}"
            )
        cells.append(row)
        lines.append(rows.line_num)
    if names is None:
        raise LogError(f"{path.name}: empty file (no header row)")
    columns = {name: [r[j] for r in cells] for j, name in enumerate(names)}
    return Table(columns, np.asarray(lines, dtype=np.int64))


def _read_npz(path: Path) -> Table:
    with np.load(path, allow_pickle=False) as z:
        if not hasattr(z, "files"):
            raise LogError(f"{path.name}: an .npy array, not an .npz archive of named columns")
        return Table({k: np.asarray(z[k]) for k in z.files}, None)


def _read_parquet(path: Path) -> Table:
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    columns = {}
    for name in table.column_names:
        col = table.column(name)
        if col.null_count:
            # nulls become NaN for numbers, so that the finiteness check names the row
            col = col.cast("float64") if _is_numeric(col.type) else col
        columns[str(name)] = np.asarray(col.to_numpy(zero_copy_only=False))
    return Table(columns, None)


def _is_numeric(t) -> bool:
    import pyarrow.types as pt

    return pt.is_integer(t) or pt.is_floating(t) or pt.is_boolean(t)


def _read_mat(path: Path) -> Table:
    import scipy.io

    from .matcheck import check_mat5

    check_mat5(path.read_bytes(), path.name)  # scipy can crash on a corrupt file: look first
    try:
        data = scipy.io.loadmat(path, squeeze_me=True, simplify_cells=True)
    except NotImplementedError as err:  # scipy: "Please use HDF reader for matlab v7.3 files"
        raise LogError(f"{path.name}: MATLAB v7.3 (HDF5) files are not supported; save with -v7") from err
    variables = {k: v for k, v in data.items() if not k.startswith("__")}
    if len(variables) == 1:
        (only,) = variables.values()
        if isinstance(only, dict):
            variables = only
    columns = {}
    for k, v in variables.items():
        try:
            columns[str(k)] = v if isinstance(v, dict) else np.asarray(v)
        except Exception:  # a ragged cell array: not a column
            columns[str(k)] = np.asarray(None)
    return Table(columns, None)
