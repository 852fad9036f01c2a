//! `map_large_blocks`: a freed multi-megabyte block between live ones leaves
//! no resident memory behind, even after a larger block has been freed
//! (which, by default, raises glibc's mapping threshold above it, so the
//! blocks after it come from the heap and a freed one leaves a resident hole).
//!
//! A test binary of its own without the test harness (`harness = false`):
//! the setting is process-wide, and the allocations must come from the main
//! thread's heap, as the harness's test threads have arenas of their own
//! that trim differently.

/// Allocates `mib` MiB and writes every page.
fn touched(mib: usize) -> Vec<u8> {
    let mut v = vec![0u8; mib << 20];
    for i in (0..v.len()).step_by(4096) {
        v[i] = 1;
    }
    std::hint::black_box(v)
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn main() {
    assert!(hybridnav_service::map_large_blocks(1 << 20), "glibc takes the setting");
    // The llm-worker's KV snapshots: a big one freed, several kept, one
    // between others replaced.
    drop(touched(16));
    let (a, b, c) = (touched(6), touched(6), touched(6));
    let held = hybridnav_service::rss_kb();
    drop(b);
    let after = hybridnav_service::rss_kb();
    assert!(held >= after + 5 * 1024, "RSS {held} KiB with the middle 6 MiB block, {after} KiB after freeing it");
    drop((a, c));
    println!("a freed snapshot-sized block gives its memory back: {held} -> {after} KiB ... ok");
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn main() {
    assert!(!hybridnav_service::map_large_blocks(1 << 20), "only glibc has the setting");
}
