"""The Gymnasium wrappers: the checker, registration, seeding, rendering, and the vector env
against ripjax.rollout_batch."""

import functools
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

import ripjax  # noqa: E402
import ripjax.env  # noqa: E402, F401  (registers the ids)
from ripjax.controllers import Controller  # noqa: E402
from ripjax.env.gym import FurutaGymEnv, FurutaVectorEnv  # noqa: E402
from ripjax.sensors import Sensor  # noqa: E402

pytestmark = pytest.mark.slow  # the whole module is left out of the quick tier


# every distribution kind of ripjax.distributions (a grid of 3 cells, a joint normal, the sensor)
ALL_KINDS = """
[plant]
m_p = { dist = "relative", pct = 10 }
l_p = { dist = "uniform", low = 0.12, high = 0.14 }
m_a = { dist = "loguniform", low = 0.08, high = 0.11 }
l_a = { dist = "normal", mean = 0.085, std = 0.002, low = 0.08 }
R_m = { dist = "lognormal", median = 8.4, sigma = 0.05 }
k_t = { dist = "choice", values = [0.035, 0.036, 0.037] }
K_g = { dist = "grid", values = [0.9, 1.0, 1.1] }
[mvnormal]
fields = ["b_p", "c_a"]
log = [true, false]
mean = [-10.57, 6.0e-4]
cov = [[0.01, 0.0], [0.0, 1e-10]]
[sensor]
noise_alpha = { dist = "uniform", low = 1e-4, high = 2e-3 }
"""


@pytest.fixture
def all_kinds(tmp_path):
    path = tmp_path / "all_kinds.toml"
    path.write_text(ALL_KINDS)
    return str(path)


@pytest.mark.parametrize("env_id", sorted(ripjax.env.ENV_IDS))
@pytest.mark.parametrize("randomized", [False, True])
def test_check_env_passes(env_id, randomized, all_kinds):
    """Gymnasium's own checker on every registered id, nominal and randomized (with encoder noise)."""
    from gymnasium.utils.env_checker import check_env

    kw = {"dist": all_kinds, "noise_std": (1e-3, 1e-3)} if randomized else {}
    env = gymnasium.make(env_id, preset="qube2", render_mode="rgb_array", **kw)
    check_env(env.unwrapped, skip_render_check=False)
    assert env.unwrapped.jax_env.config.task == ripjax.env.ENV_IDS[env_id]
    assert env.action_space.high[0] == pytest.approx(10.0)


def test_make_without_importing_ripjax_env_first():
    """A fresh interpreter: ``import ripjax`` does not import Gymnasium, and
    ``gymnasium.make("ripjax.env:ripjax/FurutaSwingUp-v0")`` (Gymnasium's ``module:id`` form,
    its way to load a third party's registrations since 1.0 dropped the entry-point plugins)
    imports and registers ripjax's envs itself."""
    import subprocess
    import sys

    code = ("import sys, ripjax; assert 'gymnasium' not in sys.modules, 'import ripjax imported gymnasium'; "
            "import gymnasium; assert 'ripjax.env' not in sys.modules; "
            "e = gymnasium.make('ripjax.env:ripjax/FurutaSwingUp-v0', preset='rotpen'); "
            "b = gymnasium.make('ripjax/FurutaBalance-v0'); "
            "print(type(e.unwrapped).__name__, e.unwrapped.jax_env.config.task, b.unwrapped.jax_env.config.task)")  # fmt: skip
    import os
    from pathlib import Path

    root = str(Path(__file__).resolve().parents[1])  # this checkout's ripjax, whatever is installed
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["FurutaGymEnv", "swingup", "balance"]


def test_seeding_is_reproducible_and_keys_differ():
    e = FurutaGymEnv("balance", "rotpen")
    o1, _ = e.reset(seed=3)
    a = [e.step(np.array([2.0]))[0] for _ in range(5)]
    o2, _ = e.reset(seed=3)
    b = [e.step(np.array([2.0]))[0] for _ in range(5)]
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(np.stack(a), np.stack(b))
    o3, _ = e.reset(seed=4)
    assert not np.array_equal(o1, o3)
    with pytest.raises(ValueError, match="action"):
        e.step(np.array([np.nan]))


def _plant_array(plant):
    """The physical fields of a (batch of) plant(s) as one array, in field order."""
    return np.asarray([np.asarray(getattr(plant, f)) for f in ripjax.params.FIELDS])


