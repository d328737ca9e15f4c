"""Whole-command latency of ``ripjax``: where the seconds of a command go, cold and warm.

Each command runs as a subprocess (``python -X importtime experiments/_latency_probe.py``,
which runs ``ripjax.cli.main`` as the ``ripjax`` entry point does), first **cold** (a
fresh, empty ``RIPJAX_CACHE_DIR``) then **warm** (the same folder, filled by the cold
run), and is broken down into:

- ``start_exit``: the interpreter's start before the probe's first line and its exit after
  the command (JAX's thread teardown): wall - in-process time;
- ``import``: every module import (``-X importtime``, top-level entries summed);
- ``trace``, ``lower``: JAX tracing to jaxprs and lowering to StableHLO (``jax.monitoring``);
- ``compile``: XLA compilation (``backend_compile_duration`` less ``cache_load``);
- ``cache_load``: loading executables from the persistent compilation cache and from ripjax's program store (``ripjax.programs``: not traced or lowered);
- ``background``: not a part of the wall time: tracing, lowering and compiling done beside
  the command, in ripjax's background thread (``ripjax.programs.prepare``), while it waited
  for another compilation (the parts count only the command's waits for those, in ``compile``);
- ``write``: ``ripjax.io``'s atomic writers and the sweep's Parquet writer;
- ``run``: the rest of the in-process time: the rollouts, the controller design, the
  Python around them (the command's own timing line is kept in ``own_timing``).

``wall`` is measured around the subprocess, ``cpu`` is its user + system CPU time
(``getrusage``). On a shared machine wall times vary with the load average (recorded
before and after): compare rows of one run, and the ``cpu`` column.

``--baseline SRC`` runs every command also with the ripjax source tree ``SRC`` (e.g.
``git archive <commit> | tar -x -C /tmp/before``) first on ``PYTHONPATH``, interleaved
with the current tree (before-cold, after-cold, before-warm, after-warm), so that a
before/after table comes from one run on one machine.

Usage::

    python experiments/bench_latency.py                        # the commands (minutes)
    python experiments/bench_latency.py --baseline /tmp/before # with a before column
    python experiments/bench_latency.py --baseline /tmp/before --repeat 3  # medians of 3 runs each
    python experiments/bench_latency.py --quick                # --help and params (a test runs it)

Writes ``<out>/bench_latency.json`` and ``<out>/bench_latency.md`` (default ``docs/results``;
``--quick`` defaults to a temporary folder so the docs keep the full run).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROBE = Path(__file__).resolve().parent / "_latency_probe.py"

# name -> (ripjax arguments, {placeholder}: a fresh output folder per run)
COMMANDS = {
    "help": ["--help"],
    "simulate": ["simulate", "--controller", "energy+lqg", "--preset", "rotpen", "--json"],
    "tune": ["tune", "--out", "{out}"],
    "tune-cmaes": ["tune", "--method", "cmaes", "--out", "{out}"],
    "sweep": ["sweep", "--controller", "l1-lqg", "--preset", "rotpen", "--dist-preset", "thesis",
              "--n", "10000", "--out", "{out}"],  # fmt: skip
}
QUICK_COMMANDS = {  # seconds in all: what a test can afford on a shared machine
    "help": ["--help"],
    "params": ["params", "--preset", "rotpen"],
}
# the targets [s], whole command, on the 2 cores
TARGETS = {("help", "cold"): 0.5, ("help", "warm"): 0.5, ("simulate", "warm"): 2.0,
           ("tune", "cold"): 5.0, ("tune", "warm"): 2.5, ("sweep", "cold"): 10.0, ("sweep", "warm"): 5.0}  # fmt: skip
PARTS = ("start_exit", "import", "trace", "lower", "compile", "cache_load", "write", "run")
# single modules' import cost, each in a fresh interpreter (what the commands pay for them)
IMPORTS = ("numpy", "ml_dtypes", "jax", "scipy.linalg", "scipy.signal", "control", "matplotlib.pyplot", "pyarrow",
           "rerun")  # fmt: skip
QUICK_IMPORTS = ("numpy", "ml_dtypes")


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="--help and params only (seconds)")
    ap.add_argument("--commands", nargs="+", default=None, help="a subset of the commands")
    ap.add_argument("--baseline", type=Path, default=None, metavar="SRC", help="a 'before' ripjax source tree")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default docs/results)")
    ap.add_argument("--python", default=sys.executable, help="interpreter to run the commands with")
    ap.add_argument("--repeat", type=int, default=1, metavar="N",
                    help="cold+warm runs of each command and tree, interleaved; the table shows each one's median run")  # fmt: skip
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error(f"--repeat must be an integer >= 1, got {args.repeat}")
    return args


def import_seconds(stderr: str) -> tuple[float, str]:
    """Sum of the top-level ``-X importtime`` entries [s], and stderr without those lines."""
    total, rest = 0.0, []
    for line in stderr.splitlines():
        if line.startswith("import time:"):
            parts = line.split("|")
            if len(parts) == 3 and parts[2].startswith(" ") and not parts[2].startswith("  "):
                try:
                    total += int(parts[1]) * 1e-6
                except ValueError:  # the header line
                    pass
        else:
            rest.append(line)
    return total, "\n".join(rest)


def _own_timing(text: str) -> str:
    keys = ("whole command", "time:", "wall")
    lines = [l.strip() for l in text.splitlines() if any(k in l for k in keys) and "ETA" not in l]
    return lines[-1] if lines else ""


def run_once(python: str, src: Path, args: list[str], cache: Path, work: Path) -> dict:
    """One command in a subprocess; its breakdown in seconds."""
    out_dir = Path(tempfile.mkdtemp(dir=work, prefix="out-"))
    out_dir.rmdir()  # the commands want a new (or empty) folder
    argv = [a.replace("{out}", str(out_dir)) for a in args]
    probe_json = work / "probe.json"
    probe_json.unlink(missing_ok=True)
    env = dict(os.environ, PYTHONPATH=str(src), RIPJAX_CACHE_DIR=str(cache))
    env.pop("XLA_FLAGS", None)
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run([python, "-X", "importtime", str(PROBE), str(probe_json), "--", *argv], env=env,
                       cwd=work, capture_output=True, text=True)  # fmt: skip
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    imp, err = import_seconds(p.stderr)
    if p.returncode != 0 or not probe_json.exists():
        raise RuntimeError(f"ripjax {' '.join(argv)} failed ({p.returncode}):\n{err[-2000:]}")
    rec = json.loads(probe_json.read_text())
    # a wait for a program compiled in the background is compilation the command waited for
    compile_s = max(0.0, rec["backend_compile_s"] - rec["cache_load_s"]) + rec.get("wait_s", 0.0)
    parts = {
        "start_exit": max(0.0, wall - rec["in_process_s"]),
        "import": imp,
        "trace": rec["trace_s"],
        "lower": rec["lower_s"],
        "compile": compile_s,
        "cache_load": rec["cache_load_s"] + rec.get("store_load_s", 0.0),
        "write": rec["write_s"],
    }
    parts["run"] = max(0.0, rec["in_process_s"] - sum(v for k, v in parts.items() if k != "start_exit"))
    return {
        "wall_s": wall,
        "cpu_s": (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime),
        "parts_s": parts,
        "background_s": rec.get("background_s", 0.0),
        "n_backend_compiles": rec["n_backend_compiles"],
        "cache_hits": rec["cache_hits"],
        "cache_entries_after": sum(1 for _ in cache.rglob("*") if _.is_file()) if cache.exists() else 0,
        "own_timing": _own_timing(p.stdout + "\n" + err),
    }


def _loadavg():
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


def measure(commands: dict, trees: dict, python: str, repeat: int = 1) -> list[dict]:
    """Every command cold then warm, the trees interleaved, ``repeat`` times (a fresh
    cache each time); one row per run (``repeat``: its index)."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="ripjax-latency-") as tmp:
        work = Path(tmp)
        for name, args in commands.items():
            for rep in range(repeat):
                caches = {}
                for state in ("cold", "warm"):
                    for tree, src in trees.items():
                        if state == "cold":
                            caches[tree] = Path(tempfile.mkdtemp(dir=work, prefix=f"cache-{tree}-"))
                        load = _loadavg()
                        r = run_once(python, src, args, caches[tree], work)
                        r.update(command=name, tree=tree, state=state, args=args, load_avg_before=load, repeat=rep)
                        rows.append(r)
                        print(f"  {name:<9} {tree:<7} {state}: {r['wall_s']:7.2f} s wall, {r['cpu_s']:7.2f} s cpu, "
                              f"{r['n_backend_compiles']} compiles, {r['cache_hits']} cache hits  "
                              f"(load {load[0] if load else '?'})", flush=True)  # fmt: skip
    return rows


