"""ripjax: design, tune and stress-test controllers of the rotary inverted (Furuta) pendulum.

Importing ripjax turns on JAX's float64 support (``jax_enable_x64``): linear analysis and
gain design need it, and rollouts then run in the precision of their initial state
(pass a ``float32`` ``x0`` for fast float32 batches).

Conventions: state ``x = (theta, theta_dot, alpha, alpha_dot)`` [rad, rad/s], ``alpha = 0``
hanging down, ``alpha = pi`` upright; input: motor voltage [V], clipped to ``+-V_max``.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from . import controllers, dynamics, linear, params  # noqa: E402
from . import data  # noqa: E402  (rig logs: ripjax.data.load_log, Log)
from .controllers import Controller, Observation, open_loop, parse_input_spec  # noqa: E402
from .dynamics import (  # noqa: E402
    accelerations,
    motor_torque,
    pendulum_energy,
    total_energy,
    vector_field,
    wrap_angle,
)
from .integrate import rk4_step  # noqa: E402
from .linear import LinearModel, analytic_linearization, ctrb_rank, linearize, obsv_rank  # noqa: E402
from .params import (  # noqa: E402
    PRESETS,
    ParamsError,
    PlantParams,
    load_params,
    params_from_dict,
    params_to_dict,
    preset,
)
from .batch import rollout_batch  # noqa: E402
from .engine import Metrics, RolloutConfig, RolloutResult, Trajectory, rollout  # noqa: E402
from .sensors import Sensor  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "Controller",
    "LinearModel",
    "Metrics",
    "Observation",
    "PRESETS",
    "ParamsError",
    "PlantParams",
    "RolloutConfig",
    "RolloutResult",
    "Sensor",
    "Trajectory",
    "accelerations",
    "analytic_linearization",
    "controllers",
    "ctrb_rank",
    "dynamics",
    "linear",
    "linearize",
    "load_params",
    "motor_torque",
    "obsv_rank",
    "open_loop",
    "params",
    "params_from_dict",
    "params_to_dict",
    "parse_input_spec",
    "pendulum_energy",
    "preset",
    "rk4_step",
    "rollout",
    "rollout_batch",
    "total_energy",
    "vector_field",
    "wrap_angle",
]
