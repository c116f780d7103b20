"""The package's layout, read from the source of every module (`pkgutil.walk_packages` + `ast`; nothing is imported).

The import graph: an edge A -> B for every `import cohac_jax.B`, `from cohac_jax.B import name` and
`from cohac_jax.P import B` (B a module) in A. An import is *module-level* when it runs as A is imported (anywhere
outside a function body; class bodies and `if`/`try` blocks included) and *function-level* inside a function; imports
under `if TYPE_CHECKING:` never run and are left out. Importing `cohac_jax.P.B` also runs `P/__init__`; that implied
edge is left out too (it is what makes a package's `__init__` and its modules import each other harmlessly).

Checks:
- no cycle among module-level imports, nor through function-level ones;
- at most 16 modules at the package's top level (plus subpackages);
- no module re-exports: every `from cohac_jax.M import N` names the module that defines N (a `def`, `class` or
  assignment at M's top level) or a module N of package M; no `import X as X` form; every name a module imports
  from the package is used in it, except in a package `__init__`, where it must be in `__all__` instead; a module's
  `__all__` lists only names it defines (an `__init__`'s lists its public names, imported from their modules);
- every subpackage `__init__` has a docstring and an `__all__` without underscore names.
"""

from __future__ import annotations

import ast
import pkgutil
from pathlib import Path

import cohac_jax

ROOT = Path(cohac_jax.__file__).parent
# cycles through function-level imports: none may remain
KNOWN_FUNCTION_LEVEL_CYCLES: set[frozenset[str]] = set()


def _modules() -> dict[str, Path]:
    mods = {"cohac_jax": ROOT / "__init__.py"}
    for m in pkgutil.walk_packages([str(ROOT)], "cohac_jax."):
        rel = Path(*m.name.split(".")[1:])
        mods[m.name] = ROOT / rel / "__init__.py" if m.ispkg else (ROOT / rel).with_suffix(".py")
    return mods


MODULES = _modules()
TREES = {m: ast.parse(p.read_text(), str(p)) for m, p in MODULES.items()}


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def _imports(tree: ast.Module):
    """(node, function_level) for every import statement that can run (not under TYPE_CHECKING)."""
    out = []

    def walk(node, in_function):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                for c in child.orelse:
                    walk(ast.Module(body=[c], type_ignores=[]), in_function)
                continue
            if isinstance(child, ast.Import | ast.ImportFrom):
                out.append((child, in_function))
            walk(child, in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda))

    walk(tree, False)
    return out


def _targets(node: ast.Import | ast.ImportFrom) -> list[str]:
    """The package's modules an import statement imports."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name.split(".")[0] == "cohac_jax"]
    if node.level or not node.module or node.module.split(".")[0] != "cohac_jax":
        return []
    return [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in MODULES else node.module for a in node.names]


def _graph(function_level: bool) -> dict[str, set[str]]:
    g: dict[str, set[str]] = {m: set() for m in MODULES}
    for m, tree in TREES.items():
        for node, in_function in _imports(tree):
            if function_level or not in_function:
                g[m].update(t for t in _targets(node) if t != m)
    return g


def _cycles(g: dict[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, n = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = n[0]
        n[0] += 1
        stack.append(v)
        on.add(v)
        for w in g.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(frozenset(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def _defined(tree: ast.Module) -> set[str]:
    """Names a module binds at its top level other than by importing them."""
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef) and node in tree.body:
            names.add(node.name)
    for stmt in tree.body:
        stmts = [stmt] + (list(ast.walk(stmt)) if isinstance(stmt, ast.If | ast.Try) else [])
        for s in stmts:
            if isinstance(s, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                names.add(s.name)
            elif isinstance(s, ast.Assign | ast.AnnAssign | ast.AugAssign):
                for t in s.targets if isinstance(s, ast.Assign) else [s.target]:
                    names.update(n.id for n in ast.walk(t) if isinstance(n, ast.Name))
    return names


def _all(tree: ast.Module) -> list[str] | None:
    for stmt in tree.body:
        if isinstance(stmt, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__" for t in stmt.targets):
            return list(ast.literal_eval(stmt.value))
    return None


def test_no_module_level_import_cycle():
    assert _cycles(_graph(function_level=False)) == []


def test_function_level_import_cycles_are_only_the_known_ones():
    found = set(_cycles(_graph(function_level=True)))
    assert found <= KNOWN_FUNCTION_LEVEL_CYCLES, sorted(map(sorted, found - KNOWN_FUNCTION_LEVEL_CYCLES))


def test_the_top_level_holds_at_most_16_modules():
    top = sorted(p.name for p in ROOT.glob("*.py"))
    assert len(top) <= 16, top


def test_every_import_names_the_module_that_defines_the_name():
    wrong = []
    for m, tree in TREES.items():
        for node, _ in _imports(tree):
            if not isinstance(node, ast.ImportFrom) or node.level or node.module not in MODULES:
                continue
            defined = _defined(TREES[node.module])
            for a in node.names:
                if f"{node.module}.{a.name}" not in MODULES and a.name not in defined:
                    wrong.append(f"{m}: from {node.module} import {a.name}")
                if a.asname is not None and a.asname == a.name:
                    wrong.append(f"{m}: from {node.module} import {a.name} as {a.name}")
    assert wrong == []


def test_no_module_re_exports_what_it_imports():
    wrong = []
    for m, tree in TREES.items():
        is_init = MODULES[m].name == "__init__.py"
        public = set(_all(tree) or [])
        used = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}
        imported = set()
        for node, in_function in _imports(tree):
            if in_function or not _targets(node):
                continue
            for a in node.names:
                name = a.asname or a.name.split(".")[0]
                imported.add(name)
                if is_init and name not in public and name not in used:
                    wrong.append(f"{m}: imports {name}, neither used nor in __all__")
                if not is_init and name not in used:
                    wrong.append(f"{m}: imports {name} and does not use it")
        if not is_init:
            wrong += [f"{m}: __all__ lists {n}, imported" for n in public & imported]
    assert wrong == []


def test_every_subpackage_init_has_a_docstring_and_a_public_list():
    for m, path in MODULES.items():
        if path.name != "__init__.py":
            continue
        tree = TREES[m]
        assert ast.get_docstring(tree), m
        names = _all(tree)
        assert names, m
        assert not [n for n in names if n.startswith("_")], (m, names)
