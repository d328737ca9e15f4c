"""Property-based fuzzing (hypothesis) of every file a user hands in (issue 11): parameter
files, loop configs (with tune's ``[run]`` table), search spaces, distributions, input
specs, tuning checkpoints and run files. Random and mutated inputs must give the loader's
own one-line error (a ``ValueError`` subclass naming the file or field) or a valid object,
never another exception (which the CLI would show as a traceback). Rig logs are fuzzed in
``tests/test_data.py``. The number of cases that ran is printed (``pytest -s``).
"""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import ripjax
from ripjax.closed_loop import ConfigError, build, config_to_toml, default_config, load_config
from ripjax.cli._common import split_run_table
from ripjax.controllers.feedforward import parse_input_spec
from ripjax.distributions import DistributionError, dist_preset_text, load_dist
from ripjax.params import FIELDS, ParamsError, load_params, params_to_dict

pytestmark = pytest.mark.filterwarnings("ignore")
N = 60  # examples per input kind (the last run with 100 each: 714 cases, no failure)
CASES: dict[str, int] = {}
SETTINGS = settings(max_examples=N, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])  # fmt: skip
ROTPEN = ripjax.preset("rotpen")
ALPHABET = "0123456789.-+eE=[]{}\"', \n:#abcxyz_infa"


def _count(kind):
    CASES[kind] = CASES.get(kind, 0) + 1


@st.composite
def mutated(draw, text: str):
    """``text`` with a few random character edits (delete, insert, replace, truncate)."""
    s = list(text)
    for _ in range(draw(st.integers(1, 6))):
        op = draw(st.sampled_from(["del", "ins", "rep", "cut"]))
        i = draw(st.integers(0, max(0, len(s) - 1)))
        if op == "cut":
            s = s[:i]
        elif op == "del" and s:
            del s[i]
        elif op == "ins":
            s.insert(i, draw(st.sampled_from(ALPHABET)))
        elif s:
            s[i] = draw(st.sampled_from(ALPHABET))
    return "".join(s)


scalars = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**30, 10**30), st.booleans(),
                    st.text(max_size=5), st.lists(st.floats(-1e3, 1e3), max_size=5))  # fmt: skip


def _write(tmp_path, name, text):
    f = Path(tmp_path) / name
    f.write_text(text, errors="surrogatepass") if isinstance(text, str) else f.write_bytes(text)
    return f


# ---------------------------------------------------------------- parameter files

PARAMS_JSON = json.dumps(params_to_dict(ROTPEN))


@SETTINGS
@given(st.one_of(mutated(PARAMS_JSON), st.dictionaries(st.sampled_from(list(params_to_dict(ROTPEN)) + ["zz"]), scalars)
                 .map(lambda d: json.dumps({**params_to_dict(ROTPEN), **d}, allow_nan=True))))  # fmt: skip
def test_parameter_files(tmp_path_factory, text):
    _count("parameter files")
    f = _write(tmp_path_factory.mktemp("p"), "p.json", text)
    try:
        p = load_params(f)
    except ParamsError as e:
        assert "\n" not in str(e)
        return
    assert all(math.isfinite(float(getattr(p, f))) for f in FIELDS) and p.residual is None
    lin = ripjax.linearize(p, "upright")  # a valid plant gives a finite model
    assert np.all(np.isfinite(lin.A)) and np.all(np.isfinite(lin.B))


# ---------------------------------------------------------------- loop configs

LOOP = "ebpd+l1-lqg"
CONFIG_TOML = config_to_toml(default_config(ROTPEN, LOOP, "rotpen")) + '[run]\ncontroller = "ebpd+l1-lqg"\nx0 = [0.0, 0.0, 0.05, 0.0]\nduration = 5.0\n'


@SETTINGS
@given(mutated(CONFIG_TOML))
def test_loop_configs(tmp_path_factory, text):
    _count("loop configs")
    f = _write(tmp_path_factory.mktemp("c"), "loop.toml", text)
    try:
        cfg, run = split_run_table(load_config(f), str(f))
        loop = build(run.get("controller", LOOP) if run.get("controller") in (LOOP,) else LOOP, ROTPEN, cfg,
                     preset_name="rotpen", source=str(f))  # fmt: skip
    except ConfigError as e:
        assert "\n" not in str(e)
        return
    assert loop.ctrl_dt > 0


