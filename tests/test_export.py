"""Exported controllers (C, Python, MATLAB) against ripjax's JAX controllers on recorded observations."""

import importlib.util
import re
import shutil
import subprocess

import numpy as np
import pytest

import ripjax
from ripjax.closed_loop import build
from ripjax.export import ExportError, export_loop, program_of, record_observations, replay, rig_loop

PRESET = "rotpen"
KINDS = ["lqr", "lqg", "energy", "pd", "ebpd", "energy+lqg", "pd+lqr", "ebpd+lqg"]
SENSOR = {"sensor": {"counts_per_rev": 4096.0, "noise_std": [0.0, 0.0]}}  # SRV02/ROTPEN encoders


@pytest.fixture(scope="module")
def plant():
    return ripjax.preset(PRESET)


@pytest.fixture(scope="module")
def record(plant):
    """10 s of the rig version of energy+lqg from hanging, quantized encoders."""
    loop = rig_loop(build("energy+lqg", plant, SENSOR, preset_name=PRESET))
    cfg = ripjax.RolloutConfig(duration=10.0, dt=1e-3, ctrl_every=2)
    rec = record_observations(plant, loop, np.zeros(4), cfg, key=None)
    q = 2 * np.pi / 4096
    assert np.allclose(rec["y"] / q, np.round(rec["y"] / q), atol=1e-9)  # quantized
    assert abs(ripjax.wrap_angle(rec["x"][-1, 2] - np.pi)) < np.deg2rad(4)  # swung up and balanced
    assert np.ptp(rec["x"][:, 2]) > 3.0  # and the record covers the swing
    return loop, rec


def test_replay_reproduces_the_rollout(record, plant):
    loop, rec = record
    u = replay(loop.controller, loop.gains, rec, plant.V_max)
    np.testing.assert_allclose(u, rec["u"], rtol=0, atol=1e-12)


def jax_outputs(kind, plant, rec):
    loop = build(kind, plant, SENSOR, preset_name=PRESET)
    rig = rig_loop(loop)
    return loop, replay(rig.controller, rig.gains, rec, plant.V_max)


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler (cc)")
@pytest.mark.parametrize("kind", KINDS)
def test_c_matches_jax(kind, record, plant, tmp_path):
    _, rec = record
    loop, u_ref = jax_outputs(kind, plant, rec)
    files = export_loop(loop, "c", tmp_path, name="ctrl", v_max=plant.V_max, driver=True)
    exe = tmp_path / "drv"
    r = subprocess.run(["cc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-O2", *[str(f) for f in files if f.suffix == ".c"],
                        "-o", str(exe), "-lm"], capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 0, r.stderr
    obs = tmp_path / "obs.txt"
    obs.write_text("".join(f"{a!r} {b!r}\n" for a, b in rec["y"].tolist()))
    subprocess.run([str(exe), str(obs), str(tmp_path / "u.txt")], check=True)
    u = np.loadtxt(tmp_path / "u.txt")
    assert u.shape == u_ref.shape
    np.testing.assert_allclose(u, u_ref, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("kind", KINDS)
def test_python_matches_jax(kind, record, plant, tmp_path):
    _, rec = record
    loop, u_ref = jax_outputs(kind, plant, rec)
    (path,) = export_loop(loop, "python", tmp_path, name="ctrl_py", v_max=plant.V_max)
    spec = importlib.util.spec_from_file_location("ctrl_py", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    imports = re.findall(r"^\s*(?:import|from)\s+(\w+)", path.read_text(), re.M)
    assert imports == ["math"]
    s = mod.init()
    u = np.array([mod.step(s, th, al) for th, al in rec["y"].tolist()])
    np.testing.assert_allclose(u, u_ref, rtol=1e-9, atol=1e-9)


def matlab_numbers(text):
    """``NAME = number;`` and ``NAME = [n n ...];`` lines of a generated MATLAB file."""
    out = {}
    for m in re.finditer(r"^([A-Z][A-Z0-9_]*) = \[([^\]]*)\];$", text, re.M):
        out[m.group(1)] = np.array([float(v) for v in m.group(2).split()])
    for m in re.finditer(r"^([A-Z][A-Z0-9_]*) = ([-+0-9.eE]+);$", text, re.M):
        out[m.group(1)] = float(m.group(2))
    return out


@pytest.mark.parametrize("kind", KINDS)
def test_matlab_is_plausible_and_holds_the_gains(kind, plant, tmp_path):
    loop = build(kind, plant, SENSOR, preset_name=PRESET)
    (path,) = export_loop(loop, "matlab", tmp_path, name="ctrl_m", v_max=plant.V_max)
    text = path.read_text()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("%")]
    assert lines[0] == "function u = ctrl_m(theta, alpha, reset)"
    openers = sum(bool(re.match(r"(function|if|for|while)\b", ln)) for ln in lines)
    assert openers == sum(ln == "end" for ln in lines)  # every block closed
    for ln in lines:
        assert ln.count("(") == ln.count(")"), ln
        assert not re.search(r"\b[A-Z][A-Z0-9_]*\[", ln), ln  # no C-style indexing left
        if " = " in ln and not ln.startswith(("function", "if", "persistent")):
            assert ln.endswith(";"), ln
    nums = matlab_numbers(text)
    g = loop.gains
    st = g["stab"] if "+" in kind else g
    sw = g["swing"] if "+" in kind else g
    if "lq" in kind:
        np.testing.assert_array_equal(nums["ST_K"], np.asarray(st["K"]))
    if "lqg" in kind:
        np.testing.assert_array_equal(nums["ST_L"], np.asarray(st["L"]).reshape(-1))
        np.testing.assert_array_equal(nums["ST_AD"], np.asarray(st["Ad"]).reshape(-1))
        np.testing.assert_array_equal(nums["ST_BD"], np.asarray(st["Bd"]))
    if kind.startswith("energy"):
        assert nums["SW_MU"] == float(sw["mu"]) and nums["SW_A_MAX"] == float(sw["a_max"])
    if kind.startswith(("pd", "ebpd")):
        assert nums["SW_KP_THETA"] == float(sw["kp_theta"]) and nums["SW_KD_ALPHA"] == float(sw["kd_alpha"])
    if "+" in kind:
        assert nums["SUP_ALPHA_SWITCH"] == float(g["alpha_switch"])
    assert nums["V_MAX"] == plant.V_max
    # every constant the program holds and uses is written, exactly
    prog = program_of(loop, v_max=plant.V_max)
    for k, v in nums.items():
        np.testing.assert_array_equal(v, prog.consts[k])


def test_refusals(plant, tmp_path):
    with pytest.raises(ExportError, match="L1-adaptive"):
        export_loop(build("energy+l1-lqg", plant, preset_name=PRESET), "c", tmp_path, v_max=plant.V_max)
    loop = build("lqg", plant, preset_name=PRESET)
    with pytest.raises(ExportError, match="lang must be one of c, python, matlab"):
        export_loop(loop, "rust", tmp_path, v_max=plant.V_max)
    with pytest.raises(ExportError, match="name must be an identifier"):
        export_loop(loop, "c", tmp_path, name="my-ctrl", v_max=plant.V_max)
    with pytest.raises(ExportError, match="v_max"):
        export_loop(loop, "c", tmp_path, v_max=float("nan"))
