import ast
import subprocess
import sys
from pathlib import Path

import streamcap
from streamcap.keypoints import NAMES, index


def test_cli_version_matches_package():
    out = subprocess.run(
        [sys.executable, "-m", "streamcap.cli", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == f"streamcap {streamcap.__version__}"


def test_wholebody135_parts_are_where_design_says():
    assert len(NAMES) == 135
    assert index("left_hand_wrist") == 25 and index("right_hand_wrist") == 46
    assert index("face_00") == 67 and index("face_67") == 134


PACKAGE = Path(streamcap.__file__).parent


def _project_imports():
    """(module, imported streamcap module, line, source line, inside a function) for every import
    of a streamcap module in the package."""
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        module = ".".join(parts)
        text = path.read_text()
        lines = text.splitlines()
        tree = ast.parse(text)
        in_function = {id(node) for fn in ast.walk(tree) if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef))
                       for node in ast.walk(fn)}
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = parts if path.name == "__init__.py" else parts[:-1]
                    base = base[:len(base) - node.level + 1]
                    targets = [".".join(base + ([node.module] if node.module else []))]
                else:
                    targets = [node.module or ""]
            else:
                continue
            for target in targets:
                if target.split(".")[0] == "streamcap":
                    out.append((module, target, node.lineno, lines[node.lineno - 1], id(node) in in_function))
    return out


def _subpackage(module: str) -> str:
    """streamcap.io.sinks -> "io"; streamcap.frames -> "frames"; streamcap -> "" (the top package)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_no_import_cycle_between_subpackages():
    graph: dict[str, set[str]] = {}
    for module, target, *_ in _project_imports():
        a, b = _subpackage(module), _subpackage(target)
        if a != b and b:  # the top package (streamcap.__version__) imports nothing of its own
            graph.setdefault(a, set()).add(b)
    cycles = []

    def visit(node, path):
        for nxt in sorted(graph.get(node, ())):
            if nxt in path:
                cycles.append(path[path.index(nxt):] + [nxt])
            elif len(path) < len(graph) + 1:
                visit(nxt, path + [nxt])

    for start in sorted(graph):
        visit(start, [start])
    assert not cycles, "subpackage import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_project_imports_inside_functions_say_why():
    """Imports are at the top of their file; a project import inside a function is a deliberate
    lazy import (a heavy dependency or an optional feature not needed before it is used) and says
    so with a `# lazy: <why>` comment on its line."""
    unexplained = [f"{m}:{line}: {src.strip()}" for m, _, line, src, inside in _project_imports()
                   if inside and "# lazy:" not in src]
    assert not unexplained, "project imports inside functions without '# lazy: <why>':\n" + "\n".join(unexplained)
