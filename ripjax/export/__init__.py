"""Export a closed loop's controller as the code that runs on the rig: C99, plain Python, MATLAB.

::

    from ripjax.closed_loop import build
    from ripjax.export import export_loop

    loop = build("energy+lqg", plant, preset_name="rotpen")
    export_loop(loop, "c", "out/", v_max=plant.V_max)      # out/ripjax_ctrl.h, out/ripjax_ctrl.c

The exported controller is :func:`~ripjax.export.rig.rig_loop` of the loop: encoder angles
in (velocities, where the controller needs them, from a filtered difference), motor voltage
out, clipped to ``+-v_max``, at the loop's sample time. See ``docs/export.md``.
"""

from __future__ import annotations

import re
from pathlib import Path

from ..closed_loop import ClosedLoop
from .emit import emit_c, emit_c_driver, emit_matlab, emit_python
from .program import ExportError, Program, build_program
from .rig import DEFAULT_CUTOFF_HZ, record_observations, reads_state, replay, rig_loop, with_velocity_estimate

__all__ = [
    "LANGUAGES",
    "DEFAULT_CUTOFF_HZ",
    "ExportError",
    "Program",
    "export_loop",
    "program_of",
    "record_observations",
    "replay",
    "rig_loop",
    "with_velocity_estimate",
]

LANGUAGES = ("c", "python", "matlab")


def program_of(loop: ClosedLoop, *, v_max: float, cutoff_hz: float = DEFAULT_CUTOFF_HZ) -> Program:
    """The language-neutral program of ``rig_loop(loop, cutoff_hz)``."""
    rig = rig_loop(loop, cutoff_hz)
    prog = build_program(loop, v_max, rig.gains if reads_state(loop.name) else None)
    if reads_state(loop.name):
        prog.notes.append(f"Velocities: filtered differences of the angles, cutoff {cutoff_hz!r} Hz.")
    return prog


def export_loop(loop: ClosedLoop, lang: str, out_dir, name: str = "ripjax_ctrl", *, v_max: float,
                cutoff_hz: float = DEFAULT_CUTOFF_HZ, driver: bool = False) -> list[Path]:  # fmt: skip
    """Write the controller of ``loop`` in ``lang`` (``"c"``, ``"python"`` or ``"matlab"``) to ``out_dir``.

    ``name``: a C identifier, used for the files, the functions and the state type.
    ``v_max``: the motor's voltage limit [V] (the nominal model's ``V_max``).
    ``cutoff_hz``: the velocity filter's cutoff (controllers that need velocities).
    ``driver`` (C only): also write ``NAME_driver.c``, which reads ``theta alpha`` lines
    from a file and writes one voltage per line. Returns the paths written.
    Refuses (:class:`ExportError`, one line) an unknown language, a bad name and a
    non-finite ``v_max``.
    """
    if lang not in LANGUAGES:
        raise ExportError(f"lang must be one of {', '.join(LANGUAGES)}, got {lang!r}")
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]{0,62}", name or ""):
        raise ExportError(f"name must be an identifier (a letter, then letters, digits, _), got {name!r}")
    prog = program_of(loop, v_max=v_max, cutoff_hz=cutoff_hz)
    clash = [m for m in (f"{name.upper()}_TS", f"{name.upper()}_V_MAX", f"{name.upper()}_H") if m in prog.consts]
    if lang == "c" and clash:
        raise ExportError(f"name {name!r} gives the C macro {clash[0]}, which is also a constant of this controller; "
                          "choose another name")  # fmt: skip
    title = f"ripjax closed loop {loop.name!r}"
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, str] = {}
    if lang == "c":
        files[f"{name}.h"], files[f"{name}.c"] = emit_c(prog, name, title)
        if driver:
            files[f"{name}_driver.c"] = emit_c_driver(name)
    elif lang == "python":
        files[f"{name}.py"] = emit_python(prog, name, title)
    else:
        files[f"{name}.m"] = emit_matlab(prog, name, title)
    paths = []
    for fn, text in files.items():
        (out / fn).write_text(text)
        paths.append(out / fn)
    return paths
