#!/usr/bin/env bash
# Run the vcan integration tests through real SocketCAN, in two stages (each its own pytest session):
#
#  main:   `pytest -m vcan` on every tests/**/test_*.py that uses the vcan marker;
#  deploy: `pytest -m vcan_deploy` on the files that use that marker: a deploy into a running HIL run with
#          the plant as a separate process on vcan0 (Zenoh, the deploy verifier and the plant process).
#
#  - kernel with vcan (a lab machine): create vcan0 if needed (root) and run pytest directly;
#  - kernel without CAN (CONFIG_CAN unset, e.g. this CI host): for each stage boot Debian's kernel in QEMU
#    with virtme-ng (the host filesystem shared read-only, $OUT shared read-write), create vcan0 inside,
#    run pytest there, and bring the junit XML, the log and the exit code back through $OUT. Each stage has
#    its own boot and its own VM timeout, so the deploy stage does not eat into the main stage's budget.
#
# Fails (non-zero) when a test of either stage fails, when a stage collected no test (pytest exit code 5),
# when a VM does not report an exit code, or when the venv's python does not work inside the VM. Every
# selected stage runs even when an earlier one failed (the CI log then has both results).
# Extra arguments go to pytest in the main stage (e.g. `scripts/run_vcan_tests.sh -k plant`).
# Env: QUAKELOOP_VCAN (vcan0), QUAKELOOP_VCAN_OUT (runs/vcan), QUAKELOOP_VCAN_TESTS (main stage's test files;
#      default: every tests/**/test_*.py that uses the vcan marker), QUAKELOOP_VCAN_STAGES ("main deploy";
#      only "main" when extra arguments or QUAKELOOP_VCAN_TESTS select tests; `QUAKELOOP_VCAN_STAGES=deploy`
#      runs the deploy test alone), QUAKELOOP_VM_MEMORY (2G), QUAKELOOP_VM_CPUS (2),
#      QUAKELOOP_VM_TIMEOUT_S (main stage's VM, 1800), QUAKELOOP_VM_DEPLOY_TIMEOUT_S (deploy stage's VM, 2400),
#      QUAKELOOP_VM_KVM=1 to use KVM (default off: it hangs on some hosts),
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
  # CAN FD (the rig configs say fd = true): vcan carries FD frames only at MTU 72, set while the link is down
  if [ "$(cat "/sys/class/net/$CHANNEL/mtu")" != 72 ]; then
    ip link set down "$CHANNEL" && ip link set "$CHANNEL" mtu 72 || { note "cannot set $CHANNEL mtu 72 (root needed)"; return 1; }
  fi
  if ! ip link show "$CHANNEL" | grep -q '[<,]UP[,>]'; then
    ip link set up "$CHANNEL" || { note "cannot bring $CHANNEL up (root needed)"; return 1; }
  fi
}

# Per stage: its pytest marker and where its results go in $OUT (the main stage keeps the historical names).
stage_marker() { case "$1" in main) echo vcan ;; deploy) echo vcan_deploy ;; esac; }
stage_suffix() { case "$1" in main) echo "" ;; deploy) echo "-deploy" ;; esac; }
stage_junit() { echo "$OUT/junit-vcan$(stage_suffix "$1").xml"; }
stage_rc() { echo "$OUT/rc$(stage_suffix "$1")"; }
stage_log() { echo "$OUT/vm$(stage_suffix "$1").log"; }
# the deploy test prints what it measured (swap tick, round trip, overruns): -rA shows a passing test's output
stage_report() { case "$1" in deploy) echo "-rA" ;; *) echo "-ra" ;; esac; }

run_pytest() {  # STAGE [pytest args]: the tests themselves, wherever we are; exit code 5 (nothing collected) fails
  local stage="$1" marker junit rc=0 files
  shift
  marker="$(stage_marker "$stage")"
  junit="$(stage_junit "$stage")"
  export QUAKELOOP_REQUIRE_VCAN=1 QUAKELOOP_VCAN="$CHANNEL"
  cd "$ROOT"
  # Only the files that use the stage's marker are collected: importing every test module (Rerun, Zenoh,
  # matplotlib, ...) would cost minutes in the emulated guest. QUAKELOOP_VCAN_TESTS overrides the main list.
  if [ "$stage" = main ] && [ -n "${QUAKELOOP_VCAN_TESTS:-}" ]; then
    read -r -a files <<<"$QUAKELOOP_VCAN_TESTS"
  else
    mapfile -t files < <(grep -rlE "mark\\.$marker\\b" tests --include='test_*.py' | sort)
  fi
  if [ "${#files[@]}" -eq 0 ]; then note "no test file uses the $marker marker: nothing to run, failing"; return 1; fi
  note "[$stage] pytest -m $marker on ${#files[@]} file(s): ${files[*]}"
  "$PY" -m pytest -m "$marker" -p no:cacheprovider -q "$(stage_report "$stage")" --durations=15 --junitxml="$junit" \
    "$@" "${files[@]}" || rc=$?
  if [ "$rc" = 5 ]; then
    note "[$stage] pytest collected no $marker tests (exit code 5): the harness ran nothing, failing"
    rc=1
  fi
  if [ "$rc" = 1 ] && [ "${QUAKELOOP_VCAN_RETRY:-1}" = 1 ]; then retry_failed "$stage" "$junit" && rc=0; fi
  return "$rc"
}

