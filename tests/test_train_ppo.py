"""PPO on the JAX env (ripjax.env.ppo), ``ripjax train``, and the committed qube2 policy.

- a tiny PPO run is bitwise reproducible with its seed and differs with another;
- learning can fail: on the balance task a few updates raise the deterministic policy's
  return above the initial policy's on the same plants and starts;
- ``ripjax train`` writes its files, the loop config runs in ``simulate``/``export``, a
  second run into the same folder is refused in one line (exit 2);
- the experiment's quick mode re-scores the committed policy and reproduces the committed
  quick-size numbers (``experiments/rl_ppo_qube2.py --quick``).
"""

import importlib.util
import json
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from ripjax.env import FurutaEnv
from ripjax.env.ppo import PPOConfig, evaluate_policy, train_ppo
from ripjax.env.recipe import recipe_env_config, recipe_ppo_config, training_bank

ROOT = Path(__file__).resolve().parents[1]
# one tiny run, the same program for the command and the library (compiled once: the suite's cache)
TINY_ARGV = ["train", "--algo", "ppo", "--task", "balance", "--preset", "qube2", "--dist", "qube2-units", "--updates", "2",
             "--envs", "16", "--steps", "16", "--chunk", "1", "--bank", "16", "--duration", "0.1", "--eval", "0"]  # fmt: skip


def _tiny(seed):
    env = FurutaEnv(recipe_env_config("balance", max_steps=20))
    bank = training_bank(env, "qube2", ["qube2-units"], n=16, seed=seed)
    return train_ppo(env, bank, recipe_ppo_config(seed=seed, num_updates=2, num_envs=16, num_steps=16, chunk=1))


def _leaves(p):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(p.layers)]


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    from ripjax.cli import main

    out = tmp_path_factory.mktemp("train") / "run"
    assert main([*TINY_ARGV, "--out", str(out)]) == 0
    return out


@pytest.mark.slow
def test_train_cli_writes_a_loop_and_refuses_to_overwrite(cli_run, tmp_path, capsys):
    from ripjax.cli import main

    out = cli_run
    for f in ("policy.npz", "loop.toml", "curve.json", "curve.png", "policy.rrd", "result.json"):
        assert (out / f).stat().st_size > 0, f
    assert not [p.name for p in out.iterdir() if ".part" in p.name]
    res = json.loads((out / "result.json").read_text())
    assert res["env_steps"] == 2 * 16 * 16 and res["env_steps_per_s"] > 0
    capsys.readouterr()
    assert main([*TINY_ARGV, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is not empty" in err and "--overwrite" in err
    # the loop config runs where a loop config runs
    assert main(["simulate", "--config", str(out / "loop.toml"), "--controller", "policy", "--preset", "qube2",
                 "--duration", "0.05", "--json"]) == 0  # fmt: skip
    assert main(["export", str(out / "loop.toml"), "--controller", "policy", "--preset", "qube2", "--lang", "python",
                 "--out", str(tmp_path / "exp")]) == 0  # fmt: skip
    capsys.readouterr()
    assert main(["train", "--dist", "nonexistent.toml", "--out", str(tmp_path / "r2")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ripjax: error: --dist") and err.count("\n") == 1


@pytest.mark.slow
def test_tiny_ppo_is_bitwise_reproducible_and_seeded(cli_run):
    """The library's run with the command's settings gives the command's policy bit for bit;
    again the same; another seed another policy."""
    from ripjax.env.policy import load_policy

    a, b, c = _tiny(0), _tiny(0), _tiny(1)
    saved = load_policy(cli_run / "policy.npz")
    assert all(np.array_equal(x, y) for x, y in zip(_leaves(a.params), _leaves(saved)))
    assert all(np.array_equal(x, y) for x, y in zip(_leaves(a.params), _leaves(b.params)))
    assert a.history == b.history
    assert not all(np.array_equal(x, y) for x, y in zip(_leaves(a.params), _leaves(c.params)))
    assert a.env_steps == 2 * 16 * 16 and len(a.history["return"]) == 2


def test_ppo_config_refuses_bad_settings():
    with pytest.raises(ValueError, match="multiple of minibatches"):
        PPOConfig(num_envs=3, num_steps=3, minibatches=2)
    with pytest.raises(ValueError, match="gamma"):
        PPOConfig(gamma=1.5)


@pytest.mark.slow
def test_ppo_learns_to_balance():
    """The deterministic policy after 40 updates balances better than the initial one (same
    plants, same starts): fails when the gradient's sign or the advantages are wrong."""
    env = FurutaEnv(recipe_env_config("balance", max_steps=100))
    bank = training_bank(env, "qube2", ["qube2-units"], n=64, seed=0)
    cfg = PPOConfig(num_envs=64, num_steps=32, num_updates=40, epochs=2, minibatches=2, chunk=40, hidden=(16, 16),
                    critic_hidden=(32, 32), lr=3e-3, log_std_init=-1.0, seed=0)  # fmt: skip
    r = train_ppo(env, bank, cfg)
    key = jax.random.key(5)
    ret0, _, _ = evaluate_policy(env, r.initial_params.layers, 10.0, bank, key, 32)
    ret1, _, _ = evaluate_policy(env, r.params.layers, 10.0, bank, key, 32)
    assert float(ret1) > float(ret0) + 5.0, (float(ret0), float(ret1))


def _load_experiment():
    spec = importlib.util.spec_from_file_location("rl_ppo_qube2", ROOT / "experiments" / "rl_ppo_qube2.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["rl_ppo_qube2"] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_quick_mode_rescores_the_committed_policy(tmp_path, capsys):
    mod = _load_experiment()
    rc = mod.main(["--quick", "--out", str(tmp_path)])
    text = capsys.readouterr().out
    assert rc == 0, text[-2000:]
    assert "reproduces" in text


def test_docs_hold_the_committed_numbers():
    """docs/rl.md's PPO table and training sentence are the committed run's (rendered by the script)."""
    mod = _load_experiment()
    res = json.loads((ROOT / "docs" / "results" / "rl_ppo_qube2.json").read_text())
    text = (ROOT / "docs" / "rl.md").read_text()
    assert mod.doc_table(res) in text
    assert mod.doc_training(res) in text
