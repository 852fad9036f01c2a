use super::*;
use heapless::Vec as HVec;
use hybridnav_protocol::{self as proto, Action, Policy, TriggerContext};
use std::sync::atomic::{AtomicUsize, Ordering};

fn bus(tag: &str) -> Bus {
    static N: AtomicUsize = AtomicUsize::new(0);
    let ns = format!("test-bus-{}-{}-{tag}", std::process::id(), N.fetch_add(1, Ordering::Relaxed));
    Bus::open("bus-test", &BusConfig { namespace: ns, ..BusConfig::default() }).unwrap()
}

fn telemetry(seq: u32) -> BusTelemetry {
    BusTelemetry { seq, distances_mm: [1, 2, 3], ..BusTelemetry::default() }
}

#[test]
fn samples_arrive_in_order_with_stamps() {
    let b = bus("order");
    let sub = b.subscriber::<topic::Telemetry>().unwrap();
    let mut publ = b.publisher::<topic::Telemetry>().unwrap();
    for i in 0..10 {
        assert_eq!(publ.publish(&telemetry(i), 1000 + u64::from(i)).unwrap(), 1);
    }
    let mut got = Vec::new();
    sub.wait_and_drain(Duration::from_secs(1), |st, t| got.push((st.seq, st.origin_ns, t.seq))).unwrap();
    assert_eq!(got, (0..10u32).map(|i| (u64::from(i), 1000 + u64::from(i), i)).collect::<Vec<_>>());
    assert_eq!(sub.lost(), 0);
    assert_eq!(publ.undelivered(), 0);
}

#[test]
fn a_full_queue_drops_counted_on_both_sides_and_never_blocks() {
    let b = bus("full");
    let sub = b.subscriber::<topic::Correction>().unwrap();
    let mut publ = b.publisher::<topic::Correction>().unwrap();
    let n = topic::Correction::BUFFER as u64 + 10;
    for _ in 0..n {
        publ.publish(&BusCorrection::default(), 0).unwrap();
    }
    let mut count = 0;
    sub.drain(|_, _| count += 1).unwrap();
    assert_eq!(publ.undelivered(), 10);
    assert_eq!(count, topic::Correction::BUFFER);
    // The subscriber sees the gap once the next sample arrives.
    publ.publish(&BusCorrection::default(), 0).unwrap();
    sub.drain(|_, _| count += 1).unwrap();
    assert_eq!(sub.lost(), 10);
}

#[test]
fn heartbeat_history_reaches_a_late_subscriber() {
    let b = bus("history");
    let mut publ = b.publisher::<topic::Heartbeat>().unwrap();
    publ.publish(&BusHeartbeat::new("svc-a", 10, 0, &[("frames", 3)]), 0).unwrap();
    let sub = b.subscriber::<topic::Heartbeat>().unwrap();
    // History is delivered on the publisher's next send.
    publ.publish(&BusHeartbeat::new("svc-a", 20, 0, &[("frames", 4)]), 0).unwrap();
    let mut got = Vec::new();
    sub.wait_and_drain(Duration::from_secs(1), |_, h| got.push((h.service().to_string(), h.uptime_ms))).unwrap();
    assert_eq!(got, vec![("svc-a".to_string(), 10), ("svc-a".to_string(), 20)]);
    let h = BusHeartbeat::new("a-very-long-service-name-that-is-truncated-here", 1, 0, &[("x", 1); MAX_COUNTERS + 3]);
    assert_eq!(h.service().len(), 32);
    assert_eq!(h.counters().len(), MAX_COUNTERS);
}

#[test]
fn prompt_requests_carry_text_grammar_and_prefix() {
    let b = bus("prompt");
    let sub = b.prompt_subscriber().unwrap();
    let mut publ = b.prompt_publisher().unwrap();
    let header = PromptHeader { deadline_ns: 42, priority: 1, ..PromptHeader::default() };
    publ.publish(header, 6, "fixed-tail é", "{\"a\":", "root ::= \"x\"", 7).unwrap();
    let got = sub.drain().unwrap();
    assert_eq!(got.len(), 1);
    assert_eq!(got[0].prefix(), "fixed-");
    assert_eq!(got[0].tail(), "tail é");
    assert_eq!(got[0].grammar, "root ::= \"x\"");
    assert_eq!(got[0].prefill, "{\"a\":");
    assert_eq!((got[0].header.deadline_ns, got[0].header.stamp.origin_ns), (42, 7));
    let big = "x".repeat(MAX_PROMPT_BYTES);
    assert!(matches!(publ.publish(header, 0, &big, "", "g", 0), Err(BusError::TooLarge(_))));
}

