"""The package's layers, read from the source: no import circles, nothing imported from a higher floor.

Every import counts, at module level or inside a function, and so do module names handed to
``importlib.import_module`` as string literals: a lazy import cannot hide an edge. An import inside a
function is allowed only where it keeps a heavy dependency (torch, pybullet, lightning, ...) off the
import path of the caller; an internal module that pulls none of them is imported at the top.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"

# Floors, lowest first. A module may import from its own package and from lower floors; packages on
# one floor are independent of each other.
LAYERS: list[tuple[str, ...]] = [
    ("utils",),
    ("structures",),
    ("data", "modeling"),
    ("export",),
    ("inference",),
    ("evaluation", "sim"),
    ("training",),
    ("apps",),
    ("__main__",),
]
FLOOR = {pkg: i for i, pkgs in enumerate(LAYERS) for pkg in pkgs}

# Third-party packages heavy enough to be imported lazily (import time or an optional extra).
HEAVY = {"torch", "pybullet", "lightning", "transformers", "onnxruntime", "onnx", "fastapi", "uvicorn",
         "safetensors", "scipy", "skimage", "PIL", "yaml", "matplotlib", "tifffile", "cv2", "pandas"}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


class _Imports(ast.NodeVisitor):
    def __init__(self, module: str, is_package: bool) -> None:
        self.package = module if is_package else module.rpartition(".")[0]
        self.edges: list[tuple[str, int, bool]] = []  # (target, line, inside a function)
        self.external: list[tuple[str, bool]] = []
        self.depth = 0

    def _add(self, target: str, line: int) -> None:
        if target == "graspsam" or target.startswith("graspsam."):
            self.edges.append((target, line, self.depth > 0))
        else:
            self.external.append((target.partition(".")[0], self.depth > 0))

    def visit_FunctionDef(self, node: ast.AST) -> None:
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_AsyncFunctionDef = visit_FunctionDef

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self._add(alias.name, node.lineno)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        if node.level:
            base = self.package.split(".")
            base = base[: len(base) - (node.level - 1)]
            module = ".".join(base + ([node.module] if node.module else []))
        else:
            module = node.module or ""
        self._add(module, node.lineno)
        for alias in node.names:  # `from graspsam.x import y` may import the submodule x.y
            self._add(f"{module}.{alias.name}", node.lineno)

    def visit_Call(self, node: ast.Call) -> None:
        func = node.func
        name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
        if name in ("import_module", "__import__") and node.args:
            arg = node.args[0]
            if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                self._add(arg.value, node.lineno)
            elif isinstance(arg, ast.JoinedStr):  # f"graspsam.pkg.{name}": an edge into that package
                head = arg.values[0]
                if isinstance(head, ast.Constant) and str(head.value).startswith("graspsam."):
                    self._add(str(head.value).rstrip("."), node.lineno)
        self.generic_visit(node)


def _graph() -> tuple[dict[str, list[tuple[str, int, bool]]], dict[str, list[tuple[str, bool]]]]:
    files = {_module_name(p): p for p in SRC.rglob("*.py")}
    edges: dict[str, list[tuple[str, int, bool]]] = {}
    external: dict[str, list[tuple[str, bool]]] = {}
    for module, path in files.items():
        visitor = _Imports(module, path.name == "__init__.py")
        visitor.visit(ast.parse(path.read_text(), str(path)))
        # Only edges to modules that exist (``from pkg import name`` also yields pkg.name).
        edges[module] = [(t, line, lazy) for t, line, lazy in visitor.edges if t in files and t != module]
        external[module] = visitor.external
    return edges, external


EDGES, EXTERNAL = _graph()
# Packages whose __init__ resolves names on first use (a module-level __getattr__).
LAZY_PACKAGES = {
    _module_name(p) for p in SRC.rglob("__init__.py")
    if any(isinstance(n, ast.FunctionDef) and n.name == "__getattr__" for n in ast.parse(p.read_text()).body)
}


def _package(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_every_package_has_a_floor() -> None:
    unplaced = sorted({_package(m) for m in EDGES if _package(m) and _package(m) not in FLOOR})
    assert not unplaced, f"packages without a floor in LAYERS: {unplaced}"


def test_no_import_from_a_higher_floor_or_a_sibling_package() -> None:
    wrong = []
    for module, targets in EDGES.items():
        src = _package(module)
        for target, line, _lazy in targets:
            dst = _package(target)
            if not src or not dst or src == dst:
                continue
            if FLOOR[dst] >= FLOOR[src]:
                wrong.append(f"{module}:{line} -> {target} ({src}: floor {FLOOR[src]}, {dst}: {FLOOR[dst]})")
    assert not wrong, "imports against the layers:\n" + "\n".join(wrong)


def _cycles() -> list[list[str]]:
    # Tarjan's strongly connected components over every edge, lazy ones included.
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    sys.setrecursionlimit(10000)

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w, _line, _lazy in EDGES.get(v, []):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(EDGES):
        if v not in index:
            visit(v)
    return found


def test_no_import_circles() -> None:
    # A package's __init__ that re-exports its own modules lazily is not a circle of files.
    cycles = [c for c in _cycles() if not all(m.count(".") <= 1 or m.endswith("__init__") for m in c)]
    assert not cycles, "import circles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def _pulls_heavy(module: str, seen: set[str] | None = None, as_parent: bool = False) -> bool:
    """Whether importing ``module`` imports a heavy third-party package at module level."""
    seen = set() if seen is None else seen
    if (module, as_parent) in seen:
        return False
    seen.add((module, as_parent))
    if module in LAZY_PACKAGES and not as_parent:  # ``from pkg import Name`` may load any of its modules
        return True
    if any(name in HEAVY for name, lazy in EXTERNAL.get(module, []) if not lazy):
        return True
    parent = module.rpartition(".")[0]
    if parent and _pulls_heavy(parent, seen, as_parent=True):  # Python imports the enclosing packages first
        return True
    return any(_pulls_heavy(t, seen) for t, _line, lazy in EDGES.get(module, []) if not lazy)


def test_imports_inside_functions_only_keep_heavy_dependencies_lazy() -> None:
    pointless = []
    for module, targets in EDGES.items():
        eager = {t for t, _line, lazy in targets if not lazy}
        for target, line, lazy in targets:
            if lazy and target not in eager and not _pulls_heavy(target):
                pointless.append(f"{module}:{line} imports {target} inside a function")
    assert not pointless, "imports inside functions that keep nothing heavy lazy:\n" + "\n".join(pointless)


def test_product_files_stay_small() -> None:
    big = sorted(
        f"{p.relative_to(SRC)}: {n} lines"
        for p in SRC.rglob("*.py")
        if (n := len(p.read_text().splitlines())) > 500
    )
    assert not big, "files over 500 lines:\n" + "\n".join(big)


def _run_fresh(code: str) -> None:
    """Run ``code`` in a fresh interpreter (nothing imported yet); fail with its stderr."""
    import subprocess

    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_top_level_names_are_lazy_and_resolve() -> None:
    _run_fresh(
        "import sys, graspsam\n"
        "assert 'torch' not in sys.modules, 'import graspsam pulled torch'\n"
        "from graspsam import GraspPredictor, GraspResult, Grasps, Prompt\n"
        "from graspsam import list_models, load_model, model_info\n"
        "from graspsam.inference.predictor import GraspPredictor as P\n"
        "assert GraspPredictor is P and callable(load_model) and 'graspsam_default' in list_models()\n"
    )
    import graspsam

    try:
        graspsam.NotAName  # noqa: B018
    except AttributeError as exc:
        assert "NotAName" in str(exc)
    else:
        raise AssertionError("an unknown attribute of graspsam must raise AttributeError")


def test_building_the_command_line_imports_no_torch() -> None:
    _run_fresh(
        "import sys\n"
        "from graspsam.apps.cli import build_parser\n"
        "build_parser()\n"
        "heavy = sorted(m for m in ('torch', 'lightning', 'pybullet', 'fastapi') if m in sys.modules)\n"
        "assert not heavy, f'graspsam --help imports {heavy}'\n"
    )
