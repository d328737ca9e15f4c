"""ripjax.data: loading rig logs.

Round trips: a synthetic trajectory (known in closed form, in ripjax's convention) is
written in another convention (degrees, upright zero, flipped signs, wrapped angles, no
time column, other column names) by the test's own writers (np.savetxt / np.savez /
pyarrow / scipy.io.savemat) and must load back to 1e-12. Errors must name file, column and
row. Fuzzed CSV text gives a LogError or a valid Log, nothing else. The shared real-rig
logs (skipped when absent) are checked against the facts in their SOURCE.md.
"""

import atexit
import itertools
import math
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import scipy.io
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import ripjax
from ripjax.data import (
    Log,
    LogError,
    estimate_velocity,
    load_log,
    load_qube1_balance,
    load_qube2_swingup,
    log_from_arrays,
    shared_realdata_dir,
)

DT = 0.002
N = 400


def synthetic():
    """theta spins past 2 pi, alpha makes several turns from 0.3 rad; closed-form rates."""
    t = DT * np.arange(N)
    theta = 2.0 * np.sin(3.0 * t) + 9.0 * t
    theta_dot = 6.0 * np.cos(3.0 * t) + 9.0
    alpha = 0.3 + 25.0 * t + 0.8 * np.sin(11.0 * t)
    alpha_dot = 25.0 + 8.8 * np.cos(11.0 * t)
    voltage = 5.0 * np.sin(7.0 * t) - 1.0
    return dict(t=t, theta=theta, alpha=alpha, voltage=voltage, theta_dot=theta_dot, alpha_dot=alpha_dot)


def wrap_pi(x):
    return (x + np.pi) % (2 * np.pi) - np.pi


def to_file_convention(sig, *, deg, up, signs, wrapped):
    """Invert load_log's mapping: what a rig in that convention would have logged."""
    s_th, s_al, s_v = signs
    th = sig["theta"] / s_th
    a = (sig["alpha"] - (np.pi if up else 0.0)) / s_al
    if wrapped:
        th, a = wrap_pi(th), wrap_pi(a)
    k = 180.0 / np.pi if deg else 1.0
    return dict(
        t=sig["t"],
        theta=k * th,
        alpha=k * a,
        voltage=sig["voltage"] / s_v,
        theta_dot=k * sig["theta_dot"] / s_th,
        alpha_dot=k * sig["alpha_dot"] / s_al,
    )


def write(path: Path, cols: dict, fmt: str, *, mat_struct=False, spaces=False):
    names = list(cols)
    if fmt == "csv":
        sep = ", " if spaces else ","
        data = np.column_stack([cols[k] for k in names])
        np.savetxt(path, data, delimiter=sep, header=sep.join(names), comments="", fmt="%.17g")
    elif fmt == "npz":
        np.savez(path, **cols)
    elif fmt == "parquet":
        pq.write_table(pa.table({k: np.asarray(v) for k, v in cols.items()}), path)
    elif fmt == "mat":
        scipy.io.savemat(path, {"log": cols} if mat_struct else cols)
    return path


SUFFIX = {"csv": ".csv", "npz": ".npz", "parquet": ".parquet", "mat": ".mat"}
RENAME = {"t": "time_s", "theta": "arm", "alpha": "pend", "voltage": "u", "theta_dot": "arm_rate",
          "alpha_dot": "pend_rate"}
CASES = list(itertools.product([False, True], [False, True], [(1, 1, 1), (-1, -1, -1), (1, -1, -1)],
                               [False, True], [False, True], [False, True]))


# every convention through CSV (the format ripjax parses itself), a spread of them through the others
ROUND_TRIPS = [("csv", *c) for c in CASES] + [(f, *c) for f in ("npz", "parquet", "mat") for c in CASES[::5]]


