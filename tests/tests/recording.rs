//! Recordings: `serial-ingress --record` (through `serial.record`) and
//! `loadgen sim --record` both write captures with both directions, raw and
//! decoded (a topic per message kind, each with a JSON Schema that names its
//! fields), indexed once closed, that `loadgen replay` replays.

use hybridnav_capture::{Direction, TOPIC_MCU_TO_PI, TOPIC_PI_TO_MCU};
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
    for t in ["/mcu/hello", "/mcu/telemetry", "/mcu/trigger", "/pi/advice"] {
        assert!(c.topics.get(t).copied().unwrap_or(0) > 0, "{t} empty: {:?}", c.topics);
    }
    // Every decoded channel's schema is a JSON Schema of named fields.
    for (topic, schema) in &c.schemas {
        if [TOPIC_MCU_TO_PI, TOPIC_PI_TO_MCU].contains(&topic.as_str()) {
            continue;
        }
        let s = schema.as_ref().unwrap_or_else(|| panic!("{topic} has no schema"));
        assert_eq!(s.encoding, "jsonschema", "{topic}");
        let v: serde_json::Value = serde_json::from_slice(&s.data).unwrap();
        let fields = v["properties"].as_object().map(|o| o.len()).unwrap_or(0);
        assert!(fields >= 3, "{topic}: {} has {fields} named fields", s.name);
    }
    // Closed cleanly: indexed chunks and the run's metadata record.
    let buf = std::fs::read(cap).unwrap();
    let summary = mcap::Summary::read(&buf).unwrap().expect("a summary section");
    assert!(!summary.chunk_indexes.is_empty(), "chunked");
    assert!(summary.metadata_indexes.iter().any(|m| m.name == hybridnav_capture::RUN_METADATA));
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
    the_simulators_view_in_foxglove_types(&cap);
    replays(&cap);
}

/// The simulator adds the robot, its beams and the map as Foxglove's
/// well-known types, the run's metadata and the map files as attachments.
fn the_simulators_view_in_foxglove_types(cap: &Path) {
    let c = hybridnav_capture::read(cap).unwrap();
    for (topic, name) in [
        ("/sim/map", "foxglove.Grid"),
        ("/sim/pose", "foxglove.PoseInFrame"),
        ("/tf", "foxglove.FrameTransform"),
        ("/sim/scan", "foxglove.LaserScan"),
        ("/sim/events", "foxglove.Log"),
    ] {
        assert!(c.topics.get(topic).copied().unwrap_or(0) > 0, "{topic} empty: {:?}", c.topics);
        assert_eq!(c.schemas[topic].as_ref().map(|s| s.name.as_str()), Some(name), "{topic}");
    }
    let buf = std::fs::read(cap).unwrap();
    let scan = mcap::MessageStream::new(&buf).unwrap().map(Result::unwrap).find(|m| m.channel.topic == "/sim/scan");
    let scan: serde_json::Value = serde_json::from_slice(&scan.unwrap().data).unwrap();
    assert_eq!(scan["ranges"].as_array().map(Vec::len), Some(3), "{scan}");
    let summary = mcap::Summary::read(&buf).unwrap().unwrap();
    let names: Vec<&str> = summary.attachment_indexes.iter().map(|a| a.name.as_str()).collect();
    assert!(names.contains(&"barn_241.yaml") && names.contains(&"barn_241.pgm"), "{names:?}");
    let run = summary.metadata_indexes.iter().find(|m| m.name == hybridnav_capture::RUN_METADATA).unwrap();
    let run = mcap::read::metadata(&buf, run).unwrap().metadata;
    assert_eq!(
        (run["method"].as_str(), run["seed"].as_str(), run["recorder"].as_str()),
        ("q-rules", "5", "loadgen sim")
    );
}
