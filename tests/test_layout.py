"""The import direction of issue 17, read from the source with ``ast`` (nothing is imported, no simulator needed).

    core → torch, numpy            envs, policies → core (never each other)      results → core
    evaluation, imitation → core, results, envs, policies      analysis → results (never torch)
    serving → core, policies (the policy server: no envs, no evaluation loop)
    entry points (run, sweep, compare, analyze, convert, demos, train, serve, bench) → anything; nothing imports them
    (bench may import bench)

Also: no import circle among the project's modules (module-level imports), and a function-local import of a
non-stdlib module only where a comment on its line, or on the line above, says why it is deferred.
"""

from __future__ import annotations

import ast
import io
import sys
import tokenize
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ROOTS = ("simpler_scale", "envs", "policies")
ENTRY_POINTS = {f"simpler_scale.{name}" for name in ("run", "sweep", "compare", "analyze", "convert", "demos", "train",
                                                     "serve", "bench")}
MAY_IMPORT = {
    "simpler_scale": set(),  # the root package: importing any subpackage runs it
    "simpler_scale.core": {"simpler_scale.core"},
    "envs": {"simpler_scale.core", "envs"},
    "policies": {"simpler_scale.core", "policies"},
    "simpler_scale.results": {"simpler_scale.core", "simpler_scale.results"},
    "simpler_scale.evaluation": {"simpler_scale.core", "simpler_scale.results", "envs", "policies",
                                 "simpler_scale.evaluation"},
    "simpler_scale.imitation": {"simpler_scale.core", "simpler_scale.results", "envs", "policies",
                                "simpler_scale.imitation"},
    "simpler_scale.analysis": {"simpler_scale.results", "simpler_scale.analysis"},
    "simpler_scale.serving": {"simpler_scale.core", "policies", "simpler_scale.serving"},
}
"""Layer → the project layers its modules may import (the root package ``simpler_scale`` may be imported by all)."""
CORE_THIRD_PARTY = {"torch", "numpy"}
NEVER_IN_ANALYSIS = {"torch"}


@dataclass(frozen=True)
class Import:
    module: str  # the importing module
    target: str  # the imported module (``from a import b`` is ``a.b`` when that is a project module)
    line: int
    local: bool  # inside a function: runs at call time
    commented: bool  # a comment on the statement's lines, or on the line above it (or above its block of imports)
    runs: bool  # False under ``if TYPE_CHECKING:``


def layer(module: str) -> str | None:
    """The layer of a project module; None for a module of ``simpler_scale`` outside the layout."""
    parts = module.split(".")
    if parts[0] != "simpler_scale":
        return parts[0]
    if len(parts) == 1:
        return "simpler_scale"
    name = f"simpler_scale.{parts[1]}"
    if name in ENTRY_POINTS:
        return "entry point"
    return name if name in MAY_IMPORT else None


def is_project(module: str) -> bool:
    return module.split(".")[0] in ROOTS


def is_stdlib(module: str) -> bool:
    top = module.split(".")[0]
    return top in sys.stdlib_module_names or top == "__future__"


def module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(module: str, source: str, known: set[str], is_package: bool = False) -> list[Import]:
    """Every import statement of ``module`` (whose text is ``source``); ``known``: the project's module names."""
    lines = source.splitlines()
    comments = {token.start[0] for token in tokenize.generate_tokens(io.StringIO(source).readline)
                if token.type == tokenize.COMMENT}
    package = module if is_package else module.rpartition(".")[0]
    found: list[Import] = []

    def comment_above(node: ast.stmt) -> bool:
        return node.lineno > 1 and lines[node.lineno - 2].lstrip().startswith("#")

    def targets(node: ast.Import | ast.ImportFrom) -> list[str]:
        if isinstance(node, ast.Import):
            return [alias.name for alias in node.names]
        base = node.module or ""
        if node.level:
            parts = package.split(".")[: len(package.split(".")) - node.level + 1]
            base = ".".join([*parts, node.module] if node.module else parts)
        return list(dict.fromkeys(f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names))

    def visit(statements: list[ast.stmt], local: bool, runs: bool) -> None:
        covered, previous = False, None  # covered: a comment line sits above this block of adjacent imports
        for node in statements:
            if isinstance(node, ast.Import | ast.ImportFrom):
                adjacent = isinstance(previous, ast.Import | ast.ImportFrom) and previous.end_lineno == node.lineno - 1
                covered = comment_above(node) or (covered and adjacent)
                own = bool(comments & set(range(node.lineno, node.end_lineno + 1)))
                found.extend(Import(module, target, node.lineno, local, own or covered, runs)
                             for target in targets(node))
            else:
                inside = local or isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
                guarded = isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
                for field in ("body", "orelse", "finalbody", "handlers", "cases"):
                    for block in _blocks(getattr(node, field, [])):
                        visit(block, inside, runs and not (guarded and field == "body"))
            previous = node

    visit(ast.parse(source).body, False, True)
    return found


