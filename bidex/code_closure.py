"""The project's source files that a module depends on: its imports, followed through the
project's packages (function-level imports included), found by reading the files, not by
importing them. Evaluation records are fingerprinted over this set (``bidex.eval_cmds``), so
a change to any code that can change a record (energy, optimiser, starts, objects, validator,
hand model) makes the record stale without anyone keeping a list of files."""

from __future__ import annotations

import ast
from collections.abc import Iterable, Iterator
from pathlib import Path

from bidex.paths import ROOT


def _packages(root: Path) -> frozenset[str]:
    return frozenset(p.name for p in root.iterdir() if (p / "__init__.py").is_file())


def _module_file(module: str, root: Path, packages: frozenset[str]) -> Path | None:
    parts = module.split(".")
    if not parts[0] or parts[0] not in packages:
        return None
    path = root.joinpath(*parts)
    if (path / "__init__.py").is_file():
        return path / "__init__.py"
    file = path.with_suffix(".py")
    return file if file.is_file() else None


def _imported_modules(file: Path, root: Path) -> Iterator[str]:
    """Every module name ``file`` imports (``from a import b`` yields ``a`` and ``a.b``: b may
    be a submodule), relative imports resolved against the file's package."""
    rel = file.relative_to(root).with_suffix("").parts
    package = list(rel[:-1])  # the package a relative import starts from (__init__ too)
    for node in ast.walk(ast.parse(file.read_text(), filename=str(file))):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package[: len(package) - (node.level - 1)]
                base = ".".join([*up, base] if base else up)
            yield base
            yield from (f"{base}.{alias.name}" for alias in node.names)


def imported_files(roots: Iterable[str], root: Path = ROOT) -> tuple[str, ...]:
    """The root files (checkout-relative) and every project file they import, directly or
    through others, with the ``__init__.py`` of each package on the way; sorted."""
    packages = _packages(root)
    seen: set[Path] = set()
    todo = [root / r for r in roots]
    while todo:
        file = todo.pop()
        if file in seen or not file.is_file():
            continue
        seen.add(file)
        for module in _imported_modules(file, root):
            parts = module.split(".")
            for k in range(1, len(parts) + 1):  # the packages on the way, then the module
                found = _module_file(".".join(parts[:k]), root, packages)
                if found is not None and found not in seen:
                    todo.append(found)
    return tuple(sorted(str(f.relative_to(root)) for f in seen))
