"""Scene splits: ``splits.json`` (ours, and what ``rsdfm import-splits`` writes) or DHD's ``splits.py``.

DHD ships Air-Co-Pred's split as a copy of the nuScenes devkit's ``splits.py`` whose module-level lists
name the scenes (``train_detect``, ``train_track``, ``train = list(sorted(set(train_detect +
train_track)))``, ``val``, ``test`` = val, ``mini_train``, ``mini_val``). It is read here as data: its
syntax tree is parsed with :mod:`ast` and only assignments of string lists, names of earlier ones, ``+``
and ``list`` / ``sorted`` / ``set`` over them are evaluated; the file is never executed, and anything else
in it (imports, the devkit's functions) is skipped.

Where a dataset's split comes from (:func:`find_splits`): an explicit file (``--split-file``,
``data.split_file``), else ``splits.json``, else ``splits.py``, looked for in the folder given as
``--data`` and in the folder that holds the tables.
"""

from __future__ import annotations

import ast
import json
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

from rsdfm.errors import InputError

SPLITS_JSON, SPLITS_PY = "splits.json", "splits.py"
# The calls a splits.py may make over its lists, as data.
_LIST_FUNCTIONS: dict[str, Callable[[Iterable[str]], Iterable[str]]] = {
    "list": list,
    "sorted": sorted,
    "set": lambda items: list(dict.fromkeys(items)),
}


def read_split_file(path: Path) -> dict[str, list[str]]:
    """``{split: [scene names]}`` from a ``splits.json`` or a DHD-style ``splits.py`` (InputError naming the
    file when it is neither)."""
    if not path.is_file():
        raise InputError(f"{path}: no such split file")
    if path.suffix == ".py":
        return _read_splits_py(path)
    try:
        splits = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc.msg})") from None
    if not isinstance(splits, dict) or not all(
        isinstance(v, list) and all(isinstance(name, str) for name in v) for v in splits.values()
    ):
        raise InputError(f"{path}: expected {{split: [scene names]}}")
    return splits


def _read_splits_py(path: Path) -> dict[str, list[str]]:
    try:
        tree = ast.parse(path.read_text(), filename=str(path))
    except SyntaxError as exc:
        raise InputError(f"{path}: not valid Python (line {exc.lineno}: {exc.msg})") from None
    splits: dict[str, list[str]] = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            value = _scene_list(node.value, splits)
            if value is not None:
                splits[node.targets[0].id] = value
    if not splits:
        raise InputError(f"{path}: no scene lists (expected assignments such as train = ['scene-0-1', ...])")
    return splits


def _scene_list(node: ast.expr, known: dict[str, list[str]]) -> list[str] | None:
    """The list of strings an expression of a splits.py denotes, or None when it is not one."""
    if isinstance(node, ast.List | ast.Tuple):
        items = [element.value for element in node.elts if isinstance(element, ast.Constant)]
        strings = [item for item in items if isinstance(item, str)]
        return strings if len(strings) == len(node.elts) else None
    if isinstance(node, ast.Name):
        return known.get(node.id)
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add):
        left, right = _scene_list(node.left, known), _scene_list(node.right, known)
        return None if left is None or right is None else left + right
    if (
        isinstance(node, ast.Call)
        and isinstance(node.func, ast.Name)
        and node.func.id in _LIST_FUNCTIONS
        and len(node.args) == 1
        and not node.keywords
    ):
        inner = _scene_list(node.args[0], known)
        return None if inner is None else list(_LIST_FUNCTIONS[node.func.id](inner))
    return None


def find_splits(
    folders: Sequence[Path], split_file: Path | None = None
) -> tuple[Path, dict[str, list[str]]] | None:
    """``(the file, its splits)``: ``split_file`` if given, else the first ``splits.json``, else the first
    ``splits.py`` in ``folders``; None when there is none."""
    if split_file is not None:
        return split_file, read_split_file(split_file)
    for name in (SPLITS_JSON, SPLITS_PY):
        for folder in dict.fromkeys(folders):
            if (folder / name).is_file():
                return folder / name, read_split_file(folder / name)
    return None


def missing_split_message(data: Path, table_dir: Path) -> str:
    """The one line that says a dataset has no split, and the three ways out."""
    return (
        f"{data}: no splits.json or DHD's splits.py beside {table_dir}; pass --split-file FILE (either "
        f"kind), copy DHD's splits.py into {table_dir.parent}, or write splits.json with "
        f"`rsdfm import-splits SPLITS.py --data {data}`"
    )
