#!/usr/bin/env bash
# SocketCAN for real: boot a virtme-ng guest (a Debian kernel with the vcan module, software
# emulated: a nested KVM guest hangs at boot here, so always --disable-kvm) that sees this
# checkout, and run in it, on vcan0:
#   1. the whole vcan suite (`pytest -m vcan` on every test file that uses the marker): every
#      test must run, none may be skipped (its skip condition is "no vcan0", and vcan0 exists);
#   2. lockstep runs of `hil run --config configs/vcan.toml --lockstep`, the emulator as its own
#      process (sim-target);
#   3. realtime runs of one trajectory cycle at 50, 20, 10, 5 ms (100 ms if 50 ms is not held),
#      while the time budget lasts: the shortest period the guest held (the run ended
#      normally, exit 0, at the default safety thresholds: no feedback loss, its missed
#      deadlines never reached the loop's limit). A measurement of the guest, not a test: a
#      period not held is reported with its outcome and fails nothing. The law is one that is
#      stable at the period (the paper's gains are for 1 ms: at 10 ms alpha1 dt = 3.6): PD with
#      kp dt^2/J = 0.1, kd dt/J = 0.5 (J = 0.018 kg m2, the smallest eigenvalue of M at the start
#      pose) and the model's inverse dynamics fed forward, on a gentle 0.1 G trajectory.
# Prints ONE summary line and exits 0 when all passed, 1 when something failed in the guest,
# 77 when no guest can be booted (no qemu, no kernel, no vng, not root): the line says why.
#
#   scripts/vcan-vm.sh                 # from anywhere; logs in $VCAN_VM_LOGDIR (/tmp/vcan-vm)
#   VCAN_VM_TIMEOUT_S=1140 scripts/vcan-vm.sh   # the limit of the whole step (default 19 min)
#   VCAN_VM_ONLY_RT="10 50" VCAN_VM_RT_PRIORITY=0 scripts/vcan-vm.sh   # investigation: only
#       realtime runs at these periods (ms), here without SCHED_FIFO; prints their outcomes
#
# Needs: qemu-system-x86, linux-image-amd64 (a /boot/vmlinuz-*), busybox-static (virtme-ng's
# initramfs) and virtme-ng in the repo's .venv (`.venv/bin/pip install virtme-ng`).
set -uo pipefail

REPO="$(cd "$(dirname "$0")/.." && pwd)"
LOGDIR="${VCAN_VM_LOGDIR:-/tmp/vcan-vm}"
DOWN_MS="${VCAN_VM_DOWN_MS:-50 20 10 5}"  # realtime periods tried, shortest held reported
UP_MS="${VCAN_VM_UP_MS:-100}"  # tried if the first of DOWN_MS is not held
SKIP_EXIT=77
TIMEOUT_S="${VCAN_VM_TIMEOUT_S:-1140}"  # the whole VM step, boot included: under 20 minutes
GUEST_BUDGET_S=$((TIMEOUT_S - 150))       # no realtime run is started that would end past this

