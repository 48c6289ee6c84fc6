"""The layering rule of docs/architecture.md, checked on the source: every import statement
(module level, inside functions, under ``TYPE_CHECKING``) of ``slam`` and ``descriptors``.

* ``slam`` imports neither ``descriptors`` nor ``pipelines``;
* ``descriptors`` imports no ``pipelines``, and of ``slam`` only ``slam.types``, which
  imports nothing of loopmap at module level but ``slam.errors`` (re-exporting its
  ``InputError``), which imports nothing of loopmap.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("slam", "pipelines", "descriptors")
DESCRIPTORS_MAY_IMPORT = ("slam.types",)
# What slam.types itself may import of loopmap at module level.
TYPES_MAY_IMPORT = ("slam.errors",)


def _imports(source: str, package: str) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in ``source``, a module of ``package``;
    relative imports resolved, ``from slam import types`` read as ``slam.types``."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            module = node.module or ""
            if node.level:
                parts = package.split(".")
                module = ".".join(parts[: len(parts) - node.level + 1] + ([module] if module else []))
            if module in PACKAGES:
                found += [(node.lineno, f"{module}.{alias.name}") for alias in node.names]
            else:
                found.append((node.lineno, module))
    return found


def _file_imports(path: Path) -> list[tuple[int, str]]:
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    return _imports(path.read_text(), package)


def _within(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _violations(package: str, allowed) -> list[str]:
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for line, module in _file_imports(path):
            if not allowed(module):
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {module}")
    return bad


def _slam_may_import(module: str) -> bool:
    return not (_within(module, "descriptors") or _within(module, "pipelines"))


def _descriptors_may_import(module: str) -> bool:
    if _within(module, "pipelines"):
        return False
    return not _within(module, "slam") or any(_within(module, allowed) for allowed in DESCRIPTORS_MAY_IMPORT)


def test_slam_imports_neither_descriptors_nor_pipelines() -> None:
    assert _violations("slam", _slam_may_import) == []


def test_descriptors_import_only_slam_types() -> None:
    assert _violations("descriptors", _descriptors_may_import) == []


def _top_level_loopmap_imports(name: str) -> list[str]:
    """The loopmap modules that module ``name`` imports at module level."""
    tree = ast.parse((ROOT / (name.replace(".", "/") + ".py")).read_text())
    top = ast.Module(body=[node for node in tree.body if isinstance(node, (ast.Import, ast.ImportFrom))], type_ignores=[])
    package = name.rsplit(".", 1)[0]
    return [module for _, module in _imports(ast.unparse(top), package) if any(_within(module, p) for p in PACKAGES)]


def test_slam_types_stands_on_leaves_only() -> None:
    """slam.types imports of loopmap, at module level, only slam.errors (for the
    ``InputError`` it re-exports); slam.errors imports nothing of loopmap, and neither does
    slam.geometry, which ``Place.thinned`` imports in its body."""
    assert set(_top_level_loopmap_imports("slam.types")) <= set(TYPES_MAY_IMPORT)
    for name in (*TYPES_MAY_IMPORT, "slam.geometry"):
        assert _top_level_loopmap_imports(name) == [], name


def test_the_checker_sees_every_kind_of_import() -> None:
    """Module-level, function-level, relative, ``from package import module`` and
    TYPE_CHECKING imports are all found, and each kind of forbidden one is refused."""
    source = (
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from descriptors.base import Calibratable\n"
        "def f():\n    import pipelines.report\n    from .geometry import voxel_keys\n"
        "    from slam import loops\n    import slam\n"
    )
    modules = [module for _, module in _imports(source, "slam.io")]
    assert modules == ["typing", "descriptors.base", "pipelines.report", "slam.io.geometry", "slam.loops", "slam"]
    assert [module for _, module in _imports("from . import types", "slam")] == ["slam.types"]
    assert not _slam_may_import("descriptors.base") and not _slam_may_import("pipelines.report")
    assert _slam_may_import("slam.loops") and _slam_may_import("numpy")
    assert _descriptors_may_import("slam.types")
    for forbidden in ("slam", "slam.errors", "slam.geometry", "slam.types_extra", "slam.loops", "pipelines.places"):
        assert not _descriptors_may_import(forbidden), forbidden
