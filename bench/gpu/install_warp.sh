#!/usr/bin/env bash
# Warp 1.20.1, CUDA-only (sm_90 machine code only; warp-clang.so, tests and examples left out), unpacked into
# ${1:-/tmp/site} with bash and python3 alone (no xz/tar binaries). warp.so travels xz-compressed in parts
# (warp.so.xz.part*), found beside this script or in /tmp/warp-parts (stashed by an earlier call on the same
# machine); its SHA-256 is checked. Idempotent.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
site="${1:-/tmp/site}"
python3 - "$here" "$site" <<'EOF'
import hashlib, lzma, pathlib, sys, tarfile

here, site = map(pathlib.Path, sys.argv[1:])
want = (here / "warp.so.sha256").read_text().split()[0]
target = site / "warp" / "bin" / "warp.so"
if target.exists() and hashlib.sha256(target.read_bytes()).hexdigest() == want:
    print(f"warp 1.20.1 already in {site}")
    sys.exit()
with tarfile.open(here / "warp-py.tar.xz") as tar:
    tar.extractall(site, filter="data")
parts = {p.name: p for d in (pathlib.Path("/tmp/warp-parts"), here) if d.is_dir()
         for p in d.glob("warp.so.xz.part*")}
expected = int((here / "warp.so.parts").read_text())
if len(parts) != expected:
    sys.exit(f"warp.so: {len(parts)} of {expected} parts found ({sorted(parts)})")
data = lzma.decompress(b"".join(parts[name].read_bytes() for name in sorted(parts)))
if hashlib.sha256(data).hexdigest() != want:
    sys.exit("warp.so: SHA-256 mismatch")
target.parent.mkdir(parents=True, exist_ok=True)
target.write_bytes(data)
print(f"warp 1.20.1 (CUDA only) installed in {site}")
EOF
