"""Conformance of every controller (optax's ``float64_test`` and diffrax's per-solver tests
are the model): for each closed-loop name that :mod:`ripjax.closed_loop` knows (the learned
``policy`` included), the rig's velocity-estimate wrapper and the open-loop signals,

- its gains hold no ``dict`` anywhere and are the type ``docs/controllers.md`` names (the
  open-loop signals' gains are still a dict of numbers: not checked);
- ``init``/``step`` run under ``jit``, in a ``lax.scan`` (the engine's carry: the state a
  step returns has the tree, shapes and dtypes of the state ``init`` made) and under
  ``vmap`` (each lane equal to its own unbatched run);
- float32 in gives float32 out, float64 gives float64 (command, state, records);
- the state survives a trip through NumPy leaves (a checkpoint) bit for bit;
- ``record`` gives the scalars ``docs/controllers.md`` lists.

``test_the_checks_catch_broken_controllers`` feeds the same checks controllers broken on
purpose (an upcast to float64, a state that changes dtype, a missing record key) and expects each
to fail.
"""

import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ripjax
from ripjax.batch import cast_floats
from ripjax.closed_loop import LOOP_BUILDERS, PLANNERS, STABILIZERS, SWINGUPS, build, parse_name
from ripjax.controllers.base import Controller, Observation
from ripjax.export.rig import rig_loop

ROOT = Path(__file__).resolve().parent.parent
POLICY = {"policy": {"file": str(ROOT / "docs/results/rl_es_swingup_policy.npz")}}
NAMES = [*STABILIZERS, *SWINGUPS, *(f"{s}+{t}" for s in SWINGUPS for t in STABILIZERS), *PLANNERS, *LOOP_BUILDERS]
# a short MPC (the checks are of the protocol, not of the plan; a short horizon compiles faster)
CONFIGS = {"policy": POLICY, "mpc": {"mpc": {"horizon": 4, "iterations": 1}}}
N_STEPS, LANES = 3, 3


def documented() -> dict:
    """``{loop: (gains type name, record keys)}`` from the table in docs/controllers.md."""
    text = (ROOT / "docs/controllers.md").read_text()
    sec = text.split("## Gains and recorded values", 1)[1].split("\n## ", 1)[0]
    out = {}
    for row in re.findall(r"^\| `([^`]+)` \| `([\w.]+)`[^|]*\| ([^|]*) \|$", sec, re.M):
        name, typ, rec = row
        out[name] = (typ.split(".")[-1], set(re.findall(r"`(\w+)`", rec)))
    return out


DOCS = documented()


def expected(name: str) -> tuple[str, set]:
    """The documented gains type and record keys of a loop name (``S+T``: the supervisor's
    ``mode`` and both parts' keys)."""
    sw, st = parse_name(name)
    if name in DOCS:
        return DOCS[name]
    return DOCS["S+T"][0], DOCS["S+T"][1] - {"S", "T"} | DOCS[sw][1] | DOCS[st][1]


def loop_of(name: str, plant):
    return build(name, plant, CONFIGS.get(name), preset_name="qube2")


def container_types(tree) -> list[type]:
    """The type of every node of ``tree``, containers included (empty ones too)."""
    seen = []
    jax.tree_util.tree_map(lambda x: x, tree, is_leaf=lambda x: seen.append(type(x)) or False)
    return seen


def floating_dtypes(tree) -> set:
    return {np.dtype(x.dtype) for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)}


def x0_of(i: int, dtype):
    return jnp.asarray([0.05 * i - 0.1, 0.2, np.pi - 0.15 + 0.1 * i, 0.3 - 0.2 * i], dtype)


def run(ctrl: Controller, gains, x0):
    """``N_STEPS`` controller samples from ``x0`` (the observation held at ``x0``) in a
    ``lax.scan``: ``(state after init, final state, u (N,), records (N,) each)``."""

    def body(c, k):
        obs = Observation(x=x0, y=jnp.stack([x0[0], x0[2]]), u_prev=0.1 * k, active=k > 0)
        u, c = ctrl.step(gains, c, obs, k * 2e-3)
        return c, (u, ctrl.record(c))

    c0 = ctrl.init(gains, x0)
    c_n, (u, rec) = jax.lax.scan(body, c0, jnp.arange(N_STEPS, dtype=x0.dtype))
    return c0, c_n, u, rec


