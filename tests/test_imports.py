"""The package's module graph: its layers (an import only goes down, function-level imports
included), no import cycles, a lazy ``calm_jax`` package, and a jax-free Hydra plugin scan.
Costs about 3 s (one subprocess)."""

import ast
import subprocess
import sys
from pathlib import Path

PKG = Path(__file__).resolve().parent.parent / "calm_jax"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PKG.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """calm_jax module -> the calm_jax modules it imports anywhere in its source (a submodule
    import also runs its parent packages, except those the importer itself lies in)."""
    modules = {_module_name(p): p for p in PKG.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules
                           else node.module for a in node.names]
            else:
                continue
            for t in targets:
                if not t.startswith("calm_jax"):
                    continue
                parts = t.split(".")
                for i in range(2, len(parts) + 1):  # parent packages, then the module
                    dep = ".".join(parts[:i])
                    if dep in modules and dep != name and not name.startswith(dep + "."):
                        deps.add(dep)
        graph[name] = deps
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of the graph (as a path that returns to its start), or None."""
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                return stack[stack.index(d):] + [d]
            if d not in state and (c := visit(d)):
                return c
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (c := visit(m)):
            return c
    return None


LAYERS = ("core", "dynamics", "worlds", "model", "sim", "config", "io", "run", "cli")
"""calm_jax's subpackages, lowest first (docs/architecture.md draws them): a module may import
its own layer and the layers before it, never one after it."""


def layer(module: str) -> int:
    """The layer index of a calm_jax module (the top-level package counts as the top)."""
    parts = module.split(".")
    return LAYERS.index(parts[1]) if len(parts) > 1 else len(LAYERS)


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    """Every import of the graph that goes up the layers, as "importer -> imported"."""
    return [f"{m} -> {d}" for m, deps in sorted(graph.items()) for d in sorted(deps)
            if layer(d) > layer(m)]


def test_every_module_lies_in_a_layer():
    assert {m.split(".")[1] for m in import_graph() if m != "calm_jax"} == set(LAYERS)


def test_imports_only_go_down_the_layers():
    assert upward_imports({"calm_jax.core.tree": {"calm_jax.sim.step"}}) == [
        "calm_jax.core.tree -> calm_jax.sim.step"]  # (the check finds a planted violation)
    assert upward_imports(import_graph()) == []


def test_find_cycle_finds_a_planted_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_calm_jax_has_no_import_cycles():
    graph = import_graph()
    assert "calm_jax.sim.rollout" in graph and "calm_jax.sim.step" in graph["calm_jax.sim.rollout"]
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph))


def test_package_and_plugin_scan_do_not_import_jax():
    """``import calm_jax`` (lazy exports) and the launcher's modules, which Hydra's plugin scan
    imports for every app, start without JAX."""
    code = ("import sys, calm_jax, calm_jax.io.files, calm_jax.run.handoff, "
            "hydra_plugins.calm_batched_launcher.batched_launcher; "
            "assert 'jax' not in sys.modules, sorted(m for m in sys.modules if 'jax' in m); "
            "assert callable(calm_jax.safety_filter)")
    subprocess.run([sys.executable, "-c", code], check=True)