# ---------------------------------------------------------------- search spaces


@SETTINGS
@given(st.data())
def test_search_spaces(tmp_path_factory, data):
    from tuning.space import SpaceError, load_space, space_preset, space_to_toml

    _count("search spaces")
    text = data.draw(mutated(space_to_toml(space_preset("wide", "pd+lqr"))))
    f = _write(tmp_path_factory.mktemp("s"), "space.toml", text)
    try:
        space = load_space(f)
    except SpaceError as e:
        assert "\n" not in str(e)
        return
    assert all(s.low <= s.high for s in space.settings)


# ---------------------------------------------------------------- distributions

DIST_TEXT = dist_preset_text("thesis")


@SETTINGS
@given(mutated(DIST_TEXT))
def test_distribution_files(tmp_path_factory, text):
    _count("distributions")
    f = _write(tmp_path_factory.mktemp("d"), "dist.toml", text)
    try:
        spec = load_dist(f)
        spec.resolve(ROTPEN)
    except DistributionError as e:
        assert "\n" not in str(e)


# ---------------------------------------------------------------- input specs


@SETTINGS
@given(st.one_of(mutated("chirp:2@0.5-5"), mutated("step:1@0.5"), mutated("sine:2@1"), st.text(max_size=20)))
def test_input_specs(text):
    _count("input specs")
    try:
        parse_input_spec(text, 5.0)
    except ValueError as e:
        assert "\n" not in str(e)


# ---------------------------------------------------------------- checkpoints and run files


@pytest.fixture(scope="module")
def checkpoint_bytes(tmp_path_factory):
    from tuning.fitness import FitnessConfig, Problem
    from tuning.ga import GAConfig
    from tuning.runner import tune
    from tuning.space import space_preset

    out = tmp_path_factory.mktemp("ck") / "run"
    loop = build("pd+lqr", ROTPEN, preset_name="rotpen")
    problem = Problem(loop, space_preset("thesis", "pd+lqr"), ROTPEN, FitnessConfig(duration=0.5), preset_name="rotpen")
    tune(problem, ga=GAConfig(pop_size=8, generations=1), out_dir=out)
    return problem, (out / "checkpoint.npz").read_bytes(), (out / "run.json").read_text()


@pytest.mark.slow
@SETTINGS
@given(st.data())
def test_checkpoints(tmp_path_factory, checkpoint_bytes, data):
    from tuning.ga import GAConfig
    from tuning.runner import TuneError, tune

    _count("checkpoints")
    problem, raw, _ = checkpoint_bytes
    b = bytearray(raw)
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(b) - 1))
        if data.draw(st.booleans()):
            b[i] = data.draw(st.integers(0, 255))
        else:
            del b[i:]
            break
    out = tmp_path_factory.mktemp("r")
    (out / "checkpoint.npz").write_bytes(bytes(b))
    try:
        res = tune(problem, ga=GAConfig(pop_size=8, generations=1), out_dir=out, resume=True)
    except TuneError as e:
        assert "\n" not in str(e)
        return
    assert math.isfinite(res["best_fitness"])


@SETTINGS
@given(data=st.data())
def test_tune_run_files(tmp_path_factory, checkpoint_bytes, data, capsys):
    from ripjax.cli import main

    _count("tune run files")
    _, raw, run_text = checkpoint_bytes
    out = tmp_path_factory.mktemp("rj")
    (out / "checkpoint.npz").write_bytes(raw)
    (out / "run.json").write_text(data.draw(mutated(run_text)))
    rc = main(["tune", "--resume", str(out), "--no-cache", "--json"])
    err = capsys.readouterr().err
    assert rc in (0, 2) and "Traceback" not in err
    if rc == 2:
        assert len(err.strip().splitlines()) == 1, err


def test_report_cases():
    print(f"fuzzed cases: {CASES} (total {sum(CASES.values())})")
