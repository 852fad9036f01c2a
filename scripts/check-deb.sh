#!/usr/bin/env bash
# Checks the Pi's Debian package (issue 14): arm64, every binary, unit and
# config where deploy/README.md says, the board firmware (a 32-bit ARM ELF)
# with its flashing helper and udev rule, the maintainer script that creates the
# `hybridnav` user, and nothing enabled (no *.wants links). Exits non-zero on
# the first thing missing. Usage: scripts/check-deb.sh PATH.deb
set -euo pipefail
deb=${1:?usage: check-deb.sh PATH.deb}
fail() { echo "check-deb: FAIL: $*" >&2; exit 1; }
contents=$(dpkg-deb --contents "$deb" | awk '{print $6}')
arch=$(dpkg-deb --field "$deb" Architecture)
[ "$arch" = arm64 ] || fail "architecture $arch, not arm64"
for p in \
    ./opt/hybridnav/bin/serial-ingress ./opt/hybridnav/bin/prompt-builder \
    ./opt/hybridnav/bin/llm-worker ./opt/hybridnav/bin/feedback-evaluator \
    ./opt/hybridnav/bin/hybridnav ./opt/hybridnav/bin/hybridnav-viz ./opt/hybridnav/bin/loadgen ./opt/hybridnav/bin/hybridnav-fetch-model \
    ./opt/hybridnav/bin/hybridnav-flash ./opt/hybridnav/firmware/hybridnav-board-wb55.elf \
    ./lib/udev/rules.d/69-hybridnav-stlink.rules \
    ./etc/hybridnav/hybridnav.toml ./etc/hybridnav/iceoryx2.toml \
    ./lib/systemd/system/hybridnav.target \
    ./lib/systemd/system/hybridnav-serial-ingress.service ./lib/systemd/system/hybridnav-prompt-builder.service \
    ./lib/systemd/system/hybridnav-llm-worker.service ./lib/systemd/system/hybridnav-feedback-evaluator.service; do
    grep -qxF "$p" <<<"$contents" || fail "$p missing"
done
if grep -q '\.wants/' <<<"$contents"; then fail "the package enables a unit"; fi
ctl=$(mktemp -d)
trap 'rm -rf "$ctl"' EXIT
dpkg-deb --control "$deb" "$ctl"
grep -q 'adduser --system' "$ctl/postinst" || fail "postinst does not create the hybridnav user"
if grep -v '^[[:space:]]*#' "$ctl/postinst" | grep -q 'systemctl enable'; then fail "postinst enables a unit"; fi
grep -qx '/etc/hybridnav/hybridnav.toml' "$ctl/conffiles" || fail "the config is not a conffile"
fs=$ctl/fs
dpkg-deb --extract "$deb" "$fs"
# elf FILE IDENT MACHINE WHAT: FILE starts with the ELF magic, then IDENT (its
# class and data bytes: 0101 = 32-bit little-endian, 0201 = 64-bit
# little-endian) and version 1, and its e_machine is MACHINE (two bytes, LE);
# otherwise fail with WHAT.
elf() {
    local hdr
    hdr=$(od -An -tx1 -N20 "$1" | tr -d ' \n')
    [ "${hdr:0:14}" = "7f454c46${2}01" ] && [ "${hdr:36:4}" = "$3" ] || fail "$4 ($hdr)"
}
for b in serial-ingress prompt-builder llm-worker feedback-evaluator hybridnav hybridnav-viz loadgen; do
    elf "$fs/opt/hybridnav/bin/$b" 0201 b700 "$b is not an AArch64 ELF"   # e_machine 0xb7 = AArch64
done
elf "$fs/opt/hybridnav/firmware/hybridnav-board-wb55.elf" 0101 2800 "the board firmware is not a 32-bit ARM ELF"   # 0x28 = ARM
echo "check-deb: $deb: arm64, $(grep -c . <<<"$contents") entries, user created, nothing enabled: ok"