def _episodes(env, seed, n_ep=4, n_step=3):
    """Plants and observations of ``n_ep`` episodes after ``reset(seed=seed)``."""
    out = []
    for e in range(n_ep):
        obs, _ = env.reset(seed=seed if e == 0 else None)
        obs = [obs] + [env.step(np.array([3.0]))[0] for _ in range(n_step)]
        prm = env.unwrapped._params
        out.append((_plant_array(prm.plant), np.asarray(prm.sensor.noise_std), np.stack(obs)))
    return out


def test_reset_seed_repeats_plants_and_observations_for_every_distribution_kind(all_kinds):
    """reset(seed=s) again, after other episodes: the same plants (every kind drawn, the grid's
    cell included: the episode count restarts), encoder noise and observations; another seed
    differs, and the episodes of one seed differ from each other."""
    env = FurutaGymEnv("swingup", dist=all_kinds, noise_std=(1e-3, 1e-3))
    a, b, c = _episodes(env, 7), _episodes(env, 7), _episodes(env, 8)
    for (pa, na, oa), (pb, nb, ob) in zip(a, b):
        np.testing.assert_array_equal(pa, pb)
        np.testing.assert_array_equal(na, nb)
        np.testing.assert_array_equal(oa, ob)
    fields = ripjax.params.FIELDS
    drawn = [fields.index(f) for f in ("m_p", "l_p", "m_a", "l_a", "R_m", "b_p", "c_a")]
    assert all(len({ep[0][i] for ep in a}) == 4 for i in drawn)  # a new draw every episode
    assert [ep[0][fields.index("K_g")] for ep in a] == pytest.approx([0.9, 1.0, 1.1, 0.9])  # cell e mod 3
    assert not np.array_equal(a[0][0], c[0][0]) and not np.array_equal(a[0][2], c[0][2])
    assert not np.array_equal(a[0][2][1:], a[1][2][1:])  # the noise of episode 0 is not episode 1's


def test_vector_reset_seed_is_reproducible(all_kinds):
    venv = FurutaVectorEnv(3, "swingup", dist=all_kinds, noise_std=(1e-3, 1e-3))
    runs = []
    for _ in range(2):
        obs, _ = venv.reset(seed=11)
        obs = [obs] + [venv.step(np.full((3, 1), 3.0))[0] for _ in range(3)]
        runs.append((_plant_array(venv._params.plant), np.stack(obs)))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    with pytest.raises(ValueError, match="one per env"):
        venv.reset(seed=[1, 2])


def test_options_errors():
    with pytest.raises(TypeError, match="unknown env option 'colour'"):
        FurutaGymEnv("swingup", colour="red")
    with pytest.raises(ValueError, match="render_mode"):
        FurutaGymEnv("swingup", render_mode="human")
    with pytest.raises(ValueError, match="EnvConfig.obs"):
        gymnasium.make("ripjax/FurutaSwingUp-v0", obs="pixels")


def test_rgb_array_shows_the_pendulum_where_it_is():
    e = FurutaGymEnv("balance", "rotpen", render_mode="rgb_array")
    e.reset(seed=0)
    up = e.render()
    e2 = FurutaGymEnv("swingup", "rotpen", render_mode="rgb_array")
    e2.reset(seed=0)
    down = e2.render()
    assert up.shape == (128, 128, 3) and up.dtype == np.uint8
    red = lambda img: np.argwhere((img[..., 0] > 180) & (img[..., 1] < 80))  # noqa: E731  pendulum pixels
    # image rows grow downwards: the upright pendulum's pixels lie above the hanging one's
    assert red(up)[:, 0].mean() < red(down)[:, 0].mean() - 10


def test_record_video_wrapper_runs(tmp_path):
    pytest.importorskip("moviepy", reason="moviepy (RecordVideo's encoder) is in the dev extra")
    env = gymnasium.wrappers.RecordVideo(gymnasium.make("ripjax/FurutaBalance-v0", render_mode="rgb_array",
                                                        max_steps=20), str(tmp_path))  # fmt: skip
    env.reset(seed=0)
    done = False
    while not done:
        _, _, te, tr, _ = env.step(np.array([0.0]))
        done = te or tr
    env.close()
    assert list(tmp_path.glob("*.mp4"))