# ------------------------------------------------------------------------------ guest side
guest() {
    # Runs inside the guest, as root, with the host's files read-only except $REPO and /tmp.
    local res="$LOGDIR/results"
    : >"$res"
    put() { echo "$1=$2" >>"$res"; }
    put guest_start "$(date +%s.%N)"
    export PATH="$REPO/.venv/bin:$PATH" PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
    # numba's on-disk cache must be writable: the one the host filled for a generic x86-64
    # CPU before the boot (compiling the kernels under emulation takes many minutes).
    export NUMBA_CACHE_DIR="$LOGDIR/numba-cache" NUMBA_CPU_NAME=generic TMPDIR="$LOGDIR/tmp"
    mkdir -p "$NUMBA_CACHE_DIR" "$TMPDIR"
    cd "$REPO" || exit 1
    if ! { modprobe vcan && scripts/setup-vcan.sh vcan0; } >"$LOGDIR/setup.log" 2>&1; then
        put setup fail
        return 1
    fi
    put setup ok
    # Run records are memory maps, which the guest's 9p view of the host's /tmp refuses
    # (mmap: EINVAL): they go to a tmpfs of the guest's own.
    mkdir -p "$LOGDIR/runs" && mount -t tmpfs -o size=1g tmpfs "$LOGDIR/runs" || put setup "no tmpfs for the run records"
    # How much slower this guest is than the host, measured the same way on both sides: the
    # rig's timing scale for the runs below (tests measure their own round trips).
    put guest_bench_s "$(bench)"
    if [ -n "${VCAN_VM_ONLY_RT:-}" ]; then
        # Investigation: only realtime runs, at the periods listed (no suite, no lockstep).
        local cfg="$LOGDIR/vcan-guest.toml" p
        for p in $VCAN_VM_ONLY_RT; do realtime_run "$cfg" "$p"; done
        put guest_end "$(date +%s.%N)"
        return 0
    fi
    # 1. the vcan suite
    local files t0 t1 rc
    mapfile -t files < <(grep -rlE --include='test_*.py' 'mark\.vcan|"vcan"' tests | sort)
    put vcan_files "${files[*]}"
    t0=$(date +%s.%N)
    python -m pytest -m vcan -p no:cacheprovider -q -rA --basetemp="$LOGDIR/pytest" \
        --junitxml="$LOGDIR/vcan-junit.xml" "${files[@]}" >"$LOGDIR/vcan-suite.log" 2>&1
    rc=$?
    t1=$(date +%s.%N)
    put vcan_rc "$rc"
    put vcan_s "$(echo "$t1 - $t0" | bc)"
    python - "$LOGDIR/vcan-junit.xml" >>"$res" <<'EOF'
import sys, xml.etree.ElementTree as ET
try:
    root = ET.parse(sys.argv[1]).getroot()
except (OSError, ET.ParseError):
    print("vcan_counts=none"); raise SystemExit
s = root if root.tag == "testsuite" else root.find("testsuite")
n, f, e, sk = (int(s.get(k, 0)) for k in ("tests", "failures", "errors", "skipped"))
print(f"vcan_counts={n - f - e - sk} {f} {e} {sk}")
EOF

    # 2. lockstep runs, sim-target as its own process
    local cfg="$LOGDIR/vcan-guest.toml" ok=0 k
    scaled_config "$cfg" ""
    local n=0
    for k in 1 2; do
        [ "$k" -eq 1 ] || in_budget || break
        n=$k
        t0=$(date +%s.%N)
        python -m hil.cli run --config "$cfg" --lockstep --cycles 1 --out "$LOGDIR/runs" --run-id "lockstep-$k" \
            --json >"$LOGDIR/lockstep-$k.log" 2>&1
        rc=$?
        t1=$(date +%s.%N)
        put "lockstep_${k}_rc" "$rc"
        LAST_RUN_S=$(echo "$t1 - $t0" | bc)
        put "lockstep_${k}_s" "$LAST_RUN_S"
        [ "$rc" -eq 0 ] && ok=$((ok + 1))
    done
    put lockstep_ok "$ok/$n"
    # Two lockstep runs of the same config are the same run: the same tracking figures.
    if [ "$n" -eq 2 ]; then
        put lockstep_same "$(tail -n1 "$LOGDIR/lockstep-1.log" | cut -d, -f2-) == $(tail -n1 "$LOGDIR/lockstep-2.log" | cut -d, -f2-)"
    fi

    # 3. realtime: the shortest period held, searched from 50 ms down (20, 10, 5) or, if 50 ms
    # is not held, up (100): a few runs of one trajectory cycle each.
    # A next run is started only while the guest's time budget lasts (a run costs minutes
    # here, most of it the two processes' imports over the guest's 9p file system).
    local p held=none
    for p in $DOWN_MS; do
        in_budget || break
        realtime_run "$cfg" "$p" || break
        held="$p"
    done
    if [ "$held" = none ]; then
        for p in $UP_MS; do
            in_budget || break
            if realtime_run "$cfg" "$p"; then
                held="$p"
                break
            fi
        done
    fi
    put rt_held_ms "$held"
    put guest_end "$(date +%s.%N)"
}

# Whether another run of the length of the last one still ends within the guest's budget.
in_budget() {
    python -c "
import sys, time
start = float(sys.argv[1]); last = float(sys.argv[2]); budget = float(sys.argv[3])
sys.exit(0 if time.time() - start + last < budget else 1)" \
        "$(grep '^guest_start=' "$LOGDIR/results" | cut -d= -f2)" "${LAST_RUN_S:-0}" "$GUEST_BUDGET_S"
}

