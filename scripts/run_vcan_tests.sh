#!/usr/bin/env bash
# Run the vcan integration tests (`pytest -m vcan`) through real SocketCAN.
#
#  - kernel with vcan (a lab machine): create vcan0 if needed (root) and run pytest directly;
#  - kernel without CAN (CONFIG_CAN unset, e.g. this CI host): boot Debian's kernel in QEMU with
#    virtme-ng (the host filesystem shared read-only, $OUT shared read-write), create vcan0 inside,
#    run pytest there, and bring the junit XML, the log and the exit code back through $OUT.
#
# Fails (non-zero) when a test fails, when no test was collected (pytest exit code 5), when the VM
# does not report an exit code, or when the venv's python does not work inside the VM.
# Extra arguments go to pytest (e.g. `scripts/run_vcan_tests.sh -k plant`).
# Env: QUAKELOOP_VCAN (vcan0), QUAKELOOP_VCAN_OUT (runs/vcan), QUAKELOOP_VCAN_TESTS (test files; default: every
#      tests/**/test_*.py that uses the vcan marker), QUAKELOOP_VM_MEMORY (2G), QUAKELOOP_VM_CPUS (2),
#      QUAKELOOP_VM_TIMEOUT_S (900), QUAKELOOP_VM_KVM=1 to use KVM (default off: it hangs on some hosts),
#      QUAKELOOP_VCAN_FORCE_VM=1 to take the VM path even where the kernel has vcan.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
PY="$ROOT/.venv/bin/python"
CHANNEL="${QUAKELOOP_VCAN:-vcan0}"
OUT="${QUAKELOOP_VCAN_OUT:-$ROOT/runs/vcan}"
SELF="$ROOT/scripts/run_vcan_tests.sh"
cd "$ROOT"

note() { echo "run_vcan_tests: $*" >&2; }

kernel_can() {  # a raw CAN socket opens: the kernel has SocketCAN
  "$PY" -c 'import socket; socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()' 2>/dev/null
}

ensure_vcan() {  # create and bring up $CHANNEL if it is missing or down (needs root)
  if [ ! -e "/sys/class/net/$CHANNEL" ]; then
    if [ "$(id -u)" != 0 ]; then note "no $CHANNEL and not root: run as root or create it first"; return 1; fi
    modprobe vcan 2>/dev/null || true
    ip link add dev "$CHANNEL" type vcan || { note "cannot create $CHANNEL (is the vcan module available?)"; return 1; }
  fi
  if ! ip link show "$CHANNEL" | grep -q '[<,]UP[,>]'; then
    ip link set up "$CHANNEL" || { note "cannot bring $CHANNEL up (root needed)"; return 1; }
  fi
}

run_pytest() {  # the tests themselves, wherever we are; exit code 5 (nothing collected) is a failure
  local junit="$OUT/junit-vcan.xml" rc=0 files
  export QUAKELOOP_REQUIRE_VCAN=1 QUAKELOOP_VCAN="$CHANNEL"
  cd "$ROOT"
  # Only the files that use the vcan marker are collected: importing every test module (Rerun, Zenoh,
  # matplotlib, ...) would cost minutes in the emulated guest. QUAKELOOP_VCAN_TESTS overrides the list.
  if [ -n "${QUAKELOOP_VCAN_TESTS:-}" ]; then
    read -r -a files <<<"$QUAKELOOP_VCAN_TESTS"
  else
    mapfile -t files < <(grep -rlE 'mark\.vcan\b' tests --include='test_*.py' | sort)
  fi
  if [ "${#files[@]}" -eq 0 ]; then note "no test file uses the vcan marker: nothing to run, failing"; return 1; fi
  note "pytest -m vcan on ${#files[@]} file(s): ${files[*]}"
  "$PY" -m pytest -m vcan -p no:cacheprovider -q --durations=15 --junitxml="$junit" "$@" "${files[@]}" || rc=$?
  if [ "$rc" = 5 ]; then
    note "pytest collected no vcan tests (exit code 5): the harness ran nothing, failing"
    rc=1
  fi
  if [ "$rc" = 1 ] && [ "${QUAKELOOP_VCAN_RETRY:-1}" = 1 ]; then retry_failed "$junit" && rc=0; fi
  return "$rc"
}

retry_failed() {  # one retry of at most 2 failed tests: the emulated VM runs Python ~15x slower and its timing
  # wobbles; a test that is really broken fails twice. The retry is said loudly; QUAKELOOP_VCAN_RETRY=0 disables it.
  local junit="$1" rc=0 failed
  mapfile -t failed < <("$PY" - "$junit" <<'PYEOF'
import sys
import xml.etree.ElementTree as ET

for case in ET.parse(sys.argv[1]).iter("testcase"):
    if case.find("failure") is not None or case.find("error") is not None:
        print(case.get("classname").replace(".", "/") + ".py::" + case.get("name"))
PYEOF
)
  if [ "${#failed[@]}" -eq 0 ] || [ "${#failed[@]}" -gt 2 ]; then return 1; fi
  note "RETRY: ${#failed[@]} vcan test(s) failed once in the VM; running them again: ${failed[*]}"
  "$PY" -m pytest -m vcan -p no:cacheprovider -q --junitxml="$OUT/junit-vcan-retry.xml" "${failed[@]}" || rc=$?
  if [ "$rc" = 0 ]; then note "RETRY passed (first attempt's failures are in $junit)"; else note "RETRY failed too"; fi
  return "$rc"
}

