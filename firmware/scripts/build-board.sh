#!/usr/bin/env bash
# Builds the STM32WB55 board firmware (firmware/board-wb55) in release and reports
# its flash and RAM use. `make firmware` calls this.
#
# Toolchain, in this order:
#   1. a rustc on PATH that already has thumbv7em-none-eabihf's `core` installed
#      (e.g. rustup with the target added): plain `cargo build --target ...`;
#   2. otherwise Debian's rustc-web 1.96 (/usr/bin/rustc, /usr/bin/cargo), installed
#      when missing by install-toolchain.sh, building `core` from rust-web-src with
#      RUSTC_BOOTSTRAP=1 -Zbuild-std=core,compiler_builtins.
# Force one with HYBRIDNAV_BOARD_TOOLCHAIN=plain|build-std.
#
# Options:
#   --clippy   run clippy (-D warnings) on the board crate first (installs
#              rust-web-clippy when the Debian toolchain is used)
#
# Sizes: flash = every allocated section with contents (vector table, .text,
# .rodata, and the load image of .data); RAM = .data + .bss + .uninit (static
# RAM; the stack takes what is left, growing down from the top of RAM). Read
# from `readelf -S` (binutils, which rustc-web depends on), else llvm-size. The
# last two lines are `flash_bytes=N` and `ram_bytes=N`.
#
# Exit status: non-zero if anything fails. Output: errors and warnings only, then
# the size report; the full cargo log is firmware/board-wb55/target/build-board.log.
# RUSTFLAGS and CARGO_BUILD_TARGET of the caller are not passed to the cross build.
set -euo pipefail

scripts=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
board=$(cd "$scripts/../board-wb55" && pwd)
target=thumbv7em-none-eabihf
target_dir=$board/target
elf=$target_dir/$target/release/hybridnav-board-wb55
log=$target_dir/build-board.log
flash_total=$((1024 * 1024))
flash_app=$((768 * 1024)) # memory.x, see board-wb55/build.rs
ram_total=$((192 * 1024))
export CARGO_BUILD_JOBS=${CARGO_BUILD_JOBS:-2}
export CARGO_TERM_COLOR=never

clippy=0
for arg in "$@"; do
    case "$arg" in
        --clippy) clippy=1 ;;
        -h | --help) sed -n '2,25p' "$0"; exit 0 ;;
        *) echo "build-board: unknown option $arg" >&2; exit 2 ;;
    esac
done

# shellcheck source=firmware/scripts/cross-toolchain.sh
source "$scripts/cross-toolchain.sh"
mode=$(choose_mode "${HYBRIDNAV_BOARD_TOOLCHAIN:-auto}" "$board")
cross_env+=(CARGO_TARGET_DIR="$target_dir")
case "$mode" in
    plain)
        build=(cargo build --release --target "$target")
        lint=(cargo clippy --release --target "$target")
        ;;
    build-std)
        if ((clippy)); then "$scripts/install-toolchain.sh" --clippy; else "$scripts/install-toolchain.sh"; fi
        std=(-Zbuild-std=core,compiler_builtins -Zbuild-std-features=compiler-builtins-mem)
        # rustup's proxies come first on PATH and cargo also looks in ~/.cargo/bin for
        # subcommands: name Debian's binaries explicitly and put /usr/bin first.
        cross_env+=(PATH="/usr/bin:$PATH" RUSTC=/usr/bin/rustc CARGO=/usr/bin/cargo RUSTC_BOOTSTRAP=1)
        build=(/usr/bin/cargo build --release --target "$target" "${std[@]}")
        lint=(/usr/bin/cargo-clippy clippy --release --target "$target" "${std[@]}")
        ;;
    *)
        echo "build-board: HYBRIDNAV_BOARD_TOOLCHAIN must be plain, build-std or auto, not '$mode'" >&2
        exit 2
        ;;
esac

mkdir -p "$target_dir"
# Runs cargo quietly into the log; on failure shows the diagnostics.
run() {
    if ! (cd "$board" && "${cross_env[@]}" "$@") >"$log" 2>&1; then
        grep -E -A14 '^(error|warning)(\[|:)' "$log" | head -200 >&2 || tail -40 "$log" >&2
        echo "build-board: FAILED: $* (full log: $log)" >&2
        exit 1
    fi
    grep -E -A10 '^warning(\[|:)' "$log" | head -80 >&2 || true
}

if ((clippy)); then
    echo "build-board: clippy ($mode)" >&2
    run "${lint[@]}" -- -D warnings
fi
echo "build-board: building ($mode): ${build[*]}" >&2
start=$(date +%s)
run "${build[@]}"
echo "build-board: built in $(($(date +%s) - start)) s" >&2
[[ -f "$elf" ]] || { echo "build-board: no ELF at $elf" >&2; exit 1; }

# Section table → flash and RAM bytes (flags: A = allocated, W = writable).
sizes_readelf() {
    local flash=0 ram=0 name type addr off size es flg rest
    while read -r name type addr off size es flg rest; do
        [[ "$flg" == *A* ]] || continue
        [[ "$type" == NOBITS ]] || flash=$((flash + 16#$size))
        [[ "$flg" == *W* ]] && ram=$((ram + 16#$size))
    done < <(readelf -S -W "$elf" | sed -n 's/^ *\[ *[0-9]*\] *//p')
    echo "$flash $ram"
}
# Without binutils: llvm-size's System V listing, classified by section name.
sizes_llvm() {
    local tool
    tool=$(compgen -c llvm-size | sort -V | tail -1)
    "$tool" -A "$elf" | awk '
        $1 == ".vector_table" || $1 == ".text" || $1 == ".rodata" || $1 == ".gnu.sgstubs" { flash += $2 }
        $1 == ".data" { flash += $2; ram += $2 }
        $1 == ".bss" || $1 == ".uninit" { ram += $2 }
        END { printf "%d %d\n", flash, ram }'
}
if command -v readelf >/dev/null; then
    read -r flash ram < <(sizes_readelf)
elif compgen -c llvm-size >/dev/null; then
    read -r flash ram < <(sizes_llvm)
else
    echo "build-board: need readelf (binutils) or llvm-size to read section sizes" >&2
    exit 1
fi
[[ "$flash" -gt 0 ]] || { echo "build-board: could not read section sizes of $elf" >&2; exit 1; }

# The defmt log: probe-rs decodes it with the ELF's table of log sites (one
# symbol each in .defmt); without the boot line a board would flash and say nothing.
if command -v readelf >/dev/null; then
    symbols=$(readelf -sW "$elf")
    sites=$(grep -c '"tag":"defmt_' <<<"$symbols" || true)
    if ! grep -q '"data":"hybridnav board-wb55, firmware' <<<"$symbols"; then
        echo "build-board: the ELF's defmt table lacks the boot line (DEFMT_LOG above info, or defmt.x not linked)" >&2
        exit 1
    fi
    echo "defmt: $sites log sites in the ELF's table, the boot line among them"
fi

pct() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.1f", 100 * a / b }'; }
echo "elf=$elf"
echo "flash: $flash bytes = $(pct "$flash" "$flash_total")% of 1 MB ($(pct "$flash" "$flash_app")% of the 768 KB application region)"
echo "ram:   $ram bytes = $(pct "$ram" "$ram_total")% of 192 KB (static; the stack uses the rest)"
echo "flash_bytes=$flash"
echo "ram_bytes=$ram"
