"""Pack this machine's Warp (``warp-lang`` from PyPI) as a CUDA-only sm_90 bundle for the GPU machine.

    python bench/gpu/bundle.py              # -> .device/warp-<version>-sm90/ and .device/stash/ (git-ignored)

For when ``../shared/device/stage.sh`` has no bundle to copy. PyPI's wheel (150 MB) does not fit the 64 MiB a
device call carries, so: ``warp.so`` keeps the sm_90 cubins of its fat binaries and the entries of every other
architecture and all PTX are zeroed (the sm_90 bytes are unchanged); ``warp-clang.so`` (the CPU back-end), tests and
examples are left out; ``warp.so`` is xz-compressed (~74 MB) and split in two. A device call carries one part at a
time: the first call stashes ``.device/stash/warp.so.xz.part0`` into ``/tmp/warp-parts`` on the machine, the next
(while it is still warm) carries ``.device/warp-<version>-sm90`` with the second part and the installer
(``install_warp.sh``), which joins them, checks the SHA-256 and unpacks everything into ``/tmp/site``.
"""

from __future__ import annotations

import hashlib
import mmap
import shutil
import struct
import subprocess
import tarfile
from pathlib import Path

import warp

ARCH = 90
PART_BYTES = 37_100_000
FATBIN_MAGIC = struct.pack("<I", 0xBA55ED50)
PTX, ELF = 1, 2


def keep_only_arch(path: Path, arch: int = ARCH) -> int:
    """Zero, in place, every fat-binary entry of ``path`` that is PTX or machine code for another arch; bytes zeroed."""
    zeroed = 0
    with open(path, "r+b") as f, mmap.mmap(f.fileno(), 0) as m:
        pos = m.find(FATBIN_MAGIC)
        while pos >= 0:
            version, header, size = struct.unpack_from("<HHQ", m, pos + 4)
            if version != 1 or header != 16 or pos + header + size > len(m):
                pos = m.find(FATBIN_MAGIC, pos + 4)
                continue
            entry, end = pos + header, pos + header + size
            while entry < end:
                kind, _, entry_header, payload = struct.unpack_from("<HHIQ", m, entry)
                entry_arch = struct.unpack_from("<I", m, entry + 28)[0]
                if entry_header == 0:
                    break
                if kind == PTX or (kind == ELF and entry_arch != arch):
                    start = entry + entry_header
                    m[start:start + payload] = bytes(payload)
                    zeroed += payload
                entry += entry_header + payload
            pos = m.find(FATBIN_MAGIC, end)
    return zeroed


def main() -> None:
    package = Path(warp.__file__).parent
    root = Path(".device")
    bundle, stash = root / f"warp-{warp.__version__}-sm{ARCH}", root / "stash"
    for folder in (bundle, stash):
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
    so = bundle / "warp.so"
    shutil.copyfile(package / "bin" / "warp.so", so)
    print(f"zeroed {keep_only_arch(so) / 1e6:.1f} MB of non-sm_{ARCH} code")
    (bundle / "warp.so.sha256").write_text(hashlib.sha256(so.read_bytes()).hexdigest() + "  warp.so\n")
    subprocess.run(["xz", "-T0", "-6", str(so)], check=True)
    data = (bundle / "warp.so.xz").read_bytes()
    (bundle / "warp.so.xz").unlink()
    parts = [data[i:i + PART_BYTES] for i in range(0, len(data), PART_BYTES)]
    for i, part in enumerate(parts):
        (stash if i < len(parts) - 1 else bundle).joinpath(f"warp.so.xz.part{i}").write_bytes(part)
    (bundle / "warp.so.parts").write_text(f"{len(parts)}\n")
    dist = next(package.parent.glob(f"warp_lang-{warp.__version__}.dist-info"))
    skip = {"bin", "tests", "examples", "__pycache__"}
    with tarfile.open(bundle / "warp-py.tar.xz", "w:xz") as tar:
        tar.add(package, "warp", filter=lambda t: None if set(Path(t.name).parts[1:2]) & skip
                or "__pycache__" in t.name else t)
        tar.add(dist, dist.name)
    shutil.copy(Path(__file__).with_name("install_warp.sh"), bundle / "install.sh")
    print(f"{bundle}: {sum(p.stat().st_size for p in bundle.iterdir()) / 1e6:.1f} MB; {stash}: "
          f"{sum(p.stat().st_size for p in stash.iterdir()) / 1e6:.1f} MB in {len(parts) - 1} part(s)")


if __name__ == "__main__":
    main()
