"""The docs name only what exists: module paths (``kdd_warp.ops.icp``, ``structures.sweep.ScanPreprocessor``),
public names (``kdd_warp.register``) and files (``kdd_warp/odometry/pipeline.py``, ``bench/ab_pipeline.py``)
written in docs/*.md and README.md; and no unchecked core carries the ``_unchecked`` suffix."""

from __future__ import annotations

import importlib
import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md"]
PACKAGES = ("ops", "structures", "odometry", "models", "datasets", "evaluation", "kernels")
PREFIX = "|".join(PACKAGES)
DOTTED = re.compile(rf"\b(kdd_warp(?:\.\w+)+|(?<![\w./])(?:{PREFIX})(?:\.\w+)+)")
SUFFIXES = (".md", ".py", ".sh", ".json", ".pt", ".txt", ".yaml", ".png")  # file names, not module paths
FILES = re.compile(rf"(?<![\w/.-])((?:kdd_warp|bench|tests|docs|{PREFIX})/[\w/]+\.(?:py|md|sh|json|pt))\b")


def _resolves(name: str) -> bool:
    """Whether ``name`` (``kdd_warp.a.b.Attr`` or ``a.b`` under kdd_warp) is a module, or a module's attribute
    path."""
    parts = name.split(".")
    if parts[0] != "kdd_warp":
        parts = ["kdd_warp", *parts]
    for k in range(len(parts), 1, -1):
        module = ".".join(parts[:k])
        try:
            found = importlib.util.find_spec(module) is not None
        except ModuleNotFoundError:
            found = False
        if not found:
            continue
        value = importlib.import_module(module)
        for attr in parts[k:]:
            if not hasattr(value, attr):
                return False
            value = getattr(value, attr)
        return True
    return hasattr(importlib.import_module("kdd_warp"), parts[1])


def _file_exists(path: str) -> bool:
    return any((base / path).exists() for base in (ROOT, ROOT / "kdd_warp"))


@pytest.mark.parametrize("doc", DOCS, ids=[d.name for d in DOCS])
def test_names_in_docs_exist(doc):
    text = doc.read_text()
    names = {m.rstrip(".") for m in DOTTED.findall(text)} - {m for m in DOTTED.findall(text) if m.endswith(SUFFIXES)}
    missing = sorted(name for name in names if not _resolves(name))
    assert not missing, f"{doc.name} names modules or attributes that do not exist: {missing}"
    files = sorted({f for f in FILES.findall(text) if not _file_exists(f)})
    assert not files, f"{doc.name} names files that do not exist: {files}"


def test_the_check_fails_on_names_that_do_not_exist():
    assert _resolves("kdd_warp.structures.voxel_map.VoxelHashMap") and _resolves("ops.icp.icp")
    assert _resolves("kdd_warp.register") and _file_exists("odometry/pipeline.py")
    assert not _resolves("kdd_warp.ops.voxel_map") and not _resolves("structures.sweep.NoSuchThing")
    assert not _resolves("kdd_warp.no_such_name") and not _file_exists("bench/train_tckdd.py")


def test_no_unchecked_suffix():
    """One naming rule for unchecked cores: named for what they compute, never ``*_unchecked``."""
    sources = [*(ROOT / "kdd_warp").rglob("*.py"), *(ROOT / "kernels").rglob("*.py")]
    named = [f"{p.relative_to(ROOT)}: {m}" for p in sources
             for m in re.findall(r"def (\w+_unchecked)\b", p.read_text())]
    assert not named, named