@pytest.mark.parametrize("fmt,deg,up,signs,wrapped,use_dt,renamed", ROUND_TRIPS)
def test_round_trip_recovers_the_trajectory(tmp_path, fmt, deg, up, signs, wrapped, use_dt, renamed):
    sig = synthetic()
    cols = to_file_convention(sig, deg=deg, up=up, signs=signs, wrapped=wrapped)
    if use_dt:
        del cols["t"]
    if renamed:
        cols = {RENAME[k]: v for k, v in cols.items()}
    cols["mode"] = np.arange(N) % 3  # an extra column, kept as it is
    path = write(tmp_path / ("log" + SUFFIX[fmt]), cols, fmt, mat_struct=renamed, spaces=deg)
    kw = dict(sign_theta=signs[0], sign_alpha=signs[1], sign_voltage=signs[2])
    if deg:
        kw["angle_unit"] = "deg"
    if up:
        kw["alpha_zero"] = "up"
    if use_dt:
        kw["dt"] = DT
    if renamed:
        kw["columns"] = {k: v for k, v in RENAME.items() if not (use_dt and k == "t")}
    log = load_log(path, **kw)
    assert isinstance(log, Log) and log.n == N and log.source == path.name
    for key in ("t", "theta", "alpha", "voltage", "theta_dot", "alpha_dot"):
        np.testing.assert_allclose(getattr(log, key), sig[key], rtol=0, atol=1e-12, err_msg=key)
    np.testing.assert_array_equal(log.extra["mode"], np.arange(N) % 3)
    assert set(log.extra) == {"mode"}
    assert log.dt == pytest.approx(DT, rel=1e-12) and log.duration == pytest.approx((N - 1) * DT)


def test_plain_si_csv_loads_with_no_option(tmp_path):
    sig = synthetic()
    path = write(tmp_path / "run.csv", {k: sig[k] for k in ("t", "theta", "alpha", "voltage")}, "csv")
    log = load_log(path)
    np.testing.assert_array_equal(log.alpha, sig["alpha"])  # no shift, no unwrap needed: exact
    np.testing.assert_array_equal(log.voltage, sig["voltage"])
    assert log.theta_dot is None and log.alpha_dot is None and log.extra == {}


def test_wrapped_false_keeps_jumps_and_true_unwraps(tmp_path):
    sig = synthetic()
    cols = to_file_convention(sig, deg=False, up=False, signs=(1, 1, 1), wrapped=True)
    path = write(tmp_path / "w.npz", cols, "npz")
    kept = load_log(path, wrapped=False)
    np.testing.assert_array_equal(kept.alpha, cols["alpha"])  # alpha[0] = 0.3: no shift either
    assert np.abs(np.diff(kept.alpha)).max() > np.pi
    np.testing.assert_allclose(load_log(path, wrapped=True).alpha, sig["alpha"], atol=1e-12)


@pytest.mark.parametrize("a0", [-np.pi + 1e-3, 0.0, np.pi, 2.5])
@pytest.mark.parametrize("offset_turns", [-2, 1, 3])
def test_alpha_start_shifted_into_minus_pi_pi(tmp_path, a0, offset_turns):
    t = DT * np.arange(10)
    alpha = a0 + 2 * np.pi * offset_turns + 0.1 * t
    path = write(tmp_path / "a.csv", dict(t=t, theta=0 * t, alpha=alpha, voltage=0 * t), "csv")
    log = load_log(path)
    assert -np.pi < log.alpha[0] <= np.pi
    np.testing.assert_allclose(log.alpha, a0 + 0.1 * t, atol=1e-12)


def test_mat_struct_and_column_vectors(tmp_path):
    sig = synthetic()
    cols = {k: sig[k].reshape(-1, 1) for k in ("t", "theta", "alpha", "voltage")}  # MATLAB N x 1
    scipy.io.savemat(tmp_path / "s.mat", {"run": {k: v for k, v in cols.items()}})
    scipy.io.savemat(tmp_path / "v.mat", {**cols, "Ts": DT, "note": "bench 3"})
    for f in ("s.mat", "v.mat"):
        log = load_log(tmp_path / f)
        np.testing.assert_allclose(log.alpha, sig["alpha"], atol=1e-12)
    assert set(load_log(tmp_path / "v.mat").extra) == set()  # a scalar and a string are not samples


def test_format_argument_overrides_suffix(tmp_path):
    sig = synthetic()
    p = tmp_path / "run.log"
    np.savez(tmp_path / "x.npz", **{k: sig[k] for k in ("t", "theta", "alpha", "voltage")})
    (tmp_path / "x.npz").rename(p)
    assert load_log(p, format="npz").n == N
    with pytest.raises(LogError, match=r"run\.log: cannot tell the format"):
        load_log(p)


# ---------------------------------------------------------------------------------------------
# errors: one line, naming file, column and row


def one_line(excinfo):
    msg = str(excinfo.value)
    assert "\n" not in msg and "Traceback" not in msg
    return msg


