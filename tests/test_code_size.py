"""Short functions and modules: no function in ``service/`` over 80 lines, no module over 600 lines.

The allowances are the scene generator (``service/sources/sim.py``, 1,100+ lines: a module that builds a
whole scene from one seed: room, furniture, pictures, small objects, supports, trajectory, rendering, ground
truth) and its ``_build_scene``, whose placement loop threads one random generator through every furniture,
picture and object draw with retries (``continue`` on a collision): split, the draws' order would hang on the
call order of several helpers, and the committed sample must regenerate byte for byte.
"""

from __future__ import annotations

import ast
from pathlib import Path

SERVICE = Path(__file__).resolve().parents[1] / "service"
MAX_FUNCTION_LINES = 80
MAX_MODULE_LINES = 600
LONG_MODULES = {"sources/sim.py"}
LONG_FUNCTIONS: set[str] = {"sources/sim.py:_build_scene"}


def _modules() -> list[Path]:
    return sorted(p for p in SERVICE.rglob("*.py") if "node_modules" not in p.parts)


def _long_functions(path: Path) -> list[tuple[str, int]]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            start = min([node.lineno, *(d.lineno for d in node.decorator_list)])
            n = (node.end_lineno or node.lineno) - start + 1
            if n > MAX_FUNCTION_LINES:
                out.append((node.name, n))
    return out


def test_no_function_is_longer_than_80_lines() -> None:
    found = {
        f"{p.relative_to(SERVICE).as_posix()}:{name}": n for p in _modules() for name, n in _long_functions(p)
    }
    assert {k: v for k, v in found.items() if k not in LONG_FUNCTIONS} == {}
    assert set(found) >= LONG_FUNCTIONS, "an allowed long function got short: take it off LONG_FUNCTIONS"


def test_no_module_is_longer_than_600_lines() -> None:
    found = {
        p.relative_to(SERVICE).as_posix(): n
        for p in _modules()
        if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_MODULE_LINES
    }
    assert {k: v for k, v in found.items() if k not in LONG_MODULES} == {}
