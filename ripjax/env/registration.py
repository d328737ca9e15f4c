"""Gymnasium registration of the ripjax envs (a no-op without Gymnasium installed)."""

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