def csv_text(tmp_path, text, name="bad.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


GOOD = "t,theta,alpha,voltage\n0,0,0,0\n0.002,0.1,0.2,1\n0.004,0.2,0.3,2\n0.006,0.3,0.4,3\n"


@pytest.mark.parametrize(
    "text,kw,pattern",
    [
        (GOOD.replace("voltage", "volts"), {}, r"bad\.csv: no column 'voltage'; columns found: t, theta, alpha, volts"),
        (GOOD, {"columns": {"alpha": "pend"}}, r"bad\.csv: no column 'pend' \(for alpha\); columns found: t, theta"),
        (GOOD.replace("0.004,", "0.002,"), {}, r"bad\.csv: column 't', row 2 \(line 4\): duplicated time"),
        (GOOD.replace("0.004,", "0.001,"), {}, r"bad\.csv: column 't', row 2 \(line 4\): time decreases"),
        (GOOD.replace("0.2,0.3", "0.2,nan"), {}, r"bad\.csv: column 'alpha', row 2 \(line 4\): value nan is not finite"),
        (GOOD.replace(",3\n", ",inf\n"), {}, r"bad\.csv: column 'voltage', row 3 \(line 5\): value inf is not finite"),
        (GOOD.replace("0.1,0.2", "0.1,x7"), {}, r"bad\.csv: column 'alpha', row 1 \(line 3\): not a number: 'x7'"),
        (GOOD.replace("0.1,0.2,1", "0.1,0.2"), {}, r"bad\.csv: row 1 \(line 3\): 3 fields, the header has 4"),
        (GOOD, {"min_duration": 1.0}, r"bad\.csv: log too short: 0\.006 s \(4 samples\), min_duration is 1 s"),
        ("t,theta,alpha,voltage\n0,0,0,0\n", {}, r"bad\.csv: log too short: 1 sample\(s\)"),
        ("", {}, r"bad\.csv: empty file"),
        ("t,theta,t,voltage\n", {}, r"bad\.csv: line 1: column name\(s\) t repeated"),
        (GOOD, {"time_column": None}, r"bad\.csv: no time: give time_column"),
        (GOOD, {"angle_unit": "grad"}, r"bad\.csv: angle_unit must be one of rad, deg, got 'grad'"),
        (GOOD, {"alpha_zero": "top"}, r"bad\.csv: alpha_zero must be one of down, up, got 'top'"),
        (GOOD, {"sign_alpha": 2}, r"bad\.csv: sign_alpha must be 1 or -1, got 2"),
        (GOOD, {"sign_theta": True}, r"bad\.csv: sign_theta must be 1 or -1, got True"),
        (GOOD, {"dt": -0.002}, r"bad\.csv: dt must be a finite number > 0 \[s\], got -0.002"),
        (GOOD, {"wrapped": "auto"}, r"bad\.csv: wrapped must be None \(detect\), True or False, got 'auto'"),
        (GOOD, {"min_duration": float("nan")}, r"bad\.csv: min_duration must be a finite number >= 0"),
        (GOOD, {"columns": {"pwm": "u"}}, r"bad\.csv: columns: unknown name 'pwm'; allowed: t, theta, alpha"),
        (GOOD, {"columns": {"theta": "x", "alpha": "x"}}, r"bad\.csv: columns map both 'theta' and 'alpha' to"),
        (GOOD.replace(",", ";"), {}, r"bad\.csv: no column 't'; columns found: t;theta;alpha;voltage "
                                     r"\(columns must be separated by ','\)"),
        (GOOD, {"format": "xlsx"}, r"bad\.csv: unknown format 'xlsx'; allowed: csv, npz, parquet, mat"),
    ],
)
def test_csv_errors_name_file_column_row(tmp_path, text, kw, pattern):
    with pytest.raises(LogError, match=pattern) as e:
        load_log(csv_text(tmp_path, text), **kw)
    one_line(e)


def test_trailing_commas_and_comments_are_accepted(tmp_path):
    text = "# bench 3, 2026-12-14\n" + GOOD.replace("\n", ",\n") + "\n\n"
    log = load_log(csv_text(tmp_path, text))
    np.testing.assert_array_equal(log.voltage, [0, 1, 2, 3])
    assert log.extra == {}


def test_renamed_column_is_named_in_errors(tmp_path):
    p = csv_text(tmp_path, "time,a,b,u\n0,0,0,0\n0.1,0,nan,0\n")
    with pytest.raises(LogError, match=r"bad\.csv: column 'b' \(alpha\), row 1 \(line 3\): value nan") as e:
        load_log(p, columns={"t": "time", "theta": "a", "alpha": "b", "voltage": "u"})
    one_line(e)


def test_npz_unequal_lengths_bad_shape_and_nan_row(tmp_path):
    sig = synthetic()
    cols = {k: sig[k] for k in ("t", "theta", "alpha", "voltage")}
    np.savez(tmp_path / "short.npz", **{**cols, "voltage": sig["voltage"][:-3]})
    with pytest.raises(LogError, match=rf"short\.npz: columns have unequal lengths \(.*voltage: {N - 3}") as e:
        load_log(tmp_path / "short.npz")
    one_line(e)
    np.savez(tmp_path / "shape.npz", **{**cols, "theta": np.zeros((N, 2))})
    with pytest.raises(LogError, match=r"shape\.npz: column 'theta' has shape \(400, 2\), expected 1-D"):
        load_log(tmp_path / "shape.npz")
    alpha = sig["alpha"].copy()
    alpha[123] = np.nan
    np.savez(tmp_path / "nan.npz", **{**cols, "alpha": alpha})
    with pytest.raises(LogError, match=r"nan\.npz: column 'alpha', row 123: value nan is not finite"):
        load_log(tmp_path / "nan.npz")
    np.savez(tmp_path / "txt.npz", **{**cols, "theta": np.array(["a"] * N)})
    with pytest.raises(LogError, match=r"txt\.npz: column 'theta' is not real numbers"):
        load_log(tmp_path / "txt.npz")


def test_parquet_null_is_reported_with_its_row(tmp_path):
    sig = synthetic()
    theta = pa.array([None if i == 7 else v for i, v in enumerate(sig["theta"])], type=pa.float64())
    table = pa.table({"t": sig["t"], "theta": theta, "alpha": sig["alpha"], "voltage": sig["voltage"]})
    pq.write_table(table, tmp_path / "null.parquet")
    with pytest.raises(LogError, match=r"null\.parquet: column 'theta', row 7: value nan is not finite"):
        load_log(tmp_path / "null.parquet")


@pytest.mark.parametrize("suffix", [".csv", ".npz", ".parquet", ".mat"])
def test_corrupt_files_are_one_line_errors(tmp_path, suffix):
    p = tmp_path / ("corrupt" + suffix)
    p.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(LogError, match=rf"corrupt\{suffix}: ") as e:
        load_log(p)
    one_line(e)


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(LogError, match=r"nope\.csv: no such file"):
        load_log(tmp_path / "nope.csv")
    (tmp_path / "d.csv").mkdir()
    with pytest.raises(LogError, match=r"d\.csv: is a folder"):
        load_log(tmp_path / "d.csv")


def test_matlab_v73_is_refused_with_the_reason(tmp_path):
    p = tmp_path / "v73.mat"  # a v7.3 file is HDF5 with a MATLAB header: scipy refuses it
    header = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024 HDF5 schema 1.00 ."
    p.write_bytes(header.ljust(116, b" ") + b"\x00" * 8 + b"\x00\x02IM" + b"\x00" * 512)
    with pytest.raises(LogError, match=r"v73\.mat: ") as e:
        load_log(p)
    one_line(e)


# ---------------------------------------------------------------------------------------------
# Log methods


def test_segment_and_split():
    sig = synthetic()
    log = log_from_arrays(sig["t"], sig["theta"], sig["alpha"], sig["voltage"], extra={"m": np.arange(N)})
    seg = log.segment(10, 60)
    assert seg.n == 50 and seg.t[0] == sig["t"][10] and seg.extra["m"][0] == 10 and seg.theta_dot is None
    parts = log.split(100, 99)  # windows sharing their end sample
    assert [p.n for p in parts] == [100] * 4 and parts[1].t[0] == parts[0].t[-1]
    assert len(log.split(150)) == 2
    with pytest.raises(LogError, match=r"arrays: segment\(5, 6\) must satisfy"):
        log.segment(5, 6)
    with pytest.raises(LogError, match=r"split size 401 exceeds the log's 400 samples"):
        log.split(401)


def test_log_from_arrays_checks_like_a_file():
    t = np.array([0.0, 1.0, 1.0])
    with pytest.raises(LogError, match=r"sim: column 't', row 2: duplicated time"):
        log_from_arrays(t, t, t, t, source="sim")
    with pytest.raises(LogError, match=r"sim: extra column 'x' has shape \(2,\), expected \(3,\)"):
        log_from_arrays([0, 1, 2], [0] * 3, [0] * 3, [0] * 3, extra={"x": [1, 2]}, source="sim")


# ---------------------------------------------------------------------------------------------
# fuzzing: mutated CSV text -> LogError or a valid Log


def check_valid(log):
    assert isinstance(log, Log) and log.n >= 2
    for a in (log.t, log.theta, log.alpha, log.voltage):
        assert a.shape == (log.n,) and a.dtype == np.float64 and np.isfinite(a).all()
    assert (np.diff(log.t) > 0).all() and -np.pi < log.alpha[0] <= np.pi


def mutate(text: str, ops) -> str:
    for kind, pos, payload in ops:
        pos = pos % (len(text) + 1)
        if kind == "insert":
            text = text[:pos] + payload + text[pos:]
        elif kind == "delete":
            text = text[:pos] + text[pos + len(payload) + 1:]
        elif kind == "replace":
            text = text[:pos] + payload + text[pos + len(payload):]
        elif kind == "dup_line":
            lines = text.splitlines(keepends=True)
            if lines:
                j = pos % len(lines)
                lines.insert(j, lines[j])
            text = "".join(lines)
        elif kind == "truncate":
            text = text[:pos]
    return text


_TOKENS = st.sampled_from([",", " ", "\n", '"', "#", "nan", "inf", "-", "e", "1e999", "0x1", "t", "alpha",
                           "\r", "\t", ";", "\x00", "é", ",,", "theta_dot", "1_0", "  ", "-0"])
_PAYLOAD = st.one_of(st.text(max_size=6), _TOKENS, st.lists(_TOKENS, max_size=4).map("".join))
_OPS = st.lists(st.tuples(st.sampled_from(["insert", "delete", "replace", "dup_line", "truncate"]),
                          st.integers(0, 10_000), _PAYLOAD), min_size=1, max_size=5)
_FUZZ_BASE = "t, theta, alpha, voltage, theta_dot\n" + "".join(
    f"{0.002 * k:.3f}, {0.01 * k:.4f}, {3.0 - 0.7 * k:.4f}, {math.sin(k):.5f}, {k % 5}\n" for k in range(12)
)
_FUZZ_DIR = Path(tempfile.mkdtemp(prefix="ripjax_fuzz_"))  # hypothesis reuses it across examples
atexit.register(shutil.rmtree, _FUZZ_DIR, ignore_errors=True)


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops=_OPS, opts=st.sampled_from([{}, {"dt": 0.002}, {"angle_unit": "deg", "alpha_zero": "up"},
                                       {"wrapped": False}, {"min_duration": 0.01}]))
