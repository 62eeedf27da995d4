"""The layering of DESIGN.md: imports only go downwards (checked on the source)."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "oamatcher_sfm"


def _imports(folder: str) -> dict[str, set[str]]:
    """`{file: modules it imports from the package}`, relative imports resolved."""
    out = {}
    for path in sorted((PACKAGE / folder).rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level:
                base = parts[: len(parts) - node.level]
                if node.module:  # from ..x.y import name: the module x.y
                    found.add(".".join((*base, node.module)))
                else:  # from .. import x: the module x
                    found.update(".".join((*base, a.name)) for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module:
                found.add(node.module)
        out[path.name] = {m for m in found if m.startswith("oamatcher_sfm.")}
    return out


def test_sfm_and_eval_do_not_import_each_other():
    metrics = {"oamatcher_sfm.eval.metrics", "oamatcher_sfm.eval.sfm_accuracy"}
    for name, modules in _imports("sfm").items():
        into_eval = {
            m
            for m in modules
            if m.startswith("oamatcher_sfm.eval.") or m == "oamatcher_sfm.eval"
        }
        assert into_eval <= metrics, (name, into_eval)
    # eval may use an sfm module only if that module does not use eval (no cycle)
    sfm = _imports("sfm")
    for name, modules in _imports("eval").items():
        for module in {m for m in modules if m.startswith("oamatcher_sfm.sfm.")}:
            used = sfm.get(module.rsplit(".", 1)[1] + ".py", set())
            assert not {m for m in used if m.startswith("oamatcher_sfm.eval")}, (
                name,
                module,
            )


def test_io_imports_nothing_above_it():
    for name, modules in _imports("io").items():
        above = {
            m
            for m in modules
            if not m.startswith(("oamatcher_sfm.io", "oamatcher_sfm.errors"))
        }
        assert not above, (name, above)


def test_the_metrics_of_eval_stay_at_the_io_layer():
    """sfm/ imports eval/metrics.py and eval/sfm_accuracy.py (DESIGN.md's table):
    they import io, errors and each other only, never sfm/."""
    allowed = ("oamatcher_sfm.io", "oamatcher_sfm.errors", "oamatcher_sfm.eval.metrics")
    modules = _imports("eval")
    for name in ("metrics.py", "sfm_accuracy.py"):
        above = {m for m in modules[name] if not m.startswith(allowed)}
        assert not above, (name, above)
