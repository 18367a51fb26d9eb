"""The package's layout rules, read from docs/architecture.md and checked against the code.

Each module's imports of springjax modules must be among those its row in the import table
allows; ``cli`` imports everything and nothing imports it; the allowed imports form no cycle.
"""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
PACKAGE = ROOT / "springjax"
EVERYTHING = "everything"


def _table() -> dict[str, set[str] | str]:
    """{module: the springjax modules it may import, or "everything"} from the doc's table."""
    allowed: dict[str, set[str] | str] = {}
    for line in (ROOT / "docs" / "architecture.md").read_text().splitlines():
        m = re.match(r"\|\s*`([a-z_]+)\.py`\s*\|.*\|\s*([^|]*)\|\s*$", line)
        if not m:
            continue
        cell = m.group(2).strip()
        if cell == EVERYTHING:
            allowed[m.group(1)] = EVERYTHING
        else:
            allowed[m.group(1)] = set(re.findall(r"`([a-z_]+)`", cell.split("(")[0]))
    return allowed


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, springjax module) for every import of a springjax module in ``path``."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level == 1 and node.module is None:  # from . import a, b
                found += [(node.lineno, alias.name) for alias in node.names]
            elif node.level == 1:  # from .a import x
                found.append((node.lineno, node.module.split(".")[0]))
            elif node.level == 0 and node.module and node.module.split(".")[0] == "springjax":
                parts = node.module.split(".")
                if len(parts) > 1:
                    found.append((node.lineno, parts[1]))
                else:  # from springjax import a, b: submodules or the package root
                    modules = {p.stem for p in PACKAGE.glob("*.py")}
                    found += [(node.lineno, a.name if a.name in modules else "__init__") for a in node.names]
        elif isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                if parts[0] == "springjax":
                    found.append((node.lineno, parts[1] if len(parts) > 1 else "__init__"))
    return found


MODULES = sorted(p.stem for p in PACKAGE.glob("*.py"))


def test_every_module_has_a_row():
    table = _table()
    assert sorted(table) == MODULES, (
        f"rows without a module: {set(table) - set(MODULES)}, modules without a row: {set(MODULES) - set(table)}"
    )


@pytest.mark.parametrize("module", MODULES)
def test_imports_follow_the_table(module):
    allowed = _table()[module]
    if allowed == EVERYTHING:
        return
    bad = [
        f"{module}.py:{line} imports {name}" for line, name in _imports(PACKAGE / f"{module}.py") if name not in allowed
    ]
    assert not bad, f"not allowed by docs/architecture.md: {bad}"


def test_nothing_imports_the_cli_and_the_table_has_no_cycle():
    table = _table()
    for module in MODULES:
        if module != "__main__":
            assert "cli" not in {name for _, name in _imports(PACKAGE / f"{module}.py")}, module
    graph = {m: (set() if a == EVERYTHING else a) for m, a in table.items()}
    state: dict[str, int] = {}

    def visit(m, path):
        if state.get(m) == 1:
            raise AssertionError(f"the allowed imports form a cycle: {' -> '.join([*path, m])}")
        if state.get(m) == 2:
            return
        state[m] = 1
        for n in graph.get(m, ()):
            visit(n, [*path, m])
        state[m] = 2

    for m in graph:
        visit(m, [])


def test_the_checker_sees_every_kind_of_import(tmp_path):
    # The parser must catch each spelling, or the rules above would pass by not looking.
    src = tmp_path / "x.py"
    src.write_text(
        "from . import mesh, store\nfrom .template import Template\nimport springjax\n"
        "from springjax.model import SpringModel\nfrom springjax import assets\n"
        "def f():\n    from .cli import app\n"
    )
    assert sorted(name for _, name in _imports(src)) == sorted(
        ["mesh", "store", "template", "__init__", "model", "assets", "cli"]
    )