def test_fuzzed_csv_gives_logerror_or_a_valid_log(ops, opts):
    p = _FUZZ_DIR / "fuzz.csv"
    p.write_text(mutate(_FUZZ_BASE, ops), encoding="utf-8", errors="surrogatepass")
    try:
        log = load_log(p, **opts)
    except LogError as e:
        assert "\n" not in str(e) and str(e).startswith("fuzz.csv")
    else:
        check_valid(log)


@settings(max_examples=60, deadline=None)
@given(data=st.binary(max_size=300), suffix=st.sampled_from([".csv", ".npz", ".parquet", ".mat"]))
def test_random_bytes_give_logerror(data, suffix):
    p = _FUZZ_DIR / ("bytes" + suffix)
    p.write_bytes(data)
    with pytest.raises(LogError):
        load_log(p)


def _valid_bytes(fmt):
    sig = synthetic()
    cols = {k: sig[k][:40] for k in ("t", "theta", "alpha", "voltage")}
    p = write(_FUZZ_DIR / ("valid" + SUFFIX[fmt]), cols, fmt)
    return p.read_bytes()


_VALID = {fmt: _valid_bytes(fmt) for fmt in ("npz", "parquet", "mat")}


@settings(max_examples=120, deadline=None)
@given(fmt=st.sampled_from(sorted(_VALID)), cut=st.integers(0, 100_000),
       flips=st.lists(st.tuples(st.integers(0, 100_000), st.integers(0, 255)), max_size=4))
