"""The runtime's one hardware seam, checked in the source (issue 11).

Only ``runtime/canbus.py`` imports python-can at run time (elsewhere in the runtime an import of
``can`` under ``if TYPE_CHECKING:`` names a type and opens nothing), and ``canbus`` reads no
private attribute of another object: what it needs of python-can is public (``fileno()``,
``protocol``, ``filters``, the udp_multicast codec), so a python-can release that reshuffles its
internals cannot break it silently.
"""

from __future__ import annotations

import ast
from pathlib import Path

import solenoid_service

RUNTIME = Path(solenoid_service.__file__).parent / "runtime"


def runtime_imports_of_can(tree: ast.Module) -> list[int]:
    """Line numbers of ``import can`` / ``from can ...`` outside ``if TYPE_CHECKING:`` blocks."""
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            skip.update(id(n) for stmt in node.body for n in ast.walk(stmt))
    lines = []
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import) and any(a.name == "can" or a.name.startswith("can.") for a in node.names):
            lines.append(node.lineno)
        elif (
            isinstance(node, ast.ImportFrom)
            and node.level == 0
            and node.module
            and (node.module == "can" or node.module.startswith("can."))
        ):
            lines.append(node.lineno)
    return lines


def test_only_canbus_imports_python_can():
    found = {p.name: runtime_imports_of_can(ast.parse(p.read_text())) for p in sorted(RUNTIME.glob("*.py"))}
    assert found["canbus.py"], "canbus.py should import python-can (or this test looks at the wrong place)"
    others = {name: lines for name, lines in found.items() if lines and name != "canbus.py"}
    assert others == {}, f"python-can imported outside runtime/canbus.py: {others}"


def test_the_checker_sees_an_import_outside_type_checking():
    tree = ast.parse(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import can\n"
        "def f():\n    from can.interfaces import udp_multicast\n"
    )
    assert runtime_imports_of_can(tree) == [5]


def test_canbus_reads_no_private_attribute_of_another_object():
    tree = ast.parse((RUNTIME / "canbus.py").read_text())
    private = sorted(
        {
            (node.lineno, ast.unparse(node))
            for node in ast.walk(tree)
            if isinstance(node, ast.Attribute)
            and node.attr.startswith("_")
            and not node.attr.startswith("__")
            and not (isinstance(node.value, ast.Name) and node.value.id in ("self", "cls"))
        }
    )
    assert private == [], f"canbus.py reads private attributes: {private}"
