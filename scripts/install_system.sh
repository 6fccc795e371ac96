#!/usr/bin/env bash
# System packages quakeloop needs, installed by the project itself (nothing by hand). Two parts:
#
#   bash scripts/install_system.sh        what running needs (`make run`, `make install`):
#     - can-utils (candump/cansend: read the bus with standard tools), iproute2 (ip link: vcan0), kmod
#   bash scripts/install_system.sh test   the above plus what only the tests need (`make test`):
#     - octave + octave-fuzzy-logic-toolkit: an independent implementation of MATLAB's readfis/writefis/evalfis,
#       so tests/integration/test_fis_octave.py checks our .fis files against it (bookworm has no octave-nox;
#       the octave package is ~240 MB installed)
#     - where this kernel has no CAN support: qemu-system-x86 + Debian's kernel + busybox, so the vcan tests
#       boot a VM (virtme-ng, from the dev extras) with real SocketCAN
#     - chromium: headless, for scripts/rerun_screenshots.py (the Rerun web viewer's screenshots in docs/images/)
#     - test_tools: add further test-only packages there (one `need_cmd`/`need_path` line each)
#
# Without root or apt-get it names what is missing and exits 0 (the tests that need a package skip or say so).
set -euo pipefail
mode="${1:-run}"
case "$mode" in run | test) ;; *) echo "install_system: unknown mode '$mode' (run or test)" >&2; exit 2 ;; esac

need=()
need_cmd() { command -v "$1" >/dev/null 2>&1 || need+=("$2"); }   # need_cmd COMMAND PACKAGE
need_path() { ls -d $1 >/dev/null 2>&1 || need+=("$2"); }          # need_path GLOB PACKAGE

run_tools() {
  need_cmd candump can-utils
  need_cmd ip iproute2
  need_cmd modprobe kmod
}

test_tools() {
  need_cmd octave-cli octave
  need_path "/usr/share/octave/packages/fuzzy-logic-toolkit-*" octave-fuzzy-logic-toolkit
  command -v chromium-browser >/dev/null 2>&1 || need_cmd chromium chromium
  local native_vcan=0
  if [ -d /sys/module/vcan ] || modprobe -n vcan >/dev/null 2>&1; then native_vcan=1; fi
  if [ "$native_vcan" = 0 ]; then
    need_cmd qemu-system-x86_64 qemu-system-x86
    need_path "/boot/vmlinuz-*" linux-image-amd64
    need_cmd busybox busybox-static
  fi
}

run_tools
if [ "$mode" = test ]; then test_tools; fi
if [ "${#need[@]}" -eq 0 ]; then exit 0; fi
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null 2>&1; then
  echo "install_system: please install: ${need[*]} (needs root and apt-get)" >&2
  exit 0
fi
echo "install_system ($mode): apt-get install ${need[*]}"
export DEBIAN_FRONTEND=noninteractive
# apt's lock may be held for a while (unattended upgrades, another install): wait for it, do not fail
apt_get() { apt-get -o DPkg::Lock::Timeout=300 "$@"; }
apt_get update -qq
apt_get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
