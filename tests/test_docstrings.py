"""Docstrings as contracts (python-control's ``tests/docstrings_test.py``, optax's style):
every public function of the core modules has an ``Args:`` section naming each of its
parameters and a ``Returns:`` section."""

import importlib
import inspect
import re

import pytest

CORE = ("dynamics", "integrate", "engine", "kernels", "sensors", "params", "linear", "riccati", "ilqr")


def _public_functions():
    for name in CORE:
        mod = importlib.import_module(f"ripjax.{name}")
        for fname, obj in vars(mod).items():
            f = inspect.unwrap(obj) if callable(obj) else obj  # jax.jit's too
            if not fname.startswith("_") and inspect.isfunction(f) and f.__module__ == mod.__name__:
                yield f"ripjax.{name}.{fname}", f


def sections(doc: str) -> dict[str, list[str]]:
    """``{"Args": [documented names], "Returns": [lines]}`` of an optax-style docstring."""
    out, cur = {}, None
    for line in inspect.cleandoc(doc or "").splitlines():
        m = re.fullmatch(r"(Args|Returns|Raises):", line.strip())
        if m and not line.startswith(" "):
            cur = out.setdefault(m.group(1), [])
        elif cur is not None and line.strip():
            if not line.startswith(" "):
                cur = None  # a section ends at the next unindented line
            elif cur is out.get("Args"):
                m = re.match(r"  (\*{0,2}\w+(?:, \*{0,2}\w+)*): ", line)
                if m:
                    cur.extend(n.lstrip("*") for n in m.group(1).split(", "))
            else:
                cur.append(line.strip())
    return out


FUNCTIONS = dict(_public_functions())


def test_the_scan_finds_the_core():
    assert {"ripjax.dynamics.vector_field", "ripjax.integrate.plant_step", "ripjax.engine.rollout",
            "ripjax.riccati.dlqr", "ripjax.riccati.spectral_radius", "ripjax.kernels.matvec"} <= set(FUNCTIONS)  # fmt: skip


@pytest.mark.parametrize("name", sorted(FUNCTIONS))
def test_public_function_states_its_contract(name):
    f = FUNCTIONS[name]
    s = sections(f.__doc__)
    params = [p for p in inspect.signature(f).parameters]
    assert "Returns" in s and s["Returns"], f"{name}: no Returns: section"
    if params:
        assert "Args" in s, f"{name}: no Args: section"
        assert s["Args"] == params, f"{name}: Args: documents {s['Args']}, the signature has {params}"


def test_the_section_parser_sees_a_missing_argument():
    def f(a, b):
        """Doc.

        Args:
          a: one.

        Returns:
          a value.
        """

    s = sections(f.__doc__)
    assert s["Args"] == ["a"] and s["Returns"] == ["a value."]
    assert sections("No sections.") == {}