def test_corrupted_binary_files_give_logerror_or_a_valid_log(fmt, cut, flips):
    data = bytearray(_VALID[fmt])
    for pos, byte in flips:
        data[pos % len(data)] = byte
    if cut % 3 == 0:  # a third of the cases truncated as well
        data = data[: cut % len(data)]
    p = _FUZZ_DIR / ("mutated" + SUFFIX[fmt])
    p.write_bytes(bytes(data))
    try:
        log = load_log(p)
    except LogError as e:
        assert "\n" not in str(e) and str(e).startswith("mutated")
    else:
        check_valid(log)


def test_mat_with_an_unknown_type_tag_is_refused_not_a_crash(tmp_path):
    # scipy.io.loadmat (1.17) dies with a segmentation fault on this one flipped byte
    data = bytearray(_VALID["mat"])
    j = data.index(b"\x09\x00\x00\x00", data.index(b"theta"))  # the miDOUBLE tag of theta's data
    data[j + 1] = 0x88
    (tmp_path / "flip.mat").write_bytes(bytes(data))
    with pytest.raises(LogError, match=r"flip\.mat: corrupt MATLAB file: unknown data type 34825 at byte"):
        load_log(tmp_path / "flip.mat")


def test_mat_checker_accepts_what_savemat_writes(tmp_path):
    import scipy.sparse

    sig = synthetic()
    content = {k: sig[k] for k in ("t", "theta", "alpha", "voltage")}
    content.update(c=np.array([1 + 2j, 3]), s="bench 3", cell=np.array([np.ones(3), "ab"], dtype=object),
                   st={"a": np.ones(2), "b": {"x": "y"}}, sp=scipy.sparse.eye(3, format="csc"),
                   flags=np.array([True, False]), empty=np.array([]), counts=np.arange(N, dtype=np.int16))
    for compress in (False, True):
        scipy.io.savemat(tmp_path / "all.mat", content, do_compression=compress)
        log = load_log(tmp_path / "all.mat")
        np.testing.assert_allclose(log.alpha, sig["alpha"], atol=1e-12)
        assert set(log.extra) == {"counts"}


