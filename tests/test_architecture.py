"""The layers import only downward: ``ftcjax`` (the library, its command-line plumbing ``ftcjax.cli``
and its writer ``ftcjax.files`` included) -> ``tuning`` -> the commands (``experiments``). Drawn
from every import statement of every module, function-local ones included."""

import ast
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ORDER = ("ftcjax", "tuning", "experiments")          # each may import only those before it


def _imports(package):
    for folder, _, files in os.walk(os.path.join(ROOT, package)):
        for f in files:
            if f.endswith(".py"):
                path = os.path.join(folder, f)
                for node in ast.walk(ast.parse(open(path).read())):
                    if isinstance(node, ast.Import):
                        yield path, [a.name for a in node.names]
                    elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                        yield path, [node.module]


def test_no_module_imports_a_layer_above_its_own():
    upward = []
    for i, package in enumerate(ORDER):
        above = set(ORDER[i + 1:])
        for path, modules in _imports(package):
            upward += [(os.path.relpath(path, ROOT), m) for m in modules if m.split(".")[0] in above]
    assert not upward, upward


def test_the_check_sees_imports():
    """The walk finds the downward imports it should (a check that reads nothing cannot fail)."""
    found = {m.split(".")[0] for _, ms in _imports("experiments") for m in ms}
    assert {"ftcjax", "tuning"} <= found


# Modules over 400 lines and functions over 80, each with the reason it stays whole.
LONG_MODULES = {}
LONG_FUNCTIONS = {}


def _sources():
    for package in ORDER:
        for folder, _, files in os.walk(os.path.join(ROOT, package)):
            for f in files:
                if f.endswith(".py"):
                    path = os.path.join(folder, f)
                    yield os.path.relpath(path, ROOT), open(path).read()


def test_modules_stay_small_and_functions_short():
    """No module over 400 lines, no function over 80, except those listed with their reason: the
    sizes the architecture keeps (docs/architecture.md)."""
    long_modules, long_functions = [], []
    for rel, text in _sources():
        if text.count("\n") > 400 and rel not in LONG_MODULES:
            long_modules.append((rel, text.count("\n")))
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > 80 and f"{rel}:{node.name}" not in LONG_FUNCTIONS:
                    long_functions.append((rel, node.name, n))
    assert not long_modules and not long_functions, (long_modules, long_functions)
    assert len(list(_sources())) > 50                    # the walk reads the tree
