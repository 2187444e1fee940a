"""README.md's Python blocks run as written (in order, one namespace), and what they show is true."""

from __future__ import annotations

import ast
import builtins
import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def free_names(block: str) -> set[str]:
    """Names a block reads but neither imports, assigns nor finds in builtins: what pasting it alone would miss."""
    tree = ast.parse(block)
    bound = set(dir(builtins))
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            bound |= {(a.asname or a.name).split(".")[0] for a in node.names}
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            bound.add(node.id)
        elif isinstance(node, ast.arg):
            bound.add(node.arg)
    return {n.id for n in ast.walk(tree) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Load)} - bound


def test_free_names_finds_a_missing_import():
    assert free_names("x = kdd_warp.knn(p)\n") == {"kdd_warp", "p"}
    assert free_names("import kdd_warp\nfor p in []:\n    kdd_warp.knn(p)\n") == set()


def test_readme_blocks_stand_alone():
    """Each block imports what it uses, so it runs pasted on its own."""
    for i, block in enumerate(python_blocks()):
        assert free_names(block) == set(), f"README.md python block {i + 1}"


def test_readme_python_blocks_run():
    blocks = python_blocks()
    assert len(blocks) == 3
    namespace: dict = {}
    for i, block in enumerate(blocks):
        exec(compile(block, f"README.md python block {i + 1}", "exec"), namespace)
    n = namespace["scan"].shape[0]
    assert namespace["idx"].shape == (n, 32) and namespace["nn_dist"].shape == (n, 16)
    # the registration and the odometry it shows work: within 0.3 m of the ground truth
    result, truth = namespace["result"], namespace["truth"]
    assert np.linalg.norm(result.transformation[:3, 3] - truth[:3, 3]) < 0.3
    odom, poses = namespace["odom"], namespace["poses"]
    relative = np.linalg.inv(poses[0]) @ poses[-1]
    assert len(odom.poses) == 4 and np.linalg.norm(odom.poses[-1][:3, 3] - relative[:3, 3]) < 0.3
    assert namespace["features"].shape == (5_000, 16) and namespace["block"].conv.weights.grad is not None