retry_failed() {  # one retry of at most 2 failed tests: the emulated VM runs Python ~15x slower and its timing
  # wobbles; a test that is really broken fails twice. The retry is said loudly; QUAKELOOP_VCAN_RETRY=0 disables it.
  local stage="$1" junit="$2" rc=0 failed
  mapfile -t failed < <("$PY" - "$junit" <<'PYEOF'
import sys
import xml.etree.ElementTree as ET

for case in ET.parse(sys.argv[1]).iter("testcase"):
    if case.find("failure") is not None or case.find("error") is not None:
        print(case.get("classname").replace(".", "/") + ".py::" + case.get("name"))
PYEOF
)
  if [ "${#failed[@]}" -eq 0 ] || [ "${#failed[@]}" -gt 2 ]; then return 1; fi
  note "RETRY [$stage]: ${#failed[@]} vcan test(s) failed once in the VM; running them again: ${failed[*]}"
  "$PY" -m pytest -m "$(stage_marker "$stage")" -p no:cacheprovider -q "$(stage_report "$stage")" \
    --junitxml="$OUT/junit-vcan$(stage_suffix "$stage")-retry.xml" "${failed[@]}" || rc=$?
  if [ "$rc" = 0 ]; then note "RETRY [$stage] passed (first attempt's failures are in $junit)"
  else note "RETRY [$stage] failed too"; fi
  return "$rc"
}

inside() {  # STAGE [pytest args]: in the VM (or natively): vcan0, a working venv, then pytest; rc also in $OUT
  local stage="$1" rc=0 rcfile
  rcfile="$(stage_rc "$stage")"
  mkdir -p "$OUT"
  echo "started" > "$rcfile"
  if ! "$PY" -c 'import can, cantools, numpy, pytest' >"$OUT/venv-check.log" 2>&1; then
    note "the venv's python ($PY) does not work here:"; cat "$OUT/venv-check.log" >&2
    echo 1 > "$rcfile"; return 1
  fi
  ensure_vcan || { echo 1 > "$rcfile"; return 1; }
  run_pytest "$@" || rc=$?
  echo "$rc" > "$rcfile"
  return "$rc"
}

if [ "${1:-}" = "--inside" ]; then
  shift
  inside "$@"
  exit $?
fi

# The stages to run: both by default; a selection of tests (extra args, QUAKELOOP_VCAN_TESTS) is the main stage's.
if [ -n "${QUAKELOOP_VCAN_STAGES:-}" ]; then
  read -r -a stages <<<"$QUAKELOOP_VCAN_STAGES"
elif [ "$#" -gt 0 ] || [ -n "${QUAKELOOP_VCAN_TESTS:-}" ]; then
  stages=(main)
  note "tests selected (arguments or QUAKELOOP_VCAN_TESTS): main stage only (QUAKELOOP_VCAN_STAGES=\"main deploy\" for both)"
else
  stages=(main deploy)
fi
for stage in "${stages[@]}"; do
  case "$stage" in main|deploy) ;; *) note "QUAKELOOP_VCAN_STAGES: unknown stage '$stage' (main, deploy)"; exit 2 ;; esac
done
[ "${#stages[@]}" -gt 0 ] || { note "QUAKELOOP_VCAN_STAGES is empty: nothing to run, failing"; exit 1; }

[ -x "$PY" ] || { note "no venv at $ROOT/.venv: run make install first"; exit 1; }
mkdir -p "$OUT"
for stage in main deploy; do rm -f "$(stage_rc "$stage")" "$(stage_junit "$stage")"; done

native=0
if [ "${QUAKELOOP_VCAN_FORCE_VM:-0}" != 1 ] && kernel_can; then
  if [ -e "/sys/class/net/$CHANNEL" ] || { [ "$(id -u)" = 0 ] && modprobe vcan 2>/dev/null; }; then native=1; fi
fi

