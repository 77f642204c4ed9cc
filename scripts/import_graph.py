"""Print the import graph's health: cycles among our modules and imports made inside functions.

Reads the source with ``ast`` (nothing is imported, so optional dependencies need not be
installed). Our modules are ``handtraj.kernels.*``, ``handtraj.tensorpipe.*`` and
``handtraj.configs.*``, found in the repository's ``kernels/``, ``tensorpipe/`` and ``configs/``.

Printed:
- cycles: strongly connected groups of our modules, once over every import (module top and
  inside functions) and once over module-top imports only (``if TYPE_CHECKING:`` blocks left out:
  they never run);
- imports inside functions: how many name one of our modules, an optional heavy third-party
  dependency (the ones an extra in pyproject.toml installs, plus torch, which the CLI imports at the
  command boundary so ``tensorpipe --help`` stays light), or anything else, with each location
  for the first and last group.

Usage: ``python scripts/import_graph.py [--list]`` (``--list`` prints every function-local import).
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections import Counter, defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TOP_LEVEL = ("kernels", "tensorpipe", "configs")
# Optional dependencies (extras in pyproject.toml) and torch at the CLI boundary: importing them
# inside the function that needs them keeps a module importable without them and start-up light.
HEAVY = {
    "torch", "kornia", "mediapipe", "ray", "av", "roboticstoolbox", "spatialmath", "toppra",
    "rerun", "pyarrow", "h5py", "pylibfreenect2", "lzstring", "matplotlib", "evo", "scipy",
    "cv2", "simplejpeg", "openpose", "pyopenpose", "google",
}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(["handtraj", *parts])


def our_modules() -> dict[str, Path]:
    found = {}
    for top in TOP_LEVEL:
        for path in sorted((ROOT / top).rglob("*.py")):
            found[module_name(path)] = path
    return found


def resolve(node: ast.ImportFrom | ast.Import, here: str, is_package: bool) -> list[str]:
    """Absolute module names one import statement names (``from a import b`` gives a.b if that
    is a module, else a)."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if node.level:
        base = here.split(".") if is_package else here.split(".")[:-1]
        base = base[: len(base) - (node.level - 1)]
        prefix = ".".join(base + ([node.module] if node.module else []))
    else:
        prefix = node.module or ""
    return [prefix] + [f"{prefix}.{alias.name}" for alias in node.names]


class Collector(ast.NodeVisitor):
    """Every import with whether it sits in a function and whether under ``if TYPE_CHECKING``."""

    def __init__(self):
        self.depth = 0
        self.type_checking = 0
        self.found: list[tuple[ast.AST, bool, bool]] = []

    def _function(self, node):
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _function

    def visit_If(self, node):
        test = node.test
        name = test.id if isinstance(test, ast.Name) else getattr(test, "attr", None)
        if name == "TYPE_CHECKING":
            self.type_checking += 1
            for child in node.body:
                self.visit(child)
            self.type_checking -= 1
            for child in node.orelse:
                self.visit(child)
        else:
            self.generic_visit(node)

    def visit_Import(self, node):
        self.found.append((node, self.depth > 0, self.type_checking > 0))

    visit_ImportFrom = visit_Import


def collect():
    modules = our_modules()
    edges_all: dict[str, set[str]] = defaultdict(set)
    edges_top: dict[str, set[str]] = defaultdict(set)
    local = {"ours": [], "heavy": [], "other": []}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), str(path))
        collector = Collector()
        collector.visit(tree)
        for node, in_function, type_checking in collector.found:
            targets = resolve(node, name, path.name == "__init__.py")
            ours = sorted({t for t in targets if t in modules and t != name})
            where = f"{path.relative_to(ROOT)}:{node.lineno}"
            if in_function:
                if ours:
                    local["ours"].append((where, ours[0]))
                else:
                    top = targets[0].split(".")[0]
                    local["heavy" if top in HEAVY else "other"].append((where, targets[0]))
            if type_checking:
                continue
            for target in ours:
                edges_all[name].add(target)
                if not in_function:
                    edges_top[name].add(target)
    return modules, edges_all, edges_top, local


def cycles(nodes, edges) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan's algorithm)."""
    index, low, stack, on_stack, groups = {}, {}, [], set(), []
    counter = [0]
    sys.setrecursionlimit(10000)

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                groups.append(sorted(group))

    for v in sorted(nodes):
        if v not in index:
            visit(v)
    return sorted(groups)


def is_package_edge(a: str, b: str) -> bool:
    """A package importing its own sub-module (or the reverse) is how ``__init__`` re-exports
    work, not a design cycle; such pairs are reported apart."""
    return a.startswith(b + ".") or b.startswith(a + ".")


def is_command_boundary(where: str) -> bool:
    """A click command's module (``cli.py``, ``demo.py``, the batch planner ``batch --help`` reads)
    or a package ``__init__`` resolving an attribute on first use."""
    path = where.split(":")[0]
    return path.endswith(("/cli.py", "/__init__.py", "tensorpipe/demo.py", "batch/plan.py"))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--list", action="store_true", help="print every function-local import")
    args = parser.parse_args(argv)
    modules, edges_all, edges_top, local = collect()
    imports = sum(len(v) for v in edges_all.values())
    print(f"modules: {len(modules)} (kernels, tensorpipe, configs); import edges between them: {imports}")
    for label, edges in (("every import", edges_all), ("module-top imports only", edges_top)):
        # Leave out package <-> own sub-module edges: an __init__ re-exporting is not a cycle.
        design = {a: {b for b in bs if not is_package_edge(a, b)} for a, bs in edges.items()}
        found = cycles(modules, design)
        print(f"cycles ({label}): {len(found)}")
        for group in found:
            print("  " + " <-> ".join(m.removeprefix("handtraj.") for m in group))
    total = sum(len(v) for v in local.values())
    print(f"imports inside functions: {total}")
    boundary = [item for item in local["ours"] if is_command_boundary(item[0])]
    print(f"  of our own modules: {len(local['ours'])} ({len(boundary)} of them in a command module or a lazy "
          "package attribute, kept there so `--help` does not import torch)")
    print(f"  of optional / heavy third-party modules: {len(local['heavy'])}")
    print(f"  of other modules (standard library, light dependencies): {len(local['other'])}")
    groups = ("ours", "heavy", "other") if args.list else ("ours",)
    for group in groups:
        if local[group]:
            print(f"function-local imports ({group}):")
            for where, target in local[group]:
                print(f"  {where}  {target.removeprefix('handtraj.')}")
    heavy = Counter(target.split(".")[0] for _, target in local["heavy"])
    print("heavy third-party imported inside functions: "
          + ", ".join(f"{name} {count}" for name, count in sorted(heavy.items())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