def test_rerun_mode_writes_the_episode(tmp_path):
    pytest.importorskip("rerun")
    from ripjax.viz.recording import read_recording

    path = tmp_path / "ep.rrd"
    e = gymnasium.make("ripjax/FurutaSwingUp-v0", preset="rotpen", render_mode="rerun", rerun_path=path, max_steps=30)
    e.reset(seed=0)
    for _ in range(30):
        e.step(np.array([5.0]))
    e.close()
    rec = read_recording(path)
    assert any("alpha" in k for k in rec)


@functools.cache
def _replay() -> Controller:
    def init(gains, x0):
        return jnp.zeros((), jnp.int32)

    def step(gains, k, obs, t):
        return gains["u"][k], k + 1

    return Controller(init=init, step=step, name="replay")


def test_vector_env_agrees_with_rollout_batch_under_randomization():
    """make_vec of the registered id, with domain randomization: step for step the states of
    ripjax.rollout_batch on the same plants from the same starts under the same actions."""
    n_env, n = 6, 150
    venv = gymnasium.make_vec("ripjax/FurutaSwingUp-v0", num_envs=n_env, vectorization_mode="vector_entry_point",
                              preset="rotpen", dist="thesis", dtype="float64", theta_limit=1e3, max_steps=1000)  # fmt: skip
    obs, info = venv.reset(seed=1)
    assert obs.shape == (n_env, 6) and venv.observation_space.contains(obs)
    x0 = info["x"]
    plants = venv.unwrapped._params.plant
    assert np.ptp(np.asarray(plants.m_p)) > 0  # plants differ between envs
    t = np.arange(n) * 2e-3
    acts = 10.0 * np.sign(np.sin(2 * np.pi * np.outer(np.linspace(0.8, 2.0, n_env), t)))  # (n_env, n)
    xs = []
    for k in range(n):
        obs, r, te, tr, info = venv.step(acts[:, k : k + 1])
        xs.append(info["x"])
    xs = np.stack(xs, 1)  # (n_env, n, 4), after each step
    cfg = ripjax.RolloutConfig(duration=n * 2e-3, dt=1e-3, ctrl_every=2, save_every=1)
    res = ripjax.rollout_batch(plants, _replay(), {"u": jnp.asarray(acts)}, jnp.asarray(x0), cfg,
                               sensor=Sensor(noise_std=jnp.zeros(2), counts_per_rev=jnp.asarray(2048.0)),
                               gains_base={"u": jnp.zeros(n)})  # fmt: skip
    np.testing.assert_allclose(xs[:, :-1], np.asarray(res.trajectory.x)[:, 1:], rtol=0, atol=1e-10)
    np.testing.assert_allclose(xs[:, -1], np.asarray(res.x_final), rtol=0, atol=1e-10)
    assert np.max(np.abs(xs[..., 2])) > 1.0


def _assert_infos_equal(got, want, where):
    assert set(got) == set(want), (where, sorted(got), sorted(want))
    for k, w in want.items():
        g = got[k]
        if isinstance(w, dict):
            _assert_infos_equal(g, w, f"{where}[{k}]")
        elif w.dtype == object:  # final_obs: an observation or None per env
            assert [v is None for v in g] == [v is None for v in w], (where, k)
            for gv, wv in zip(g, w):
                if wv is not None:
                    assert gv.dtype == wv.dtype and gv.shape == wv.shape
                    np.testing.assert_allclose(gv, wv, rtol=0, atol=1e-6, err_msg=f"{where}[{k}]")
        else:
            assert g.dtype == w.dtype and g.shape == w.shape, (where, k, g.dtype, w.dtype, g.shape, w.shape)
            np.testing.assert_allclose(g, w, rtol=0, atol=1e-9, err_msg=f"{where}[{k}]")