inside() {  # in the VM (or natively): vcan0, a working venv, then pytest; rc also written to $OUT/rc
  local rc=0
  mkdir -p "$OUT"
  echo "started" > "$OUT/rc"
  if ! "$PY" -c 'import can, cantools, numpy, pytest' >"$OUT/venv-check.log" 2>&1; then
    note "the venv's python ($PY) does not work here:"; cat "$OUT/venv-check.log" >&2
    echo 1 > "$OUT/rc"; return 1
  fi
  ensure_vcan || { echo 1 > "$OUT/rc"; return 1; }
  run_pytest "$@" || rc=$?
  echo "$rc" > "$OUT/rc"
  return "$rc"
}

if [ "${1:-}" = "--inside" ]; then
  shift
  inside "$@"
  exit $?
fi

[ -x "$PY" ] || { note "no venv at $ROOT/.venv: run make install first"; exit 1; }
mkdir -p "$OUT"
rm -f "$OUT/rc" "$OUT/junit-vcan.xml"

native=0
if [ "${QUAKELOOP_VCAN_FORCE_VM:-0}" != 1 ] && kernel_can; then
  if [ -e "/sys/class/net/$CHANNEL" ] || { [ "$(id -u)" = 0 ] && modprobe vcan 2>/dev/null; }; then native=1; fi
fi

if [ "$native" = 1 ]; then
  note "this kernel has vcan: running pytest -m vcan directly on $CHANNEL"
  rc=0
  inside "$@" || rc=$?
  exit "$rc"
fi

kernel="$(ls -1 /boot/vmlinuz-* 2>/dev/null | sort -V | tail -n 1 || true)"
VNG="$ROOT/.venv/bin/vng"
if [ -z "$kernel" ] || [ ! -x "$VNG" ] || ! command -v qemu-system-x86_64 >/dev/null; then
  note "no vcan in this kernel and no VM (need /boot/vmlinuz-*, qemu-system-x86_64, .venv/bin/vng):"
  note "run scripts/install_system.sh as root and make install"
  exit 1
fi
kvm=(--disable-kvm)
[ "${QUAKELOOP_VM_KVM:-0}" = 1 ] && kvm=()
note "no vcan in this kernel ($(uname -r)): booting $(basename "$kernel") in QEMU (virtme-ng) for pytest -m vcan"
# numba: the shared root is read-only in the guest, so its cache lives in $OUT; a generic CPU target makes
# the host-compiled kernels valid in QEMU's TCG CPU, and compiling them here first saves minutes in the guest.
NUMBA_ENV=(NUMBA_CACHE_DIR="$OUT/numba-cache" NUMBA_CPU_NAME=generic)
env "${NUMBA_ENV[@]}" "$PY" - <<'PYEOF' || note "numba warm-up failed (the guest will compile: slower)"
import numpy as np
from sim_plant.plant import SimulatedPlant, load_system
for name in ("miso", "mimo"):
    system = load_system(name)
    plant = SimulatedPlant(system)
    plant.outputs(np.zeros(system.n_dampers))
    plant.advance(0.0, 0.0, np.zeros((1, system.n_dampers)))
PYEOF
# The guest command: the extra pytest args are quoted for the guest shell.
guest_args=""
for a in "$@"; do guest_args+=" $(printf '%q' "$a")"; done
vm_rc=0
# timeout runs in its own process group: forward INT/TERM to it so that stopping this script stops the VM
PATH="$ROOT/.venv/bin:$PATH" timeout "${QUAKELOOP_VM_TIMEOUT_S:-900}" "$VNG" --run "$kernel" --user root "${kvm[@]}" \
  --memory "${QUAKELOOP_VM_MEMORY:-2G}" --cpus "${QUAKELOOP_VM_CPUS:-2}" --rwdir "$OUT" --cwd "$ROOT" \
  --exec "QUAKELOOP_VCAN_OUT=$(printf '%q' "$OUT") QUAKELOOP_VCAN_TESTS=$(printf '%q' "${QUAKELOOP_VCAN_TESTS:-}") NUMBA_CACHE_DIR=$(printf '%q' "$OUT/numba-cache") NUMBA_CPU_NAME=generic bash $(printf '%q' "$SELF") --inside$guest_args" \
  </dev/null > >(tee "$OUT/vm.log") 2>&1 &
vm_pid=$!
trap 'kill -TERM "$vm_pid" 2>/dev/null; exit 143' INT TERM
wait "$vm_pid" || vm_rc=$?
trap - INT TERM
guest_rc="$(cat "$OUT/rc" 2>/dev/null || echo missing)"
if [ "$vm_rc" = 124 ]; then note "the VM timed out after ${QUAKELOOP_VM_TIMEOUT_S:-900} s"; exit 1; fi
if ! [[ "$guest_rc" =~ ^[0-9]+$ ]]; then
  note "the VM did not report a test result (rc: $guest_rc, vng exit $vm_rc); see $OUT/vm.log"; exit 1
fi
if [ "$guest_rc" != 0 ] || [ "$vm_rc" != 0 ]; then
  note "vcan tests failed in the VM (pytest rc $guest_rc, vng exit $vm_rc); junit: $OUT/junit-vcan.xml"
  exit $(( guest_rc != 0 ? guest_rc : vm_rc ))
fi
note "vcan tests passed in the VM; junit: $OUT/junit-vcan.xml"
