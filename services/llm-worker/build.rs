//! Tells the prefix cache which llama.cpp bindings it is built with: the
//! version of `llama-cpp-sys-2` in the workspace's Cargo.lock (a state file
//! written by one llama.cpp build is not trusted by another).

fn main() {
    let lock = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../Cargo.lock");
    println!("cargo:rerun-if-changed={}", lock.display());
    let text = std::fs::read_to_string(&lock).unwrap_or_default();
    let version = text
        .split("[[package]]")
        .find(|p| p.contains("name = \"llama-cpp-sys-2\""))
        .and_then(|p| p.lines().find_map(|l| l.strip_prefix("version = \"")))
        .and_then(|v| v.strip_suffix('"'))
        .unwrap_or("unknown");
    println!("cargo:rustc-env=HYBRIDNAV_LLAMA_CPP_SYS_VERSION={version}");
}
