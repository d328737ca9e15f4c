"""Gymnasium registration of the ripjax envs (a no-op without Gymnasium installed).

Importing :mod:`ripjax.env` registers :data:`ENV_IDS`; ``import ripjax`` alone does not
(it does not import Gymnasium). Without an import of ours, Gymnasium's own ``module:id``
form imports and registers in one go::

    gymnasium.make("ripjax.env:ripjax/FurutaSwingUp-v0")   # later makes: "ripjax/FurutaSwingUp-v0"

An installed package cannot register itself on ``import gymnasium``: Gymnasium 1.0 removed
the ``gymnasium.envs`` entry-point plugins of 0.26-0.29 (``gymnasium/envs/registration.py``
of 1.x reads no entry points; the ``rl`` extra needs ``gymnasium>=1.0``), so ripjax declares
none.
"""

from __future__ import annotations

__all__ = ["ENV_IDS", "register_envs"]

ENV_IDS = {
    "ripjax/FurutaSwingUp-v0": "swingup",
    "ripjax/FurutaBalance-v0": "balance",
}


def register_envs() -> bool:
    """Register :data:`ENV_IDS` with Gymnasium (single and vector entry points); False if
    Gymnasium is not installed. Idempotent."""
    try:
        import gymnasium
    except ImportError:
        return False
    for env_id, task in ENV_IDS.items():
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point="ripjax.env.gym:FurutaGymEnv",
            vector_entry_point="ripjax.env.gym:FurutaVectorEnv",
            kwargs={"task": task},
            max_episode_steps=None,
        )
    return True
