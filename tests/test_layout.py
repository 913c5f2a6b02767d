"""The house's layout: which room may import which (README "What runs"), no import circles, small files.

Every module's imports are read with ``ast`` (function-level and ``TYPE_CHECKING`` imports included:
a lazy import is still an arrow, and a circle through one is still a circle).
"""

from __future__ import annotations

import ast
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("app", "learner")
MAX_LINES = 400

#: Rooms each room may import (its own included). Arrows run down only:
#: cli -> bench -> runtime -> app (create_app) -> web / render -> store -> config; learner under all of app.
ALLOWED: dict[str, set[str]] = {
    "learner": {"learner"},
    "learner.bench": {"learner", "learner.bench"},
    "app.config": {"app.config"},
    "app.store": {"app.store", "app.config", "learner"},
    "app.render": {"app.render", "app.store", "app.config", "learner"},
    "app.web": {"app.web", "app.store", "app.config", "learner"},
    "app": {"app", "app.web", "app.store", "app.config", "learner"},
    "app.runtime": {"app.runtime", "app", "app.web", "app.render", "app.store", "app.config", "learner"},
    "app.bench": {"app.bench", "app.runtime", "app", "app.web", "app.render", "app.store", "app.config",
                  "learner", "learner.bench"},  # fmt: skip
    "app.cli": {"app.cli", "app.bench", "app.runtime", "app", "app.web", "app.render", "app.store", "app.config",
                "learner", "learner.bench"},  # fmt: skip
}


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(root: Path) -> dict[str, set[str]]:
    """Module -> the project modules it imports, for every ``.py`` under ``root``'s packages."""
    modules = {module_name(root, p): p for pkg in PACKAGES for p in sorted((root / pkg).rglob("*.py"))}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                # `from app.store import db` imports the module app.store.db; `from app import create_app` app.
                targets = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module
                           for a in node.names]  # fmt: skip
            else:
                continue
            for t in targets:
                while t and t not in modules and "." in t:
                    t = t.rsplit(".", 1)[0]
                if t in modules and t != name:
                    deps.add(t)
        graph[name] = deps
    return graph


def room(module: str) -> str:
    """The room of a module: ``app.store``, ``app.web``…, ``app`` (create_app), ``learner.bench``, ``learner``."""
    parts = module.split(".")
    if parts[0] == "learner":
        return "learner.bench" if parts[1:2] == ["bench"] else "learner"
    return "app" if len(parts) == 1 else f"app.{parts[1]}"


def wrong_arrows(graph: dict[str, set[str]]) -> list[str]:
    """Every import whose target room the importer's room may not import."""
    bad = []
    for mod, deps in sorted(graph.items()):
        allowed = ALLOWED.get(room(mod))
        if allowed is None:
            bad.append(f"{mod}: room {room(mod)} is not in the layout")
            continue
        bad += [f"{mod} -> {d}" for d in sorted(deps) if room(d) not in allowed]
    return bad


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_every_import_runs_down_the_layout():
    assert wrong_arrows(import_graph(ROOT)) == []


def test_no_import_circles():
    assert circles(import_graph(ROOT)) == []


def test_app_top_level_holds_only_the_factory_and_settings():
    assert sorted(p.name for p in (ROOT / "app").glob("*.py")) == ["__init__.py", "config.py"]
    rooms = sorted(p.name for p in (ROOT / "app").iterdir() if p.is_dir() and p.name != "__pycache__")
    assert rooms == ["bench", "cli", "render", "runtime", "store", "web"]


@pytest.mark.parametrize("path", sorted(p.relative_to(ROOT) for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")),
                         ids=str)  # fmt: skip
def test_module_is_small_and_says_its_job(path):
    text = (ROOT / path).read_text()
    assert len(text.splitlines()) <= MAX_LINES
    doc = ast.get_docstring(ast.parse(text))
    assert doc and doc.strip().splitlines()[0].strip(), "a one-line opening docstring says the module's job"


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for rel, body in files.items():
        f = tmp_path / rel
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(textwrap.dedent(body))
    return tmp_path


def test_a_reversed_arrow_and_a_circle_are_caught(tmp_path):
    root = _tree(tmp_path, {
        "app/__init__.py": '"""Factory."""\n',
        "app/store/__init__.py": '"""Store."""\n',
        "app/store/queue.py": '"""Queue."""\nfrom app.web import views\n',  # store -> web: wrong way
        "app/web/__init__.py": '"""Web."""\n',
        "app/web/views.py": '"""Views."""\nfrom app.store import queue\n\ndef f():\n    from app.runtime import proc\n',
        "app/runtime/__init__.py": '"""Runtime."""\n',
        "app/runtime/proc.py": '"""Proc."""\nimport app.cli\n',  # nothing below cli imports cli
        "app/cli/__init__.py": '"""CLI."""\n',
        "learner/__init__.py": '"""Learner."""\n',
        "learner/a.py": '"""A."""\nfrom typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from learner.b import B\n',
        "learner/b.py": '"""B."""\nfrom learner import a\nfrom app.store.queue import x\n',  # learner -> app
    })  # fmt: skip
    graph = import_graph(root)
    assert wrong_arrows(graph) == [
        "app.runtime.proc -> app.cli",
        "app.store.queue -> app.web.views",
        "app.web.views -> app.runtime.proc",
        "learner.b -> app.store.queue",
    ]
    assert sorted(circles(graph)) == [["app.store.queue", "app.web.views"], ["learner.a", "learner.b"]]