# One realtime run at $2 ms; true when held: the run ended normally (exit 0), so the loop's own
# limit on consecutive missed deadlines (safety.overrun_limit_cycles) was never reached.
realtime_run() {
    local cfg="$1" p="$2" t0 t1 rc missed log="$LOGDIR/realtime-$2ms.log"
    scaled_config "$cfg" "$p"
    t0=$(date +%s.%N)
    python -m hil.cli run --config "$cfg" --cycles 1 --out "$LOGDIR/runs" --run-id "rt-${p}ms" >"$log" 2>&1
    rc=$?
    t1=$(date +%s.%N)
    LAST_RUN_S=$(echo "$t1 - $t0" | bc)
    # its record out of the guest's tmpfs: each cycle's period, lateness, read and samples
    cp "$LOGDIR/runs/rt-${p}ms.parquet" "$LOGDIR/" 2>/dev/null
    missed=$(grep -oE 'missed deadlines [0-9]+' "$log" | grep -oE '[0-9]+$')
    put "rt_${p}ms" "rc $rc, ${missed:-?} missed of $(grep -oE 'cycles [0-9]+' "$log" | head -n1 | grep -oE '[0-9]+') cycles, $(printf '%.0f' "$(echo "$t1 - $t0" | bc)") s"
    [ "$rc" -eq 0 ]
}

# A pure-Python and an import workload, timed: the guest/host ratio is the timing scale.
bench() {
    python - <<'EOF'
import time
t0 = time.perf_counter()
s = 0
for i in range(300_000):
    s += i * i % 7
print(f"{time.perf_counter() - t0:.4f}")
EOF
}

# configs/vcan.toml with the guest's timing scale in [rig], and for a realtime run ($2 ms)
# its period in [loop] and [drives].
scaled_config() {
    local out="$1" period_ms="$2" scale
    # VCAN_VM_SCALE overrides the measured one (a host loaded while it measured itself gives a
    # ratio too small: 4.9 instead of 16 once, and sim-target's start-up outlived its wait).
    scale=${VCAN_VM_SCALE:-$(python -c "print(max(1.0, round($(grep '^guest_bench_s=' "$LOGDIR/results" | cut -d= -f2) / $(cat "$LOGDIR/host_bench_s"), 1)))")}
    python - "$REPO/configs/vcan.toml" "$out" "$scale" "$period_ms" <<'EOF'
import sys
import os
src, out, scale, period_ms = sys.argv[1:]
add = {"rig": [f"timing_scale = {scale}"]}
if os.environ.get("VCAN_VM_RT_PRIORITY"):  # e.g. 0: the realtime runs without SCHED_FIFO
    add["realtime"] = [f"priority = {int(os.environ['VCAN_VM_RT_PRIORITY'])}"]
if period_ms:
    p = float(period_ms) / 1000
    # Samples are read until half a period after the deadline: the emulator answers a SYNC
    # about 6 ms after it here, and the master's cycle computes for about 4 ms.
    add["loop"] = [f"period_s = {p}", f"read_budget_s = {0.5 * p}"]
    add["drives"] = [f"period_s = {p}"]
    # A law stable at this period (see the top of this script), and its stop law as soft.
    j_min = 0.018
    kp, kd = 0.1 * j_min / p**2, 0.5 * j_min / p
    add["controller"] = ['kind = "pd"', 'feedforward = "inverse_dynamics"']
    add["controller.pd"] = [f"kp = {kp:.6g}", f"kd = {kd:.6g}"]
    add["safety"] = [f"hold_kp_nm_rad = {kp:.6g}", f"hold_kd_nm_s_rad = {kd:.6g}"]
    add["trajectory"] = ["accel_g = 0.1"]
    # The virtual robot integrates each period in RK4 steps of 0.25 ms (substeps 4 of 1 ms)
    # before it answers the SYNC: 200 steps at 50 ms, 18.6 ms of the guest's time, past half
    # the period with the TPDOs. Steps of 1 ms: RMSE_x 12.0437 vs 12.0430 mm at 50 ms, 0.9310
    # vs 0.9287 mm at 20 ms (the same runs in lockstep on the host).
    add["emulator.plant"] = ["substeps = 1"]
lines = []
for line in open(src).read().splitlines():
    lines.append(line)
    name = line.strip()[1:-1] if line.strip().startswith("[") else None
    if name in add:
        lines += add.pop(name)
for name, extra in add.items():
    lines += ["", f"[{name}]", *extra]
open(out, "w").write("\n".join(lines) + "\n")
EOF
}

if [ "${1:-}" = "--guest" ]; then
    guest
    exit 0