@pytest.mark.parametrize("task", ["balance", "swingup"])
def test_vector_env_is_sync_vector_env_of_the_single_env(task, all_kinds):
    """The vector env against Gymnasium's own SyncVectorEnv of the single env in the mode it
    declares (SAME_STEP), over the same seeds (an int, a list, and a reset without one):
    observations, rewards, terminations, truncations and every info key with its mask
    (final_obs, final_info) at every step, through auto-resets at different steps per env,
    on randomized plants (every distribution kind) with encoder noise."""
    from gymnasium.vector import AutoresetMode, SyncVectorEnv

    n = 4
    kw = dict(task=task, preset="qube2", dist=all_kinds, noise_std=(1e-3, 1e-3), dtype="float64", max_steps=25,
              fall_angle=0.3, theta_limit=0.6)  # fmt: skip
    venv = FurutaVectorEnv(n, **kw)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    sync = SyncVectorEnv([functools.partial(FurutaGymEnv, **kw) for _ in range(n)],
                         autoreset_mode=venv.metadata["autoreset_mode"])  # fmt: skip
    rng = np.random.default_rng(0)
    ends = np.zeros(n, int)
    for seed in (5, [3, 9, 1, 4], None):
        (o1, i1), (o2, i2) = venv.reset(seed=seed), sync.reset(seed=seed)
        np.testing.assert_allclose(o1, o2, rtol=0, atol=1e-6)
        _assert_infos_equal(i1, i2, f"reset({seed})")
        for k in range(40):  # > max_steps: every env truncates (and auto-resets) at least once per seed
            a = rng.uniform(-6, 6, (n, 1))
            got, want = venv.step(a), sync.step(a)
            for g, w, name in zip(got[:4], want[:4], ("obs", "reward", "terminated", "truncated")):
                assert g.dtype == w.dtype, name
                np.testing.assert_allclose(g, w, rtol=0, atol=1e-6, err_msg=f"{name} at step {k}")
            _assert_infos_equal(got[4], want[4], f"step {k} after reset({seed})")
            ends += got[2] | got[3]
    assert np.all(ends >= 3)  # every env went through auto-resets
    assert venv.render() is None


ROOT = Path(__file__).resolve().parents[1]


def _rl_md() -> str:
    return " ".join((ROOT / "docs" / "rl.md").read_text().split())


def _ordinal(n: int) -> str:
    return "th" if n % 100 in (11, 12, 13) else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")


def test_rl_md_training_figures_are_the_committed_history():
    """docs/rl.md's sentence on the ES training is computed here from the committed history
    (docs/results/rl_es_swingup.json): it fails when the two disagree."""
    tr = json.loads((ROOT / "docs" / "results" / "rl_es_swingup.json").read_text())["training"]
    fit, succ = np.asarray(tr["history"]["mean_fitness"]), np.asarray(tr["history"]["mean_success"])
    first = int(np.flatnonzero(succ == 1.0)[0])  # 0-based generation
    after = succ[first + 1 :]
    all_from = int(np.flatnonzero(succ < 1.0)[-1]) + 2  # 1-based: every generation from here on
    sentence = (f"the ES mean's return rose from {fit[0]:.0f} (generation 1) to {fit[-1]:.0f} (of at most ~1500); "
                f"both training episodes first succeed at generation {first + 1}, both succeed in "
                f"{100 * np.mean(after == 1.0):.1f} % of the {after.size} generations after it (at least one in "
                f"{100 * np.mean(after > 0):.1f} %), and both in every generation from the {all_from}{_ordinal(all_from)} on.")  # fmt: skip
    assert sentence.replace("-", "−") in _rl_md()


def test_arm_limit_figures_are_the_real_logs():
    """The real QUBE-Servo 2 arm travels docs/rl.md states (its justification of the default
    theta_limit), recomputed from ../shared/realdata; and the default lies inside them."""
    from ripjax.data.rigs import shared_realdata_dir
    from ripjax.env import EnvConfig

    root = shared_realdata_dir()
    if root is None:
        pytest.skip("../shared/realdata is not here")
    sets = [np.abs(np.loadtxt(root / "qube2_swingup_samir" / f"SwingUpData{i}" / "theta", delimiter=",")[:, 1]).max()
            for i in (1, 2, 3)]  # fmt: skip
    prbs = max(np.abs(np.genfromtxt(f, delimiter=",", names=True)["theta"]).max()
               for f in sorted((root / "qube2_prbs_proffit_train").glob("prbs_*.csv")))  # fmt: skip
    s, p = np.rad2deg(sets).round().astype(int), int(np.rad2deg(prbs).round())
    text = _rl_md()
    assert f"reach `|θ|` = {s[2]}° (the closed-loop swing-up `qube2_swingup_samir`, set 3; sets 1 and 2: {s[0]}° and {s[1]}°) and {p}°" in text  # fmt: skip
    assert f"inside the travel a real unit is known to survive ({max(s.max(), p)}°)" in text
    assert np.rad2deg(EnvConfig().theta_limit) <= max(s.max(), p)
