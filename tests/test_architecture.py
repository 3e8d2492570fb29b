"""The layer order of docs/architecture.md, enforced: every import between subpackages of ``rbpose`` (at module
level or inside a function) goes down the layers, never up or sideways, so there is no import cycle."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "src" / "rbpose"

# Layer of each subpackage, bottom (0) first: a subpackage may import only from lower layers (and itself).
LAYERS = {
    "proto": 0,
    "common": 1,
    "scene": 2,
    "evaluation": 2,
    "aae": 3,
    "region": 4,
    "gpu_worker": 5,
    "filter_worker": 5,
    "client": 5,
    "services": 6,
}


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, rbpose subpackage) of every absolute import of ``rbpose.<sub>`` in ``path``."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names = []
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module] + ([f"{node.module}.{a.name}" for a in node.names] if node.module == "rbpose" else [])
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        for name in names:
            parts = name.split(".")
            if parts[0] == "rbpose" and len(parts) > 1 and parts[1] in LAYERS:
                out.append((node.lineno, parts[1]))
    return out


def _subpackage_edges() -> dict[tuple[str, str], list[str]]:
    edges: dict[tuple[str, str], list[str]] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE)
        if len(rel.parts) < 2:
            continue  # rbpose/__init__.py
        src = rel.parts[0]
        for line, dst in _imports(path):
            if dst != src:
                edges.setdefault((src, dst), []).append(f"{rel}:{line}")
    return edges


def test_every_subpackage_has_a_layer_and_a_test_folder():
    subpackages = {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").is_file()}
    assert subpackages == set(LAYERS), subpackages ^ set(LAYERS)
    for name in subpackages:
        assert (REPO / "tests" / name).is_dir(), f"tests/{name}/ missing: tests mirror the package layout"


def test_imports_go_down_the_layers():
    upward = {
        (src, dst): where for (src, dst), where in _subpackage_edges().items() if LAYERS[dst] >= LAYERS[src]
    }
    assert not upward, "imports up or across the layers:\n" + "\n".join(
        f"{s} -> {d}: {', '.join(w[:3])}" for (s, d), w in sorted(upward.items())
    )


def test_proto_imports_nothing_of_the_project():
    found = [(p.name, line, sub) for p in (PACKAGE / "proto").rglob("*.py") for line, sub in _imports(p)
             if sub != "proto"]
    assert found == []


def test_architecture_document_states_the_same_layers():
    text = (REPO / "docs" / "architecture.md").read_text()
    for name, layer in LAYERS.items():
        row = re.search(rf"\|\s*{layer}\s*\|[^\n]*`{name}`", text)
        assert row, f"docs/architecture.md: {name} not in layer {layer}"


@pytest.mark.parametrize("code, expected", [
    ("from rbpose.common.geometry import x", [(1, "common")]),
    ("import rbpose.proto.keys", [(1, "proto")]),
    ("def f():\n    from rbpose.scene import y", [(2, "scene")]),
    ("from rbpose import aae", [(1, "aae")]),
    ("from . import z\nimport numpy", []),
])
def test_the_import_walker_sees_every_form(tmp_path, code, expected):
    f = tmp_path / "m.py"
    f.write_text(code)
    assert _imports(f) == expected


MAX_CLASS_LINES = 400
MAX_FUNCTION_LINES = 80


def _too_long(path: Path) -> list[str]:
    where = path.relative_to(REPO) if path.is_relative_to(REPO) else path.name
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        limit = (MAX_CLASS_LINES if isinstance(node, ast.ClassDef)
                 else MAX_FUNCTION_LINES if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) else None)
        if limit is not None and node.end_lineno - node.lineno + 1 > limit:
            out.append(f"{where}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1} lines)")
    return out


def test_no_class_over_400_lines_and_no_function_over_80():
    """Issue 16's size bar, over the whole package (decorators and docstrings included)."""
    long = [entry for path in sorted(PACKAGE.rglob("*.py")) for entry in _too_long(path)]
    assert not long, "split these:\n" + "\n".join(long)


def test_the_size_check_sees_a_long_function(tmp_path):
    f = tmp_path / "probe.py"
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    f.write_text(f"def short():\n    pass\n\n\ndef long():\n{body}\n")
    assert _too_long(f) == [f"probe.py:5 long ({MAX_FUNCTION_LINES + 1} lines)"]
