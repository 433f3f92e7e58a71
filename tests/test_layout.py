"""The package's floors (DESIGN.md §1): a module imports only from its own folder and from
folders on lower floors, and no two modules import each other, directly or around a loop."""
import ast
import os
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "python" / "nassd"
# Folder -> floor. Folders on one floor are independent of each other.
FLOORS = {"": 0, "runtime": 0, "models": 1, "data": 1, "pictures": 2, "evaluation": 3, "mvs": 4,
          "training": 4, "commands": 5, "cli": 6}


def module_name(path: Path) -> str:
    parts = ["nassd", *path.relative_to(PACKAGE).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def folder(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def imports(path: Path) -> set[str]:
    """The nassd modules ``path`` imports anywhere in it (lazy imports in functions too)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "nassd" or node.module.startswith("nassd."):
                found.add(node.module)
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("nassd.")}
        elif isinstance(node, ast.ImportFrom) and node.level > 0:
            found.add("<relative>")
    return found


def graph() -> dict[str, set[str]]:
    return {module_name(p): imports(p) for p in PACKAGE.rglob("*.py")}


def test_every_folder_has_a_floor_and_an_init_that_says_what_it_holds():
    for path in PACKAGE.rglob("*.py"):
        assert folder(module_name(path)) in FLOORS, f"{path}: folder without a floor"
    for init in PACKAGE.rglob("__init__.py"):
        doc = ast.get_docstring(ast.parse(init.read_text()))
        assert doc and len(doc) > 40, f"{init}: say in a line or two what the folder holds"


def test_imports_go_down_the_floors_only():
    wrong = []
    for module, targets in graph().items():
        assert "<relative>" not in targets, f"{module}: relative import (absolute ones name the floor)"
        here = folder(module)
        for target in targets:
            there = folder(target)
            if there != here and not FLOORS[there] < FLOORS[here]:
                wrong.append(f"{module} -> {target}")
    assert not wrong, "imports up or sideways across floors:\n" + "\n".join(wrong)


def test_no_import_cycle():
    edges = graph()
    modules = set(edges)

    def resolve(target: str) -> str:
        # `from nassd.data import x` imports the package nassd.data (its __init__).
        return target if target in modules else target.rpartition(".")[0]

    edges = {m: {resolve(t) for t in ts} - {m} for m, ts in edges.items()}
    # A package's __init__ importing its own modules is not a cycle of theirs when they import
    # siblings by full name; count only edges into a package's __init__ from outside it.
    edges = {m: {t for t in ts if not (m.startswith(t + "."))} for m, ts in edges.items()}
    state, stack = {}, []

    def visit(m: str) -> None:
        state[m] = "open"
        stack.append(m)
        for t in sorted(edges.get(m, ())):
            if state.get(t) == "open":
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(t):] + [t]))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = "done"

    for m in sorted(edges):
        if m not in state:
            visit(m)


def test_command_modules_are_fronts():
    """A command module parses, calls the library and prints: no classes, short."""
    for path in (PACKAGE / "commands").glob("*.py"):
        tree = ast.parse(path.read_text())
        assert not any(isinstance(n, ast.ClassDef) for n in tree.body), f"{path}: a class"
        assert len(path.read_text().splitlines()) <= 150, f"{path}: over 150 lines"


def test_the_cli_starts_without_matplotlib():
    """Figures load when a command draws one: every `nassd` start (and each CLI test's
    interpreter) saves matplotlib's import, about a fifth of the start."""
    code = ("import sys, nassd.cli, nassd.pictures; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'matplotlib'))")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(PACKAGE.parent), *filter(None, [os.environ.get("PYTHONPATH")])])}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         check=True).stdout
    assert out.strip() == "[]", out
