"""The service's rooms and what each may touch (DESIGN.md, "Layers of solenoid_service").

* ``estimate/``: pure numerics. numpy, scipy, numba kernels and the protocol package's pure
  definitions (DBC-derived layout, dataclasses). Never python-can, Zenoh, threads, sockets, logging
  handlers, the runtime or the tools.
* ``runtime/``: I/O (bus, Zenoh, systemd). Never the tools.
* ``tools/``: programs built on the two.
* Nothing in the service imports the simulator.

Checked twice: statically, every ``import`` in the source (function-level ones too, relative ones
resolved), and dynamically, by importing every ``estimate`` module in a fresh interpreter.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PKG_DIR = Path(__file__).resolve().parents[2] / "service" / "src" / "solenoid_service"

FORBIDDEN = {
    "estimate": (
        "can",
        "zenoh",
        "threading",
        "_thread",
        "socket",
        "selectors",
        "asyncio",
        "subprocess",
        "logging.handlers",
        "solenoid_service.runtime",
        "solenoid_service.tools",
        # the protocol package's codec loads cantools, which loads python-can: the runtime
        # hands estimate/ the DBC's numbers instead
        "solenoid_protocol",
        "solenoid_sim",
    ),
    "runtime": ("solenoid_service.tools", "solenoid_sim"),
    "tools": ("solenoid_sim",),
    "": ("solenoid_sim",),
}


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG_DIR.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path, text: str | None = None) -> list[tuple[int, str]]:
    """Every module ``path`` (or ``text`` as if it were at ``path``) imports, absolute
    (``from . import x`` gives ``pkg`` and ``pkg.x``)."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    tree = ast.parse(path.read_text() if text is None else text, str(path))
    # `if TYPE_CHECKING:` bodies are for the type checker only: never executed, they load nothing.
    type_only = {
        id(n)
        for node in ast.walk(tree)
        if isinstance(node, ast.If) and _is_type_checking(node.test)
        for stmt in node.body
        for n in ast.walk(stmt)
    }
    for node in ast.walk(tree):
        if id(node) in type_only:
            continue
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.append((node.lineno, mod))
            out += [(node.lineno, f"{mod}.{a.name}") for a in node.names]  # `from pkg import submodule`
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _layer(path: Path) -> str:
    rel = path.relative_to(PKG_DIR).parts
    return rel[0] if len(rel) > 1 else ""


def _hits(mod: str, banned: tuple[str, ...]) -> list[str]:
    return [b for b in banned if mod == b or mod.startswith(b + ".")]


SOURCES = sorted(PKG_DIR.rglob("*.py"))


def test_the_layers_exist():
    for layer in ("estimate", "runtime", "tools"):
        assert (PKG_DIR / layer / "__init__.py").is_file(), layer
    assert len([p for p in SOURCES if _layer(p) == "estimate"]) >= 5


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(PKG_DIR)))
def test_imports_respect_the_layers(path):
    layer = _layer(path)
    banned = FORBIDDEN.get(layer, ()) + FORBIDDEN[""]
    bad = [
        f"line {line}: {mod} (not allowed in {layer or 'the top level'}/)"
        for line, mod in _imports(path)
        for _ in _hits(mod, banned)
    ]
    assert not bad, f"{path.relative_to(PKG_DIR)}: " + "; ".join(bad)


def test_the_scanner_sees_a_violation():
    """The rule can fail: function-level and relative imports of the bus side are caught."""
    fake = PKG_DIR / "estimate" / "dsp.py"
    text = fake.read_text() + "\n\ndef _f():\n    from ..runtime import canbus\n    import zenoh\n"
    mods = [m for _, m in _imports(fake, text)]
    assert "solenoid_service.runtime.canbus" in mods and "zenoh" in mods
    assert _hits("solenoid_service.runtime.canbus", FORBIDDEN["estimate"])
    assert _hits("solenoid_protocol.codec", FORBIDDEN["estimate"])
    assert not _hits("numpy", FORBIDDEN["estimate"])


def test_estimate_loads_without_bus_or_zenoh():
    """Importing the whole estimation core pulls in neither python-can nor Zenoh."""
    mods = [_module_name(p) for p in SOURCES if _layer(p) == "estimate"]
    code = (
        "import sys\n"
        + "".join(f"import {m}\n" for m in mods)
        + "bad = [m for m in ('can', 'zenoh') if m in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "", f"estimate/ loaded {out.stdout.strip()}"


def test_stream_defaults_are_the_dbc_layout():
    """estimate/stream.py's protocol-v1 defaults are the DBC's (the runtime passes the DBC's anyway)."""
    from solenoid_protocol import SAMPLES_INDEX_MODULO, SAMPLES_PER_FRAME
    from solenoid_service.estimate.stream import SampleTracker
    from solenoid_service.runtime.session import BoardSession

    tr = SampleTracker()
    assert (tr.samples_per_frame, tr.index_modulo) == (SAMPLES_PER_FRAME, SAMPLES_INDEX_MODULO)
    fields = BoardSession.__dataclass_fields__["tracker"]
    made = fields.default_factory()
    assert (made.samples_per_frame, made.index_modulo) == (SAMPLES_PER_FRAME, SAMPLES_INDEX_MODULO)


def test_info_model_number_is_the_codecs():
    from solenoid_protocol import codec
    from solenoid_service.estimate import models

    assert models.CAL_MODEL_QUADRATIC == codec.CAL_MODEL_QUADRATIC
