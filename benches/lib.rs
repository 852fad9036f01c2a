//! Shared fixtures of the hybridnav benchmarks: one representative message of
//! each kind, a deterministic sensor trace for the controller, and the run
//! mode of the HDR benchmarks.
//!
//! **Smoke mode.** `cargo bench` passes `--bench` to every benchmark binary;
//! `cargo test --benches` (what `make test` runs) does not. Criterion then runs
//! each routine once; the HDR benchmarks ([`samples`]) take a hundredth of
//! their samples. Either way every benchmark runs, so none can rot unnoticed.

use heapless::Vec as HVec;
use hybridnav_firmware::{GoalFix, Readings};
use hybridnav_protocol::*;

/// One message of each kind, with realistic sizes (full windows).
pub fn messages() -> Vec<Message> {
    vec![
        Message::Hello(Hello {
            firmware: FIRMWARE_VERSION,
            boot_id: 0xdead_beef,
            policy: Policy::QLearning,
            uptime_ms: 12,
        }),
        Message::Heartbeat(Heartbeat {
            firmware: FIRMWARE_VERSION,
            uptime_ms: 3_600_000,
            counters: McuCounters { rx_frames: 1000, telemetry_skipped: 3, ..McuCounters::default() },
        }),
        Message::Telemetry(Telemetry {
            seq: 123_456,
            t_us: 1_234_567_890,
            distances_mm: [412, 1530, 198],
            state: 77,
            action: Action::Left,
            reward: 0.125,
            q: [0.5, -0.25, 1.5, -2.0],
            epsilon: 0.05,
            alpha: 0.1,
            speed: 0.8,
            episode: 321,
            step: 4567,
            flags: TelemetryFlags::ADVICE_ACTIVE,
        }),
        Message::Trigger(Trigger {
            id: 9876,
            t_us: 1_234_567_890,
            policy: Policy::QLearning,
            state: 40,
            distances_mm: [300, 310, 290],
            goal_bearing_cdeg: -4500,
            last_action: Action::Left,
            q: [0.1, 0.1, 0.1, -1.0],
            episode: 321,
            context: TriggerContext::DeadlockResolution {
                recent_states: HVec::from_iter((0..16).map(|i| 40 + (i % 2) as u8)),
                recent_actions: HVec::from_iter((0..16).map(|i| Action::ALL[i % 4])),
                progress_mm: 12,
            },
        }),
        Message::Advice(Advice {
            advice_id: 555,
            trigger_id: 9876,
            round: 0,
            source: AdviceSource::Llm,
            actions: HVec::from_slice(&[Action::Stop, Action::Left, Action::Forward]).unwrap_or_default(),
            ttl_ms: 1200,
            ..Advice::default()
        }),
        Message::Outcome(Outcome {
            advice_id: 555,
            trigger_id: 9876,
            reward_before: -0.05,
            reward_after: 0.2,
            refused: false,
            steps_active: 120,
            t_us: 1_235_000_000,
        }),
    ]
}

/// A deterministic trace of readings: walls that approach and recede, a goal
/// that swings from side to side.
pub fn trace(n: usize) -> Vec<Readings> {
    (0..n)
        .map(|k| {
            let phase = (k % 400) as f32 / 400.0;
            let front = (2000.0 * (1.0 - phase)).max(40.0) as u16;
            let left = 200 + ((k * 37) % 1500) as u16;
            let right = 200 + ((k * 53) % 1500) as u16;
            Readings {
                tof: [Ok(front), Ok(left), Ok(right)],
                goal: Some(GoalFix { bearing_rad: (k as f32 * 0.01).sin(), distance_m: 10.0 - k as f32 * 0.001 }),
            }
        })
        .collect()
}

/// Whether this is a measuring run (`cargo bench`), not the smoke run of
/// `cargo test --benches`.
pub fn measuring() -> bool {
    std::env::args().any(|a| a == "--bench")
}

/// `full` samples when measuring, a hundredth (at least 50) in smoke mode.
pub fn samples(full: u32) -> u32 {
    if measuring() { full } else { (full / 100).max(50) }
}
