"""The native module's type stubs (``_core.pyi``, made by nanobind's stubgen at build time) and docstrings."""

from __future__ import annotations

import ast
import enum
import importlib.util
from pathlib import Path

import pytest

import p35p_sfm
from p35p_sfm import _core

STUB = Path(_core.__file__).with_name("_core.pyi")


def public(names) -> set[str]:
    return {name for name in names if not name.startswith("_")}


def native_members(cls: type) -> set[str]:
    """The public members the binding defines (not those Python code adds, e.g. ``cam_from_world``)."""
    members = set()
    for name, value in vars(cls).items():
        function = value.fget if isinstance(value, property) else value
        if not name.startswith("_") and type(function).__module__ == "nanobind":
            members.add(name)
    if issubclass(cls, enum.Enum):
        members |= set(cls.__members__)
    return members


@pytest.fixture(scope="module")
def stub() -> ast.Module:
    assert STUB.is_file(), f"no stub next to the native module: {STUB}"
    return ast.parse(STUB.read_text(), filename=str(STUB))


def stub_members(node: ast.ClassDef) -> set[str]:
    names = set()
    for item in node.body:
        if isinstance(item, ast.FunctionDef):
            names.add(item.name)
        elif isinstance(item, ast.Assign):
            names |= {target.id for target in item.targets if isinstance(target, ast.Name)}
    return public(names)


def is_setter(node: ast.AST) -> bool:
    return isinstance(node, ast.FunctionDef) and any(
        isinstance(d, ast.Attribute) and d.attr == "setter" for d in node.decorator_list
    )


def test_stub_and_marker_are_installed_with_the_module():
    assert STUB.is_file()
    assert Path(p35p_sfm.__file__).with_name("py.typed").is_file()


def test_stub_names_what_the_module_binds(stub):
    defined = {node.name: node for node in stub.body if isinstance(node, ast.ClassDef | ast.FunctionDef)}
    assert set(defined) == public(dir(_core))
    for name, node in defined.items():
        if isinstance(node, ast.ClassDef):
            assert stub_members(node) == native_members(getattr(_core, name)), name


def test_stub_runs_as_python():
    spec = importlib.util.spec_from_loader("_core_stub", loader=None)
    module = importlib.util.module_from_spec(spec)
    # dont_inherit: evaluate the annotations (this file's `from __future__ import annotations` would not).
    exec(compile(STUB.read_text(), str(STUB), "exec", dont_inherit=True), module.__dict__)
    assert module.estimate_pose_focal.__annotations__["options"] is module.RansacOptions


def test_every_bound_name_has_a_docstring(stub):
    # In the stub, which is what editors show: the module, every class, function and
    # property (a setter shares its getter's), and every enum value (the string after it).
    assert ast.get_docstring(stub)
    for node in ast.walk(stub):
        if isinstance(node, ast.ClassDef | ast.FunctionDef) and not is_setter(node):
            assert ast.get_docstring(node), node.name
        if isinstance(node, ast.ClassDef):
            for item, after in zip(node.body, node.body[1:] + [None]):
                if isinstance(item, ast.Assign):
                    assert isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant), item.targets[0].id
    # At run time too, for help(): the fields (a function's __doc__ always holds its signature).
    for name in public(dir(_core)):
        cls = getattr(_core, name)
        for member, value in vars(cls).items() if isinstance(cls, type) else ():
            if isinstance(value, property) and member in native_members(cls):
                assert value.__doc__, f"{name}.{member}"
