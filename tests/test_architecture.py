"""The import graph of ``src/backchannel``: no circles, and no private cross-box import beyond a known list.

Every import counts, wherever it stands: at the top of a module, lazily inside a function, or under
``TYPE_CHECKING``. A *box* is a subpackage (``backchannel.sim``) or a top-level module
(``backchannel.kinds``); the package's own private modules (``backchannel._io``, ``_workers``, ...)
are shared plumbing, open to every box. A private cross-box import is one of another box's private
module (``backchannel.sim._corpus`` from outside ``sim``) or of an underscore name from another box.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"

_KINDS_TWIN = "the K-kind twin of the laugh path, merged into it by issue 29"
ALLOWED_PRIVATE: dict[tuple[str, str, tuple[str, ...]], str] = {
    # (file under src/backchannel, module, names taken): why it is kept for now
    ("actions.py", "backchannel.corpus._model", ("EventKind",)): (
        "a type only (TYPE_CHECKING): the corpus's event names; the package itself would be an import circle"
    ),
    ("agent/_model.py", "backchannel.learn._train", ("agent_spec",)): "a checkpoint's model spec, not in learn's API",
    ("evaluate/_truth.py", "backchannel.sim._corpus", ("dialog_ids", "speaker_ids")): (
        "the simulated corpus's dialog and speaker names, which the truth replays"
    ),
}
"""Every private cross-box import statement there is, with its reason: a new one fails the test."""


@dataclass(frozen=True)
class Import:
    """One name (or module) that one module imports from the package."""

    source: str
    """the importing module, dotted"""
    target: str
    """the module imported from (or imported), dotted"""
    name: str | None
    """the name taken from ``target``; None where ``target`` itself is imported"""
    where: str
    """file:line, the file under src/backchannel"""


def modules(src: Path) -> dict[str, Path]:
    """Every module of the package under ``src``, by dotted name (a package by its ``__init__``)."""
    found = {}
    for path in sorted((src / "backchannel").rglob("*.py")):
        parts = list(path.relative_to(src).with_suffix("").parts)
        found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def imports(src: Path) -> Iterator[Import]:
    """Every import of the package's own modules, at any depth of any module's syntax tree."""
    known = modules(src)
    for module, path in known.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        where = path.relative_to(src / "backchannel").as_posix()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                pairs = [(alias.name, None) for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parent = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*parent, *([base] if base else [])])
                pairs = [
                    (f"{base}.{alias.name}", None) if f"{base}.{alias.name}" in known else (base, alias.name)
                    for alias in node.names
                ]
            else:
                continue
            for target, name in pairs:
                if target == "backchannel" or target.startswith("backchannel."):
                    yield Import(module, target, name, f"{where}:{node.lineno}")


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


def box(module: str, packages: set[str]) -> str:
    """The box a module belongs to: its subpackage, or itself where it is a top-level module."""
    parts = module.split(".")
    if len(parts) == 1:
        return module
    return parts[1] if parts[1] in packages else ".".join(parts[:2])


def private_cross_box(src: Path) -> dict[tuple[str, str, tuple[str, ...]], list[str]]:
    """The private cross-box import statements under ``src``: (file, module, names taken) -> their file:line."""
    known = modules(src)
    packages = {m.split(".")[1] for m, p in known.items() if p.name == "__init__.py" and m.count(".") == 1}
    names: dict[tuple[str, str, str], list[str]] = {}
    for i in imports(src):
        if box(i.source, packages) == box(i.target, packages):
            continue
        inner = i.target.split(".")[2:] if box(i.target, packages) in packages else []
        private_module = any(part.startswith("_") for part in inner)
        private_name = i.name is not None and i.name.startswith("_") and not i.name.startswith("__")
        if private_module or private_name:
            names.setdefault((i.where, i.source, i.target), []).extend([i.name] if i.name else [])
    found: dict[tuple[str, str, tuple[str, ...]], list[str]] = {}
    for (where, _, target), taken in names.items():
        found.setdefault((where.partition(":")[0], target, tuple(sorted(taken))), []).append(where)
    return found


def graph_of(src: Path) -> dict[str, set[str]]:
    """Module -> the modules it imports (a name taken from a package counts as the package)."""
    graph: dict[str, set[str]] = {m: set() for m in modules(src)}
    for i in imports(src):
        if i.target != i.source:
            graph[i.source].add(i.target)
    return graph


def test_the_package_has_no_import_circle() -> None:
    assert circles(graph_of(SRC)) == []


def test_private_cross_box_imports_are_the_listed_ones() -> None:
    found = private_cross_box(SRC)
    new = sorted(f"{', '.join(where)} {key[1]} {key[2]}" for key, where in found.items() if key not in ALLOWED_PRIVATE)
    gone = sorted(
        f"{file} {module} {names}" for file, module, names in ALLOWED_PRIVATE if (file, module, names) not in found
    )
    assert not new, (
        f"new private cross-box imports (import the box's public names, or list each with its reason): {new}"
    )
    assert not gone, f"listed private imports no longer made (delete them from ALLOWED_PRIVATE): {gone}"
    assert all(reason.strip() for reason in ALLOWED_PRIVATE.values())


def test_the_scan_sees_every_kind_of_import(tmp_path: Path) -> None:
    """A circle through a lazy and a TYPE_CHECKING import, relative imports, a private module and name."""
    files = {
        "backchannel/__init__.py": "",
        "backchannel/_io.py": "",
        "backchannel/a/__init__.py": "from ._one import f\n",
        "backchannel/a/_one.py": "def f():\n    from backchannel.b import g\n",
        "backchannel/b/__init__.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from ..a import _one\n",
        "backchannel/c.py": (
            "import backchannel._io\nfrom backchannel.a._one import f\nfrom backchannel.b import _h\n"
            "def k():\n    from backchannel.b import _h\n"
        ),
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    assert circles(graph_of(tmp_path)) == [["backchannel.a._one", "backchannel.b"]]
    assert private_cross_box(tmp_path) == {
        ("b/__init__.py", "backchannel.a._one", ()): ["b/__init__.py:3"],
        ("c.py", "backchannel.a._one", ("f",)): ["c.py:2"],
        ("c.py", "backchannel.b", ("_h",)): ["c.py:3", "c.py:5"],
    }
