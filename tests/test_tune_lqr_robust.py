"""experiments/tune_lqr_robust.py in its quick mode: its default and tuned scores, recomputed
here from loops built the ordinary way (python-control designs, ``build``) and plain rollouts."""

import importlib.util
import json
from pathlib import Path

import jax
import numpy as np

import ripjax
from ripjax.closed_loop import build
from ripjax.engine import simulate
from tuning.space import tuned_config

ROOT = Path(__file__).resolve().parent.parent


def _load():
    spec = importlib.util.spec_from_file_location("tune_lqr_robust", ROOT / "experiments" / "tune_lqr_robust.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _robust_fitness(loop, prob):
    """Mean over the problem's scenarios of IAE(alpha) + pi T [not success] + pi T [diverged]."""
    rc = prob.rollout_cfg
    met = jax.vmap(lambda p, x: simulate(rc, loop.controller, p, loop.gains, x, None, loop.sensor).metrics)(
        prob.plants, prob.x0s)
    t = prob.cfg.duration
    j = np.asarray(met.iae_alpha) + np.pi * t * (~np.asarray(met.success)) + np.pi * t * np.asarray(met.diverged)
    return float(j.mean())


def test_quick_mode_scores_match_loops_built_with_python_control(tmp_path):
    mod = _load()
    res = mod.main(["--quick", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "tune_lqr_robust.json").read_text())
    assert saved["summary"] == res["summary"] and saved["quick"]
    tuned, default, z0, loop = mod.problems(res["robust"], res["duration_s"])
    plant = ripjax.preset(mod.PRESET)
    assert np.isclose(_robust_fitness(loop, tuned), res["default"]["fitness"], rtol=1e-9, atol=0)
    for method in ("cmaes", "ga"):
        run = res["runs"][method][0]
        cfg = tuned_config(loop.config, run["best"])
        mine = build(mod.CONTROLLER, plant, cfg, preset_name=mod.PRESET)
        assert np.isclose(_robust_fitness(mine, tuned), run["fitness"], rtol=1e-6, atol=0), method
        assert run["rollouts"] == res["summary"][method]["rollouts"]