# ---------------------------------------------------------------------------------------------
# velocity estimate


@pytest.mark.parametrize("freq,amp", [(1.5, 0.6), (5.0, 1.0)])
def test_estimate_velocity_beats_the_raw_difference_on_a_quantized_sine(freq, amp):
    q = 2 * np.pi / 2048  # encoder quantum
    t = DT * np.arange(2500)
    w = 2 * np.pi * freq
    x = q * np.round(amp * np.sin(w * t) / q)
    v_true = amp * w * np.cos(w * t)
    v = estimate_velocity(t, x)
    raw = np.gradient(x, t)  # central difference
    inner = slice(20, -20)
    err, err_raw = np.sqrt(np.mean((v - v_true)[inner] ** 2)), np.sqrt(np.mean((raw - v_true)[inner] ** 2))
    assert err < 0.25 * err_raw
    assert err < 0.01 * amp * w
    assert np.abs(v - v_true).max() < 0.05 * amp * w  # ends included (off-centre fit)


def test_estimate_velocity_is_exact_on_a_cubic_and_refuses_gaps():
    t = DT * np.arange(50)
    x = 1 + 2 * t - 30 * t**2 + 400 * t**3
    np.testing.assert_allclose(estimate_velocity(t, x), 2 - 60 * t + 1200 * t**2, atol=1e-9)
    t_gap = t.copy()
    t_gap[30:] += 0.01
    with pytest.raises(LogError, match=r"not uniformly sampled \(row 30"):
        estimate_velocity(t_gap, x)


# ---------------------------------------------------------------------------------------------
# the shared real-rig logs (skipped when absent): the facts of their SOURCE.md

REAL = shared_realdata_dir()
needs_real = pytest.mark.skipif(REAL is None, reason="../shared/realdata not present (set $RIPJAX_REALDATA)")
Q = 2 * np.pi / 2048


def test_shared_realdata_dir_honours_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("RIPJAX_REALDATA", str(tmp_path))
    assert shared_realdata_dir() == tmp_path
    monkeypatch.setenv("RIPJAX_REALDATA", str(tmp_path / "absent"))
    assert shared_realdata_dir() is None


def check_quantum(angle, digits_err):
    d = np.diff(angle)
    moved = d[np.abs(d) > Q / 2]
    k = np.round(moved / Q)
    assert np.abs(moved - k * Q).max() < digits_err  # integer steps of 2 pi / 2048 ...
    assert np.abs(moved).min() == pytest.approx(Q, abs=digits_err)  # ... and one step occurs
    assert np.abs(d[np.abs(d) <= Q / 2]).max() < digits_err  # no sub-quantum motion