def _blocks(field: list) -> list[list[ast.stmt]]:
    """The statement lists of one field of a compound statement (``except`` and ``case`` clauses hold their own)."""
    if field and isinstance(field[0], ast.excepthandler | ast.match_case):
        return [clause.body for clause in field]
    return [field] if field and isinstance(field[0], ast.stmt) else []


def project_imports() -> dict[str, tuple[Path, list[Import]]]:
    """Module name → (its file, its imports), for every module under ``ROOTS``."""
    files = {module_name(path): path for root in ROOTS for path in sorted((REPO / root).rglob("*.py"))
             if "__pycache__" not in path.parts}
    known = set(files)
    return {name: (path, imports_of(name, path.read_text(encoding="utf-8"), known, path.name == "__init__.py"))
            for name, path in files.items()}


def direction_violations(imp: Import) -> list[str]:
    """The rules ``imp`` breaks (empty when it follows the direction; a module in no layer is reported apart)."""
    source_layer = layer(imp.module)
    if source_layer is None:
        return []
    top = imp.target.split(".")[0]
    if not is_project(imp.target):
        if source_layer == "simpler_scale.core" and not is_stdlib(imp.target) and top not in CORE_THIRD_PARTY:
            return [f"core imports only torch, numpy and the standard library, not {top}"]
        if source_layer == "simpler_scale.analysis" and top in NEVER_IN_ANALYSIS:
            return ["analysis never imports torch"]
        return []
    target_layer = layer(imp.target)
    if target_layer == "entry point":
        in_bench = [m.split(".")[:2] == ["simpler_scale", "bench"] for m in (imp.module, imp.target)]
        return [] if all(in_bench) else [f"nothing imports an entry point ({imp.target})"]
    if source_layer == "entry point" or target_layer == "simpler_scale":
        return []
    if target_layer not in MAY_IMPORT[source_layer]:
        allowed = ", ".join(sorted(MAY_IMPORT[source_layer] - {source_layer})) or "no project package"
        return [f"{source_layer} may import {allowed}; not {target_layer or imp.target}"]
    return []