fi

# ------------------------------------------------------------------------------ host side
cannot() {
    echo "vcan-vm: SKIPPED, no guest can be booted: $*"
    exit "$SKIP_EXIT"
}

[ "$(id -u)" -eq 0 ] || cannot "not root (vng needs root here for the guest's vcan0)"
command -v qemu-system-x86_64 >/dev/null || cannot "no qemu-system-x86_64 (apt-get install qemu-system-x86)"
KERNEL="$(ls -1 /boot/vmlinuz-* 2>/dev/null | sort -V | tail -n1)"
[ -n "$KERNEL" ] || cannot "no kernel under /boot (apt-get install linux-image-amd64)"
VNG="$REPO/.venv/bin/vng"
[ -x "$VNG" ] || cannot "no virtme-ng in $REPO/.venv (.venv/bin/pip install virtme-ng)"
command -v busybox >/dev/null || cannot "no busybox for the initramfs (apt-get install busybox-static)"
command -v bc >/dev/null || cannot "no bc"

rm -rf "$LOGDIR/runs" "$LOGDIR/pytest" "$LOGDIR/tmp" "$LOGDIR/host-warm" "$LOGDIR/numba-cache"
mkdir -p "$LOGDIR"
: >"$LOGDIR/results"
# the fastest of three: the host's own figure, with as little of its other load as may be
for _ in 1 2 3; do PATH="$REPO/.venv/bin:$PATH" bench; done | sort -g | head -n1 >"$LOGDIR/host_bench_s"
# The guest's numba cache, compiled here for a generic x86-64 CPU (the emulated one is not
# this host's): seconds here instead of many minutes under emulation.
NUMBA_CACHE_DIR="$LOGDIR/numba-cache" NUMBA_CPU_NAME=generic "$REPO/.venv/bin/python" -c '
from hil.control.laws import list_laws, make_law
from hil.robot import model, plant
model.warmup(); plant.warmup()
for info, cls, _ in list_laws():
    if cls is not None and not cls.wraps:
        make_law(info.name).warmup()' >"$LOGDIR/numba-warmup.log" 2>&1 ||
    cannot "the numba warm-up failed on the host: $(tail -n2 "$LOGDIR/numba-warmup.log")"
# ... and every kernel signature the guest's runs use, by the same runs here in lockstep on a
# udp_multicast bus (a kernel the warm-ups above miss is compiled in the guest: a minute each).
for p in "" "${DOWN_MS%% *}"; do
    VCAN_VM_SCALE=1 scaled_config "$LOGDIR/host-warm.toml" "$p"
    sed -i 's/^interface = "socketcan"/interface = "udp_multicast"/; s/^channel = "vcan0"/channel = ""\nport = 0/; s/^mode = "realtime"/mode = "lockstep"/' "$LOGDIR/host-warm.toml"
    NUMBA_CACHE_DIR="$LOGDIR/numba-cache" NUMBA_CPU_NAME=generic "$REPO/.venv/bin/python" -m hil.cli run \
        --config "$LOGDIR/host-warm.toml" --cycles 1 --out "$LOGDIR/host-warm" >>"$LOGDIR/numba-warmup.log" 2>&1 ||
        cannot "the warm-up run on the host failed: $(tail -n3 "$LOGDIR/numba-warmup.log")"
done

T0=$(date +%s.%N)
PATH="$REPO/.venv/bin:$PATH" timeout --kill-after=30 "$TIMEOUT_S" \
    "$VNG" --disable-kvm -r "$KERNEL" --memory 4G --cpus 2 --rwdir="$REPO" --rwdir=/tmp \
    -- "VCAN_VM_LOGDIR=$LOGDIR VCAN_VM_TIMEOUT_S=$TIMEOUT_S VCAN_VM_ONLY_RT='${VCAN_VM_ONLY_RT:-}' VCAN_VM_RT_PRIORITY='${VCAN_VM_RT_PRIORITY:-}' VCAN_VM_SCALE='${VCAN_VM_SCALE:-}' $REPO/scripts/vcan-vm.sh --guest" </dev/null >"$LOGDIR/guest.log" 2>&1
VNG_RC=$?
T1=$(date +%s.%N)

