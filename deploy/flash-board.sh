#!/bin/sh
# hybridnav-flash: flashes the board firmware this package ships
# (/opt/hybridnav/firmware/hybridnav-board-wb55.elf, built by `make pi` from
# the same commit as the services, so the protocol versions match) onto the
# NUCLEO-WB55 through its ST-LINK on USB, resets it and prints its defmt log
# over RTT until Ctrl-C (deploy/README.md, "6. The firmware, from the Pi").
#
#   hybridnav-flash              flash, reset, show the log
#   hybridnav-flash --no-log     flash and reset only
#   hybridnav-flash FILE.elf     another ELF (e.g. one built by `make firmware`)
#
# Needs probe-rs on the Pi (aarch64): `cargo install probe-rs-tools --locked`
# (with libudev-dev and pkg-config), or probe-rs's own installer, which has
# aarch64 Linux builds. The udev rule this package installs
# (/lib/udev/rules.d/69-hybridnav-stlink.rules) lets the `plugdev` group and
# the logged-in user open the ST-LINK; without it, run as root.
set -eu
chip=STM32WB55RGVx
elf=/opt/hybridnav/firmware/hybridnav-board-wb55.elf
log=yes
for a in "$@"; do
    case "$a" in
        --no-log) log=no ;;
        -h | --help) sed -n '2,17p' "$0"; exit 0 ;;
        *) elf=$a ;;
    esac
done
[ -f "$elf" ] || { echo "hybridnav-flash: $elf not found" >&2; exit 2; }
command -v probe-rs >/dev/null || {
    echo "hybridnav-flash: probe-rs not installed: cargo install probe-rs-tools --locked (needs libudev-dev pkg-config)" >&2
    exit 2
}
if [ "$log" = yes ]; then
    exec probe-rs run --chip "$chip" "$elf"
fi
probe-rs download --chip "$chip" "$elf"
exec probe-rs reset --chip "$chip"