def conform(ctrl: Controller, gains, dtype, record_keys: set) -> None:
    """Every check of the module docstring but the gains' type (AssertionError if one fails)."""
    dtype = np.dtype(dtype)
    g = cast_floats(gains, dtype)
    x0 = x0_of(0, dtype)
    # shapes and dtypes without running: a step gives back the tree init made
    c0 = jax.eval_shape(ctrl.init, g, x0)
    obs = Observation(x=x0, y=x0[::2], u_prev=jnp.zeros((), dtype), active=True)
    u, c1 = jax.eval_shape(ctrl.step, g, c0, obs, jnp.zeros((), dtype))
    assert (u.shape, u.dtype) == ((), dtype), f"{ctrl.name}: u is {u.dtype}{list(u.shape)}, not a {dtype} scalar"
    assert floating_dtypes(c0) <= {dtype}, f"{ctrl.name}: init makes {floating_dtypes(c0)} from {dtype}"
    assert jax.tree_util.tree_structure(c1) == jax.tree_util.tree_structure(c0), f"{ctrl.name}: the state tree changes"
    for a, b in zip(jax.tree_util.tree_leaves(c0), jax.tree_util.tree_leaves(c1)):
        assert (a.shape, a.dtype) == (b.shape, b.dtype), f"{ctrl.name}: a state leaf {a} comes back as {b}"
    # jit, in a scan
    s0, s_n, u, rec = jax.jit(run, static_argnums=0)(ctrl, g, x0)
    assert u.dtype == dtype and bool(jnp.all(jnp.isfinite(u))), f"{ctrl.name}: u = {u}"
    assert floating_dtypes((s_n, rec)) <= {dtype}, f"{ctrl.name}: {floating_dtypes((s_n, rec))} in a {dtype} run"
    assert set(rec) == record_keys, f"{ctrl.name}: records {sorted(rec)}, documented {sorted(record_keys)}"
    assert all(v.shape == (N_STEPS,) for v in rec.values()), f"{ctrl.name}: a record is not a scalar per sample"
    # the state through NumPy leaves (a checkpoint) and back: the same next command, bit for bit
    leaves, tree = jax.tree_util.tree_flatten(s_n)
    back = jax.tree_util.tree_unflatten(tree, [np.asarray(v) for v in leaves])
    step = jax.jit(lambda c: ctrl.step(g, c, obs, jnp.zeros((), dtype)))
    np.testing.assert_array_equal(step(back)[0], step(s_n)[0])
    # vmap over a population of gains and a batch of start states: each lane its own run
    gb = jax.tree_util.tree_map(lambda *v: jnp.stack(v), *(_nudged(g, i) for i in range(LANES)))
    xb = jnp.stack([x0_of(i, dtype) for i in range(LANES)])
    ub = jax.jit(jax.vmap(run, in_axes=(None, 0, 0)), static_argnums=0)(ctrl, gb, xb)[2]
    tol = 1e-5 if dtype == np.float32 else 1e-12
    for i in range(LANES):
        ui = jax.jit(run, static_argnums=0)(ctrl, _nudged(g, i), xb[i])[2]
        np.testing.assert_allclose(ub[i], ui, rtol=tol, atol=tol, err_msg=f"{ctrl.name}: lane {i} under vmap")


def _nudged(g, i: int):
    """``g`` with every floating leaf scaled by ``1 + 1e-3 i``: a population of ``LANES`` candidates."""
    return jax.tree_util.tree_map(lambda v: v * (1 + 1e-3 * i) if jnp.issubdtype(v.dtype, jnp.floating) else v, g)


@pytest.fixture(scope="module")
def qube2():
    return ripjax.preset("qube2")


@pytest.mark.parametrize("name", NAMES)
def test_gains_are_typed_with_no_dict_anywhere(name, qube2):
    gains = loop_of(name, qube2).gains
    dicts = [t.__name__ for t in container_types(gains) if issubclass(t, dict)]
    assert not dicts, f"{name}: the gains hold {dicts}"
    assert type(gains).__name__ == expected(name)[0]
    assert hasattr(gains, "_fields")


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("name", NAMES)
def test_every_controller_conforms(name, dtype, qube2):
    loop = loop_of(name, qube2)
    conform(loop.controller, loop.gains, dtype, expected(name)[1])


@pytest.mark.parametrize("spec", ["zero", "const:1.5", "step:2@0.002", "sine:2@5", "chirp:2@1-50"])
def test_open_loop_signals_conform(spec):
    ctrl, gains = ripjax.parse_input_spec(spec, 1.0)
    for dtype in ("float32", "float64"):
        conform(ctrl, gains, dtype, set())


def test_the_docs_table_lists_every_loop():
    assert set(DOCS) == {*STABILIZERS, *SWINGUPS, "S+T", *PLANNERS, *LOOP_BUILDERS, "vel(C)"}
    assert DOCS["lqg"][1] == {f"xhat_{i}" for i in range(4)}  # the parser reads a row's keys


@pytest.mark.parametrize("name", ["pd+lqr", "energy"])
def test_the_rig_wrapper_conforms(name, qube2):
    loop = rig_loop(loop_of(name, qube2))
    assert type(loop.gains).__name__ == DOCS["vel(C)"][0]
    conform(loop.controller, loop.gains, "float32", DOCS["vel(C)"][1] - {"C"} | expected(name)[1])


def _broken(kind: str) -> Controller:
    lqg = build("lqg", ripjax.preset("qube2")).controller

    def step(g, c, obs, t):
        u, c2 = lqg.step(g, c, obs, t)
        if kind == "upcast":
            return u.astype(jnp.float64), c2
        if kind == "state dtype":
            return u, c2._replace(e_hat=c2.e_hat.astype(jnp.float64))
        return u, c2

    record = (lambda c: {}) if kind == "missing record" else lqg.record
    return Controller(init=lqg.init, step=step, record=record, name=f"broken-{kind}")


@pytest.mark.parametrize("kind", ["upcast", "state dtype", "missing record"])
def test_the_checks_catch_broken_controllers(kind):
    loop = build("lqg", ripjax.preset("qube2"))
    with pytest.raises(AssertionError):
        conform(_broken(kind), loop.gains, "float32", expected("lqg")[1])
    conform(_broken("none"), loop.gains, "float32", expected("lqg")[1])  # the same checks pass unbroken
