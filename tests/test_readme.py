"""README.md's Python blocks run as written (in order, one namespace), and what they show is true."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_python_blocks_run():
    blocks = python_blocks()
    assert len(blocks) == 2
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
