#!/usr/bin/env bash
# Flashes the board firmware onto a NUCLEO-WB55 (STM32WB55RG) through its ST-LINK
# and prints its defmt log over RTT until Ctrl-C: `make flash`.
#
# Builds first (firmware/scripts/build-board.sh, as `make firmware`), then runs
#   probe-rs run --chip STM32WB55RGVx <elf>
# which erases and programs the application region, resets the chip and decodes
# the log with the ELF's defmt table. Installs probe-rs when it is missing
# (`cargo install probe-rs-tools --locked`, with Debian's libudev-dev and
# pkg-config; several minutes once). On Linux the ST-LINK needs the udev rules
# from https://probe.rs/docs/getting-started/probe-setup/ (or root).
#
# Not exercised on hardware by this project yet: see firmware/board-wb55/README.md.
set -euo pipefail
scripts=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
elf=$scripts/../board-wb55/target/thumbv7em-none-eabihf/release/hybridnav-board-wb55
"$scripts/build-board.sh"
if ! command -v probe-rs >/dev/null; then
    sudo_=""; [ "$(id -u)" -eq 0 ] || sudo_=sudo
    $sudo_ apt-get install -y --no-install-recommends -o DPkg::Lock::Timeout=600 libudev-dev pkg-config
    cargo install probe-rs-tools --locked
fi
exec probe-rs run --chip STM32WB55RGVx "$elf"
