#!/usr/bin/env bash
# Cross-builds the Pi's release binaries for aarch64-unknown-linux-gnu on this
# x86-64 machine (issue 14; deploy/README.md). Installs what is missing,
# idempotently:
#   gcc-aarch64-linux-gnu g++-aarch64-linux-gnu   the C/C++ cross compilers and
#       the arm64 glibc (for llama.cpp, SQLite, iceoryx2's C parts, the link)
#   rustc-web cargo-web rust-web-src               Debian's Rust 1.96 with its library
#       sources: rustup cannot add targets here, so std is built for the target
#       from those sources (-Zbuild-std), as for the firmware
# llama.cpp is built for the Pi 5's Cortex-A76 — Armv8.2-A with dotprod and fp16,
# which ggml's quantised kernels use — not the plain armv8-a that llama-cpp-sys-2
# pins for cross builds: deploy/pi-toolchain.cmake sets GGML_CPU_ARM_ARCH.
#
# Then packages them for arm64 with cargo-deb (installed into ~/.cargo/bin when
# missing; the metadata is in services/hybridnav/Cargo.toml) and checks the
# package's contents (scripts/check-deb.sh).
#
# Output: target/pi/aarch64-unknown-linux-gnu/release/{serial-ingress,
# prompt-builder,llm-worker,feedback-evaluator,hybridnav,hybridnav-viz,loadgen},
# the board ELF (firmware/scripts/build-board.sh, packaged for hybridnav-flash)
# and target/pi/debian/hybridnav_<version>_arm64.deb.
# Environment: CARGO_BUILD_JOBS (default 2).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
"$root/scripts/install-deps.sh" gcc-aarch64-linux-gnu g++-aarch64-linux-gnu rustc-web cargo-web rust-web-src
target=aarch64-unknown-linux-gnu
t=${target//-/_}
export CARGO_BUILD_JOBS=${CARGO_BUILD_JOBS:-2}
export PATH=/usr/bin:$PATH RUSTC=/usr/bin/rustc RUSTC_BOOTSTRAP=1
export CARGO_TARGET_DIR=$root/target/pi
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
export "CC_$t=aarch64-linux-gnu-gcc" "CXX_$t=aarch64-linux-gnu-g++" "AR_$t=aarch64-linux-gnu-ar"
export "CMAKE_TOOLCHAIN_FILE_$t=$root/deploy/pi-toolchain.cmake"
export "BINDGEN_EXTRA_CLANG_ARGS_$t=--sysroot=/usr/aarch64-linux-gnu"
unset RUSTFLAGS CARGO_BUILD_TARGET
bins=(serial-ingress prompt-builder llm-worker feedback-evaluator hybridnav hybridnav-viz loadgen)
/usr/bin/cargo build --release --target "$target" -Zbuild-std=std,panic_abort "${bins[@]/#/--package=}"
(cd "$CARGO_TARGET_DIR/$target/release" && ls -l "${bins[@]}")
# The board firmware of the same commit goes into the package too
# (hybridnav-flash, deploy/README.md section 6): the firmware's own build.
env -u CARGO_TARGET_DIR "$root/firmware/scripts/build-board.sh"
# The package (cargo-deb is a cargo subcommand built for the host).
if ! command -v cargo-deb >/dev/null; then
    "$HOME/.cargo/bin/cargo" install cargo-deb --locked --version 3.8.0
fi
deb=$(cargo deb -p hybridnav --target "$target" --no-build --no-strip | tail -n 1)
"$root/scripts/check-deb.sh" "$deb"
ls -l "$deb"
