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


@pytest.mark.slow
def test_replay_reproduces_the_rollout(record, plant):
    loop, rec = record
    u = replay(loop.controller, loop.gains, rec, plant.V_max)
    np.testing.assert_allclose(u, rec["u"], rtol=0, atol=1e-12)


def _cfg(law=None):
    return SENSOR if law is None else {**SENSOR, "l1": {"law": law}}


def jax_outputs(kind, plant, rec, law=None):
    loop = build(kind, plant, _cfg(law), preset_name=PRESET)
    rig = rig_loop(loop)
    return loop, replay(rig.controller, rig.gains, rec, plant.V_max)


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler (cc)")
@pytest.mark.parametrize("kind", KINDS)
def test_c_matches_jax(kind, record, plant, tmp_path):
    _, rec = record
    loop, u_ref = jax_outputs(kind, plant, rec)
    u = _run_c(export_loop(loop, "c", tmp_path, name="ctrl", v_max=plant.V_max, driver=True), rec["y"], tmp_path)
    assert u.shape == u_ref.shape
    np.testing.assert_allclose(u, u_ref, rtol=1e-9, atol=1e-9)


def _run_c(files, y, tmp_path):
    """Compile the exported C with its driver (strict C99, warnings as errors) and run it on
    the observations ``y``; the voltages it writes."""
    exe = tmp_path / "drv"
    r = subprocess.run(["cc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-O2", *[str(f) for f in files if f.suffix == ".c"],
                        "-o", str(exe), "-lm"], capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 0, r.stderr
    obs = tmp_path / "obs.txt"
    obs.write_text("".join(f"{a!r} {b!r}\n" for a, b in np.asarray(y).tolist()))
    subprocess.run([str(exe), str(obs), str(tmp_path / "u.txt")], check=True)
    return np.loadtxt(tmp_path / "u.txt")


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


OCTAVE = shutil.which("octave-cli") or shutil.which("octave")
NO_OCTAVE = "no GNU Octave (octave-cli) to run the exported MATLAB (Debian: apt-get install octave)"


def _run_octave(mfile, y, tmp_path):
    """Run the exported MATLAB function ``mfile`` under GNU Octave on the observations ``y``,
    one call per sample (the first one resetting its state); the voltages it returns."""
    np.savetxt(tmp_path / "obs.txt", np.asarray(y), fmt="%.17g")
    script = (f"y = load('{tmp_path / 'obs.txt'}'); u = zeros(rows(y), 1);"
              f" for k = 1:rows(y), u(k) = {mfile.stem}(y(k, 1), y(k, 2), k == 1); end;"
              f" fid = fopen('{tmp_path / 'u.txt'}', 'w'); fprintf(fid, '%.17g\\n', u); fclose(fid);")  # fmt: skip
    r = subprocess.run([OCTAVE, "--no-gui", "--norc", "--quiet", "--eval", script], cwd=mfile.parent,
                       capture_output=True, text=True, timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    return np.loadtxt(tmp_path / "u.txt")


@pytest.mark.slow
@pytest.mark.skipif(OCTAVE is None, reason=NO_OCTAVE)
@pytest.mark.parametrize("kind", KINDS)
def test_matlab_matches_jax(kind, record, plant, tmp_path):
    _, rec = record
    loop, u_ref = jax_outputs(kind, plant, rec)
    (path,) = export_loop(loop, "matlab", tmp_path, name="ctrl_m", v_max=plant.V_max)
    u = _run_octave(path, rec["y"], tmp_path)
    assert u.shape == u_ref.shape
    np.testing.assert_allclose(u, u_ref, rtol=1e-9, atol=1e-9)


# ---- the L1-adaptive augmentation, on a 10 s closed-loop recording of its own rig loop

L1_KINDS = [("l1-lqg", "gradient"), ("energy+l1-lqg", "gradient"), ("energy+l1-lqg", "pwc")]


@pytest.fixture(scope="module")
def l1_record(plant):
    """10 s of the rig version of energy+l1-lqg (gradient law) from hanging, quantized encoders:
    the L1 adapts once the supervisor hands over."""
    loop = rig_loop(build("energy+l1-lqg", plant, SENSOR, preset_name=PRESET))
    cfg = ripjax.RolloutConfig(duration=10.0, dt=1e-3, ctrl_every=2)
    rec = record_observations(plant, loop, np.zeros(4), cfg, key=None)
    assert abs(ripjax.wrap_angle(rec["x"][-1, 2] - np.pi)) < np.deg2rad(4)  # swung up and balanced
    u = replay(loop.controller, loop.gains, rec, plant.V_max)
    np.testing.assert_allclose(u, rec["u"], rtol=0, atol=1e-12)
    return rec


_L1_REF: dict = {}


def _l1_ref(kind, law, plant, rec):
    """The JAX controller's voltages (shared by the C and Python tests)."""
    if (kind, law) not in _L1_REF:
        loop, u_ref = jax_outputs(kind, plant, rec, law)
        # the record exercises the adaptation: the L1 part of the voltage is not zero
        base = jax_outputs(kind.replace("l1-lqg", "lqg"), plant, rec)[1]
        assert np.max(np.abs(u_ref - base)) > 1e-3
        _L1_REF[kind, law] = loop, u_ref
    return _L1_REF[kind, law]


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler (cc)")
@pytest.mark.parametrize("kind,law", L1_KINDS)
def test_l1_c_matches_jax(kind, law, l1_record, plant, tmp_path):
    loop, u_ref = _l1_ref(kind, law, plant, l1_record)
    files = export_loop(loop, "c", tmp_path, name="ctrl", v_max=plant.V_max, driver=True)
    np.testing.assert_allclose(_run_c(files, l1_record["y"], tmp_path), u_ref, rtol=1e-9, atol=1e-9)


@pytest.mark.slow
@pytest.mark.skipif(OCTAVE is None, reason=NO_OCTAVE)
@pytest.mark.parametrize("kind,law", L1_KINDS)
def test_l1_matlab_matches_jax(kind, law, l1_record, plant, tmp_path):
    loop, u_ref = _l1_ref(kind, law, plant, l1_record)
    (path,) = export_loop(loop, "matlab", tmp_path, name="ctrl_m", v_max=plant.V_max)
    np.testing.assert_allclose(_run_octave(path, l1_record["y"], tmp_path), u_ref, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("kind,law", L1_KINDS)
def test_l1_python_and_matlab(kind, law, l1_record, plant, tmp_path):
    loop, u_ref = _l1_ref(kind, law, plant, l1_record)
    (path,) = export_loop(loop, "python", tmp_path, name="ctrl_l1", v_max=plant.V_max)
    spec = importlib.util.spec_from_file_location("ctrl_l1", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    s = mod.init()
    u = np.array([mod.step(s, th, al) for th, al in l1_record["y"].tolist()])
    np.testing.assert_allclose(u, u_ref, rtol=1e-9, atol=1e-9)
    (mpath,) = export_loop(loop, "matlab", tmp_path, name="ctrl_m", v_max=plant.V_max)
    nums = matlab_numbers(mpath.read_text())
    g = loop.gains.stab if "+" in kind else loop.gains
    assert nums["ST_L1_K"] == float(g.k) and nums["ST_L1_SIGMA_MAX"] == float(g.sigma_max)
    assert nums.get("ST_L1_GAMMA") == (float(g.gamma) if law == "gradient" else None)  # the law's constants only
    np.testing.assert_array_equal(nums["ST_L1_PHI"], np.asarray(g.Phi).reshape(-1))
    np.testing.assert_array_equal(nums["ST_K"], np.asarray(g.lqg.K))
    assert ("ST_L1_PWC_GAIN" in nums) == (law == "pwc")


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
    st = g.stab if "+" in kind else g
    sw = g.swing if "+" in kind else g
    if "lq" in kind:
        np.testing.assert_array_equal(nums["ST_K"], np.asarray(st.K))
    if "lqg" in kind:
        np.testing.assert_array_equal(nums["ST_L"], np.asarray(st.L).reshape(-1))
        np.testing.assert_array_equal(nums["ST_AD"], np.asarray(st.Ad).reshape(-1))
        np.testing.assert_array_equal(nums["ST_BD"], np.asarray(st.Bd))
    if kind.startswith("energy"):
        assert nums["SW_MU"] == float(sw.mu) and nums["SW_A_MAX"] == float(sw.a_max)
    if kind.startswith(("pd", "ebpd")):
        assert nums["SW_KP_THETA"] == float(sw.kp_theta) and nums["SW_KD_ALPHA"] == float(sw.kd_alpha)
    if "+" in kind:
        assert nums["SUP_ALPHA_SWITCH"] == float(g.alpha_switch)
    assert nums["V_MAX"] == plant.V_max
    # every constant the program holds and uses is written, exactly
    prog = program_of(loop, v_max=plant.V_max)
    for k, v in nums.items():
        np.testing.assert_array_equal(v, prog.consts[k])


def test_refusals(plant, tmp_path):
    loop = build("lqg", plant, preset_name=PRESET)
    with pytest.raises(ExportError, match="lang must be one of c, python, matlab"):
        export_loop(loop, "rust", tmp_path, v_max=plant.V_max)
    with pytest.raises(ExportError, match="name must be an identifier"):
        export_loop(loop, "c", tmp_path, name="my-ctrl", v_max=plant.V_max)
    with pytest.raises(ExportError, match="v_max"):
        export_loop(loop, "c", tmp_path, v_max=float("nan"))


# ---- a learned MLP policy (ripjax.env.policy): its own velocity filter, features, delay


@pytest.mark.slow
@pytest.mark.parametrize("obs,delay,filt", [("sincos", True, 0.0), ("angles", False, 0.0), ("sincos", False, 20.0)])
def test_policy_exports_match_jax(obs, delay, filt, record, plant, tmp_path, capsys):
    """A policy over the 10 s record's angles: the C, the Python, the MATLAB (under GNU Octave,
    where installed) and the ``ripjax export`` CLI's code give the JAX policy controller's
    voltages to 1e-9 (the record is energy+lqg's, so the policy sees a full swing; its
    weights are bold enough that its output moves); with and without the voltage low-pass."""
    import jax

    from ripjax.cli import main
    from ripjax.env import EnvConfig
    from ripjax.env.policy import init_mlp, policy_closed_loop, save_policy

    _, rec = record
    cfg = EnvConfig(obs=obs, delay=delay, action_filter_hz=filt)  # filt: the voltage low-pass (PPO recipe)
    pol = init_mlp(jax.random.key(5), obs, (8, 6), v_scale=plant.V_max, dtype=np.float64, out_scale=3.0)
    loop = policy_closed_loop(pol, cfg)
    u_ref = replay(loop.controller, loop.gains, rec, plant.V_max)
    assert np.ptp(u_ref) > 2.0 and np.mean(np.abs(u_ref) < plant.V_max) > 0.5  # reacts, mostly unsaturated
    if shutil.which("cc") is not None:
        files = export_loop(loop, "c", tmp_path / "c", name="pol", v_max=plant.V_max, driver=True)
        np.testing.assert_allclose(_run_c(files, rec["y"], tmp_path), u_ref, rtol=1e-9, atol=1e-9)
    # through the CLI: the closed-loop name `policy` and its TOML, as `ripjax simulate` takes it
    save_policy(tmp_path / "p.npz", pol, cfg)
    toml = tmp_path / "p.toml"
    toml.write_text(f'[policy]\nfile = "{tmp_path / "p.npz"}"\n')
    assert main(["export", str(toml), "--controller", "policy", "--preset", PRESET, "--lang", "python",
                 "--out", str(tmp_path / "py"), "--name", "pol_py"]) == 0, capsys.readouterr().err  # fmt: skip
    spec = importlib.util.spec_from_file_location("pol_py", tmp_path / "py" / "pol_py.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    s = mod.init()
    u = np.array([mod.step(s, th, al) for th, al in rec["y"].tolist()])
    np.testing.assert_allclose(u, u_ref, rtol=1e-9, atol=1e-9)
    (mpath,) = export_loop(loop, "matlab", tmp_path / "m", name="pol_m", v_max=plant.V_max)
    m = mpath.read_text()
    assert "tanh(" in m and "MLP_W1(" in m
    if OCTAVE is not None:  # the MATLAB run where GNU Octave is installed (test_matlab_matches_jax)
        np.testing.assert_allclose(_run_octave(mpath, rec["y"], tmp_path), u_ref, rtol=1e-9, atol=1e-9)


def test_a_state_policy_is_refused(plant):
    import jax

    from ripjax.env import EnvConfig
    from ripjax.env.policy import init_mlp, policy_closed_loop

    loop = policy_closed_loop(init_mlp(jax.random.key(0), "state", (4,)), EnvConfig(obs="state"))
    with pytest.raises(ExportError, match="true state .* measures only the angles"):
        export_loop(loop, "c", "/nonexistent-never-written", v_max=plant.V_max)


def test_a_c_name_whose_macros_clash_with_a_constant_is_refused(record, plant, tmp_path):
    loop = build("energy+lqg", plant, SENSOR, preset_name=PRESET)  # its rig loop has the constant VEL_TS
    with pytest.raises(ExportError, match="name 'vel' gives the C macro VEL_TS"):
        export_loop(loop, "c", tmp_path, name="vel", v_max=plant.V_max)
    assert not any(tmp_path.iterdir())
