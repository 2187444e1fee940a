"""Precompiled sm_90 kernels for the GPU machine, built here with NVRTC (no GPU needed).

    python bench/gpu/cache.py build .device/kernel_cache.tar.xz     # here: cubins + .meta of every kernel module
    python bench/gpu/cache.py unpack .device/kernel_cache.tar.xz DIR  # there: into DIR/<warp version>/ (no xz binary)
    python bench/gpu/cache.py compiled ARCHIVE DIR [--also BASE]     # there, after a run: modules Warp still built

Warp looks for ``$WARP_CACHE_PATH/<version>/wp_<module>_<hash>/wp_<module>_<hash>.sm90.cubin`` and its ``.meta``;
the hash covers the kernel sources and module options, not the device, so an archive built from exactly the tree
that travels lets the GPU load every module without compiling. Sources are left out of the archive.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
import tarfile
import tempfile
from pathlib import Path

ARCH = 90


def build(archive: Path) -> None:
    import kdd_warp.kernels
    import warp as wp

    from kdd_warp._warp import init

    init()
    if ARCH not in wp._src.context.runtime.nvrtc_supported_archs:
        sys.exit(f"this Warp build has no NVRTC for sm_{ARCH}")
    archive.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp, tarfile.open(archive, "w:xz") as tar:
        for info in sorted(pkgutil.iter_modules(kdd_warp.kernels.__path__), key=lambda m: m.name):
            module = wp.get_module(importlib.import_module(f"kdd_warp.kernels.{info.name}").__name__)
            if not module.kernels:  # wp.func helpers only, compiled into their callers
                continue
            folder = Path(tmp) / module.get_module_identifier()
            wp.compile_aot_module(module, arch=ARCH, module_dir=folder)
            for path in sorted(folder.iterdir()):
                if path.suffix in (".cubin", ".meta"):
                    tar.add(path, arcname=f"{wp.config.version}/{folder.name}/{path.name}")
            print(f"{folder.name}: {sum(p.stat().st_size for p in folder.glob('*.cubin')) / 1024:.0f} KiB")
    print(f"{archive}: {archive.stat().st_size / 1024:.0f} KiB")


def unpack(archive: Path, cache: Path) -> None:
    with tarfile.open(archive, "r:xz") as tar:
        tar.extractall(cache, filter="data")
    print(f"{len(modules(archive))} precompiled modules in {cache}")


def modules(archive: Path) -> set[str]:
    with tarfile.open(archive, "r:xz") as tar:
        return {Path(name).parts[1] for name in tar.getnames() if len(Path(name).parts) == 3}


def compiled(archive: Path, cache: Path, also: list[Path]) -> None:
    """Print the module folders in ``cache`` that the archive (nor those ``also`` unpacked there, e.g. a baseline's)
    did not hold: Warp compiled those on this machine."""
    shipped = set().union(*(modules(a) for a in [archive, *also]))
    built = sorted(p.name for p in cache.glob("*/wp_*") if p.is_dir() and p.name not in shipped)
    print("compiled on this machine:", ", ".join(built) if built else "none")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("build").add_argument("archive", type=Path)
    for name in ("unpack", "compiled"):
        p = sub.add_parser(name)
        p.add_argument("archive", type=Path)
        p.add_argument("cache", type=Path)
    p.add_argument("--also", type=Path, nargs="*", default=[], help="more archives unpacked into the cache")
    args = parser.parse_args()
    if args.command == "build":
        build(args.archive)
    elif args.command == "unpack":
        unpack(args.archive, args.cache)
    else:
        compiled(args.archive, args.cache, args.also)


if __name__ == "__main__":
    main()
