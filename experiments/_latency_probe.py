"""Run one ``ripjax`` command in this process and write where its time went (for bench_latency.py).

Usage: ``python -X importtime experiments/_latency_probe.py OUT.json -- ARGS...`` runs
``ripjax ARGS...`` exactly as the ``ripjax`` entry point does (``ripjax.cli.main()`` with
``sys.argv``) and writes ``OUT.json``:

- ``in_process_s``: wall time from this script's first line to the command's end (the
  interpreter's own start-up is the parent's wall time minus this);
- ``trace_s``, ``lower_s``, ``backend_compile_s``: JAX's ``jax.monitoring`` duration events
  (``jaxpr_trace_duration``, ``jaxpr_to_mlir_module_duration``,
  ``backend_compile_duration``; the last includes a persistent-cache load, reported
  apart as ``cache_load_s``), ``n_backend_compiles`` and ``cache_hits``; ``store_load_s``:
  programs loaded from ripjax's program store (``ripjax.programs.LOAD_EVENT``: not traced,
  lowered or compiled);
- ``background_s``: tracing, lowering, compiling and loading in ripjax's background
  thread (``ripjax.programs.prepare``: programs compiled beside the command's own, not on
  its path; none of the other entries); ``wait_s``: the command's waits for those
  (``ripjax.programs.WAIT_EVENT``);
- ``write_s``: time inside ``ripjax.io``'s atomic writers and the sweep's Parquet writer;
- ``rc``: the command's exit status.

JAX is imported (to register the listeners) only when the command is not ``--help``:
every other command imports it anyway, and the import is counted by ``-X importtime``.
"""

from __future__ import annotations

import time

T0 = time.perf_counter()

import json  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402

EVENTS = {
    "jaxpr_trace_duration": "trace_s",
    "jaxpr_to_mlir_module_duration": "lower_s",
    "backend_compile_duration": "backend_compile_s",
    "cache_retrieval_time_sec": "cache_load_s",
    "load_duration": "store_load_s",  # ripjax.programs.LOAD_EVENT: programs loaded from the program store
    "wait_duration": "wait_s",  # ripjax.programs.WAIT_EVENT: waits for a program prepared in the background
}
BACKGROUND = "ripjax-prepare"  # ripjax.programs.PREPARE_THREAD (not imported: an older tree has none)


def main() -> int:
    out_path, argv = sys.argv[1], sys.argv[3:]
    rec = {k: 0.0 for k in EVENTS.values()}
    rec.update(n_backend_compiles=0, cache_hits=0, write_s=0.0, background_s=0.0)

    import ripjax.io as rio

    def timed(f):
        def wrapper(*a, **kw):
            t = time.perf_counter()
            try:
                return f(*a, **kw)
            finally:
                rec["write_s"] += time.perf_counter() - t

        return wrapper

    for name in ("atomic_write_bytes", "atomic_write_text", "atomic_savez"):
        setattr(rio, name, timed(getattr(rio, name)))

    if "--help" not in argv and "-h" not in argv:
        import jax.monitoring

        def on_duration(event, duration, **kw):
            key = EVENTS.get(event.rsplit("/", 1)[-1])
            if key:
                if key == "backend_compile_s":
                    rec["n_backend_compiles"] += 1
                if threading.current_thread().name.startswith(BACKGROUND):  # beside the command, not on its path
                    if key in ("trace_s", "lower_s", "backend_compile_s", "store_load_s"):
                        rec["background_s"] += duration
                    return
                rec[key] += duration

        def on_event(event, **kw):
            if event == "/jax/compilation_cache/cache_hits":
                rec["cache_hits"] += 1

        jax.monitoring.register_event_duration_secs_listener(on_duration)
        jax.monitoring.register_event_listener(on_event)
        if argv and argv[0] == "sweep":
            try:  # the Parquet writer of a sweep's samples
                import ripjax.sweep.writer as w

                for cls in vars(w).values():
                    if isinstance(cls, type):
                        for m in ("write", "append", "close", "finish"):
                            if m in vars(cls):
                                setattr(cls, m, timed(vars(cls)[m]))
            except ImportError:
                pass

    import ripjax.cli as cli

    def write(rc):
        rec["rc"] = rc
        rec["in_process_s"] = time.perf_counter() - T0
        with open(out_path, "w") as f:
            json.dump(rec, f)

    leave = getattr(cli, "_leave", None)  # (an older tree, --baseline, has none)

    def write_then_leave(rc):  # the command's own end (it leaves without the interpreter's teardown)
        write(rc)
        leave(rc)

    if leave is not None:
        cli._leave = write_then_leave
    sys.argv = ["ripjax", *argv]
    try:
        rc = cli.main()
    except SystemExit as e:  # --help, argparse errors
        rc = e.code if isinstance(e.code, int) else 0
    write(rc)
    sys.stdout.flush()
    return rc


if __name__ == "__main__":
    sys.exit(main())
