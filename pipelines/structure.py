"""Measure the package's structure: folder ties, import circles, local imports, sizes.

Run from the repository root: ``python3 pipelines/structure.py [--local]``.
Prints
- the folder-level import ties (``a -> b`` when a module under ``a`` imports one under ``b``),
  marking those that go both ways;
- the import circles between modules (strongly connected components of the module graph,
  counting module-level and function-local imports alike);
- the number of function-local imports (``--local`` lists them with their line);
- the longest function and the longest class;
- the places that mention an issue number in the package, tests and pipelines.
"""

from __future__ import annotations

import argparse
import ast
import re
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = "ristretto_grid"


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _resolve(module: str, is_pkg: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".")
    if not is_pkg:
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _folder(module: str) -> str:
    """The sub-package of a module; a top-level module is a unit of its own."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "(package)"


def collect():
    modules = {}
    for path in sorted((ROOT / PKG).rglob("*.py")):
        modules[_module_name(path)] = path
    edges = defaultdict(set)
    local = []
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), str(path))
        is_pkg = path.name == "__init__.py"
        parents = {}
        for node in ast.walk(tree):
            for child in ast.iter_child_nodes(node):
                parents[child] = node
        for node in ast.walk(tree):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = _resolve(name, is_pkg, node)
                targets = [base] if base != PKG else []
                for alias in node.names:
                    sub = f"{base}.{alias.name}"
                    if sub in modules:
                        targets.append(sub)
            else:
                continue
            targets = [t for t in targets if t.startswith(PKG)]
            # an import under `if TYPE_CHECKING:` never runs
            p = parents.get(node)
            in_function = False
            type_only = False
            while p is not None:
                if isinstance(p, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    in_function = True
                if isinstance(p, ast.If) and "TYPE_CHECKING" in ast.unparse(p.test):
                    type_only = True
                p = parents.get(p)
            if type_only:
                continue
            if in_function:
                local.append((str(path.relative_to(ROOT)), node.lineno, ast.unparse(node)))
            for t in targets:
                while t not in modules and "." in t:
                    t = t.rsplit(".", 1)[0]
                if t in modules and t != name:
                    edges[name].add(t)
    return modules, edges, local


def _sccs(nodes, edges):
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]
    sys.setrecursionlimit(10000)

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in nodes:
        if v not in index:
            visit(v)
    return out


def _longest(modules):
    best_f, best_c = (0, ""), (0, "")
    for name, path in modules.items():
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                n = node.end_lineno - node.lineno + 1
                where = f"{path.relative_to(ROOT)}:{node.lineno} {node.name}"
                if isinstance(node, ast.ClassDef):
                    best_c = max(best_c, (n, where))
                else:
                    best_f = max(best_f, (n, where))
    return best_f, best_c


ISSUE_RE = re.compile(r"\bissues?[ -]?#?\d+|\(#\d+\)|\bissue-\d+", re.IGNORECASE)


def issue_mentions():
    hits = []
    for folder in (PKG, "tests", "pipelines", "conf"):
        for path in sorted((ROOT / folder).rglob("*")):
            if path.suffix not in (".py", ".yaml", ".ipynb", "") or not path.is_file():
                continue
            if path.resolve() == Path(__file__).resolve():
                continue
            try:
                text = path.read_text()
            except UnicodeDecodeError:
                continue
            for i, line in enumerate(text.splitlines(), 1):
                if ISSUE_RE.search(line):
                    hits.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()[:100]}")
    return hits


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--local", action="store_true", help="list every function-local import")
    args = ap.parse_args(argv)
    modules, edges, local = collect()

    ties = defaultdict(set)
    for a, targets in edges.items():
        for b in targets:
            fa, fb = _folder(a), _folder(b)
            if fa != fb:
                ties[fa].add(fb)
    print("folder-level import ties (a -> b):")
    two_way = 0
    for a in sorted(ties):
        for b in sorted(ties[a]):
            mark = "  <-> TWO-WAY" if a in ties.get(b, ()) else ""
            two_way += bool(mark)
            print(f"  {a} -> {b}{mark}")
    print(f"two-way folder ties: {two_way // 2}")

    circles = _sccs(sorted(modules), edges)
    print(f"import circles: {len(circles)}")
    for comp in circles:
        print("  " + " <-> ".join(comp))

    print(f"function-local imports of the package: {len(local)}")
    if args.local:
        for path, line, text in local:
            print(f"  {path}:{line}: {text}")

    (nf, wf), (nc, wc) = _longest(modules)
    print(f"longest function: {nf} lines ({wf})")
    print(f"longest class: {nc} lines ({wc})")

    hits = issue_mentions()
    print(f"issue numbers in the tree: {len(hits)}")
    for h in hits[:200]:
        print("  " + h)
    return 0


if __name__ == "__main__":
    sys.exit(main())
