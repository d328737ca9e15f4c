r"""The training recipes ripjax ships (``ripjax train``, ``experiments/rl_ppo_qube2.py``): the env
each task is trained on, the training distribution of plants and sensors, and PPO's settings.

**Env** (:func:`recipe_env_config`): a 5 ms policy sample (``ctrl_every = 5`` plant steps of
1 ms; the plant's input delay, up to 2 ms, lies inside it), the rig's observation pipeline
(``sincos`` of the 2048-count encoder angles, velocities by the filtered backward difference
at 15 Hz), Gaussian encoder noise drawn per plant, a 20 Hz low-pass on the voltage
(``action_filter_hz``) and the voltage-rate penalty ``c_du`` against chatter, and the default 135 deg arm limit (a conservative limit inside the travel real
units survive, ``docs/rl.md``). ``swingup``: 5 s episodes from hanging; ``balance``: 2 s from
the thesis's tilt. For the swing-up, 30 % of the training episodes start at a pendulum
angle uniform over the circle (``init_random``): those that start near upright meet the
balance early (a curriculum; its effect alone was not measured).

**Training distribution** (:func:`training_bank`): ``n`` plants drawn from each of the given
distributions in turn (for the identified ``qube2``: its posterior,
``docs/results/identify_units_qube2_posterior.toml``, and the ``qube2-units`` spread with its
input delay up to 2 ms), each with encoder noise ``noise_std ~ U(0, noise_max)`` per axis.
The bank's keys come from ``fold_in(key(seed), 2)``: they differ from any sweep's
(``ripjax.sweep``: ``fold_in(key(seed'), i)``), so a sweep scores the policy on plants that
training did not see.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..params import preset as get_preset
from .core import EnvConfig, EnvParams, FurutaEnv
from .ppo import PPOConfig
from .randomize import randomizer, sample_params

__all__ = ["recipe_env_config", "recipe_ppo_config", "training_bank", "default_dists", "POSTERIOR_FILE", "NOISE_MAX"]

ROOT = Path(__file__).resolve().parents[2]
POSTERIOR_FILE = ROOT / "docs" / "results" / "identify_units_qube2_posterior.toml"
NOISE_MAX = 1e-3  # [rad]: the upper end of the encoder noise std drawn per training plant


def recipe_env_config(task: str = "swingup", **overrides) -> EnvConfig:
    """The env a task is trained on (module docstring); ``overrides``: EnvConfig fields.

    Args:
      task: ``"swingup"`` or ``"balance"``.
      **overrides: EnvConfig fields to change.

    Returns:
      the :class:`~ripjax.env.core.EnvConfig`.
    """
    base = dict(task=task, ctrl_every=5, max_steps=1000 if task == "swingup" else 400, obs="sincos",
                sensor_noise=True, delay=False, c_du=0.3, vel_cutoff_hz=15.0, action_filter_hz=20.0,
                init_random=0.3 if task == "swingup" else 0.0)  # fmt: skip
    return EnvConfig(**(base | overrides))


def recipe_ppo_config(**overrides) -> PPOConfig:
    """PPO's settings of the recipe: 512 envs x 64 samples per update, 2 epochs of 4
    minibatches, gamma 0.995 (a 1 s horizon at 5 ms), Adam 5e-4 annealed to 0 over 2000
    updates, a 64x64 actor and critic, initial exploration std ``e^-1`` (pre-squash), rewards
    scaled by 0.1 for the critic.

    Args:
      **overrides: PPOConfig fields to change.

    Returns:
      the :class:`~ripjax.env.ppo.PPOConfig`.
    """
    base = dict(num_envs=512, num_steps=64, num_updates=2000, epochs=2, minibatches=4, gamma=0.995, gae_lambda=0.95,
                lr=5e-4, hidden=(64, 64), critic_hidden=(64, 64), log_std_init=-1.0, reward_scale=0.1, chunk=50)  # fmt: skip
    return PPOConfig(**(base | overrides))


def default_dists(preset_name: str | None) -> list:
    """The training distributions of a preset: the identified ``qube2``'s posterior and
    unit spread; none (the nominal plant) for the others.

    Args:
      preset_name: the preset (or None for a parameter file).

    Returns:
      a list of distributions (names or files) for :func:`training_bank`.
    """
    if preset_name == "qube2":
        return [str(POSTERIOR_FILE), "qube2-units"] if POSTERIOR_FILE.is_file() else ["qube2-units"]
    return []


def training_bank(env: FurutaEnv, plant, dists, *, n: int, seed: int, noise_max: float = NOISE_MAX) -> EnvParams:
    """The training plants: ``n`` draws split over ``dists`` (module docstring), float32.

    Args:
      env: the env (its sensor-noise setting).
      plant: the nominal :class:`~ripjax.params.PlantParams` (or a preset name).
      dists: distributions (preset names, files or DistSpecs); empty: the nominal plant only.
      n: plants in the bank.
      seed: the training seed (the bank's keys: ``fold_in(key(seed), 2)``).
      noise_max: encoder noise std drawn ``U(0, noise_max)`` per axis and plant [rad]
        (only with ``EnvConfig.sensor_noise``).

    Returns:
      :class:`~ripjax.env.core.EnvParams` with a leading axis ``n``.
    """
    if isinstance(plant, str):
        plant = get_preset(plant)
    base = env.default_params(plant=plant)
    key = jax.random.fold_in(jax.random.key(seed), 2)
    if not dists:
        bank = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (n,) + jnp.shape(v)), base)
    else:
        parts, sizes = [], np.diff(np.linspace(0, n, len(dists) + 1).round().astype(int))
        for j, (d, m) in enumerate(zip(dists, sizes)):
            if m == 0:
                continue
            spec = randomizer(d, plant)
            prm, _ = sample_params(jax.random.fold_in(key, j), spec, int(m), base)
            parts.append(prm)
        bank = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *parts)
    if env.config.sensor_noise and noise_max > 0:
        ns = noise_max * jax.random.uniform(jax.random.fold_in(key, 99), (n, 2), jnp.float32)
        bank = bank._replace(sensor=bank.sensor._replace(noise_std=ns))
    return bank


def config_fields(config) -> dict:
    """A dataclass's fields as a plain dict (tuples as lists: JSON).

    Args:
      config: a dataclass instance.

    Returns:
      the dict.
    """
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()}
