"""Per-sample output of a sweep, written as the chunks come: Parquet (pyarrow) or CSV.

One row per sample, in global index order. Columns: ``index``, ``accepted``,
``rejected_rule`` (the first rule a rejected sample broke, empty if accepted), the sampled
entries and derived plant fields (``plant.m_p``, ``x0.alpha``, ...: float64), then the
rollout metrics (:class:`ripjax.Metrics` fields in the rollout's dtype, plus
``settling_time``). Rejected samples have NaN metrics, ``success = diverged = false``
and ``mode_final = -1``. CSV writes floats with enough digits to read back exactly
(9 significant digits for float32, 17 for float64) and booleans as 0/1.
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path
from typing import Mapping

import numpy as np

__all__ = ["SampleWriter", "have_pyarrow", "read_samples"]

ROW_GROUP = 1 << 17


def have_pyarrow() -> bool:
    try:
        import pyarrow  # noqa: F401
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        return False
    return True


class SampleWriter:
    """Append-only writer of per-sample rows to ``directory/samples.{parquet,csv}``."""

    def __init__(self, directory: str | Path, fmt: str = "parquet"):
        if fmt not in ("parquet", "csv"):
            raise ValueError(f"format must be 'parquet' or 'csv', got {fmt!r}")
        if fmt == "parquet" and not have_pyarrow():
            raise ValueError("format 'parquet' needs pyarrow (pip install pyarrow), or use csv")
        self.fmt = fmt
        self.path = Path(directory) / f"samples.{fmt}"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # rows go to a hidden partial file, renamed onto ``path`` by :meth:`close`: a crash
        # or a kill never leaves a half-written samples file under its real name
        self.partial = self.path.with_name(f".{self.path.name}.partial")
        self._pq = None
        self._buf: list[dict] = []
        self._buf_rows = 0
        self._csv = None
        self._cols: list[str] | None = None
        self.rows = 0

    def write(self, rows: Mapping[str, np.ndarray]) -> None:
        rows = {k: np.asarray(v) for k, v in rows.items()}
        if self._cols is None:
            self._cols = list(rows)
        n = len(rows[self._cols[0]])
        self.rows += n
        if self.fmt == "parquet":
            self._buf.append(rows)
            self._buf_rows += n
            if self._buf_rows >= ROW_GROUP:
                self._flush()
        else:
            self._write_csv(rows, n)

    def _flush(self) -> None:
        if not self._buf:
            return
        import pyarrow as pa
        import pyarrow.parquet as pq

        cols = {c: np.concatenate([b[c] for b in self._buf]) for c in self._cols}
        table = pa.table({c: pa.array(v) for c, v in cols.items()})
        if self._pq is None:
            self._pq = pq.ParquetWriter(self.partial, table.schema)
        self._pq.write_table(table)
        self._buf, self._buf_rows = [], 0

    def _write_csv(self, rows, n) -> None:
        if self._csv is None:
            self._csv = open(self.partial, "w", newline="")
            csv.writer(self._csv).writerow(self._cols)
        text = []
        for c in self._cols:
            v = rows[c]
            if v.dtype == bool:
                text.append(v.astype(np.int8).astype(str))
            elif np.issubdtype(v.dtype, np.floating):
                fmt = "%.9g" if v.dtype == np.float32 else "%.17g"
                text.append(np.char.mod(fmt, v))
            elif np.issubdtype(v.dtype, np.integer):
                text.append(v.astype(str))
            else:  # strings: quote those with a comma
                s = v.astype(str)
                text.append(np.where(np.char.find(s, ",") >= 0, np.char.add(np.char.add('"', s), '"'), s))
        out = io.StringIO()
        for i in range(n):
            out.write(",".join(t[i] for t in text))
            out.write("\n")
        self._csv.write(out.getvalue())

    def abandon(self) -> None:
        """Stop writing and remove the partial file (an interrupted sweep: no samples file)."""
        import contextlib

        for h in (self._pq, self._csv):
            if h is not None:
                with contextlib.suppress(Exception):
                    h.close()
        self._pq = self._csv = None
        self._buf, self._buf_rows = [], 0
        with contextlib.suppress(OSError):
            self.partial.unlink()

    def close(self) -> None:
        if self.fmt == "parquet":
            self._flush()
            if self._pq is not None:
                self._pq.close()
                self._pq = None
        elif self._csv is not None:
            self._csv.flush()
            os.fsync(self._csv.fileno())
            self._csv.close()
            self._csv = None
        if self.partial.exists():
            os.replace(self.partial, self.path)


def read_samples(path: str | Path) -> dict[str, np.ndarray]:
    """Read a per-sample file back as ``{column: array}`` (Parquet or CSV)."""
    path = Path(path)
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        t = pq.read_table(path)
        return {c: t[c].to_numpy(zero_copy_only=False) for c in t.column_names}
    with open(path, newline="") as f:
        r = csv.reader(f)
        header = next(r)
        data = list(r)
    out = {}
    for j, c in enumerate(header):
        col = [row[j] for row in data]
        if c == "rejected_rule":
            out[c] = np.asarray(col, dtype=object)
        else:
            out[c] = np.asarray(col, dtype=np.float64)
    return out
