"""The package's import structure: no circles, layers respected, lazy imports explained.

Read from the source with `ast` (nothing is imported), so a violation names the file and line.
Layers, lowest first (a module may import its own layer and the ones below it, never above):

    config.py, logs.py, atomic.py  <-  env/, policy/  <-  epos/  <-  agent/, coordinator/  <-  methods/, world/,
    learner/  <-  swarm/, experiments/  <-  cli/  <-  __main__

agent/ is what every drone process loads: it must not reach torch or the learner. world/ (the
simulated swarm's stand-in for physics) holds the truth, never a learner: no torch, no
coordinator/ although it sits above it. learner/ (the learner service) is the one part that joins
the two halves: the torch trainer of coordinator/ and the wire protocol of agent/.
"""

from __future__ import annotations

import ast
import collections
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "dorl_runtime"
PACKAGE = "dorl_runtime"

LAYERS: dict[str, int] = {
    "__init__": 0, "config": 0, "logs": 0, "atomic": 0,
    "env": 1, "policy": 1,
    "epos": 2,
    "agent": 3, "coordinator": 3,
    "methods": 4, "world": 4, "learner": 4,
    "swarm": 5, "experiments": 5,
    "cli": 6,
    "__main__": 7,  # `python -m dorl_runtime` runs the cli
}
# what each top-level part may import besides the layers below it (same-layer neighbours are not
# allowed by default: agent and coordinator, swarm and experiments stay independent)
SAME_LAYER_ALLOWED: set[tuple[str, str]] = set()
# third-party modules a part must never import, even lazily
FORBIDDEN_EXTERNAL = {
    "agent": {"torch", "tensorboard", "matplotlib", "libsumo"},
    "world": {"torch", "tensorboard", "matplotlib", "libsumo"},
    "policy": {"torch", "tensorboard", "matplotlib", "libsumo"},
}
# parts of dorl_runtime a part must never import although the layers would allow it
FORBIDDEN_INTERNAL = {"world": {"coordinator"}}


@dataclass(frozen=True)
class Import:
    source: str  # importing module, dotted
    target: str  # imported module, dotted (a dorl_runtime module or a third-party top-level name)
    path: Path
    line: int
    in_function: bool
    commented: bool  # a comment on the import's lines or above its block of import lines


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES = {_module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def _resolve(module: str, path: Path, node: ast.ImportFrom | ast.Import) -> list[str]:
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    if node.level:
        base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
        prefix = ".".join(base + ([node.module] if node.module else []))
    else:
        prefix = node.module or ""
    if not prefix.startswith(PACKAGE):
        return [prefix]
    # `from pkg import mod` names a module; `from mod import name` names the module itself
    return [f"{prefix}.{a.name}" if f"{prefix}.{a.name}" in MODULES else prefix for a in node.names]


def _imports() -> list[Import]:
    out: list[Import] = []
    for module, path in MODULES.items():
        text = path.read_text()
        lines = text.splitlines()
        tree = ast.parse(text, filename=str(path))
        in_function: set[int] = set()
        explained: set[int] = set()  # lazy imports under a comment: one comment covers a block
        for fn in ast.walk(tree):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                nodes = sorted((n for n in ast.walk(fn) if isinstance(n, (ast.Import, ast.ImportFrom))),
                               key=lambda n: n.lineno)
                in_function.update(id(n) for n in nodes)
                block_commented, prev_end = False, -2
                for n in nodes:
                    if n.lineno != prev_end + 1:  # a new block of consecutive import lines
                        above = lines[n.lineno - 2].strip() if n.lineno > 1 else ""
                        block_commented = above.startswith("#")
                    block_commented = block_commented or any(
                        "#" in line for line in lines[n.lineno - 1 : n.end_lineno])
                    if block_commented:
                        explained.add(id(n))
                    prev_end = n.end_lineno
        type_checking: set[int] = set()
        for block in ast.walk(tree):
            if isinstance(block, ast.If) and "TYPE_CHECKING" in ast.unparse(block.test):
                type_checking.update(id(n) for n in ast.walk(block) if isinstance(n, (ast.Import, ast.ImportFrom)))
        for node in ast.walk(tree):
            if not isinstance(node, (ast.Import, ast.ImportFrom)) or id(node) in type_checking:
                continue
            commented = id(node) in explained
            for target in _resolve(module, path, node):
                out.append(Import(module, target, path, node.lineno, id(node) in in_function, commented))
    return out


IMPORTS = _imports()


def _part(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _where(imp: Import) -> str:
    return f"{imp.path.relative_to(ROOT.parent)}:{imp.line} ({imp.source} imports {imp.target})"


def test_every_top_level_part_has_a_layer():
    parts = {_part(m) for m in MODULES}
    missing = sorted(parts - set(LAYERS))
    assert not missing, f"add these parts of dorl_runtime to LAYERS in {__file__}: {missing}"


def test_no_import_circles():
    """Circles among dorl_runtime's modules, counting imports inside functions too."""
    graph: dict[str, set[str]] = collections.defaultdict(set)
    for imp in IMPORTS:
        if imp.target in MODULES and imp.target != imp.source:
            graph[imp.source].add(imp.target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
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
                circles.append(sorted(component))

    for v in sorted(MODULES):
        if v not in index:
            visit(v)
    assert not circles, "import circles (break each by moving the shared part down a module):\n" + "\n".join(
        " <-> ".join(c) for c in circles
    )


def test_imports_respect_the_layers():
    wrong = []
    for imp in IMPORTS:
        if not imp.target.startswith(PACKAGE + "."):
            continue
        src, dst = _part(imp.source), _part(imp.target)
        if src == dst or dst == "__init__":
            continue
        if LAYERS[dst] > LAYERS[src] or (LAYERS[dst] == LAYERS[src] and (src, dst) not in SAME_LAYER_ALLOWED):
            wrong.append(_where(imp))
    assert not wrong, "imports that run up (or across) a layer; move the shared part down:\n" + "\n".join(wrong)


@pytest.mark.parametrize("part", sorted(FORBIDDEN_EXTERNAL))
def test_forbidden_third_party_imports(part):
    bad = [_where(i) for i in IMPORTS if _part(i.source) == part and i.target.split(".")[0] in FORBIDDEN_EXTERNAL[part]]
    assert not bad, f"{part}/ must stay small (it runs in every drone process):\n" + "\n".join(bad)


@pytest.mark.parametrize("part", sorted(FORBIDDEN_INTERNAL))
def test_forbidden_internal_imports(part):
    bad = [_where(i) for i in IMPORTS if _part(i.source) == part and i.target.startswith(PACKAGE + ".")
           and _part(i.target) in FORBIDDEN_INTERNAL[part]]
    assert not bad, f"{part}/ must not import {sorted(FORBIDDEN_INTERNAL[part])}:\n" + "\n".join(bad)


def test_imports_inside_functions_say_why():
    """An import inside a function is for a measured start-up reason, given in a comment."""
    bare = sorted({_where(i) for i in IMPORTS if i.in_function and not i.commented})
    assert not bare, (
        "imports inside functions without a comment saying why (move them to the top of the module,"
        " or say which start-up cost they avoid):\n" + "\n".join(bare)
    )
