"""The direction of imports between the layers (docs/design.md section 2), checked on the source.

Every import counts, at module level or inside a function. A module of a layer imports only
from layers below it (or its own layer), no module imports itself back through others, and
``qbot_runtime`` finds ``drivers`` and ``sim_backend`` only by name (device URLs, the registry).
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("qbot_runtime", "sim_backend", "drivers")

#: lowest first; a module may import its own layer and the ones before it
QBOT_LAYERS = [
    {"qbot_runtime", "qbot_runtime.errors", "qbot_runtime.ports", "qbot_runtime.clocks", "qbot_runtime.registry",
     "qbot_runtime.device_url"},
    {"qbot_runtime.config"},
    {"qbot_runtime.comm"},
    {"qbot_runtime.algorithm"},
    {"qbot_runtime.logs"},
    {"qbot_runtime.runtime"},
    {"qbot_runtime.tools", "qbot_runtime.__main__"},
]
#: which sim_backend parts may import which (besides qbot_runtime and themselves)
SIM_ALLOWED = {
    "sim_backend": set(),
    "sim_backend.dynamics": set(),
    "sim_backend.results": set(),
    "sim_backend.inprocess": {"sim_backend.dynamics", "sim_backend.results"},
    "sim_backend.batch": {"sim_backend.dynamics", "sim_backend.results"},
    "sim_backend.emulators": {"sim_backend.dynamics"},
    "sim_backend.runs": {"sim_backend.inprocess", "sim_backend.batch", "sim_backend.results"},
}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES = {module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}


def imports_of(name: str) -> set[str]:
    """The project modules ``name`` imports, anywhere in its source."""
    path = MODULES[name]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".")
                if path.name != "__init__.py":
                    base = base[:-1]
                base = base[:len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module
            found.add(mod)
            found.update(f"{mod}.{a.name}" for a in node.names)
    out = set()
    for mod in found:
        while mod and mod not in MODULES:
            mod = mod.rpartition(".")[0]
        if mod and mod != name:
            out.add(mod)
    return out


GRAPH = {name: imports_of(name) for name in MODULES}


def part(name: str, depth: int = 2) -> str:
    return ".".join(name.split(".")[:depth])


def qbot_layer(name: str) -> int:
    for i, layer in enumerate(QBOT_LAYERS):
        if name in layer or part(name) in layer:
            return i
    raise AssertionError(f"{name} is in no layer: add it to QBOT_LAYERS")


def test_every_qbot_runtime_module_imports_only_its_layer_and_the_ones_below():
    bad = []
    for name, deps in GRAPH.items():
        if not name.startswith("qbot_runtime"):
            continue
        for dep in deps:
            if dep.startswith("qbot_runtime") and qbot_layer(dep) > qbot_layer(name):
                bad.append((name, dep))
    assert bad == []


def test_qbot_runtime_never_imports_drivers_or_the_simulator():
    bad = [(n, d) for n, deps in GRAPH.items() if n.startswith("qbot_runtime")
           for d in deps if d.split(".")[0] in ("drivers", "sim_backend")]
    assert bad == []


def test_drivers_and_simulator_never_import_each_other():
    bad = [(n, d) for n, deps in GRAPH.items() for d in deps
           if {n.split(".")[0], d.split(".")[0]} == {"drivers", "sim_backend"}]
    assert bad == []


def test_the_parts_of_the_simulator_keep_apart():
    bad = []
    for name, deps in GRAPH.items():
        if not name.startswith("sim_backend"):
            continue
        mine = part(name)
        for dep in deps:
            if dep.startswith("sim_backend") and part(dep) != mine and part(dep) not in SIM_ALLOWED[mine]:
                bad.append((name, dep))
    assert bad == []


def test_no_import_cycle():
    index, low, stack, on, cycles, counter = {}, {}, [], set(), [], [0]

    def visit(v):  # Tarjan's strongly connected components
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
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
                cycles.append(sorted(comp))

    for v in GRAPH:
        if v not in index:
            visit(v)
    assert cycles == []


def test_the_checks_see_function_level_imports():
    """A guard on the test itself: an import inside a function body is found."""
    assert "qbot_runtime.registry" in GRAPH["qbot_runtime.tools.cli"]
    assert "sim_backend.batch.batch_world" in GRAPH["sim_backend.runs"]