get() { grep "^$1=" "$LOGDIR/results" | tail -n1 | cut -d= -f2-; }
if [ -n "${VCAN_VM_ONLY_RT:-}" ]; then
    echo "vcan-vm: realtime only ($VCAN_VM_ONLY_RT ms, priority ${VCAN_VM_RT_PRIORITY:-as configured}): $(grep '^rt_' "$LOGDIR/results" | tr '\n' ' ')"
    exit 0
fi
START="$(get guest_start)"
if [ -z "$START" ]; then
    if [ "$VNG_RC" -eq 124 ] || [ "$VNG_RC" -eq 137 ]; then
        echo "vcan-vm: FAIL, the guest did not start within $TIMEOUT_S s (log: $LOGDIR/guest.log)"
        exit 1
    fi
    cannot "vng exited with $VNG_RC before the guest ran anything: $(tail -n3 "$LOGDIR/guest.log" | tr '\n' ' ')"
fi

BOOT_S=$(printf '%.0f' "$(echo "$START - $T0" | bc)")
TOTAL_S=$(printf '%.0f' "$(echo "$T1 - $T0" | bc)")
read -r PASSED FAILED ERRORS SKIPPED <<<"$(get vcan_counts)"
FAIL=()
[ "$(get setup)" = ok ] || FAIL+=("vcan0 setup")
[ "$(get vcan_rc)" = 0 ] || FAIL+=("vcan suite rc $(get vcan_rc)")
[ "${PASSED:-0}" -gt 0 ] 2>/dev/null || FAIL+=("no vcan test ran")
[ "${SKIPPED:-1}" = 0 ] || FAIL+=("${SKIPPED:-?} vcan tests skipped")
LOCK="$(get lockstep_ok)"  # passed/started; the second run starts only within the budget
[ -n "$LOCK" ] && [ "${LOCK%/*}" = "${LOCK#*/}" ] && [ "${LOCK#*/}" -gt 0 ] || FAIL+=("lockstep $LOCK")
SAME="$(get lockstep_same)"
[ -z "$SAME" ] || [ "${SAME% == *}" = "${SAME#* == }" ] || FAIL+=("the two lockstep runs differ")
[ -n "$SAME" ] || LOCK="$LOCK, second run not started (time budget)"
# The realtime period is a measurement of the guest, not a test: a guest that holds none of the
# periods tried is reported as such (every period's outcome is in the line and the logs), and
# fails nothing. The suite and the lockstep runs are the tests.
RT_NOTE=""
[ "$(get rt_held_ms)" != none ] && [ -n "$(get rt_held_ms)" ] ||
    RT_NOTE=" (no period tried was held: $(for p in $DOWN_MS $UP_MS; do r="$(get "rt_${p}ms")"; [ -n "$r" ] && printf '%s ms [%s] ' "$p" "$r"; done))"
[ -n "$(get guest_end)" ] || FAIL+=("the guest did not finish (vng rc $VNG_RC)")

SCALE=$(python3 -c "print(round($(get guest_bench_s)/$(cat "$LOGDIR/host_bench_s"), 1))" 2>/dev/null)
VERDICT=PASS
[ "${#FAIL[@]}" -eq 0 ] || VERDICT="FAIL ($(IFS=';'; echo "${FAIL[*]}"))"
HELD="$(get rt_held_ms)"
NEXT=""  # the period tried after the one held, not held (or the last one tried)
for p in $DOWN_MS $UP_MS; do
    if [ -n "$(get "rt_${p}ms")" ] && [ "$p" != "$HELD" ] && [ -z "$NEXT" ]; then
        case "$(get "rt_${p}ms")" in "rc 0,"*) ;; *) NEXT="$p" ;; esac
    fi
done
printf 'vcan-vm: %s | boot %ss (TCG, %sx slower than host) | vcan suite %s passed, %s failed, %s errors, %s skipped in %.0fs | lockstep %s (%.0fs, %.0fs; identical if two) | realtime held %s ms [%s]%s%s | total %ss, logs %s\n' \
    "$VERDICT" "$BOOT_S" "${SCALE:-?}" "${PASSED:-?}" "${FAILED:-?}" "${ERRORS:-?}" "${SKIPPED:-?}" \
    "$(get vcan_s)" "$LOCK" "$(get lockstep_1_s)" "$(get lockstep_2_s)" "${HELD:-?}" \
    "$(get "rt_${HELD}ms")" "${NEXT:+; ${NEXT} ms not held [$(get "rt_${NEXT}ms")]}" "$RT_NOTE" "$TOTAL_S" "$LOGDIR"
[ "$VERDICT" = PASS ]
