#!/usr/bin/env bash
# The Pi's service set without a Pi (issue 14; deploy/README.md "Check it under
# emulation"): the aarch64 release binaries that `make pi` built run under
# QEMU user-mode emulation (Debian's qemu-user-static, installed when missing)
# and one committed capture is replayed through them. It passes when every
# frame is ingested, every trigger answered and at least one answer came from
# the model (SmolLM2 running as aarch64 code).
#
# What runs where: the four services are the aarch64 builds, each started by
# the supervisor through a wrapper in $work/bin that execs
# `qemu-aarch64-static -L /usr/aarch64-linux-gnu -cpu cortex-a76` (the Pi 5's core) (this machine has no
# binfmt_misc, so an aarch64 executable cannot be exec'd directly). The robot
# side — `loadgen replay`, the virtual MCU — and the `hybridnav up` supervisor
# are this machine's x86-64 builds (on a Pi, systemd supervises the services
# instead). Host and emulated processes share one iceoryx2 bus: both are
# 64-bit little-endian, and the heartbeats, telemetry and advice cross it.
#
# Emulation is ~100x slower than native here, so the budgets are generous and
# said so: the model's deadline is 60 s (prompt.deadline_ms, its maximum), the
# services get 30 min to load the model and warm every prompt prefix, the
# trigger-to-advice budget is 65 s at p100, and the supervisor's hang timeout is
# 60 s. The capture is replayed as recorded (--speed 1).
#
# One shim, for emulation only: QEMU 7.2 does not translate the termios2
# ioctls (TCGETS2/TCSETS2) the serialport crate sets the baud rate with, and
# answers ENOSYS; deploy/emulation/termios2-shim.c (preloaded into the
# emulated serial-ingress alone) maps them onto TCGETS/TCSETS.
#
# Usage: scripts/pi-emulated-replay.sh [CAPTURE]   (default tests/captures/static-q-llm.mcap)
# Output: out/pi-emulated/{replay.json,services.log}; exit 0 when it passed.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
capture=${1:-tests/captures/static-q-llm.mcap}
arm=$root/target/pi/aarch64-unknown-linux-gnu/release
services=(serial-ingress prompt-builder llm-worker feedback-evaluator)
for s in "${services[@]}"; do
    [ -x "$arm/$s" ] || { echo "pi-emulated-replay: $arm/$s missing: run \`make pi\` first" >&2; exit 2; }
done
"$root/scripts/install-deps.sh" qemu-user-static gcc-aarch64-linux-gnu
model=$root/models/SmolLM2-135M-Instruct.Q4_1.gguf
[ -f "$model" ] || { echo "pi-emulated-replay: $model missing: run \`make model\` first" >&2; exit 2; }
out=$root/out/pi-emulated
work=$root/target/pi/emulation
rm -rf "$work/run" && mkdir -p "$work/bin" "$work/run" "$out"
aarch64-linux-gnu-gcc -shared -fPIC -O2 -Wall -o "$work/termios2-shim.so" deploy/emulation/termios2-shim.c -ldl
qemu=(qemu-aarch64-static -L /usr/aarch64-linux-gnu -cpu cortex-a76)
for s in "${services[@]}"; do
    preload=""
    [ "$s" = serial-ingress ] && preload="-E LD_PRELOAD=$work/termios2-shim.so"
    printf '#!/bin/sh\nexec %s %s %s "$@"\n' "${qemu[*]}" "$preload" "$arm/$s" >"$work/bin/$s"
    chmod +x "$work/bin/$s"
done
cat >"$work/emulated.toml" <<EOF
# The emulated service set's config (scripts/pi-emulated-replay.sh).
[prompt]
deadline_ms = 60000
[llm]
model = "$model"
[supervisor]
bin_dir = "$work/bin"
hang_timeout_ms = 60000
startup_grace_ms = 600000
EOF
cargo build -q -p loadgen -p hybridnav
bin=${CARGO_TARGET_DIR:-$root/target}/debug   # where that build put them (as the Makefile's BIN)
start=$(date +%s)
set +e
"$bin/loadgen" replay "$capture" --config "$work/emulated.toml" --speed 1 \
    --ready-timeout 45min --budget trigger_to_advice=65s@p100 --budget controller_step=2ms@p100 \
    --work-dir "$work/run" --report-json "$out/replay.json"
rc=$?
set -e
cp "$work/run/services.log" "$out/services.log" 2>/dev/null || true
echo "pi-emulated-replay: $(($(date +%s) - start)) s (services started, model warmed, capture replayed)"
[ $rc -eq 0 ] || { echo "pi-emulated-replay: the replay failed (exit $rc); log: $out/services.log" >&2; exit $rc; }
llm=$(sed -n 's/.*"advice_llm": *\([0-9]*\).*/\1/p' "$out/replay.json")
if [ "${llm:-0}" -eq 0 ]; then
    echo "pi-emulated-replay: no advice came from the model (advice_llm = ${llm:-missing})" >&2
    exit 1
fi
echo "pi-emulated-replay: passed; $llm advice from the emulated model; report $out/replay.json"