fn trigger(context: TriggerContext) -> proto::Trigger {
    proto::Trigger {
        id: 9,
        t_us: 123,
        policy: Policy::Dqn,
        state: 77,
        distances_mm: [10, 20, 30],
        goal_bearing_cdeg: -1234,
        last_action: Action::Right,
        q: [1.0, 2.0, 3.0, 4.0],
        episode: 5,
        context,
    }
}

#[test]
fn every_trigger_context_round_trips_through_the_bus_type() {
    let acts = HVec::from_slice(&[Action::Left, Action::Stop, Action::Forward]).unwrap();
    let contexts = [
        TriggerContext::HighRiskAvoidance { critical_mask: 5, threshold_mm: 80 },
        TriggerContext::DeadlockResolution {
            recent_states: HVec::from_slice(&[1, 2, 3]).unwrap(),
            recent_actions: acts.clone(),
            progress_mm: -4,
        },
        TriggerContext::NavigationOptimization { recent_actions: acts, margin: 0.5 },
        TriggerContext::QTableEnhancement {
            low_q: HVec::from_slice(&[proto::QEntry { state: 4, action: Action::Left, q: -2.0 }]).unwrap(),
        },
        TriggerContext::AdaptiveExploration { epsilon: 0.2, recent_rewards: HVec::from_slice(&[0.1, 0.2]).unwrap() },
        TriggerContext::LearningRateOptimization { alpha: 0.1, td_error_abs: 0.3, td_sign_flips: 0.4 },
        TriggerContext::AdaptiveSpeed { speed: 0.9, obstacle_density: 0.6 },
    ];
    for c in contexts {
        let t = trigger(c);
        let b = BusTrigger::from(&t);
        assert_eq!(proto::Trigger::try_from(&b).unwrap(), t);
    }
    let mut bad = BusTrigger::from(&trigger(TriggerContext::HighRiskAvoidance { critical_mask: 1, threshold_mm: 1 }));
    bad.situation = 9;
    assert!(proto::Trigger::try_from(&bad).is_err());
}

#[test]
fn advice_round_trips_with_its_answer() {
    let a = proto::Advice {
        advice_id: 3,
        trigger_id: 9,
        round: 1,
        source: proto::AdviceSource::Correction,
        actions: HVec::from_slice(&[Action::Stop, Action::Left]).unwrap(),
        ttl_ms: 800,
        q_adjust: HVec::from_slice(&[proto::QAdjust { state: 1, action: Action::Right, delta: 0.5 }]).unwrap(),
        epsilon: None,
        alpha: Some(0.05),
        speed: Some(0.7),
    };
    let b = BusAdvice::new(
        &a,
        proto::Situation::DeadlockResolution,
        "{\"actions\":[\"stop\",\"left\"]}",
        FallbackReason::None,
    );
    assert_eq!(b.to_protocol().unwrap(), a);
    assert_eq!(b.answer(), "{\"actions\":[\"stop\",\"left\"]}");
    let mut long = BusAdvice::default();
    long.set_answer(&"é".repeat(200));
    assert!(long.answer().len() <= MAX_ANSWER && long.answer().chars().all(|c| c == 'é'));
}

#[test]
fn the_deployed_iceoryx2_config_loads() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/iceoryx2.toml");
    let fp = FilePath::new(path.as_bytes()).unwrap();
    let c = iceoryx2::config::Config::from_file(&fp).unwrap();
    assert_eq!(c.global.prefix.as_bytes(), b"hybridnav_");
}

#[test]
fn mcu_status_converts_back_to_the_hello_or_heartbeat_it_came_from() {
    let firmware = proto::FIRMWARE_VERSION;
    let hello = proto::Hello { firmware, boot_id: 7, policy: Policy::Dqn, uptime_ms: 12 };
    let back = proto::Message::try_from(&BusMcuStatus::hello(&hello)).unwrap();
    assert_eq!(back, proto::Message::Hello(hello));
    let counters = proto::McuCounters {
        rx_frames: 1,
        rx_errors: 2,
        advice_applied: 3,
        advice_refused: 4,
        advice_ignored: 5,
        telemetry_skipped: 6,
        sensor_faults: 7,
        safe_stop_steps: 8,
    };
    let hb = proto::Heartbeat { firmware, uptime_ms: 99, counters };
    let back = proto::Message::try_from(&BusMcuStatus::heartbeat(&hb)).unwrap();
    assert_eq!(back, proto::Message::Heartbeat(hb));
    let bad = BusMcuStatus { kind: 9, ..BusMcuStatus::default() };
    assert!(proto::Message::try_from(&bad).is_err());
}
