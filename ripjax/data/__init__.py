"""``ripjax.data``: real rigs' logs -> one validated record, :class:`Log`.

A :class:`Log` is SI and ripjax's convention: ``t`` [s] strictly increasing; ``theta``
[rad] the arm angle, unwrapped, counter-clockwise seen from above; ``alpha`` [rad] the
pendulum angle, unwrapped, ``alpha = 0`` hanging, ``alpha = pi`` upright, positive swinging
the bob towards the arm's positive motion, ``alpha[0]`` in ``(-pi, pi]``; ``voltage`` [V]
applied, positive accelerates ``theta`` positively; ``theta_dot``, ``alpha_dot`` [rad/s]
or ``None``; ``extra`` the other per-sample columns as logged; ``source`` the file name.

* :func:`load_log` reads CSV, NPZ, Parquet and MATLAB ``.mat`` files and converts any
  file convention: ``alpha = sign_alpha * a (+ pi if alpha_zero == "up")``,
  ``theta = sign_theta * th``, ``voltage = sign_voltage * v``, degrees, wrapped angles,
  renamed columns, a sample time instead of a time column (see :mod:`ripjax.data.load`).
* :func:`load_qube2_swingup`, :func:`load_qube1_balance` read the two real-rig sets in
  ``../shared/realdata`` (:func:`shared_realdata_dir`).
* :func:`estimate_velocity` differentiates a measured angle (Savitzky-Golay, centred).

Every refusal is a :class:`LogError` (a ``ValueError``) with a one-line message naming the
file, and where it applies the column and the row (rows count samples from 0; CSV
messages add the file's line). How to bring your own rig's log:
``docs/identification_data.md``.
"""

from .formats import FORMATS
from .load import load_log
from .log import Log, LogError, log_from_arrays
from .rigs import load_qube1_balance, load_qube2_swingup, shared_realdata_dir
from .velocity import estimate_velocity

__all__ = [
    "FORMATS",
    "Log",
    "LogError",
    "estimate_velocity",
    "load_log",
    "load_qube1_balance",
    "load_qube2_swingup",
    "log_from_arrays",
    "shared_realdata_dir",
]
