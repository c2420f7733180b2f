"""The package's layers (docs/architecture.md): each module imports only from its own layer or
below, there are no import cycles, and the library does not pay for its heavy optional imports."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
import types
from pathlib import Path

import p35p_sfm

PACKAGE = Path(p35p_sfm.__file__).parent

# Module → (layer, rank within the layer). A module may import a module of a lower layer, or of
# its own layer with a lower or equal rank; importing a subpackage means importing its __init__.
LAYERS: dict[str, tuple[int, int]] = {
    "errors": (0, 0),
    "events": (0, 0),
    "io": (0, 1),
    "geometry": (0, 0),
    "features": (1, 0),
    "matching": (1, 1),
    "synthetic": (1, 0),
    "partition": (1, 0),
    "export": (1, 0),
    "viz.options": (1, 0),
    "mapper.options": (1, 0),
    "mapper.observations": (1, 0),
    "mapper.session": (1, 1),
    "mapper.priors": (1, 1),
    "mapper.uncertainty": (1, 2),
    "mapper.registration": (1, 2),
    "mapper.bundle": (1, 2),
    "mapper.initial_pair": (1, 3),
    "mapper.merge": (1, 4),
    "mapper.pipeline": (1, 5),
    "mapper": (1, 6),
    "register.options": (2, 0),
    "register.results": (2, 0),
    "register.working_database": (2, 1),
    "register.candidates": (2, 1),
    "register.pipeline": (2, 2),
    "register": (2, 3),
    "parallel": (2, 0),
    "config": (3, 0),
    "pipeline": (4, 0),
    "dropin": (4, 0),
    "evaluate": (5, 0),
    "plots": (5, 0),
    "viz.rerun_recorder": (5, 0),
    "viz": (5, 1),
    "testing": (6, 0),
    "testing.problems": (6, 0),
    "testing.checks": (6, 0),
    "testing.datasets": (6, 0),
    "testing.registration": (6, 0),
    "testing.reregistration": (6, 1),
    "testing.foreign_database": (6, 0),
    "cli": (6, 0),
    "": (7, 0),  # the package itself re-exports lazily from every layer
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """Modules of the package that ``path`` imports anywhere (also inside functions)."""
    name = _module_name(path)
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level and not node.module and all(a.name == "_core" for a in node.names):
                continue
            if node.level:
                base = package[: len(package) - node.level + 1] if node.level > 1 else package
                target = ".".join([*base, *(node.module.split(".") if node.module else [])])
            elif node.module and node.module.startswith("p35p_sfm"):
                target = node.module.removeprefix("p35p_sfm").lstrip(".")
            else:
                continue
            for alias in node.names:  # `from . import x` may import a module
                if alias.name == "_core":  # the native core: below every layer
                    continue
                candidate = f"{target}.{alias.name}".lstrip(".")
                found.add(candidate if candidate in LAYERS else target)
        elif isinstance(node, ast.Import):
            found |= {a.name.removeprefix("p35p_sfm").lstrip(".") for a in node.names if a.name.startswith("p35p_sfm.")}
    found.discard(name)
    return {module for module in found if module != "_core"}


def _graph() -> dict[str, set[str]]:
    return {_module_name(path): _imports(path) for path in PACKAGE.rglob("*.py")}


def test_every_module_has_a_layer() -> None:
    unplaced = sorted(set(_graph()) - set(LAYERS))
    assert not unplaced, f"modules without a layer in tests/test_architecture.py: {unplaced}"


def test_no_import_points_up_a_layer() -> None:
    upward = [
        f"{module} {LAYERS[module]} imports {target} {LAYERS[target]}"
        for module, targets in _graph().items()
        for target in targets
        if module in LAYERS and target in LAYERS and LAYERS[target] > LAYERS[module]
    ]
    assert not upward, "\n".join(upward)


def test_no_import_cycles() -> None:
    graph = _graph()
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    cycles: list[list[str]] = []

    def visit(module: str, stack: list[str]) -> None:
        state[module] = 1
        for target in sorted(graph.get(module, ())):
            if state.get(target) == 1:
                cycles.append([*stack[stack.index(target) :], target])
            elif target not in state:
                visit(target, [*stack, target])
        state[module] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    assert not cycles, "\n".join(" → ".join(cycle) for cycle in cycles)


def test_library_imports_load_neither_rerun_nor_open3d(tmp_path: Path) -> None:
    script = (
        "import sys\n"
        "import p35p_sfm, p35p_sfm.pipeline, p35p_sfm.register, p35p_sfm.cli, p35p_sfm.config\n"
        "p35p_sfm.estimate_pose_focal\n"
        "print(sorted(m for m in ('rerun', 'open3d', 'ray') if m in sys.modules))\n"
    )
    # Run outside the checkout, so that the installed package (with its native core) is imported.
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout


def test_every_lazy_export_is_what_it_promises_after_its_module_is_imported() -> None:
    """A module named like the function it defines would replace it as the package's attribute
    once imported (``p35p_sfm.reconstruct`` was the module after ``import p35p_sfm.reconstruct``)."""
    for name in p35p_sfm.__all__:
        importlib.import_module(getattr(p35p_sfm, name).__module__)
        assert not isinstance(getattr(p35p_sfm, name), types.ModuleType), f"p35p_sfm.{name} is a module"


#: Longest function (decorators and docstring included) the package may hold.
MAX_FUNCTION_LINES = 80


def test_no_function_is_longer_than_80_lines() -> None:
    long = [
        f"{path.relative_to(PACKAGE)}:{node.lineno} {node.name} ({length} lines)"
        for path in sorted(PACKAGE.rglob("*.py"))
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
        and (length := node.end_lineno - min([node.lineno, *(d.lineno for d in node.decorator_list)]) + 1)
        > MAX_FUNCTION_LINES
    ]
    assert not long, "split these along their steps:\n" + "\n".join(long)
