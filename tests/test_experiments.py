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
import sys
import warnings
from pathlib import Path

import pytest

from ripjax.data import shared_realdata_dir

ROOT = Path(__file__).resolve().parents[1]
EXP = ROOT / "experiments"
sys.path.insert(0, str(EXP))

import _results  # noqa: E402  (experiments/_results.py)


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
}
# quick runs that live with the tests of their subject
ELSEWHERE = {
    "identify_qube": "tests/test_identify.py (check_committed)",
    "identify_synthetic": "tests/test_identify.py (4 seeds, seed 0 against the committed JSON)",
    "tune_lqr_robust": "tests/test_tune_lqr_robust.py",
    "bench_env": "tests/test_env_experiments.py",
    "rl_es_swingup": "tests/test_env_experiments.py",
    "bench_riccati": "tests/test_riccati.py",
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
