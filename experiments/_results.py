"""What every experiment script shares: where its outputs go, how they are written, its
``--quick`` / ``--out`` options, and the check that the committed numbers are the ones the
script produces.

The pattern (``tests/test_experiments.py`` runs it for every experiment): ``--quick``
recomputes a part of the full run exactly (the same seeds, plants and settings: one
preset, a sub-grid, a prefix of a GA's generations, or the committed best candidate
re-scored), writes it under ``--out`` (a scratch folder; never ``docs/results``), and
compares it with the committed ``docs/results/NAME.json`` through :func:`differences`.
Timings are not compared (:data:`NOT_COMPARED`).

Platforms. A run's last bits depend on the machine as well as on the code: OpenBLAS picks
its kernels for the CPU (``Haswell``, ``SkylakeX``, ...), and those round the designs'
small matrix products (``expm``, the Riccati and Lyapunov solves) differently; XLA
compiles for the CPU's vector width. Most results are the same bits everywhere, but the
loops that read quantized, noisy encoders amplify a last-bit change in a gain into a
visibly different trajectory. So every result written records :func:`platform`, and a
script whose results are known to move across platforms passes ``other_platform_rtol``
to :func:`report`: committed on this platform, its numbers must still agree to 1e-9;
committed on another, to that tolerance (flags and counts still exactly).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
from functools import cache
from pathlib import Path

OUT = Path(__file__).resolve().parent.parent / "docs" / "results"
# keys that hold measurements of the machine, not of the experiment
NOT_COMPARED = frozenset({"wall_s", "timing", "load", "fit_s", "compute_s", "compile_s", "quick", "platform"})
# Measured 2026-12-21: the committed exp2_alqg_vs_lqg and l1_vs_lqg_masses results of an
# AVX-512 machine (OpenBLAS SkylakeX-class kernels) recomputed on an AVX2 one (Haswell kernels),
# same code: every success and divergence flag the same, numbers apart by at most 0.57 %
# (exp2) and 2.6 % (one plant's IAE in the mass grid); 5 % leaves room for a third CPU.
OTHER_PLATFORM_RTOL = 5e-2


@cache
def platform() -> dict:
    """What a run's last bits depend on beyond the code: the kernels OpenBLAS chose for this
    CPU (numpy's copy, then SciPy's) and the CPU's widest vector instructions (XLA's code)."""
    import numpy  # noqa: F401  (loads the BLAS libraries read below)
    import scipy.linalg  # noqa: F401

    cores = []
    for path in sorted({line.split()[-1] for line in open("/proc/self/maps") if "openblas" in line.lower()}
                       if Path("/proc/self/maps").is_file() else ()):  # fmt: skip
        lib = ctypes.CDLL(path)
        for sym in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename", "openblas_get_corename"):
            f = getattr(lib, sym, None)
            if f is not None:
                f.restype = ctypes.c_char_p
                cores.append(f().decode())
                break
    flags = set()
    if Path("/proc/cpuinfo").is_file():
        flags = {w for line in open("/proc/cpuinfo") if line.startswith("flags") for w in line.split()}
    isa = next((i for i in ("avx512f", "avx2", "avx", "sse4_2") if i in flags), "unknown")
    return {"blas": "/".join(cores) or "unknown", "isa": isa}


def add_quick_args(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``--quick`` (recompute part of the run and compare it with the committed numbers)
    and ``--out DIR`` (default ``docs/results``)."""
    ap.add_argument("--quick", action="store_true",
                    help="recompute a part of the run exactly and compare it with the committed docs/results numbers")
    ap.add_argument("--out", type=Path, default=None,
                    help="folder for the outputs (default: docs/results; --quick requires another folder)")  # fmt: skip
    return ap


def out_dir(args: argparse.Namespace) -> Path:
    """The output folder of a run: ``--out``, else ``docs/results`` (a quick run never
    writes there: its numbers are a part of the full run's)."""
    if args.out is None:
        if args.quick:
            raise SystemExit("--quick writes a partial run: give --out DIR (not docs/results)")
        return OUT
    if args.out.resolve() == OUT.resolve() and args.quick:
        raise SystemExit("--quick writes a partial run: give an --out DIR other than docs/results")
    args.out.mkdir(parents=True, exist_ok=True)
    return args.out


