"""Reinforcement-learning environments of the Furuta pendulum (see ``docs/rl.md``).

- :mod:`ripjax.env.core`: the functional JAX env (gymnax style): :class:`FurutaEnv`,
  :class:`EnvConfig`, :class:`EnvParams`, :class:`EnvState`;
- :mod:`ripjax.env.randomize`: domain randomization from ripjax's distributions;
- :mod:`ripjax.env.policy`: an MLP policy and its bridge back to ``rollout``/``run_sweep``;
- :mod:`ripjax.env.train`: evolution-strategy training (evosax; the ``rl`` extra);
- :mod:`ripjax.env.gym`: Gymnasium wrappers (the ``rl`` extra), registered on import of
  this package when Gymnasium is installed: ``ripjax/FurutaSwingUp-v0`` and
  ``ripjax/FurutaBalance-v0`` (without an import of ours:
  ``gymnasium.make("ripjax.env:ripjax/FurutaSwingUp-v0")``, see :mod:`ripjax.env.registration`).

A trained policy's file is the closed-loop name ``policy`` (``[policy] file = ...``) of
:func:`ripjax.closed_loop.build`, so ``ripjax simulate`` and ``ripjax sweep`` run it
(:func:`ripjax.env.policy.policy_from_config`).
"""

from .core import OBS_KINDS, TASKS, EnvConfig, EnvParams, EnvState, FurutaEnv
from .policy import init_mlp, mlp_apply, policy_closed_loop, policy_controller, sweep_policy
from .randomize import randomizer, sample_one, sample_params
from .registration import ENV_IDS, register_envs

__all__ = ["EnvConfig", "EnvParams", "EnvState", "FurutaEnv", "TASKS", "OBS_KINDS", "randomizer", "sample_params",
           "sample_one", "init_mlp", "mlp_apply", "policy_controller", "policy_closed_loop", "sweep_policy",
           "ENV_IDS", "register_envs"]  # fmt: skip

register_envs()
