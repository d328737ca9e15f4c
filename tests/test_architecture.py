"""The house rules of the package layout (docs/architecture.md).

(a) No import cycle between the project's modules: every module of ``ripjax/`` and
    ``tuning/`` is parsed with ``ast`` (absolute and relative imports, at module level and
    inside functions) into the intra-project import graph, which must be acyclic.
(a') The layers of docs/architecture.md: a module imports only modules of lower layers, or
    of its own entry of its layer (its own package); a ``ripjax.cli`` subcommand imports
    no other subcommand, only ``ripjax.cli._common`` and the library.
(b) No package attribute shadows a submodule: where ``pkg/name.py`` (or ``pkg/name/``)
    exists, ``pkg.name`` is that module or absent (checked in a fresh interpreter, before
    the submodules are imported, so that what an import overwrites is seen).
"""

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("ripjax", "tuning")
# docs/architecture.md, lowest layer first. An entry is a module or package (with its
# submodules); ``ripjax`` is the package face alone. Modules not listed are not checked.
LAYERS = [
    ("ripjax.errors",),
    ("ripjax.io", "ripjax.xla_flags", "ripjax.residual"),
    ("ripjax.compile_cache", "ripjax.programs", "ripjax.params", "ripjax.kernels", "ripjax.sensors", "ripjax.data"),
    ("ripjax.dynamics", "ripjax.reference", "ripjax.distributions"),
    ("ripjax.integrate", "ripjax.linear", "ripjax.riccati", "ripjax.ilqr", "ripjax.viz"),
    ("ripjax.controllers",),
    ("ripjax.engine", "ripjax.trajopt", "ripjax.trajopt_casadi"),
    ("ripjax.batch", "ripjax.closed_loop"),
    ("ripjax.parallel", "ripjax"),
    ("ripjax.sweep", "tuning", "ripjax.identify", "ripjax.export"),
    ("ripjax.env",),
    ("ripjax.cli",),
]


