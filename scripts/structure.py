#!/usr/bin/env python3
"""How the code is laid out, read from its syntax trees: for a before/after of a restructuring.

    python scripts/structure.py [ROOT] [--json]

ROOT is a checkout (default: this one). Prints, for ``labd``:

- modules and lines per folder;
- import cycles between modules of ``labd.daemon`` (and of ``labd.runs``);
- "upward" imports: a module importing a package that contains it (its own package's
  ``__init__`` or an ancestor's), which the lazy ``__getattr__`` of a package hides;
- the longest functions (lines, including nested functions);
- test files that import a private module (``labd.x._y``).

Imports inside functions count too (a lazy import is still an arrow between rooms).
"""

from __future__ import annotations

import ast
import json
import sys
from collections import defaultdict
from pathlib import Path


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(tree: ast.AST, name: str, is_package: bool) -> set[str]:
    """The labd modules ``name`` imports, resolved (relative imports too)."""
    found: set[str] = set()
    package = name if is_package else name.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("labd"))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            if not target.startswith("labd"):
                continue
            found.add(target)
            for alias in node.names:  # ``from labd.x import y``: y may be a module
                found.add(f"{target}.{alias.name}")
    return found


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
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
                out.append(sorted(component))

    sys.setrecursionlimit(10000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def measure(root: Path) -> dict[str, object]:
    files = sorted((root / "labd").rglob("*.py"))
    modules: dict[str, Path] = {module_name(root, f): f for f in files}
    graph: dict[str, set[str]] = {}
    per_folder: dict[str, list[int]] = defaultdict(lambda: [0, 0])
    functions: list[tuple[int, str]] = []
    upward: list[str] = []
    for name, path in modules.items():
        text = path.read_text()
        tree = ast.parse(text)
        folder = str(path.parent.relative_to(root))
        per_folder[folder][0] += 1
        per_folder[folder][1] += len(text.splitlines())
        targets = {t for t in imports_of(tree, name, path.name == "__init__.py") if t in modules}
        graph[name] = {t for t in targets if t != name}
        for target in sorted(targets):
            if target != name and name.startswith(target + ".") and target != "labd":
                upward.append(f"{name} -> {target}")
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                length = (node.end_lineno or node.lineno) - node.lineno + 1
                functions.append((length, f"{name}.{node.name}"))
    # Cycles between modules within a package tree (an arrow into a package is an arrow to
    # its __init__, which is how Python runs it).
    found = []
    for top in ("labd.daemon", "labd.runs"):
        sub = {m: {t for t in ts if t == top or t.startswith(top + ".")}
               for m, ts in graph.items() if m == top or m.startswith(top + ".")}
        # A package's __init__ re-exporting its own modules is not a circle of design.
        sub = {m: {t for t in ts if not (m == t.rpartition(".")[0] or t.startswith(m + "."))}
               for m, ts in sub.items()}
        found += cycles(sub)
    private_tests = []
    for test in sorted((root / "tests").rglob("*.py")):
        tree = ast.parse(test.read_text())
        names = imports_of(tree, module_name(root, test), False)
        private = sorted(n for n in names if n in modules and any(
            part.startswith("_") and not part.startswith("__") for part in n.split(".")))
        if private:
            private_tests.append(f"{test.relative_to(root)}: {', '.join(private)}")
    functions.sort(reverse=True)
    return {
        "folders": {k: {"modules": v[0], "lines": v[1]} for k, v in sorted(per_folder.items())},
        "cycles": found,
        "upward_imports": upward,
        "longest_functions": [f"{n} lines  {f}" for n, f in functions[:12]],
        "tests_importing_private_modules": private_tests,
    }


def main() -> int:
    args = [a for a in sys.argv[1:] if a != "--json"]
    root = Path(args[0] if args else Path(__file__).resolve().parents[1])
    result = measure(root)
    if "--json" in sys.argv:
        print(json.dumps(result, indent=2))
        return 0
    print("modules and lines per folder:")
    for folder, v in result["folders"].items():  # type: ignore[union-attr]
        print(f"  {folder:32s} {v['modules']:3d} modules {v['lines']:6d} lines")
    print(f"import cycles in labd.daemon / labd.runs: {len(result['cycles'])}")  # type: ignore[arg-type]
    for c in result["cycles"]:  # type: ignore[union-attr]
        print("  " + " <-> ".join(c))
    print(f"upward imports (a module importing a package above it): "
          f"{len(result['upward_imports'])}")  # type: ignore[arg-type]
    for u in result["upward_imports"]:  # type: ignore[union-attr]
        print("  " + u)
    print("longest functions:")
    for f in result["longest_functions"]:  # type: ignore[union-attr]
        print("  " + f)
    private = result["tests_importing_private_modules"]
    print(f"test files importing private modules: {len(private)}")  # type: ignore[arg-type]
    for t in private:  # type: ignore[union-attr]
        print("  " + t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
