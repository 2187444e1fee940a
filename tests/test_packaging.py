"""pyproject.toml lists every folder of the package, so an install ships it without setuptools' "absent from the
`packages` configuration" warning (which a data folder such as kdd_warp/models/weights triggers)."""

from __future__ import annotations

from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_folder_is_listed():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    folders = {"kdd_warp." + ".".join(d.relative_to(ROOT / "kdd_warp").parts)
               for d in (ROOT / "kdd_warp").rglob("*")
               if d.is_dir() and d.name != "__pycache__" and any(f.is_file() for f in d.iterdir())}
    assert folders - listed == set()
    assert {"kdd_warp", "kdd_warp.kernels"} <= listed and config["package-dir"]["kdd_warp.kernels"] == "kernels"
    data = config["package-data"]["kdd_warp.models.weights"]
    shipped = {f.name for f in (ROOT / "kdd_warp" / "models" / "weights").iterdir()}
    assert all(any(Path(name).match(pattern) for pattern in data) for name in shipped)