def _modules() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the project's packages."""
    out = {}
    for top in PACKAGES:
        for f in sorted((ROOT / top).rglob("*.py")):
            parts = list(f.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = f
    return out


def import_graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> the project modules it imports (``from A import b`` is ``A.b`` when that
    is a module, else ``A``)."""
    graph = {}
    for name, f in modules.items():
        is_pkg = f.name == "__init__.py"
        package = name if is_pkg else name.rpartition(".")[0]
        deps = set()
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    base = ".".join(base + ([node.module] if node.module else []))
                else:
                    base = node.module
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            else:
                continue
            for t in targets:
                while t and t not in modules:  # import a.b.c of a non-module c: the module a.b
                    t = t.rpartition(".")[0]
                if t and t != name:
                    deps.add(t)
        graph[name] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[tuple[list[str], list[str]]]:
    """Per strongly connected component of more than one module: one cycle through it (a
    path a -> ... -> a) and all its members."""
    index, low, stack, on, comps, counter = {}, {}, [], set(), [], [0]

    def strong(v):  # Tarjan
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(set(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    out = []
    for comp in comps:  # a shortest way back to the smallest member
        start = min(comp)
        prev, frontier = {start: None}, [start]
        while frontier and start not in [w for v in frontier for w in graph[v]]:
            nxt = []
            for v in frontier:
                for w in sorted(graph[v] & comp):
                    if w not in prev:
                        prev[w] = v
                        nxt.append(w)
            frontier = nxt
        last = next(v for v in frontier if start in graph[v])
        path = [last]
        while prev[path[-1]] is not None:
            path.append(prev[path[-1]])
        out.append(([start] + path[::-1][1:] + [start] if len(path) > 1 else [start, last, start], sorted(comp)))
    return out


def test_the_import_graph_is_acyclic():
    modules = _modules()
    graph = import_graph(modules)
    assert "ripjax.params" in graph["ripjax.dynamics"]  # the parser sees relative imports
    found = cycles(graph)
    assert not found, "import cycles:\n" + "\n".join(
        f"{' -> '.join(path)}  (all of {', '.join(members)} import each other)" for path, members in found
    )


def _entry(module: str):
    """(layer, entry) of ``module`` in :data:`LAYERS`, or None."""
    for i, entries in enumerate(LAYERS):
        for e in entries:
            if module == e or (e != "ripjax" and module.startswith(e + ".")):
                return i, e
    return None


def test_every_import_goes_down_the_layers():
    graph = import_graph(_modules())
    assert _entry("ripjax.cli.tune") == (len(LAYERS) - 1, "ripjax.cli") and _entry("ripjax.linear") == (4, "ripjax.linear")
    bad = []
    for a, deps in sorted(graph.items()):
        for b in sorted(deps):
            la, lb = _entry(a), _entry(b)
            if la and lb and not (lb[0] < la[0] or lb[1] == la[1]):
                bad.append(f"{a} (layer {la[0]}) imports {b} (layer {lb[0]})")
    assert not bad, "imports against the layers of docs/architecture.md:\n" + "\n".join(bad)


def test_subcommands_import_only_common_and_the_library():
    graph = import_graph(_modules())
    commands = [m for m in graph if m.startswith("ripjax.cli.") and m not in ("ripjax.cli._common", "ripjax.cli.__main__")]
    assert {"ripjax.cli.simulate", "ripjax.cli.tune"} <= set(commands)
    bad = {m: sorted(d for d in graph[m] if d.startswith("ripjax.cli") and d != "ripjax.cli._common") for m in commands}
    assert not any(bad.values()), bad


def test_cycle_finder_finds_a_planted_cycle():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"e"} - {"e"}}
    assert cycles(g) == [(["a", "b", "c", "a"], ["a", "b", "c"])]
    assert cycles({"a": {"b"}, "b": set()}) == []


_SHADOW_CHECK = r"""
import importlib, json, sys
from pathlib import Path
root = Path(sys.argv[1])
pkgs = sorted({".".join(p.parent.relative_to(root).parts) for top in sys.argv[2:]
               for p in (root / top).rglob("__init__.py")}, key=lambda s: (s.count("."), s))
subs = {}
for pkg in pkgs:
    d = root.joinpath(*pkg.split("."))
    subs[pkg] = sorted({f.stem for f in d.glob("*.py") if not f.stem.startswith("__")}
                       | {c.name for c in d.iterdir() if (c / "__init__.py").is_file()})
before = {}
for pkg in pkgs:  # parents first; the submodules are not imported yet unless a package imports them
    mod = importlib.import_module(pkg)
    before[pkg] = {n: mod.__dict__[n] for n in subs[pkg] if n in mod.__dict__}
bad = []
for pkg in pkgs:
    mod = sys.modules[pkg]
    for n in subs[pkg]:
        v = before[pkg].get(n)
        if v is None and "__getattr__" in mod.__dict__:  # a lazy package face (PEP 562)
            try:
                v = mod.__getattr__(n)
            except AttributeError:
                v = None
        sub = importlib.import_module(f"{pkg}.{n}")
        if v is not None and v is not sub:
            bad.append((f"{pkg}.{n}", f"{pkg}.{n} is {type(v).__name__} {getattr(v, '__qualname__', '')}, "
                        f"not the submodule {pkg}.{n}"))
print(json.dumps(bad))
"""


@pytest.mark.slow
def test_no_package_attribute_shadows_a_submodule():
    r = subprocess.run([sys.executable, "-c", _SHADOW_CHECK, str(ROOT), *PACKAGES], capture_output=True, text=True,
                       cwd=ROOT, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    bad = dict(json.loads(r.stdout.strip().splitlines()[-1]))
    assert not bad, "package attributes shadow submodules:\n" + "\n".join(bad.values())


def test_no_test_module_defines_a_test_name_twice():
    """A second ``def test_x`` in one module replaces the first, which then never runs."""
    import collections

    twice = {}
    for f in sorted((ROOT / "tests").glob("test_*.py")):
        body = ast.parse(f.read_text()).body
        names = collections.Counter(n.name for n in body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))
                                    and n.name.startswith("test_"))  # fmt: skip
        dup = sorted(k for k, v in names.items() if v > 1)
        if dup:
            twice[f.name] = dup
    assert not twice, f"test names defined twice (the first never runs): {twice}"
