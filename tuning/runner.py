"""The tuning driver: :func:`tune` runs the GA, CMA-ES or the gradient tuner in jitted chunks,
reports progress, writes results and checkpoints, and resumes bit-for-bit.

Chunks. A run is a sequence of calls of one compiled program, each advancing ``chunk``
generations (GA) or steps (gradient) inside a ``lax.scan``; the last call masks the
steps past the end (``lax.cond``), so every call runs the same program. Between calls
the host reports progress (``progress_fn(generation, metrics)``) and writes the
checkpoint. No host round trip happens inside a chunk.

Timing. Compilation is done ahead of time (``jit(...).lower(...).compile()``) and timed
on its own (``compile_s``; with JAX's persistent compilation cache on, a repeated run
only loads the programs); ``compute_s`` is the time spent running the compiled
programs (initial population included, final float64 rescoring excluded: that is
``rescore_s``).

Output directory (``out_dir``):

- ``result.json``: best settings in physical units, best and mean fitness per generation
  (index 0: the initial population), exact float64 scores of the best candidate,
  rollouts and rollout steps evaluated, wall times (compile separately), seed, versions
  of jax / ripjax / numpy / python, device;
- ``run.json``: the resolved settings (problem, method, GA or gradient settings, seed,
  chunk) and the fingerprint that ``resume`` checks;
- ``closed_loop.toml`` and ``space.toml``: the resolved closed-loop configuration and the
  search space, readable by ``ripjax simulate --config`` and ``ripjax tune --space``;
- ``checkpoint.npz``: the tuner state after the last finished chunk (population,
  fitness, PRNG key data, generation, history, counters). ``resume=True`` restores it
  (keys through ``jax.random.wrap_key_data``) and continues with the same compiled
  chunk: the result equals that of an uninterrupted run, bit for bit.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from ripjax.closed_loop import config_to_toml

from . import cmaes as cma_mod
from . import ga as ga_mod
from .fitness import Problem, metrics_to_json
from .grad import GradConfig, GradState, Tuner
from .space import space_to_toml
from ripjax.io import atomic_savez, atomic_write_text

__all__ = ["tune", "TuneError", "default_chunk", "versions", "device_info", "METHODS"]

METHODS = ("ga", "cmaes", "grad")
CHECKPOINT = "checkpoint.npz"


class TuneError(ValueError):
    """A tuning run was refused (bad settings, a checkpoint that does not match)."""


def default_chunk(total: int) -> int:
    """Generations per chunk: about ten chunks per run (progress updates), at least 1."""
    return max(1, math.ceil(total / 10))


def versions() -> dict:
    import ripjax

    return {"jax": jax.__version__, "jaxlib": getattr(jax.lib, "__version__", None) or _jaxlib_version(),
            "ripjax": ripjax.__version__, "numpy": np.__version__, "python": platform.python_version()}  # fmt: skip


def _jaxlib_version():
    try:
        import jaxlib

        return jaxlib.__version__
    except Exception:  # pragma: no cover
        return None


def device_info() -> dict:
    devs = jax.local_devices()
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"platform": devs[0].platform, "device_kind": devs[0].device_kind, "n_devices": len(devs),
            "cpu": cpu, "cpu_cores": os.cpu_count()}  # fmt: skip


def _fingerprint(d: dict) -> str:
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _json_float(x):
    x = float(x)
    return x if math.isfinite(x) else None


# ---------------------------------------------------------------- compiled programs


_PROGRAMS: dict = {}


def _compiler_options() -> dict | None:
    """On CPU ask LLVM for 512-bit vectors, as :mod:`ripjax.parallel` does (about 1.2x
    faster rollouts on AVX-512 machines; no effect where the CPU lacks them)."""
    return {"xla_cpu_prefer_vector_width": 512} if jax.default_backend() == "cpu" else None


def _compile(fn, *args, key=None):
    """AOT-compile ``fn`` for ``args``; returns (compiled, seconds).

    ``key``: a hashable description of ``fn``; a program compiled before in this process
    under the same key (and argument shapes) is reused (0 s), so that repeated runs of one
    problem (tests, experiments) compile once. Keys hold the problem object itself, so an
    entry cannot be mistaken for another problem's.
    """
    if key is not None:
        avals = tuple((np.shape(a), str(getattr(a, "dtype", type(a)))) for a in jax.tree_util.tree_leaves(args))
        full = (key, avals)
        if full in _PROGRAMS:
            return _PROGRAMS[full], 0.0
    t = time.perf_counter()
    c = jax.jit(fn).lower(*args).compile(compiler_options=_compiler_options())
    dt = time.perf_counter() - t
    if key is not None:
        if len(_PROGRAMS) > 64:
            _PROGRAMS.clear()
        _PROGRAMS[full] = c
    return c, dt


def eval_rows(problem: Problem, cfg: ga_mod.GAConfig) -> tuple[int, int]:
    """Batch sizes (candidates) of the GA's initial and per-generation evaluations.

    Rounded up to a multiple of 8 per device (the CPU's vector width likes it). Small
    populations (P <= 512) evaluate their P - E children padded to the initial
    population's size, so that one traced evaluation serves the initial population,
    every generation and the final rescoring (tracing and lowering a rollout costs about
    0.4 s per batch shape; the padding costs E rollouts per generation).
    """
    q = 8 * len(problem.devices)
    up = lambda n: -(-n // q) * q  # noqa: E731
    if cfg.pop_size <= 512:
        return up(cfg.pop_size), up(cfg.pop_size)
    return up(cfg.pop_size), up(cfg.n_children)


def _ga_programs(problem: Problem, cfg: ga_mod.GAConfig, chunk: int):
    _, r1 = eval_rows(problem, cfg)
    f = problem.padded_fitness(r1)

    def run_chunk(state, n_active):
        def body(s, i):
            def do(s):
                return ga_mod.step(s, cfg, f)

            def skip(s):
                nan = jnp.full((), jnp.nan)
                return s, {"best": nan, "mean": nan, "best_z": jnp.full((problem.dim,), jnp.nan)}

            return jax.lax.cond(i < n_active, do, skip, s)

        return jax.lax.scan(body, state, jnp.arange(chunk))

    return run_chunk


def _pad_rows(z, rows: int) -> np.ndarray:
    """``z`` (host copy) padded to ``rows`` rows by repeating its last row."""
    z = np.asarray(z)
    n = z.shape[0]
    return z if n >= rows else np.concatenate([z, np.repeat(z[-1:], rows - n, axis=0)], axis=0)


# ---------------------------------------------------------------- checkpoints


def _save(path: Path, arrays: dict) -> None:
    atomic_savez(path, **arrays)


def _load_checkpoint(ckpt: Path, out_dir) -> dict:
    """The checkpoint's arrays; a corrupt, truncated or foreign file is a :class:`TuneError`."""
    try:
        with np.load(ckpt, allow_pickle=False) as d:
            return {k: d[k] for k in d.files}
    except Exception as e:  # BadZipFile, "pickled data", EOFError, OSError, ...
        raise TuneError(f"resume: {str(ckpt)!r} is not a readable checkpoint ({type(e).__name__}: {e}); "
                        "start a new run") from None  # fmt: skip


def tuned_config(problem: Problem, best: dict) -> dict:
    """The resolved closed-loop configuration with the tuned settings ``best`` (``{"table.key":
    value}``) in it, and a ``[run]`` table (controller, preset, x0, duration, dt) so that
    ``ripjax simulate --config closed_loop.toml`` replays the tuned loop from the tuner's
    start state over its horizon on the nominal plant."""
    import copy

    cfg = copy.deepcopy(problem.loop.config)
    for s in problem.space.settings:
        if s.name in best and s.table in cfg and s.key in cfg[s.table]:
            cfg[s.table][s.key] = float(best[s.name])
    run = {"controller": problem.loop.name, "x0": [float(v) for v in problem.cfg.x0],
           "duration": float(problem.cfg.duration), "dt": float(problem.cfg.dt)}  # fmt: skip
    if problem.preset_name:
        run["preset"] = problem.preset_name
    cfg["run"] = run
    return cfg


def _state_arrays(method: str, state) -> dict:
    if method == "ga":
        return {"population": np.asarray(state.population), "fitness": np.asarray(state.fitness),
                "key_data": np.asarray(jax.random.key_data(state.key)), "generation": np.asarray(state.generation)}  # fmt: skip
    leaves = jax.tree_util.tree_leaves(state.opt)
    out = {"w": np.asarray(state.w), "step": np.asarray(state.step), "best_z": np.asarray(state.best_z),
           "best_fitness": np.asarray(state.best_fitness)}  # fmt: skip
    out.update({f"opt_{i}": np.asarray(v) for i, v in enumerate(leaves)})
    return out


def _restore_state(method: str, data, template):
    if method == "ga":
        key = jax.random.wrap_key_data(jnp.asarray(data["key_data"]))
        return ga_mod.GAState(population=jnp.asarray(data["population"]), fitness=jnp.asarray(data["fitness"]),
                              key=key, generation=jnp.asarray(data["generation"]))  # fmt: skip
    leaves, treedef = jax.tree_util.tree_flatten(template.opt)
    opt = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(data[f"opt_{i}"]) for i in range(len(leaves))])
    return GradState(w=jnp.asarray(data["w"]), opt=opt, step=jnp.asarray(data["step"]),
                     best_z=jnp.asarray(data["best_z"]), best_fitness=jnp.asarray(data["best_fitness"]))  # fmt: skip