def where(path: Path, imp: Import) -> str:
    return f"{path.relative_to(REPO)}:{imp.line}: {imp.module} imports {imp.target}"


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def connect(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for other in sorted(graph.get(node, ())):
            if other not in index:
                connect(other)
                low[node] = min(low[node], low[other])
            elif other in stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            connect(node)
    return found


def report(problems: list[str], what: str) -> str:
    return f"{len(problems)} {what}:\n" + "\n".join(problems)


@pytest.fixture(scope="module")
def modules() -> dict[str, tuple[Path, list[Import]]]:
    return project_imports()


def test_every_module_is_in_a_layer(modules):
    problems = [f"{path.relative_to(REPO)}: {name} is in no layer (core, results, evaluation, analysis, serving, or an entry "
                f"point: {', '.join(sorted(ENTRY_POINTS))})" for name, (path, _) in modules.items() if layer(name) is None]
    assert not problems, report(problems, "modules outside the layout")


def test_every_import_follows_the_direction(modules):
    problems = [f"{where(path, imp)}: {rule}" for path, imports in modules.values() for imp in imports
                for rule in direction_violations(imp)]
    assert not problems, report(problems, "imports against the direction")


def test_no_import_circle(modules):
    graph = {name: {imp.target for imp in imports if is_project(imp.target) and imp.runs and not imp.local
                    and imp.target in modules and imp.target != name}
             for name, (_, imports) in modules.items()}
    problems = []
    for component in cycles(graph):
        members = set(component)
        edges = [f"  {where(modules[name][0], imp)}" for name in component for imp in modules[name][1]
                 if imp.target in members and imp.runs and not imp.local]
        problems.append(f"circle among {', '.join(component)}:\n" + "\n".join(edges))
    assert not problems, report(problems, "import circles (module-level imports)")


def test_function_local_imports_say_why_they_are_deferred(modules):
    problems = [f"{where(path, imp)} inside a function, without a comment (on its line or the line above) saying "
                "why it is deferred; only a heavy optional dependency (ManiSkill, Ray, matplotlib) is, else import "
                "at module top" for path, imports in modules.values() for imp in imports
                if imp.local and not imp.commented and not is_stdlib(imp.target)]
    assert not problems, report(problems, "undeclared function-local imports")


def test_nothing_outside_the_tests_imports_them():
    """A helper only the tests use lives in tests/; the packages and scripts/ never import it (a script runs where
    tests/ may not be, and the wheel has none)."""
    scripts = [(path.stem, path) for path in sorted((REPO / "scripts").rglob("*.py"))]
    files = [(name, path) for name, (path, _) in project_imports().items()] + scripts
    problems = [where(path, imp) for name, path in files
                for imp in imports_of(name, path.read_text(encoding="utf-8"), set())
                if imp.target.split(".")[0] == "tests"]
    assert not problems, report(problems, "imports of the tests outside them")


KNOWN = {"simpler_scale.core.methods", "simpler_scale.results.folder", "simpler_scale.run", "simpler_scale.serve",
         "simpler_scale.serving.server", "policies.remote.wire",
         "simpler_scale.bench.bench_steps",
         "simpler_scale.bench.bench_decoding", "envs.tasks", "policies.checkpoints", "simpler_scale.evaluation.config"}


@pytest.mark.parametrize(("module", "source", "rules"), [
    ("simpler_scale.core.methods", "import torch\nimport numpy as np\nimport math", []),
    ("simpler_scale.core.methods", "import yaml", ["core imports only torch, numpy and the standard library, not yaml"]),
    ("simpler_scale.core.methods", "from simpler_scale.results import folder",
     ["simpler_scale.core may import no project package; not simpler_scale.results"]),
    ("envs.tasks", "from policies.checkpoints import CheckpointError",
     ["envs may import simpler_scale.core; not policies"]),
    ("policies.checkpoints", "from ..envs import tasks", ["policies may import simpler_scale.core; not envs"]),
    ("simpler_scale.results.folder", "from simpler_scale.evaluation import config",
     ["simpler_scale.results may import simpler_scale.core; not simpler_scale.evaluation"]),
    ("simpler_scale.analysis.stats", "import torch", ["analysis never imports torch"]),
    ("simpler_scale.analysis.stats", "from simpler_scale.core import methods",
     ["simpler_scale.analysis may import simpler_scale.results; not simpler_scale.core"]),
    ("simpler_scale.evaluation.config", "from simpler_scale import run",
     ["nothing imports an entry point (simpler_scale.run)"]),
    ("simpler_scale.sweep", "from simpler_scale.run import main", ["nothing imports an entry point (simpler_scale.run)"]),
    ("simpler_scale.sweep", "import envs, policies, ray\nfrom simpler_scale.evaluation import config", []),
    ("simpler_scale.bench.bench_decoding", "from simpler_scale.bench import bench_steps", []),
    ("simpler_scale.serving.server", "from policies.remote.wire import packb\nfrom simpler_scale.core import methods",
     []),
    ("simpler_scale.serving.server", "from simpler_scale.evaluation import config",
     ["simpler_scale.serving may import policies, simpler_scale.core; not simpler_scale.evaluation"]),
    ("simpler_scale.serving.server", "import envs", ["simpler_scale.serving may import policies, simpler_scale.core; "
                                                      "not envs"]),
    ("policies.remote.wire", "from simpler_scale.serving import server",
     ["policies may import simpler_scale.core; not simpler_scale.serving"]),
    ("simpler_scale.serving.server", "from simpler_scale.serve import main",
     ["nothing imports an entry point (simpler_scale.serve)"]),
    ("simpler_scale.bench.bench_decoding", "from . import bench_steps", []),
    ("simpler_scale.core.methods", "if TYPE_CHECKING:\n    import yaml\nelse:\n    import pydantic",
     ["core imports only torch, numpy and the standard library, not yaml",
      "core imports only torch, numpy and the standard library, not pydantic"]),
])
def test_the_direction_check_itself(module, source, rules):
    assert [rule for imp in imports_of(module, source, KNOWN) for rule in direction_violations(imp)] == rules


def test_the_import_reader_itself():
    source = '''from __future__ import annotations
from typing import TYPE_CHECKING
from . import methods
if TYPE_CHECKING:
    from simpler_scale.results.folder import FolderError
else:
    import math
def f():
    import json
    # ManiSkill is heavy: only a simulator run needs it
    import envs.tasks
    from policies import checkpoints
    import yaml  # deferred: the CLI's --help must stay fast

    import torch
'''
    found = {imp.target: imp for imp in imports_of("simpler_scale.core.controller", source, KNOWN)}
    assert layer("simpler_scale.checkpoints") is None and layer("simpler_scale.bench.bench_steps") == "entry point"
    assert found["simpler_scale.core.methods"].local is False
    assert found["simpler_scale.results.folder"].runs is False and found["math"].runs
    assert found["json"].local and not found["json"].commented
    assert found["envs.tasks"].commented and found["policies.checkpoints"].commented and found["yaml"].commented
    assert not found["torch"].commented
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
