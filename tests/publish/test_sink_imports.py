"""Sinks read the estimator through its read model (:mod:`iloco.view`), never its parts: no
sink module reaches :mod:`iloco.odometry` or :mod:`iloco.backend`, directly or through the
modules it imports (every import in the file counts, at the top or inside a function)."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "iloco"
SINKS = [
    "iloco.sinks",
    "iloco.view",
    "iloco.publish.common",
    "iloco.publish.foxglove",
    "iloco.publish.jsonlines",
    "iloco.viz.rerun_sink",
    "iloco.realtime.status",
]
FORBIDDEN = ("iloco.odometry", "iloco.backend")


def module_file(name: str) -> Path | None:
    path = PACKAGE.parent / Path(*name.split("."))
    if path.with_suffix(".py").is_file():
        return path.with_suffix(".py")
    if (path / "__init__.py").is_file():
        return path / "__init__.py"
    return None


def iloco_imports(name: str) -> set[str]:
    """The iloco modules ``name``'s file imports (``from iloco.x import y`` counts ``iloco.x``
    and, where ``y`` is a module, ``iloco.x.y``)."""
    path = module_file(name)
    assert path is not None, name
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("iloco")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("iloco"):
            found.add(node.module)
            found |= {
                f"{node.module}.{a.name}"
                for a in node.names
                if module_file(f"{node.module}.{a.name}") is not None
            }
    return found


def reached_from(start: str) -> dict[str, str]:
    """Every iloco module ``start`` reaches, each with the module that imports it."""
    seen: dict[str, str] = {start: ""}
    todo = [start]
    while todo:
        name = todo.pop()
        for imported in iloco_imports(name):
            parents = imported.split(".")
            for k in range(2, len(parents) + 1):  # importing a.b.c runs a.b's __init__ too
                module = ".".join(parents[:k])
                if module not in seen and module_file(module) is not None:
                    seen[module] = name
                    todo.append(module)
    return seen


@pytest.mark.parametrize("sink", SINKS)
def test_a_sink_reaches_neither_the_front_ends_nor_the_back_end(sink):
    reached = reached_from(sink)
    bad = {m: by for m, by in reached.items() if m.startswith(FORBIDDEN)}
    assert not bad, f"{sink} reaches {bad} (module: imported by)"


def test_the_check_sees_an_import_inside_a_function():
    """The walk must find what a lazy import brings in, or the test above proves nothing."""
    assert "iloco.realtime.runner" in reached_from("iloco.realtime.api")
    assert any(m.startswith(FORBIDDEN) for m in reached_from("iloco.run"))
