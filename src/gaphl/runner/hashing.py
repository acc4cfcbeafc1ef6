"""Content hashes of files and dirs, and a stage script's import closure inside a package
dep (``ast``, nothing is imported)."""

from __future__ import annotations

import ast
import hashlib
import pathlib
from collections.abc import Mapping
from typing import Any

from gaphl.core.fileio import sha256_file

# RUN_INFO_DIR: <artifact>/run_info/ (timings, host, TensorBoard), never hashed;
# PUBLISH_LIST: <artifact>/publish.json


def _walk_files(path: pathlib.Path) -> list[pathlib.Path]:
    """Files under a dir, sorted, skipping caches (``__pycache__``, ``*.pyc``, ``*.egg-info``)."""
    files = []
    for p in sorted(path.rglob("*")):
        rel = p.relative_to(path).parts
        if any(part == "__pycache__" or part.endswith(".egg-info") for part in rel) or p.suffix == ".pyc":
            continue
        if p.is_file():
            files.append(p)
    return files


def file_records(path: pathlib.Path) -> dict[str, dict[str, Any]]:
    """``{relative posix path: {size, mtime_ns, sha256}}`` for a file ("" key) or every file of a dir."""
    files = [path] if path.is_file() else _walk_files(path)
    records = {}
    for f in files:
        stat = f.stat()
        rel = "" if f == path else f.relative_to(path).as_posix()
        records[rel] = {"size": stat.st_size, "mtime_ns": stat.st_mtime_ns, "sha256": sha256_file(f)}
    return records


def tree_hash(records: Mapping[str, Mapping[str, Any]]) -> str:
    """One sha256 over the (path, content hash) pairs of ``file_records`` (sizes/mtimes excluded)."""
    digest = hashlib.sha256()
    for rel in sorted(records):
        digest.update(f"{rel}\0{records[rel]['sha256']}\n".encode())
    return digest.hexdigest()


def dep_hash(root: pathlib.Path, dep: str) -> str | None:
    """Content hash of a file or dir dep, or None if it does not exist."""
    path = root / dep
    if not path.exists():
        return None
    return tree_hash(file_records(path))


DOC_SUFFIXES = (".md", ".rst")  # files in a package dir that no code reads (everything else non-.py is data)


def is_package_dep(root: pathlib.Path, dep: str) -> bool:
    """Whether a dep is a Python package dir (it has an ``__init__.py``), e.g. ``src/gaphl``."""
    return (root / dep / "__init__.py").is_file()


def _package_location(package_dir: pathlib.Path) -> tuple[pathlib.Path, str]:
    """``(import root, dotted name)`` of a package dir: ``src/gaphl/deploy`` -> ``(src, "gaphl.deploy")``."""
    parts = [package_dir.name]
    parent = package_dir.parent
    while (parent / "__init__.py").is_file():
        parts.insert(0, parent.name)
        parent = parent.parent
    return parent, ".".join(parts)


def _module_file(import_root: pathlib.Path, dotted: str) -> pathlib.Path | None:
    """The file that ``import <dotted>`` loads from ``import_root`` (a package's ``__init__.py`` wins over a
    same-named ``.py``, as in Python's own finder), or None (a name that is not a module, e.g. a function)."""
    base = import_root.joinpath(*dotted.split("."))
    for candidate in (base / "__init__.py", base.with_name(base.name + ".py")):
        if candidate.is_file():
            return candidate
    return None


def _imported_names(source: bytes, module: str | None, is_package: bool) -> set[str]:
    """Dotted names a module may import, anywhere in it (functions, ``try`` and ``if`` blocks included).

    ``from a.b import c`` yields ``a.b`` and ``a.b.c`` (``c`` may be a submodule; the caller drops names
    that are not files). Relative imports are resolved against ``module`` (None for a stage script, which
    cannot use them). An unparsable file yields nothing: the file itself is still hashed.
    """
    try:
        tree = ast.parse(source)
    except (SyntaxError, ValueError):
        return set()
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                base = node.module or ""
            else:
                if module is None:
                    continue
                package = module.split(".") if is_package else module.split(".")[:-1]
                package = package[:len(package) - (node.level - 1)] if node.level > 1 else package
                base = ".".join([*package, *([node.module] if node.module else [])])
            if not base:
                continue
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names if alias.name != "*")
    return names


def _package_data(package_dir: pathlib.Path) -> list[pathlib.Path]:
    """Non-Python files a package ships beside its modules (``robot/oli.xml``): every file in its dir and
    in its non-package subdirs, except docs (``DOC_SUFFIXES``), dotfiles and caches."""
    data = []
    for path in sorted(package_dir.iterdir()):
        if path.name.startswith(".") or path.name == "__pycache__":
            continue
        if path.is_file() and path.suffix not in (".py", ".pyc", *DOC_SUFFIXES):
            data.append(path)
        elif path.is_dir() and not (path / "__init__.py").is_file():
            data += [f for f in _walk_files(path) if f.suffix not in DOC_SUFFIXES
                     and not any(part.startswith(".") for part in f.relative_to(path).parts)]
    return data


def import_closure(root: pathlib.Path, script: str, package_dep: str) -> dict[str, str]:
    """``{path: sha256}`` (paths relative to ``root``, sorted) of the files under the package dir
    ``package_dep`` that ``script`` imports, directly or through the package's own modules.

    Found with ``ast`` (nothing is imported): ``import p.x``, ``from p import x``, ``from p.x import y`` and
    relative imports inside the package. Importing ``p.x.y`` also loads ``p/__init__.py`` and
    ``p/x/__init__.py``; every imported package brings its data files (``_package_data``). Not seen:
    dynamic imports (``importlib.import_module``) and ``python -m p.x`` subprocesses.
    """
    package_dir = root / package_dep
    import_root, package_name = _package_location(package_dir)
    files: dict[pathlib.Path, str] = {}  # file -> sha256
    todo: list[tuple[bytes, str | None, bool]] = [((root / script).read_bytes(), None, False)]
    while todo:
        source, module, is_package = todo.pop()
        for name in _imported_names(source, module, is_package):
            if name != package_name and not name.startswith(package_name + "."):
                continue
            parts = name.split(".")
            for n in range(len(package_name.split(".")), len(parts) + 1):  # p, p.x, p.x.y: each one loads
                dotted = ".".join(parts[:n])
                path = _module_file(import_root, dotted)
                if path is None or path in files:
                    continue
                data = path.read_bytes()
                files[path] = hashlib.sha256(data).hexdigest()
                todo.append((data, dotted, path.name == "__init__.py"))
                if path.name == "__init__.py":
                    for extra in _package_data(path.parent):
                        files[extra] = sha256_file(extra)
    by_name = {path.relative_to(root).as_posix(): digest for path, digest in files.items()}
    return {name: by_name[name] for name in sorted(by_name)}


