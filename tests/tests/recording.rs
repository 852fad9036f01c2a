//! Recordings: `serial-ingress --record` (through `serial.record`) and
//! `loadgen sim --record` both write captures with both directions, raw and
//! decoded, that `loadgen replay` replays.

use hybridnav_capture::{Direction, TOPIC_DECODED_MCU_TO_PI, TOPIC_DECODED_PI_TO_MCU};
use hybridnav_e2e::*;
use hybridnav_protocol::*;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

fn replays(cap: &Path) {
    let loadgen = hybridnav_harness::default_bin_dir().join("loadgen");
    let out = Command::new(&loadgen)
        .current_dir(root())
        .args(["replay", cap.to_str().unwrap(), "--max", "--config"])
        .arg(root().join("tests/recording-fallback.toml"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{} does not replay:\n{}", cap.display(), String::from_utf8_lossy(&out.stdout));
}

fn both_directions_raw_and_decoded(cap: &Path) {
    let c = hybridnav_capture::read(cap).unwrap();
    assert!(c.damaged.is_none());
    assert!(
        c.direction(Direction::McuToPi).count() > 0 && c.direction(Direction::PiToMcu).count() > 0,
        "{:?}",
        c.topics
    );
    for t in [TOPIC_DECODED_MCU_TO_PI, TOPIC_DECODED_PI_TO_MCU] {
        assert!(c.topics.get(t).copied().unwrap_or(0) > 0, "{t} empty: {:?}", c.topics);
    }
}

#[test]
fn serial_ingress_records_both_directions_and_the_recording_replays() {
    let _x = exclusive();
    let mut cfg = base_config();
    cfg.llm.fallback_only = true;
    let dir = tempfile::tempdir().unwrap();
    let cap = dir.path().join("ingress.mcap");
    cfg.serial.record = cap.display().to_string();
    let mut rig = Rig::start(cfg, "record", false);
    rig.mcu.send(&Message::Hello(Hello {
        firmware: FIRMWARE_VERSION,
        boot_id: 5,
        policy: Policy::QLearning,
        uptime_ms: 1,
    }));
    // A session as the MCU sends it: telemetry (the replay times the
    // controller on its distances) with triggers among it.
    for id in 1..=3 {
        for seq in 0..20 {
            rig.mcu.send(&telemetry((id - 1) * 20 + seq));
        }
        let mut t = hybridnav_advice::samples::all(Policy::QLearning).remove(0);
        t.id = id;
        t.t_us = u64::from(id) * 1_000_000;
        rig.mcu.send(&Message::Trigger(t));
        assert!(rig.mcu.final_advice(Duration::from_secs(3)).is_some());
    }
    assert!(rig.services.stop(Duration::from_secs(5)), "the services did not stop");
    both_directions_raw_and_decoded(&cap);
    replays(&cap);
}

#[test]
fn loadgen_sim_records_a_capture_that_replays() {
    let _x = exclusive();
    require_binaries();
    let dir = tempfile::tempdir().unwrap();
    let cap = dir.path().join("sim.mcap");
    let loadgen = hybridnav_harness::default_bin_dir().join("loadgen");
    let out = Command::new(&loadgen)
        .current_dir(root())
        .args(["sim", "--map", "loadgen/maps/barn-dev/barn_241.yaml", "--method", "q-rules", "--episodes", "1"])
        .args(["--seed", "5", "--record"])
        .arg(&cap)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    both_directions_raw_and_decoded(&cap);
    replays(&cap);
}