# ---------------------------------------------------------------- the driver


def tune(
    problem: Problem,
    *,
    method: str = "ga",
    ga: ga_mod.GAConfig = ga_mod.GAConfig(),
    grad: GradConfig = GradConfig(),
    cmaes: cma_mod.CMAESConfig = cma_mod.CMAESConfig(),
    seed: int = 0,
    chunk: int | None = None,
    progress_fn: Callable[[int, dict], Any] | None = None,
    out_dir: str | Path | None = None,
    resume: bool = False,
    initial_population=None,
    extra: dict | None = None,
) -> dict:
    """Tune ``problem`` with the GA (``method="ga"``) or the gradient tuner (``"grad"``).

    ``seed`` seeds everything random (initial population / starts, the GA's operators);
    ``chunk``: generations (GA) or steps (gradient) per jitted call (default: about ten
    calls per run); ``progress_fn(generation, metrics)`` is called after the initial
    evaluation (generation 0) and after every chunk, with ``metrics = {"best", "mean",
    "rollouts", "elapsed_s"}`` (for the gradient tuner ``generation`` counts steps and
    ``best``/``mean`` are the exact fitness: best so far, mean over starts).
    ``out_dir``: where result, settings and checkpoint go (None: nothing written);
    ``resume``: continue from ``out_dir``'s checkpoint (refused if its settings differ);
    ``initial_population``: normalized starting points, ``(pop_size, dim)`` for the GA,
    ``(starts, dim)`` for the gradient tuner (e.g. a GA's best to refine); ``extra``: more
    JSON-able entries for ``result.json``. Returns the content of ``result.json``.
    """
    if method not in METHODS:
        raise TuneError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise TuneError(f"seed must be an integer >= 0, got {seed!r}")
    total = {"ga": ga.generations, "cmaes": cmaes.generations, "grad": grad.steps}[method]
    if chunk is None:
        chunk = default_chunk(total) if method != "grad" else grad.eval_every
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise TuneError(f"chunk must be an integer >= 1, got {chunk!r}")
    t_start = time.perf_counter()
    settings = {
        "problem": problem.describe(),
        "method": method,
        "ga": ga.to_dict() if method == "ga" else None,
        "grad": grad.to_dict() if method == "grad" else None,
        **({"cmaes": cmaes.to_dict()} if method == "cmaes" else {}),  # absent otherwise: old fingerprints stay
        "seed": seed,
        "chunk": chunk,
        "initial_population": None if initial_population is None else np.asarray(initial_population).tolist(),
    }
    fp = _fingerprint(settings)
    out = Path(out_dir) if out_dir is not None else None
    ckpt = out / CHECKPOINT if out is not None else None
    if resume:
        if ckpt is None or not ckpt.exists():
            raise TuneError(f"resume: no checkpoint {CHECKPOINT} in {out_dir!r}")
        data = _load_checkpoint(ckpt, out_dir)
        if "fingerprint" not in data or str(data["fingerprint"]) != fp:
            raise TuneError(f"resume: the checkpoint in {str(out_dir)!r} was made with other settings "
                            "(problem, method, GA/gradient settings, seed or chunk differ)")  # fmt: skip
        need = {"ga": ("population", "fitness", "key_data", "generation", "hist_best", "hist_mean", "hist_best_z"),
                "cmaes": ("key_data", "generation", "best_z", "best_fitness"),
                "grad": ("w", "step", "best_z", "best_fitness", "hist_best", "hist_steps")}[method]
        need += ("rollouts", "compute_s", "compile_s", "computed")
        missing = [k for k in need if k not in data]
        if missing:
            raise TuneError(f"resume: {str(ckpt)!r} is incomplete (no {missing[0]!r}); start a new run")
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "run.json", json.dumps({**settings, "fingerprint": fp}, indent=2, default=str))
        atomic_write_text(out / "space.toml", space_to_toml(problem.space))

    key = jax.random.key(seed)
    compile_s = 0.0
    compute_s = 0.0
    m = problem.m
    if method == "ga":
        chunk_fn = _ga_programs(problem, ga, chunk)
        per_gen = ga.n_children * m
        rows0, rows1 = eval_rows(problem, ga)
        detail_rows = rows0
        if resume:
            ok = (np.shape(data["population"]) == (ga.pop_size, problem.dim) and np.shape(data["fitness"]) == (ga.pop_size,)
                  and np.shape(data["generation"]) == () and 0 <= int(data["generation"]) <= total)  # fmt: skip
            if not ok:
                raise TuneError(f"resume: {str(ckpt)!r} does not hold this run's population; start a new run")
            state = _restore_state("ga", data, None)
            hist = {k: list(np.asarray(data[f"hist_{k}"])) for k in ("best", "mean")}
            hist_z = list(np.asarray(data["hist_best_z"]))
            rollouts, compute_s, compile_prev = int(data["rollouts"]), float(data["compute_s"]), float(data["compile_s"])
            computed = int(data["computed"])
        c_eval, dt = _compile(problem.evaluate, np.zeros((rows0, problem.dim), np.float64), key=("eval", problem))
        compile_s += dt
        if not resume:
            # ga.init, with the evaluation through the shared compiled batch program
            def draw(k):
                k, k0 = jax.random.split(k)
                return k, jax.random.uniform(k0, (ga.pop_size, problem.dim), jnp.float64)

            c_draw, dt = _compile(draw, key, key=("draw", ga.pop_size, problem.dim))
            compile_s += dt
            t = time.perf_counter()
            key, pop0 = c_draw(key)
            if initial_population is not None:
                pop0 = np.clip(np.asarray(initial_population, np.float64), 0.0, 1.0)
                if pop0.shape != (ga.pop_size, problem.dim):
                    raise TuneError(f"initial_population must have shape ({ga.pop_size}, {problem.dim}), got {pop0.shape}")
            _, fit0 = c_eval(_pad_rows(pop0, rows0))
            fit0 = np.asarray(fit0)[: ga.pop_size]
            state = ga_mod.GAState(population=pop0, fitness=jnp.asarray(fit0), key=key,
                                   generation=jnp.asarray(np.int32(0)))  # fmt: skip
            compute_s += time.perf_counter() - t
            i = int(np.argmin(fit0))
            hist = {"best": [float(fit0[i])], "mean": [float(np.mean(fit0))]}
            hist_z = [np.asarray(pop0)[i]]
            rollouts, compile_prev = ga.pop_size * m, 0.0
            computed = rows0 * m
        gen = int(state.generation)
        if gen < total:
            c_chunk, dt = _compile(chunk_fn, state, np.int32(0), key=("ga_chunk", problem, ga, chunk))
            compile_s += dt
        _report(progress_fn, gen, hist["best"][-1], hist["mean"][-1], rollouts, t_start)
        while gen < total:
            n_act = min(chunk, total - gen)
            t = time.perf_counter()
            state, rec = c_chunk(state, np.int32(n_act))
            rec = jax.block_until_ready(rec)
            compute_s += time.perf_counter() - t
            hist["best"] += [float(v) for v in np.asarray(rec["best"])[:n_act]]
            hist["mean"] += [float(v) for v in np.asarray(rec["mean"])[:n_act]]
            hist_z += list(np.asarray(rec["best_z"])[:n_act])
            gen += n_act
            rollouts += n_act * per_gen
            computed += n_act * rows1 * m
            if ckpt is not None:
                _save(ckpt, {**_state_arrays("ga", state), "computed": np.array(computed), "hist_best": np.array(hist["best"]),
                             "hist_mean": np.array(hist["mean"]), "hist_best_z": np.array(hist_z),
                             "rollouts": np.array(rollouts), "compute_s": np.array(compute_s),
                             "compile_s": np.array(compile_prev + compile_s), "fingerprint": np.array(fp)})  # fmt: skip
            _report(progress_fn, gen, hist["best"][-1], hist["mean"][-1], rollouts, t_start)
        fit = np.asarray(state.fitness)
        i = int(np.argmin(fit))
        best_z, best_f = np.asarray(state.population)[i], float(fit[i])
        history = {"best": hist["best"], "mean": hist["mean"]}
        done = gen
    elif method == "cmaes":
        if initial_population is not None:
            raise TuneError("initial_population is for the GA and the gradient tuner; CMA-ES starts from "
                            "CMAESConfig.mean_init")  # fmt: skip
        out_c = _cmaes_loop(problem, cmaes, chunk, key, data if resume else None, ckpt, fp, progress_fn, t_start)
        best_z, best_f, history, done, rollouts, computed, compute_s, compile_s, compile_prev, detail_rows, c_eval = out_c
        rows0 = detail_rows
    else:
        tuner = Tuner(problem, grad)
        detail_rows = grad.starts
        k_init = jax.random.fold_in(key, 1)
        if initial_population is None:
            c_init0, dt = _compile(tuner.init, k_init, key=("grad_init", problem, grad))
            c_init = c_init0
        else:
            z0 = np.asarray(initial_population, np.float64)
            if z0.shape != (grad.starts, problem.dim):
                raise TuneError(f"initial_population must have shape (starts = {grad.starts}, {problem.dim}), "
                                f"got {z0.shape}")  # fmt: skip
            c_init0, dt = _compile(tuner.init, k_init, z0, key=("grad_init_z0", problem, grad))

            def c_init(k):
                return c_init0(k, z0)
        compile_s += dt
        per_chunk_exact = grad.starts * m
        if resume:
            template, _ = jax.block_until_ready(c_init(k_init))
            state = _restore_state("grad", data, template)
            hist = {k: list(np.asarray(data[f"hist_{k}"])) for k in ("best", "mean", "loss_min", "loss_mean")}
            hist_steps = list(np.asarray(data["hist_steps"]))
            rollouts, compute_s, compile_prev = int(data["rollouts"]), float(data["compute_s"]), float(data["compile_s"])
            computed = int(data["computed"])
        else:
            t = time.perf_counter()
            state, f0 = jax.block_until_ready(c_init(k_init))
            compute_s += time.perf_counter() - t
            hist = {"best": [float(state.best_fitness)], "mean": [float(np.mean(f0))], "loss_min": [], "loss_mean": []}
            hist_steps = [0]
            rollouts, compile_prev = per_chunk_exact, 0.0
            computed = rollouts
        step = int(state.step)

        def run_chunk(s, n_active):
            return tuner.run(s, chunk, n_active)

        if step < total:
            c_chunk, dt = _compile(run_chunk, state, np.int32(0), key=("grad_chunk", problem, grad, chunk))
            compile_s += dt
        _report(progress_fn, step, hist["best"][-1], hist["mean"][-1], rollouts, t_start)
        while step < total:
            n_act = min(chunk, total - step)
            t = time.perf_counter()
            state, rec = c_chunk(state, np.int32(n_act))
            rec = jax.block_until_ready(rec)
            compute_s += time.perf_counter() - t
            step += n_act
            rollouts += n_act * grad.starts * m + per_chunk_exact
            computed = rollouts
            hist["best"].append(float(state.best_fitness))
            hist["mean"].append(float(np.mean(np.asarray(rec["fitness"]))))
            hist["loss_min"] += [float(v) for v in np.asarray(rec["loss_min"])[:n_act]]
            hist["loss_mean"] += [float(v) for v in np.asarray(rec["loss_mean"])[:n_act]]
            hist_steps.append(step)
            if ckpt is not None:
                _save(ckpt, {**_state_arrays("grad", state), "computed": np.array(computed), **{f"hist_{k}": np.array(v) for k, v in hist.items()},
                             "hist_steps": np.array(hist_steps), "rollouts": np.array(rollouts),
                             "compute_s": np.array(compute_s), "compile_s": np.array(compile_prev + compile_s),
                             "fingerprint": np.array(fp)})  # fmt: skip
            _report(progress_fn, step, hist["best"][-1], hist["mean"][-1], rollouts, t_start)
        best_z, best_f = np.asarray(state.best_z), float(state.best_fitness)
        history = {**hist, "steps": hist_steps}
        done = step

    compute_prev = float(data["compute_s"]) if resume else 0.0
    t = time.perf_counter()
    if method in ("ga", "cmaes") and problem.dtype == jnp.float64:  # the compiled batch program is already exact
        met, fit = c_eval(_pad_rows(best_z[None], rows0))
        det = problem.summarize(best_z[None], met, fit)
    else:
        det = problem.details(best_z[None], rows=detail_rows)
    rescore_s = time.perf_counter() - t
    rc = problem.rollout_cfg
    result = {
        "method": method,
        "controller": problem.loop.name,
        "preset": problem.preset_name,
        "settings": problem.space.names,
        "best": problem.space.as_dict(det["values"][0]),
        "best_normalized": [float(v) for v in best_z],
        "best_fitness": best_f,
        "best_exact": metrics_to_json(det, 0),
        "history": {k: [_json_float(x) if not isinstance(x, (int, np.integer)) else int(x) for x in v]
                    for k, v in history.items()},  # fmt: skip
        "generations": done if method != "grad" else None,
        "steps": done if method == "grad" else None,
        "rollouts": int(rollouts),
        "rollouts_computed": int(computed),
        "rollout_steps": int(rollouts) * rc.n_steps,
        "scenarios": m,
        "timing": {
            "compile_s": compile_s + (compile_prev if resume else 0.0),
            "compile_s_this_process": compile_s,
            "compute_s": compute_s,
            "compute_s_this_process": compute_s - compute_prev,
            "rescore_s": rescore_s,
            "wall_s": time.perf_counter() - t_start,
            "rollout_steps_per_s": (int(computed) * rc.n_steps / compute_s) if compute_s > 0 else None,
        },
        "resumed": bool(resume),
        "seed": seed,
        "fingerprint": fp,
        "versions": versions(),
        "device": device_info(),
        "search_dtype": problem.cfg.dtype,
    }
    if extra:
        result.update(extra)
    if out is not None:
        atomic_write_text(out / "closed_loop.toml", config_to_toml(tuned_config(problem, result["best"])))
        atomic_write_text(out / "result.json", json.dumps(result, indent=2))
    return result


