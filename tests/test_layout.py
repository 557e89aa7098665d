"""The library's import graph: no circle, and every import of the project's own modules at the
top of its module, so the arrows a reader follows are the ones Python follows."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: Package -> its folder (pyproject's package-dir).
PACKAGES = {"compass_rl": ROOT / "compass_rl", "compass_rl.envs": ROOT / "envs",
            "compass_rl.modules": ROOT / "modules"}


def _modules() -> dict[str, Path]:
    found = {}
    for package, folder in PACKAGES.items():
        for path in folder.rglob("*.py"):
            parts = [p for p in path.relative_to(folder).with_suffix("").parts if p != "__init__"]
            name = ".".join([package, *parts])
            if not any(name.startswith(f"{other}.") or name == other for other in PACKAGES
                       if other != package and other.startswith(f"{package}.")):
                found[name] = path
    return found


def _targets(node, modules: dict) -> set[str]:
    """The project modules one import statement loads (a submodule, else its package)."""
    if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("compass_rl"):
        names = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules
                 else node.module for a in node.names]
    elif isinstance(node, ast.Import):
        names = [a.name for a in node.names if a.name.startswith("compass_rl")]
    else:
        return set()
    out = set()
    for name in names:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        if name:
            out.add(name)
    return out


def _graph():
    modules = _modules()
    edges, local = {m: set() for m in modules}, []
    for name, path in modules.items():
        tree = ast.parse(path.read_text())
        top = {id(n) for n in tree.body}
        for node in ast.walk(tree):
            targets = _targets(node, modules) - {name}
            edges[name] |= targets
            if targets and id(node) not in top:
                local.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    return edges, local


def _cycle(edges: dict) -> list[str] | None:
    """One import circle of ``edges`` (depth-first), or None."""
    state, stack = {}, []

    def visit(v):
        state[v] = "open"
        stack.append(v)
        for w in sorted(edges[v]):
            if state.get(w) == "open":
                return stack[stack.index(w):] + [w]
            if w not in state and (found := visit(w)):
                return found
        state[v] = "done"
        stack.pop()
        return None

    for v in sorted(edges):
        if v not in state and (found := visit(v)):
            return found
    return None


def test_no_import_circle():
    edges, _ = _graph()
    assert len(edges) > 40
    assert _cycle(edges) is None, " -> ".join(_cycle(edges))


def test_the_project_is_imported_at_the_top_of_each_module():
    _, local = _graph()
    assert local == [], f"function-local imports of compass_rl modules: {local}"


def test_the_check_sees_a_circle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


#: The library's layers, lowest first: a module imports only from its own layer or below.
LAYERS = (
    ("infrastructure", ("compass_rl", "compass_rl.errors", "compass_rl.io", "compass_rl.log",
                        "compass_rl.keys", "compass_rl.graph", "compass_rl.memory",
                        "compass_rl.inputs", "compass_rl.cli", "compass_rl.precision",
                        "compass_rl.distributed", "compass_rl.checkpoint")),
    ("language", ("compass_rl.language",)),
    ("config", ("compass_rl.config",)),
    ("env and modules", ("compass_rl.envs", "compass_rl.modules", "compass_rl.expert")),
    ("policy building", ("compass_rl.policies", "compass_rl.release", "compass_rl.conf")),
    ("evaluation", ("compass_rl.evaluation",)),
    ("training", ("compass_rl.training",)),
    ("live flight", ("compass_rl.live",)),
)


def _layer(module: str) -> int:
    """The index in :data:`LAYERS` of the longest prefix naming ``module``."""
    matches = [(len(p), i) for i, (_, prefixes) in enumerate(LAYERS) for p in prefixes
               if module == p or module.startswith(f"{p}.")]
    assert matches, f"{module} is in no layer of LAYERS"
    return max(matches)[1]


def test_every_import_runs_down_the_layers():
    edges, _ = _graph()
    upward = [f"{a} ({LAYERS[_layer(a)][0]}) -> {b} ({LAYERS[_layer(b)][0]})"
              for a, targets in sorted(edges.items()) for b in sorted(targets)
              if _layer(b) > _layer(a)]
    assert upward == []
    assert _layer("compass_rl.training.tbptt") > _layer("compass_rl.evaluation.flight")