def medians(runs: list[dict]) -> list[dict]:
    """Per (command, tree, state), in the order first run: the run of median wall time (the
    lower median of an even count; a real run, so that its parts add up), with
    ``walls_s``, every run's wall time, in run order."""
    groups: dict = {}
    for r in runs:
        groups.setdefault((r["command"], r["tree"], r["state"]), []).append(r)
    out = []
    for g in groups.values():
        med = sorted(g, key=lambda r: r["wall_s"])[(len(g) - 1) // 2]
        out.append({**med, "walls_s": [r["wall_s"] for r in g]})
    return out


def import_cost(python: str, module: str, repeats: int = 3) -> dict:
    """``{"module", "version", "seconds"}``: the median over ``repeats`` fresh interpreters
    of ``module``'s cumulative ``-X importtime`` (``seconds`` None where it is not installed)."""
    top = module.split(".")[0]
    code = (f"import {module}, importlib.metadata as md\n"
            f"try:\n    print(md.version(md.packages_distributions().get({top!r}, [{top!r}])[0]))\n"
            "except Exception:\n    print('')")  # fmt: skip
    times, version = [], None
    for _ in range(repeats):
        p = subprocess.run([python, "-X", "importtime", "-c", code], capture_output=True, text=True, timeout=120)
        if p.returncode != 0:
            return {"module": module, "version": None, "seconds": None}
        version = p.stdout.strip() or None
        for line in p.stderr.splitlines():
            parts = line.split("|")
            if len(parts) == 3 and parts[2].strip() == module:
                times.append(int(parts[1]) * 1e-6)
                break
    times.sort()
    return {"module": module, "version": version, "seconds": times[len(times) // 2] if times else None}


def fmt(v: float) -> str:
    return f"{v:.2f}"


def markdown(res: dict) -> str:
    """The table of ``res`` (every number printed is one the json holds, rounded to 0.01)."""
    m = res["machine"]
    lines = [
        "# Whole-command latency",
        "",
        f"`python experiments/bench_latency.py{' --quick' if res['quick'] else ''}"
        f"{' --baseline SRC' if res['baseline'] else ''}` on {m['cpu']} ({m['cores']} cores), "
        f"jax {m['jax']}; load average before/after {m['load_avg_before']} / {m['load_avg_after']} "
        "(shared machine: compare rows of this run, and the CPU column).",
        "",
        "Seconds. cold: empty compilation cache; warm: the cache the cold run filled. "
        "run = the rest of the command (rollouts, design, Python). "
        "compile is XLA's; trace + lower is JAX's; background is compiled beside the command (not in its wall time). "
        "Commands:",
        "",
    ]
    for name, args in res["commands"].items():
        lines.append(f"- {name}: `ripjax {' '.join(args)}`")
    n = res.get("repeat", 1)
    if n > 1:
        lines += ["", f"Each command ran {n} times per tree and cache state, interleaved, each time with a fresh "
                  "cache; a row is the run of median wall time (its parts add up), `walls` every run's wall time."]  # fmt: skip
    lines += ["", "| command | tree | cache | wall | cpu | target | " + " | ".join(PARTS) + " | background | compiles "
              "| cache hits | walls |", "|---" * (10 + len(PARTS)) + "|"]  # fmt: skip
    for r in res["rows"]:
        t = TARGETS.get((r["command"], r["state"]))
        lines.append(
            f"| {r['command']} | {r['tree']} | {r['state']} | {fmt(r['wall_s'])} | {fmt(r['cpu_s'])} | "
            f"{'< ' + fmt(t) if t else '-'} | " + " | ".join(fmt(r["parts_s"][k]) for k in PARTS)
            + f" | {fmt(r.get('background_s', 0.0))} | {r['n_backend_compiles']} | {r['cache_hits']} | "
            f"{' / '.join(fmt(w) for w in r['walls_s'])} |"
        )
    lines += ["", "Single modules, each imported in a fresh interpreter (`-X importtime`, cumulative, "
              "median of 3): what a command pays for the ones it imports.", "",
              "| module | version | import s |", "|---|---|---|"]  # fmt: skip
    for r in res["imports"]:
        lines.append(f"| {r['module']} | {r['version'] or '-'} | {'-' if r['seconds'] is None else fmt(r['seconds'])} |")
    lines += ["", "The commands' own timing lines:", ""]
    for r in res["rows"]:
        if r["own_timing"]:
            lines.append(f"- {r['command']} {r['tree']} {r['state']}: `{r['own_timing']}`")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    args = parse_args(argv)
    commands = dict(QUICK_COMMANDS if args.quick else COMMANDS)
    if args.commands:
        unknown = sorted(set(args.commands) - set(commands))
        if unknown:
            print(f"bench_latency: unknown --commands {unknown}; choose from {sorted(commands)}", file=sys.stderr)
            return 2
        commands = {k: v for k, v in commands.items() if k in args.commands}
    trees = {"after": ROOT}
    if args.baseline is not None:
        if not (args.baseline / "ripjax" / "__init__.py").is_file():
            print(f"bench_latency: --baseline {args.baseline} holds no ripjax/__init__.py", file=sys.stderr)
            return 2
        trees = {"before": args.baseline.resolve(), "after": ROOT}
    out = args.out or (Path(tempfile.mkdtemp(prefix="bench-latency-")) if args.quick else ROOT / "docs" / "results")
    load0 = _loadavg()
    runs = measure(commands, trees, args.python, args.repeat)
    imports = [import_cost(args.python, m) for m in (QUICK_IMPORTS if args.quick else IMPORTS)]
    import jax

    sys.path.insert(0, str(ROOT / "experiments"))
    from bench_engine import _cpu_model

    res = {
        "description": "whole-command latency, cold and warm; see experiments/bench_latency.py",
        "quick": args.quick,
        "baseline": str(args.baseline) if args.baseline else None,
        "commands": commands,
        "targets_s": {f"{c} {s}": v for (c, s), v in TARGETS.items()},
        "machine": {"cpu": _cpu_model(), "cores": os.cpu_count(), "platform": platform.platform(),
                    "jax": jax.__version__, "load_avg_before": load0, "load_avg_after": _loadavg()},  # fmt: skip
        "repeat": args.repeat,
        "rows": medians(runs),  # what the table shows
        "runs": runs,
        "imports": imports,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_latency.json").write_text(json.dumps(res, indent=2))
    (out / "bench_latency.md").write_text(markdown(res))
    print(markdown(res))
    print(f"wrote {out / 'bench_latency.json'} and {out / 'bench_latency.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