@needs_real
@pytest.mark.parametrize("k,alpha0", [(1, -0.5), (2, -0.15), (3, 0.24)])
def test_qube2_swingup_set_matches_source(k, alpha0):
    folder = REAL / "qube2_swingup_samir" / f"SwingUpData{k}"
    log = load_qube2_swingup(folder)
    assert log.n == 5001 and log.theta_dot is None and log.alpha_dot is None
    np.testing.assert_allclose(np.diff(log.t), 0.002, atol=1e-12)
    assert log.t[0] == 0 and log.duration == pytest.approx(10.0)
    assert log.alpha[0] == pytest.approx(alpha0, abs=0.01)  # near hanging
    vin = np.loadtxt(folder / "Vin", delimiter=",")
    np.testing.assert_array_equal(log.voltage, -vin[:, 1])
    np.testing.assert_array_equal(log.t, vin[:, 0])
    raw_alpha = np.loadtxt(folder / "alpha", delimiter=",")[:, 1]
    np.testing.assert_allclose(wrap_pi(log.alpha - np.pi - raw_alpha), 0, atol=1e-12)  # alpha_log = 0 upright
    check_quantum(log.theta, 1.1e-4)  # values printed to 5 significant digits
    check_quantum(log.alpha, 1.1e-4)
    assert np.abs(np.diff(log.alpha)).max() < 0.2  # unwrapped


@needs_real
def test_qube1_balance_episodes_match_source():
    files = sorted((REAL / "qube1_balance_decar" / "controller_20230828").glob("*.csv"))
    assert len(files) == 3
    for f in files:
        log = load_qube1_balance(f)
        raw = np.loadtxt(f, delimiter=",", skiprows=1)
        assert log.n == 10000 and raw.shape == (10000, 9)
        np.testing.assert_allclose(np.diff(log.t), 0.002, atol=1e-12)
        np.testing.assert_array_equal(log.voltage, raw[:, 7])  # plant_input
        np.testing.assert_array_equal(log.theta, raw[:, 3])
        np.testing.assert_allclose(wrap_pi(np.pi - log.alpha - raw[:, 4]), 0, atol=1e-12)
        assert np.abs(wrap_pi(log.alpha - np.pi)).max() < 0.3  # balanced upright throughout
        assert -np.pi < log.alpha[0] <= np.pi
        assert set(log.extra) == {"target_theta", "target_alpha", "feedforward", "control_output", "saturation"}
        np.testing.assert_array_equal(log.extra["feedforward"], raw[:, 6])
        assert set(np.unique(log.extra["saturation"])) <= {-1.0, 0.0, 1.0}
        check_quantum(log.theta, 1e-9)


@needs_real
def test_realdata_summary_experiment_matches_the_readme():
    import importlib.util

    path = Path(__file__).resolve().parent.parent / "experiments" / "realdata_summary.py"
    spec = importlib.util.spec_from_file_location("realdata_summary", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    res = mod.summarize(REAL)
    assert mod.table(res).count("\n|") == len(res) + 1
    q2 = [res[f"qube2_swingup_samir/SwingUpData{k}"] for k in (1, 2, 3)]
    # README: "within 10 deg of upright for good from 2.9 s and 3.0 s" (sets 1, 2), set 3 keeps swinging
    assert q2[0]["upright_for_good_from_s"] == pytest.approx(2.9, abs=0.05)
    assert q2[1]["upright_for_good_from_s"] == pytest.approx(3.0, abs=0.05)
    assert q2[2]["upright_for_good_from_s"] is None
    assert max(r["max_abs_voltage_V"] for r in q2[:2]) <= 5.7 and q2[2]["max_abs_voltage_V"] == pytest.approx(9, abs=0.1)
    decar = [r for k, r in res.items() if k.startswith("qube1")]
    assert len(decar) == 3 and all(r["max_abs_voltage_V"] == 10.0 for r in decar)  # clamped at the catch
    assert all(r["max_upright_error_second_half_deg"] < 20 for r in decar)  # balanced
    assert all(r["max_upright_error_second_half_deg"] < 10 for r in q2[:2])


def test_package_exports_data():
    assert ripjax.data.load_log is load_log
