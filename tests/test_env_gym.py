"""The Gymnasium wrappers: the checker, registration, seeding, rendering, and the vector env
against ripjax.rollout_batch."""

import functools

import jax.numpy as jnp
import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

import ripjax  # noqa: E402
import ripjax.env  # noqa: E402, F401  (registers the ids)
from ripjax.controllers import Controller  # noqa: E402
from ripjax.env.gym import FurutaGymEnv, FurutaVectorEnv  # noqa: E402
from ripjax.sensors import Sensor  # noqa: E402


@pytest.mark.parametrize("env_id", ["ripjax/FurutaSwingUp-v0", "ripjax/FurutaBalance-v0"])
def test_check_env_passes(env_id):
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make(env_id, preset="qube2", render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    assert env.unwrapped.jax_env.config.task == ("swingup" if "SwingUp" in env_id else "balance")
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
    pytest.importorskip("moviepy")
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


def test_vector_env_autoresets_same_step():
    venv = FurutaVectorEnv(4, "balance", "rotpen", max_steps=5)
    obs0, _ = venv.reset(seed=0)
    for _ in range(4):
        venv.step(np.zeros((4, 1)))
    obs, r, te, tr, info = venv.step(np.zeros((4, 1)))
    assert np.all(tr | te)
    assert not np.array_equal(obs, info["final_obs"])  # a fresh episode's first observation
    assert np.all(np.asarray(venv.jax_state.step) == 0)
    assert venv.render() is None