def write_results(name: str, results: dict, text: str, out: Path = OUT) -> None:
    """Write ``OUT/NAME.json`` (``results``) and ``NAME.md`` (``text``), and print the table."""
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps({**results, "platform": platform()}, indent=1))
    (out / f"{name}.md").write_text(text)
    print(text)


def committed(name: str) -> dict:
    """The committed ``docs/results/NAME.json``."""
    return json.loads((OUT / f"{name}.json").read_text())


def committed_run(name: str) -> dict:
    """The committed results of ``NAME`` as the script's ``run`` returned them (without the
    platform :func:`write_results` adds): what a ``--from-json`` rewrite renders again."""
    return {k: v for k, v in committed(name).items() if k != "platform"}


def differences(fresh, saved, rtol: float = 1e-9, atol: float = 1e-12, path: str = "") -> list[str]:
    """Where ``fresh`` (a recomputed part of a run) disagrees with ``saved`` (the committed
    results): every key of ``fresh`` (but :data:`NOT_COMPARED`) must be in ``saved`` with
    an equal value, numbers to ``|a - b| <= atol + rtol |b|`` (NaN equals NaN, infinities
    must match), lists of the same length element by element. Returns one line per
    difference (empty: reproduced)."""
    if isinstance(fresh, dict):
        if not isinstance(saved, dict):
            return [f"{path or '/'}: a table here, {type(saved).__name__} committed"]
        out = []
        for k, v in fresh.items():
            if k in NOT_COMPARED:
                continue
            if k not in saved:
                out.append(f"{path}/{k}: not in the committed results")
                continue
            out += differences(v, saved[k], rtol, atol, f"{path}/{k}")
        return out
    if isinstance(fresh, (list, tuple)):
        if not isinstance(saved, (list, tuple)) or len(saved) != len(fresh):
            return [f"{path}: {_short(fresh)} here, {_short(saved)} committed"]
        return [d for i, (a, b) in enumerate(zip(fresh, saved)) for d in differences(a, b, rtol, atol, f"{path}[{i}]")]
    if isinstance(fresh, bool) or fresh is None or isinstance(fresh, str):
        return [] if fresh == saved and type(fresh) is type(saved) else [f"{path}: {fresh!r} here, {saved!r} committed"]
    if isinstance(fresh, int) and isinstance(saved, int) and not isinstance(saved, bool):  # counts: exactly
        return [] if fresh == saved else [f"{path}: {fresh!r} here, {saved!r} committed"]
    if isinstance(fresh, (int, float)):
        if isinstance(saved, bool) or not isinstance(saved, (int, float)):
            return [f"{path}: {fresh!r} here, {saved!r} committed"]
        a, b = float(fresh), float(saved)
        if math.isnan(a) and math.isnan(b):
            return []
        if math.isinf(a) or math.isinf(b):
            return [] if a == b else [f"{path}: {a!r} here, {b!r} committed"]
        return [] if abs(a - b) <= atol + rtol * abs(b) else [f"{path}: {a!r} here, {b!r} committed"]
    return [f"{path}: cannot compare a {type(fresh).__name__}"]


def _short(v) -> str:
    s = json.dumps(v) if not isinstance(v, str) else v
    return s if len(s) < 60 else s[:57] + "..."


def report(name: str, fresh: dict, saved: dict | None = None, *, other_platform_rtol: float | None = None,
           **tol) -> int:
    """Compare ``fresh`` with the committed ``NAME.json`` (or ``saved``), print the verdict;
    0 if reproduced, 1 if not. With ``other_platform_rtol``, numbers committed on another
    :func:`platform` (or on an unrecorded one) are compared to that relative tolerance."""
    saved = committed(name) if saved is None else saved
    there = saved.get("platform") if isinstance(saved, dict) else None
    if other_platform_rtol is not None and there != platform():
        print(f"{name}: committed on {there or 'an unrecorded platform'}, recomputed on {platform()}:"
              f" numbers compared to rtol {other_platform_rtol:g}, flags and counts exactly")  # fmt: skip
        tol = {**tol, "rtol": other_platform_rtol}
    diffs = differences(fresh, saved, **tol)
    if diffs:
        print(f"{name}: {len(diffs)} numbers differ from docs/results/{name}.json:")
        for d in diffs[:20]:
            print("  " + d)
        return 1
    print(f"{name}: the recomputed part reproduces docs/results/{name}.json")
    return 0
