#!/usr/bin/env bash
# System packages quakeloop needs, installed by the project itself (nothing by hand):
#  - can-utils (candump/cansend to read the bus with standard tools), iproute2, kmod
#  - where this kernel has no CAN support: qemu-system-x86 + Debian's kernel, so the vcan tests can
#    boot a VM (virtme-ng, from pip) with real SocketCAN.
#  - octave + octave-fuzzy-logic-toolkit: an independent implementation of MATLAB's readfis/writefis/evalfis,
#    so tests/integration/test_fis_octave.py checks our .fis files against it (bookworm has no octave-nox;
#    the octave package is ~242 MB installed, 106 packages, 73.5 MB download).
set -euo pipefail
need=()
command -v candump >/dev/null 2>&1 || need+=(can-utils)
command -v ip >/dev/null 2>&1 || need+=(iproute2)
command -v modprobe >/dev/null 2>&1 || need+=(kmod)
command -v octave-cli >/dev/null 2>&1 || need+=(octave)
ls -d /usr/share/octave/packages/fuzzy-logic-toolkit-* >/dev/null 2>&1 || need+=(octave-fuzzy-logic-toolkit)
native_vcan=0
if [ -d /sys/module/vcan ] || modprobe -n vcan >/dev/null 2>&1; then native_vcan=1; fi
if [ "$native_vcan" = 0 ]; then
  command -v qemu-system-x86_64 >/dev/null 2>&1 || need+=(qemu-system-x86)
  ls /boot/vmlinuz-* >/dev/null 2>&1 || need+=(linux-image-amd64)
  command -v busybox >/dev/null 2>&1 || need+=(busybox-static)
fi
if [ "${#need[@]}" -eq 0 ]; then exit 0; fi
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null 2>&1; then
  echo "install_system: please install: ${need[*]} (needs root and apt-get)" >&2
  exit 0
fi
echo "install_system: apt-get install ${need[*]}"
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