failed_stages=()
if [ "$native" = 1 ]; then
  note "this kernel has vcan: running the vcan stages (${stages[*]}) directly on $CHANNEL"
  for stage in "${stages[@]}"; do
    if [ "$stage" = main ]; then inside main "$@" || failed_stages+=("$stage")
    else inside "$stage" || failed_stages+=("$stage"); fi
  done
  if [ "${#failed_stages[@]}" -gt 0 ]; then note "vcan stage(s) failed: ${failed_stages[*]}"; exit 1; fi
  note "vcan stages passed: ${stages[*]}"
  exit 0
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
note "no vcan in this kernel ($(uname -r)): booting $(basename "$kernel") in QEMU (virtme-ng), one boot per stage (${stages[*]})"
# numba: the shared root is read-only in the guest, so its cache lives in $OUT; a generic CPU target makes
# the host-compiled kernels valid in QEMU's TCG CPU, and compiling them here first saves minutes in the guest:
# the plant's kernels (plant processes), the offline passive-off simulation (every run's J1-J4) and the FIS
# kernel (the deploy verifier and the deployed controller; compiling it in the guest takes over 5 minutes), and
# the loop's compiled tick (runtime.fused_tick.compile_kernels: the reader's decode, the guard, the fused tick).
NUMBA_ENV=(NUMBA_CACHE_DIR="$OUT/numba-cache" NUMBA_CPU_NAME=generic)
t_warm=$SECONDS
env "${NUMBA_ENV[@]}" "$PY" - <<'PYEOF' || note "numba warm-up failed (the guest will compile: slower)"
import numpy as np

from analysis.simulation import simulate_passive_population
from runtime.deploy.fisview import warm_up
from runtime.fused_tick import compile_kernels
from sim_plant.ground_motion import load_record
from sim_plant.plant import SimulatedPlant, load_system

for name in ("miso", "mimo"):
    system = load_system(name)
    plant = SimulatedPlant(system)
    plant.outputs(np.zeros(system.n_dampers))
    plant.advance(0.0, 0.0, np.zeros((1, system.n_dampers)))
    motion = load_record("el_centro", system.dt_s, 100.0)
    short = motion.__class__(motion.name, motion.dt_s, motion.accel_mps2[:50], motion.source)
    simulate_passive_population(system, np.zeros(1), short)
    warm_up(system.n_dampers)
compile_kernels()
PYEOF
note "numba warm-up on the host: $((SECONDS - t_warm)) s"

boot_stage() {  # STAGE [pytest args]: one VM boot running that stage; 0 when it reported success
  local stage="$1" timeout_s rcfile log guest_args="" vm_rc=0 guest_rc t0=$SECONDS
  shift
  if [ "$stage" = deploy ]; then timeout_s="${QUAKELOOP_VM_DEPLOY_TIMEOUT_S:-2400}"
  else timeout_s="${QUAKELOOP_VM_TIMEOUT_S:-1800}"; fi
  rcfile="$(stage_rc "$stage")"
  log="$(stage_log "$stage")"
  # The guest command: the extra pytest args are quoted for the guest shell.
  for a in "$@"; do guest_args+=" $(printf '%q' "$a")"; done
  note "[$stage] booting the VM (timeout $timeout_s s; log $log)"
  # timeout runs in its own process group: forward INT/TERM to it so that stopping this script stops the VM
  PATH="$ROOT/.venv/bin:$PATH" timeout "$timeout_s" "$VNG" --run "$kernel" --user root "${kvm[@]}" \
    --memory "${QUAKELOOP_VM_MEMORY:-2G}" --cpus "${QUAKELOOP_VM_CPUS:-2}" --rwdir "$OUT" --cwd "$ROOT" \
    --exec "QUAKELOOP_VCAN_OUT=$(printf '%q' "$OUT") QUAKELOOP_VCAN_TESTS=$(printf '%q' "${QUAKELOOP_VCAN_TESTS:-}") QUAKELOOP_VCAN_EMULATED=1 QUAKELOOP_TELEMETRY=thread NUMBA_CACHE_DIR=$(printf '%q' "$OUT/numba-cache") NUMBA_CPU_NAME=generic bash $(printf '%q' "$SELF") --inside $stage$guest_args" \
    </dev/null > >(tee "$log") 2>&1 &
  vm_pid=$!
  trap 'kill -TERM "$vm_pid" 2>/dev/null; exit 143' INT TERM
  wait "$vm_pid" || vm_rc=$?
  trap - INT TERM
  guest_rc="$(cat "$rcfile" 2>/dev/null || echo missing)"
  note "[$stage] VM wall time $((SECONDS - t0)) s"
  if [ "$vm_rc" = 124 ]; then note "[$stage] the VM timed out after $timeout_s s; see $log"; return 1; fi
  if ! [[ "$guest_rc" =~ ^[0-9]+$ ]]; then
    note "[$stage] the VM did not report a test result (rc: $guest_rc, vng exit $vm_rc); see $log"; return 1
  fi
  if [ "$guest_rc" != 0 ] || [ "$vm_rc" != 0 ]; then
    note "[$stage] vcan tests failed in the VM (pytest rc $guest_rc, vng exit $vm_rc); junit: $(stage_junit "$stage")"
    return 1
  fi
  note "[$stage] vcan tests passed in the VM; junit: $(stage_junit "$stage")"
}

for stage in "${stages[@]}"; do
  if [ "$stage" = main ]; then boot_stage main "$@" || failed_stages+=("$stage")
  else boot_stage "$stage" || failed_stages+=("$stage"); fi
done
if [ "${#failed_stages[@]}" -gt 0 ]; then note "vcan stage(s) failed in the VM: ${failed_stages[*]}"; exit 1; fi
note "vcan stages passed in the VM: ${stages[*]}"
