"""The library's shape (docs/library.md): one-way imports, imports at the top, short modules and functions."""

import ast
from pathlib import Path

import pytest

LIB = Path(__file__).resolve().parents[1] / "csnap_lib"

CHAIN = [  # docs/library.md, top to bottom: a module imports only modules of earlier rows
    {"config"},
    {"paths", "utils", "cli"},
    {"geometry"},
    {"shapes"},
    {"scenes"},
    {"render"},
    {"depth_noise"},
    {"dataset"},
    {"layout", "facing", "rgbd_input"},
    {"targets"},
    {"losses"},
    {"models"},
    {"weights"},
    {"quantize"},
    {"train"},
    {"inference"},
    {"refine"},
    {"metrics"},
    {"viz"},
    {"evaluate"},
    {"ablation", "bench", "camera_sweep", "environment", "exercises", "train.cli", "__main__", "__init__"},  # the top
]
MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 80


def _modules() -> dict:
    """``{dotted name below csnap_lib: path}`` for every module of the package."""
    out = {}
    for path in sorted(LIB.rglob("*.py")):
        parts = list(path.relative_to(LIB).with_suffix("").parts)
        if parts[-1] == "__init__" and len(parts) > 1:
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path):
    """``(target module below csnap_lib, line, at module level)`` for every import of a csnap_lib module."""
    tree = ast.parse(path.read_text())
    top = {id(node) for node in tree.body}
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    if name == "__init__":
        package = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.ImportFrom):
            if isinstance(node, ast.Import):
                assert not any(a.name.startswith("csnap_lib") for a in node.names), f"{name}: import csnap_lib..."
            continue
        if node.level == 0:
            assert not (node.module or "").startswith("csnap_lib"), f"{name}:{node.lineno}: use a relative import"
            continue
        base = package[: len(package) - (node.level - 1)]
        module = ".".join(base + ([node.module] if node.module else []))
        targets = [module] if module else []
        targets += [f"{module}.{a.name}".lstrip(".") for a in node.names if f"{module}.{a.name}".lstrip(".") in MODULES]
        for target in targets:
            if target in MODULES and target != name:
                yield target, node.lineno, id(node) in top


def _rank(name: str) -> int:
    for candidate in (name, name.split(".")[0]):
        for i, group in enumerate(CHAIN):
            if candidate in group:
                return i
    raise AssertionError(f"{name} is not in CHAIN: add it to docs/library.md and to this test")


@pytest.mark.parametrize("name", sorted(MODULES))
def test_imports_point_up_the_chain(name):
    for target, line, _ in _imports(name, MODULES[name]):
        same_package = name.split(".")[0] == target.split(".")[0]
        if same_package and name != "train.cli":
            continue  # a package's own submodules (their order is the package docstring's)
        assert _rank(target) < _rank(name), f"csnap_lib.{name}:{line} imports {target}, which is further down"


def test_no_import_cycle():
    graph = {n: {t for t, _, _ in _imports(n, p)} for n, p in MODULES.items()}
    state: dict = {}

    def visit(n, stack):
        state[n] = "open"
        for t in graph[n]:
            assert state.get(t) != "open", "import cycle: " + " -> ".join([*stack, n, t])
            if t not in state:
                visit(t, [*stack, n])
        state[n] = "done"

    for n in graph:
        if n not in state:
            visit(n, [])


def _has_reason(lines: list, node) -> bool:
    """A comment on the import, or above the block of imports it belongs to."""
    block, i = lines[node.lineno - 1: node.end_lineno], node.lineno - 2
    while i >= 0 and (not lines[i].strip() or lines[i].lstrip().startswith(("import ", "from ", "#", "matplotlib.use"))):
        block.append(lines[i])
        i -= 1
    return any("#" in line for line in block)


@pytest.mark.parametrize("name", sorted(MODULES))
def test_modules_and_functions_are_short_and_local_imports_say_why(name):
    path = MODULES[name]
    text = path.read_text()
    lines = text.splitlines()
    assert len(lines) <= MAX_MODULE_LINES, f"{path.name}: {len(lines)} lines (at most {MAX_MODULE_LINES})"
    tree = ast.parse(text)
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            n = node.end_lineno - node.lineno + 1
            assert n <= MAX_FUNCTION_LINES, f"{name}.{node.name}: {n} lines (at most {MAX_FUNCTION_LINES})"
            for inner in ast.walk(node):
                if isinstance(inner, (ast.Import, ast.ImportFrom)):
                    assert _has_reason(lines, inner), \
                        f"{name}:{inner.lineno}: a local import needs a comment that says why it is local"
