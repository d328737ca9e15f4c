"""Every experiment script runs in its ``--quick`` mode, and the numbers committed under
``docs/results`` are the ones the script produces (issue 11, defect 12).

A quick mode recomputes a part of the full run exactly (one preset, one loop, the first
generations of the same GA, the committed best re-scored; see each script's docstring)
and compares it with the committed JSON through ``experiments/_results.py``'s
``differences``; it returns 1 when a number differs. The full runs are what the docs
quote; their timings are not compared.
"""

import importlib.util
import json

import numpy as np
import sys
import warnings
from pathlib import Path

import pytest

from ripjax.data import shared_realdata_dir

ROOT = Path(__file__).resolve().parents[1]
EXP = ROOT / "experiments"
sys.path.insert(0, str(EXP))

import _results  # noqa: E402  (experiments/_results.py)

pytestmark = pytest.mark.slow  # the whole module is left out of the quick tier


def _load(name):
    spec = importlib.util.spec_from_file_location(name, EXP / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    with warnings.catch_warnings():  # scripts that ask for host devices: too late inside the suite
        warnings.simplefilter("ignore")
        spec.loader.exec_module(mod)
    return mod


# script: files its quick mode writes under --out
QUICK = {
    "exp1_natural_dynamics": ["exp1_natural_dynamics.json", "exp1_qube2_responses.png"],
    "exp2_alqg_vs_lqg": ["exp2_alqg_vs_lqg.json"],
    "exp3_swingup_pd_vs_ebpd": ["exp3_swingup_pd_vs_ebpd.json"],
    "exp4_ga_convergence": ["exp4_ga_convergence_quick.json"],
    "exp5_requirements": ["exp5_requirements.json"],
    "l1_vs_lqg_masses": ["l1_vs_lqg_masses.json", "l1_vs_lqg_masses.md"],
    "robustness_thesis_question": ["robustness_thesis_question.md"],
    "tune_thesis_protocol": [],
    "thesis_errata_compare": ["thesis_errata_side_by_side.md"],
    "realdata_summary": ["realdata_summary.json"],
    "identify_robust": ["identify_robust_quick.json"],
    "leaderboard": ["leaderboard_quick.json", "leaderboard_quick.md"],
}
# quick runs that live with the tests of their subject
ELSEWHERE = {
    "identify_qube": "tests/test_identify.py (check_committed)",
    "identify_synthetic": "tests/test_identify.py (6 seeds recomputed, seed 0 against the committed JSON)",
    "identify_ladder": "tests/test_identify.py (quick mode; the committed selection is DEFAULT_FIT)",
    "identify_multistart": "tests/test_identify.py (quick mode; the committed best converged)",
    "identify_graybox": "tests/test_identify_graybox.py (quick mode; the committed plant file and markdown are the JSON's)",
    "identify_units": "tests/test_identify.py (quick mode; the committed fits converged, the qube2-units preset is theirs)",
    "tune_lqr_robust": "tests/test_tune_lqr_robust.py",
    "bench_env": "tests/test_env_experiments.py",
    "rl_es_swingup": "tests/test_env_experiments.py",
    "rl_ppo_qube2": "tests/test_train_ppo.py (quick mode: the committed policy re-scored on the first 64 plants)",
    "bench_riccati": "tests/test_riccati.py",
    "trajopt_min_time": "tests/test_trajopt.py (quick mode: rotpen against the committed numbers)",
    "compare_tuners": "tests/test_compare_tuners.py (problem (a) quick, the committed (a) GA seed 0 and targets)",
}
# not yet run by the suite (said here so that the check below stays strict for new scripts)
NOT_YET: dict[str, str] = {}
NEEDS_DATA = {"realdata_summary"}


@pytest.mark.parametrize("name", sorted(QUICK))
def test_quick_mode_reproduces_the_committed_numbers(name, tmp_path, capsys):
    if name in NEEDS_DATA and shared_realdata_dir() is None:
        pytest.skip("../shared/realdata is not here")
    rc = _load(name).main(["--quick", "--out", str(tmp_path)])
    text = capsys.readouterr().out
    assert rc == 0, text[-2000:]
    for f in QUICK[name]:
        assert (tmp_path / f).stat().st_size > 0, f


def test_every_experiment_has_a_quick_run_in_the_suite():
    scripts = {p.stem for p in EXP.glob("*.py") if not p.stem.startswith("_")}
    benchmarks = {s for s in scripts if s.startswith("bench_") and s not in ELSEWHERE}  # timings: nothing to check
    untested = scripts - set(QUICK) - set(ELSEWHERE) - set(NOT_YET) - benchmarks - {"thesis_appendix"}
    assert not untested, f"experiments without a quick run in the suite: {sorted(untested)}"


def test_quick_refuses_to_write_into_docs_results():
    with pytest.raises(SystemExit, match="--quick writes a partial run"):
        _load("exp1_natural_dynamics").main(["--quick"])


def test_differences_finds_every_kind_of_change():
    saved = json.loads((ROOT / "docs/results/exp5_requirements.json").read_text())
    fresh = {"swingup_2s": {"rotpen energy+lqg": dict(saved["swingup_2s"]["rotpen energy+lqg"])}}
    assert _results.differences(fresh, saved) == []
    row = fresh["swingup_2s"]["rotpen energy+lqg"]
    for key, value in (("swingup_time_s", row["swingup_time_s"] * (1 + 1e-6)), ("pass", not row["pass"]),
                       ("swingup_time_s", None), ("start", "x(0) = 1"), ("extra", 1.0)):  # fmt: skip
        changed = {"swingup_2s": {"rotpen energy+lqg": {**row, key: value}}}
        d = _results.differences(changed, saved)
        assert len(d) == 1 and f"rotpen energy+lqg/{key}" in d[0], (key, d)
    assert _results.differences({"a": [1.0, 2.0]}, {"a": [1.0]}) != []
    assert _results.differences({"a": float("inf")}, {"a": 1e308}) != []
    assert _results.differences({"a": 1.0, "wall_s": 3.0}, {"a": 1.0, "wall_s": 9.0}) == []  # timings not compared


def test_counts_are_compared_exactly_whatever_the_tolerance():
    assert _results.differences({"n": 117}, {"n": 116}, rtol=0.5) != []
    assert _results.differences({"x": 1.1}, {"x": 1.0}, rtol=0.5) == []


def test_report_is_exact_on_the_committing_platform_and_loose_only_where_asked(capsys):
    here = _results.platform()
    assert here["isa"] != "" and set(here) == {"blas", "isa"}
    saved = {"x": 1.0, "ok": True, "n": 3, "platform": here}
    nudged = {"x": 1.0 + 1e-3, "ok": True, "n": 3}
    # committed here: a 1e-3 change is a difference, with or without the other-platform tolerance
    assert _results.report("t", nudged, saved) == 1
    assert _results.report("t", nudged, saved, other_platform_rtol=5e-2) == 1
    # committed on another platform (or an unrecorded one): the tolerance applies, where asked only
    for there in ({**here, "blas": "SkylakeX"}, None):
        other = {k: v for k, v in {**saved, "platform": there}.items() if v is not None}
        assert _results.report("t", nudged, other, other_platform_rtol=5e-2) == 0
        assert _results.report("t", nudged, other) == 1
        assert _results.report("t", {**nudged, "x": 1.1}, other, other_platform_rtol=5e-2) == 1
        assert _results.report("t", {**nudged, "ok": False}, other, other_platform_rtol=5e-2) == 1  # flags exactly
        assert _results.report("t", {**nudged, "n": 4}, other, other_platform_rtol=5e-2) == 1  # counts exactly
    assert "numbers compared to rtol 0.05" in capsys.readouterr().out


def test_written_results_record_their_platform(tmp_path):
    _results.write_results("t", {"x": 1.0}, "x = 1\n", tmp_path)
    assert json.loads((tmp_path / "t.json").read_text()) == {"x": 1.0, "platform": _results.platform()}


def _mass_grid_rows(text):
    """(preset, controller) -> 'rate % [lo, hi]' from l1_vs_lqg_masses.md's table."""
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 6 and cells[2].endswith(")") and "%" in cells[2]:
            rate = cells[2].split("%")[0]
            lo, hi = (c.strip(" %") for c in cells[3].strip("[]").split(","))
            rows[cells[0], cells[1]] = f"{rate} % [{lo}, {hi}]"
    return rows


def test_controllers_md_quotes_the_committed_mass_grid():
    rows = _mass_grid_rows((ROOT / "docs/results/l1_vs_lqg_masses.md").read_text())
    assert len(rows) == 6
    doc = (ROOT / "docs/controllers.md").read_text()
    for preset in ("qube2", "rotpen"):
        line = next(ln for ln in doc.splitlines() if ln.startswith(f"| {preset} ") and "% [" in ln)
        quoted = [r for (p, _), r in rows.items() if p == preset]  # lqg, l1-lqg gradient, l1-lqg pwc
        assert len(quoted) == 3 and all(q in line.replace("**", "") for q in quoted), (preset, quoted, line)


def test_exp2_draws_the_success_maps_of_the_committed_grid(tmp_path):
    """The full run's last step (not in its quick mode): it once failed on every full run."""
    maps = _load("exp2_alqg_vs_lqg").success_maps(tmp_path)
    assert sorted(maps) == ["qube2 L1-LQG", "qube2 LQG", "rotpen L1-LQG", "rotpen LQG"]
    grid = json.loads((ROOT / "docs/results/l1_vs_lqg_masses.json").read_text())["qube2"]
    pp = grid["l1-lqg (gradient, thesis Γ = 1.5)"]["per_plant"]
    share = np.mean(np.asarray(pp["success"], float))  # recomputed from the per-plant flags
    assert f"({share:.1%} of {len(pp['success'])})" in maps["qube2 L1-LQG"]
    for v in maps.values():
        assert (tmp_path / v.split()[0]).stat().st_size > 0