def _report(progress_fn, gen, best, mean, rollouts, t_start):
    if progress_fn is not None:
        progress_fn(gen, {"best": best, "mean": mean, "rollouts": rollouts, "elapsed_s": time.perf_counter() - t_start})




# ---------------------------------------------------------------- CMA-ES


def _cmaes_loop(problem: Problem, cfg: cma_mod.CMAESConfig, chunk: int, key, data, ckpt, fp, progress_fn, t_start):
    """The CMA-ES run of :func:`tune`: generation 0 is the initial mean's fitness, then
    ``generations`` of ``pop_size`` candidates in jitted chunks, checkpointed after each
    (evosax's state leaves, the key data, ripjax's best so far and the history)."""
    q = 8 * len(problem.devices)
    rows = -(-cfg.pop_size // q) * q
    f = problem.padded_fitness(rows)
    m, total = problem.m, cfg.generations
    compile_s = 0.0
    c_eval, dt = _compile(problem.evaluate, np.zeros((rows, problem.dim), np.float64), key=("eval", problem))
    compile_s += dt
    template = cma_mod.init(key, cfg, problem.dim)
    if data is not None:
        leaves, treedef = jax.tree_util.tree_flatten(template.es)
        es = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(data[f"es_{i}"]) for i in range(len(leaves))])
        state = cma_mod.CMAState(es=es, key=jax.random.wrap_key_data(jnp.asarray(data["key_data"])),
                                 generation=jnp.asarray(data["generation"]), best_z=jnp.asarray(data["best_z"]),
                                 best_fitness=jnp.asarray(data["best_fitness"]))  # fmt: skip
        hist = {k: list(np.asarray(data[f"hist_{k}"])) for k in ("best", "mean")}
        rollouts, compute_s, compile_prev = int(data["rollouts"]), float(data["compute_s"]), float(data["compile_s"])
        computed = int(data["computed"])
    else:
        t = time.perf_counter()
        _, fit0 = c_eval(_pad_rows(np.asarray(template.best_z)[None], rows))
        f0 = float(np.asarray(fit0)[0])
        compute_s = time.perf_counter() - t
        state = template._replace(best_fitness=jnp.asarray(f0))
        hist = {"best": [f0], "mean": [f0]}
        rollouts, computed, compile_prev = m, rows * m, 0.0

    def run_chunk(state, n_active):
        def body(s, i):
            def skip(s):
                nan = jnp.full((), jnp.nan)
                return s, {"best": nan, "mean": nan, "best_z": jnp.full((problem.dim,), jnp.nan)}

            return jax.lax.cond(i < n_active, lambda s: cma_mod.step(s, cfg, f), skip, s)

        return jax.lax.scan(body, state, jnp.arange(chunk))

    gen = int(state.generation)
    if gen < total:
        c_chunk, dt = _compile(run_chunk, state, np.int32(0), key=("cmaes_chunk", problem, cfg, chunk))
        compile_s += dt
    _report(progress_fn, gen, hist["best"][-1], hist["mean"][-1], rollouts, t_start)
    while gen < total:
        n_act = min(chunk, total - gen)
        t = time.perf_counter()
        state, rec = c_chunk(state, np.int32(n_act))
        rec = jax.block_until_ready(rec)
        compute_s += time.perf_counter() - t
        hist["best"] += [float(v) for v in np.asarray(rec["best"])[:n_act]]
        hist["mean"] += [float(v) for v in np.asarray(rec["mean"])[:n_act]]
        gen += n_act
        rollouts += n_act * cfg.pop_size * m
        computed += n_act * rows * m
        if ckpt is not None:
            leaves = jax.tree_util.tree_leaves(state.es)
            _save(ckpt, {**{f"es_{i}": np.asarray(v) for i, v in enumerate(leaves)},
                         "key_data": np.asarray(jax.random.key_data(state.key)), "generation": np.asarray(state.generation),
                         "best_z": np.asarray(state.best_z), "best_fitness": np.asarray(state.best_fitness),
                         "hist_best": np.array(hist["best"]), "hist_mean": np.array(hist["mean"]),
                         "computed": np.array(computed), "rollouts": np.array(rollouts), "compute_s": np.array(compute_s),
                         "compile_s": np.array(compile_prev + compile_s), "fingerprint": np.array(fp)})  # fmt: skip
        _report(progress_fn, gen, hist["best"][-1], hist["mean"][-1], rollouts, t_start)
    best_z, best_f = np.asarray(state.best_z), float(state.best_fitness)
    return best_z, best_f, hist, gen, rollouts, computed, compute_s, compile_s, compile_prev, rows, c_eval
