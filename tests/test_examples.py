"""The examples/ scripts run: a few training steps of the KPConv segmenter on small generated scans."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def load(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_kpconv_segmentation_learns(capsys):
    """A dozen steps on two small scans beat the majority class on an unseen scene."""
    example = load("kpconv_segmentation")
    result = example.main(["--steps", "12", "--train-scenes", "1", "--frames", "2", "--azimuth", "300",
                           "--seconds", "120"])
    assert result["steps"] == 12 and math.isfinite(result["loss"])
    assert 0.5 <= result["majority_accuracy"] < 1.0
    assert result["test_accuracy"] > result["majority_accuracy"] + 0.05
    out = capsys.readouterr().out
    assert "test accuracy" in out and "majority class" in out


@pytest.mark.parametrize("argv", [["--steps", "0"], ["--azimuth", "0"]])
def test_kpconv_segmentation_arguments(argv):
    with pytest.raises(SystemExit):
        load("kpconv_segmentation").main(argv)
