//! Writes `memory.x` for the STM32WB55RG into OUT_DIR and links with
//! cortex-m-rt's `link.x`, which includes it. (A `memory.x` in the package root
//! would silently win over this one: do not add one.)
//!
//! Flash: 1 MB at 0x08000000, of which the top is taken by CPU2's firmware (the
//! FUS, and the BLE stack when installed) above the secure flash start address
//! (option byte SFSA). ST's BLE "full" stack and the FUS take under 256 KB, so
//! the application gets the lower 768 KB; with no wireless stack installed,
//! everything below SFSA is free. RAM: SRAM1, 192 KB at 0x20000000 (SRAM2a/2b
//! belong to CPU2 and the mailbox, and stay unused).
use std::{env, fs, path::PathBuf};

const FLASH_ORIGIN: u32 = 0x0800_0000;
const FLASH_KB: u32 = 768;
const RAM_ORIGIN: u32 = 0x2000_0000;
const RAM_KB: u32 = 192;

fn main() {
    let out = PathBuf::from(env::var_os("OUT_DIR").expect("cargo sets OUT_DIR"));
    let memory = format!(
        "MEMORY\n{{\n  FLASH : ORIGIN = {FLASH_ORIGIN:#010x}, LENGTH = {FLASH_KB}K\n  RAM   : ORIGIN = {RAM_ORIGIN:#010x}, LENGTH = {RAM_KB}K\n}}\n"
    );
    fs::write(out.join("memory.x"), memory).expect("write memory.x");
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rustc-link-arg-bins=--nmagic");
    println!("cargo:rustc-link-arg-bins=-Tlink.x");
    // defmt's table of log strings (read by probe-rs from the ELF).
    println!("cargo:rustc-link-arg-bins=-Tdefmt.x");
    println!("cargo:rerun-if-changed=build.rs");
}
