#!/usr/bin/env bash
# The node's frame on aarch64 (emulated by qemu-user), checked against this machine's: the same network inputs
# from the numpy steps, the same network outputs and decoded boxes (python -m lif.cross_arch). Correctness, not
# speed: an emulated CPU says nothing about a Raspberry Pi's or a Jetson's frame time.
#
#   sudo bash edge/deploy/arm64_emulated.sh [WORK_DIR]      # Debian/Ubuntu x86-64, root (apt), ~4 min
#
# Needs the edge install in the python that runs it (PYTHON, default python3): it records the reference frame
# with it, and the aarch64 side gets the same versions of numpy, onnxruntime, opencv, onnx, pymavlink and tqdm as
# manylinux aarch64 wheels from PyPI, beside Debian's arm64 python3.11 unpacked into WORK_DIR/root (no chroot,
# no binfmt: qemu-aarch64-static runs the interpreter with -L WORK_DIR/root).
set -euo pipefail
REPO=$(cd "$(dirname "$0")/../.." && pwd)
WORK=$(mkdir -p "${1:-/tmp/lif-arm64}" && cd "${1:-/tmp/lif-arm64}" && pwd)
PY=${PYTHON:-python3}
export DEBIAN_FRONTEND=noninteractive

command -v qemu-aarch64-static >/dev/null || apt-get install -y -qq qemu-user-static
if ! dpkg --print-foreign-architectures | grep -qx arm64; then dpkg --add-architecture arm64; fi
apt-get update -qq

# Debian's arm64 interpreter and the libraries it and the wheels load, unpacked (not installed)
if [ ! -x "$WORK/root/usr/bin/python3.11" ]; then
    mkdir -p "$WORK/debs" "$WORK/root"
    pkgs=$(apt-cache depends --recurse --no-recommends --no-suggests --no-conflicts --no-breaks --no-replaces \
               --no-enhances --no-pre-depends python3.11:arm64 libstdc++6:arm64 libgomp1:arm64 \
           | grep -E '^[a-z0-9].*:arm64$' | grep -vE '^(dpkg|tar|install-info):' | sort -u)
    # shellcheck disable=SC2086
    (cd "$WORK/debs" && apt-get download $pkgs)
    for d in "$WORK"/debs/*.deb; do dpkg -x "$d" "$WORK/root"; done
fi

# qemu-user shows the guest the host's /proc/cpuinfo (x86), which onnxruntime's cpuinfo cannot parse: it
# crashes at import. -L serves these files from the root instead: 4 Cortex-A76 cores, a Raspberry Pi 5's.
mkdir -p "$WORK/root/proc" "$WORK/root/sys/devices/system/cpu"
for i in 0 1 2 3; do
    printf 'processor\t: %s\nBogoMIPS\t: 108.00\nFeatures\t: fp asimd evtstrm aes pmull sha1 sha2 crc32 atomics fphp asimdhp cpuid asimdrdm lrcpc dcpop asimddp\nCPU implementer\t: 0x41\nCPU architecture: 8\nCPU variant\t: 0x4\nCPU part\t: 0xd0b\nCPU revision\t: 1\n\n' "$i"
done > "$WORK/root/proc/cpuinfo"
for f in possible present online; do echo 0-3 > "$WORK/root/sys/devices/system/cpu/$f"; done

# the same versions as this machine's edge install, as aarch64 wheels
pins=$("$PY" -c "
import importlib.metadata as m
print(' '.join(f'{d}=={m.version(d)}' for d in ('numpy', 'onnxruntime', 'opencv-python-headless', 'onnx', 'pymavlink', 'tqdm')))")
# shellcheck disable=SC2086
"$PY" -m pip install -q --no-warn-conflicts --target "$WORK/site" --upgrade --only-binary=:all: --python-version 3.11 \
    --implementation cp --abi cp311 --abi abi3 --abi none --platform manylinux_2_28_aarch64 \
    --platform manylinux_2_17_aarch64 --platform manylinux2014_aarch64 --platform linux_aarch64 $pins

(cd "$WORK" && "$PY" -m lif.cross_arch record --out "$WORK/record")
cd "$WORK"
PYTHONPATH="$WORK/site:$REPO" qemu-aarch64-static -cpu cortex-a76 -L "$WORK/root" "$WORK/root/usr/bin/python3.11" \
    -m lif.cross_arch check "$WORK/record" --json "$WORK/check_arm64.json"
