//! Behaviour of the whole loop through `Controller::step`.

use heapless::Vec as HVec;
use hybridnav_firmware::config::DecisionConfig;
use hybridnav_firmware::*;
use hybridnav_protocol::*;

const OPEN: [u16; 3] = [2000, 2000, 2000];

fn readings(d: [u16; 3], goal_m: f32) -> Readings {
    Readings { tof: [Ok(d[0]), Ok(d[1]), Ok(d[2])], goal: Some(GoalFix { bearing_rad: 0.0, distance_m: goal_m }) }
}

fn decode(frames: &[u8]) -> Vec<Message> {
    let mut d: Decoder = Decoder::new();
    let out: Vec<Message> = d.feed(frames).map(|r| r.expect("the controller emits valid frames")).collect();
    out
}

fn only(s: Option<Situation>) -> ControllerConfig {
    let mut c = ControllerConfig::default();
    c.decision.situation_enabled = [false; 7];
    if let Some(s) = s {
        c.decision.situation_enabled[s.index()] = true;
    } else {
        c.decision = DecisionConfig { enabled: false, ..c.decision };
    }
    c
}

fn wire(m: &Message) -> Vec<u8> {
    let mut b = [0u8; MAX_WIRE_LEN];
    let n = encode(m, &mut b).unwrap();
    b[..n].to_vec()
}

fn advice_for(trigger_id: u32, actions: &[Action], ttl_ms: u16) -> Vec<u8> {
    wire(&Message::Advice(Advice {
        advice_id: 100 + trigger_id,
        trigger_id,
        round: 0,
        source: AdviceSource::Llm,
        actions: HVec::from_slice(actions).unwrap(),
        ttl_ms,
        ..Advice::default()
    }))
}

/// Steps until a trigger is sent; returns its id and the step time.
fn run_until_trigger(c: &mut Controller, d: [u16; 3], t0: u64) -> (u32, u64) {
    for k in 0..1000u64 {
        let t = t0 + k * 10_000;
        let out = c.step(&readings(d, 5.0), t);
        if let Some((id, _)) = out.events.trigger {
            return (id, t);
        }
    }
    panic!("no trigger");
}

fn outcomes(msgs: &[Message]) -> Vec<Outcome> {
    msgs.iter()
        .filter_map(|m| match m {
            Message::Outcome(o) => Some(o.clone()),
            _ => None,
        })
        .collect()
}

#[test]
fn first_step_says_hello_and_heartbeat() {
    let mut c = Controller::new(only(None), PolicyKind::QLearning, 7);
    let out = c.step(&readings(OPEN, 5.0), 0);
    let msgs = decode(out.frames);
    assert!(matches!(&msgs[0], Message::Hello(h) if h.policy == Policy::QLearning && h.firmware == FIRMWARE_VERSION));
    assert!(msgs.iter().any(|m| matches!(m, Message::Heartbeat(_))));
}

#[test]
fn q_update_through_the_loop_matches_hand_computation() {
    let mut cfg = only(None);
    cfg.learning.epsilon_start = 0.0;
    let mut c = Controller::new(cfg, PolicyKind::QLearning, 1);
    // Constant open state, goal 3 mm closer every 10 ms step.
    let s = State::new(OPEN, Some(0.0), &cfg.bands).id();
    for k in 0..11u64 {
        c.step(&readings(OPEN, 5.0 - 0.003 * k as f32), k * 10_000);
    }
    // Step 1 chose Forward (greedy on zeros) with no prior transition. Steps 2..=11
    // earn 10 * 0.003 - 0.005 = 0.025 each: r = 0.25 at the agent step of step 11.
    // Q(s, F) = 0 + 0.1 * (0.25 + 0.9 * 0 - 0) = 0.025.
    let q = c.table().get(s, Action::Forward);
    assert!((q - 0.025).abs() < 1e-5, "{q}");
    assert_eq!(c.table().get(s, Action::Left), 0.0);
}

#[test]
fn a_collision_is_a_terminal_penalty_and_decays_epsilon() {
    let cfg = only(None);
    let mut c = Controller::new(cfg, PolicyKind::QLearning, 3);
    c.set_epsilon(0.0);
    let s = State::new(OPEN, Some(0.0), &cfg.bands).id();
    c.step(&readings(OPEN, 5.0), 0);
    c.set_epsilon(1.0);
    c.end_episode(EpisodeEnd::Collision, 10_000);
    // The first step's reward closed the (empty) agent step before it, so the
    // terminal update sees the collision alone: Q = 0 + 0.1 * (-10 - 0) = -1.0.
    assert!((c.table().get(s, Action::Forward) + 1.0).abs() < 1e-5);
    assert!((c.epsilon() - 0.995).abs() < 1e-6);
    assert_eq!(c.episode(), 1);
}

/// A controller that has just received an advised Forward for its
/// HighRiskAvoidance trigger, the front reading close (the shield refuses it
/// in the next step): the controller, the trigger id, its time, the readings.
fn advised_forward_at_a_close_front() -> (Controller, u32, u64, Readings) {
    let mut c = Controller::new(only(Some(Situation::HighRiskAvoidance)), PolicyKind::QLearning, 5);
    let close_front = [60, 2000, 2000];
    let (id, t) = run_until_trigger(&mut c, close_front, 0);
    c.receive(&advice_for(id, &[Action::Forward], 500));
    (c, id, t, readings(close_front, 5.0))
}

#[test]
fn the_two_halves_of_a_step_send_what_step_sends_even_when_the_second_never_comes() {
    let (c, id, t, r) = advised_forward_at_a_close_front();
    let mut whole = c.clone();
    let step_frames = whole.step(&r, t + 10_000).frames.to_vec();
    // The refusal's outcome is queued before the motor command, encoded after it.
    assert!(outcomes(&decode(&step_frames)).iter().any(|o| o.refused && o.trigger_id == id));
    let mut halves = c.clone();
    let commanded = halves.command(&r, t + 10_000);
    assert!(commanded.events().shield_refused && !commanded.events().outcome);
    let out = commanded.finish();
    assert!(out.events.outcome);
    assert_eq!(out.frames, &step_frames[..]);
    // A step whose second half never comes loses no frame: the episode's end sends it.
    let mut dropped = c.clone();
    let _ = dropped.command(&r, t + 10_000);
    let o = outcomes(&decode(dropped.end_episode(EpisodeEnd::Timeout, t + 20_000)));
    assert!(o.iter().any(|o| o.refused && o.trigger_id == id), "{o:?}");
}

#[test]
fn the_shield_refuses_an_advised_forward_when_the_front_reads_close() {
    let (mut c, id, t, r) = advised_forward_at_a_close_front();
    let out = c.step(&r, t + 10_000);
    assert!(out.events.shield_refused);
    assert_eq!(out.events.advice_applied, Some(100 + id));
    let o = outcomes(&decode(out.frames));
    assert_eq!(o.len(), 1);
    assert!(o[0].refused);
    assert_eq!(o[0].trigger_id, id);
    assert_eq!(c.counters().advice_refused, 1);
    assert!(c.active_advice().is_none());
}

#[test]
fn an_advised_action_lasts_its_ttl_then_the_outcome_follows_its_tail() {
    let mut cfg = only(Some(Situation::HighRiskAvoidance));
    cfg.advice.tail_ms = 200;
    let mut c = Controller::new(cfg, PolicyKind::QLearning, 9);
    c.set_epsilon(0.0);
    let left_critical = [2000, 60, 2000];
    let (id, t) = run_until_trigger(&mut c, left_critical, 0);
    c.receive(&advice_for(id, &[Action::Right], 300));
    let mut actions = Vec::new();
    let mut outcome_at = None;
    for k in 1..=60u64 {
        let out = c.step(&readings(OPEN, 5.0), t + k * 10_000);
        actions.push(out.action);
        if !outcomes(&decode(out.frames)).is_empty() {
            outcome_at = Some(k);
        }
    }
    // 300 ms = 30 steps of Right, then the greedy local policy (Forward on zeros).
    assert!(actions[..30].iter().all(|a| *a == Action::Right), "{actions:?}");
    assert_eq!(actions[30], Action::Forward);
    // Outcome after TTL (30 steps) + tail (20 steps).
    assert_eq!(outcome_at, Some(51));
}

#[test]
fn advice_for_an_unknown_trigger_or_malformed_bytes_is_ignored_and_counted() {
    let mut c = Controller::new(only(Some(Situation::HighRiskAvoidance)), PolicyKind::QLearning, 2);
    c.step(&readings(OPEN, 5.0), 0);
    c.receive(&advice_for(4242, &[Action::Stop], 500));
    let out = c.step(&readings(OPEN, 5.0), 10_000);
    assert!(out.events.advice_ignored);
    assert!(c.active_advice().is_none());
    c.receive(&[0x01, 0x02, 0x03, 0x00, 0x55, 0x00]);
    c.receive(&[0xAA; 600]);
    c.receive(&[0x00]);
    assert_eq!(c.counters().advice_ignored, 1);
    assert_eq!(c.counters().rx_errors, 3);
    // The loop carries on with its local policy.
    let out = c.step(&readings(OPEN, 5.0), 20_000);
    assert!(!out.events.safe_stop);
}

#[test]
fn stale_advice_is_ignored() {
    let mut c = Controller::new(only(Some(Situation::HighRiskAvoidance)), PolicyKind::QLearning, 2);
    let (id, t) = run_until_trigger(&mut c, [50, 2000, 2000], 0);
    c.receive(&advice_for(id, &[Action::Stop], 500));
    // 8 s later (max_age_ms) plus one step.
    let out = c.step(&readings(OPEN, 5.0), t + 8_010_000);
    assert!(out.events.advice_ignored);
}

#[test]
fn a_failing_sensor_is_held_then_stops_the_motors_until_it_recovers() {
    let mut c = Controller::new(only(None), PolicyKind::QLearning, 4);
    c.set_epsilon(0.0);
    let out = c.step(&readings(OPEN, 5.0), 0);
    assert_eq!(out.motor, MotorCommand::of(Action::Forward, 1.0));
    let mut bad = readings(OPEN, 5.0);
    bad.tof[1] = Err(SensorFault::Timeout);
    // Three failed reads reuse the last value; the fourth stops.
    for k in 1..=3u64 {
        let out = c.step(&bad, k * 10_000);
        assert!(!out.events.safe_stop, "step {k}");
    }
    let out = c.step(&bad, 40_000);
    assert!(out.events.safe_stop);
    assert_eq!(out.motor, MotorCommand::STOP);
    let out = c.step(&readings(OPEN, 5.0), 50_000);
    assert!(!out.events.safe_stop);
    assert_eq!(c.counters().sensor_faults, 4);
    assert_eq!(c.counters().safe_stop_steps, 1);
}

#[test]
fn a_sensor_that_never_answered_is_a_safe_stop_at_once() {
    let mut c = Controller::new(only(None), PolicyKind::QLearning, 4);
    let mut bad = readings(OPEN, 5.0);
    bad.tof[0] = Err(SensorFault::Bus);
    assert!(c.step(&bad, 0).events.safe_stop);
}

#[test]
fn out_of_range_readings_are_clamped_or_faulted() {
    let cfg = only(None);
    let mut c = Controller::new(cfg, PolicyKind::QLearning, 4);
    c.set_epsilon(0.0);
    // 8190 = no target -> max range (Far); 5 mm -> 30 mm (Close); 65535 -> fault.
    let r = Readings { tof: [Ok(8190), Ok(5), Ok(65_535)], goal: None };
    let out = c.step(&r, 0);
    assert!(out.events.safe_stop, "a sensor that never gave a good value");
    let r = Readings { tof: [Ok(8190), Ok(5), Ok(700)], goal: None };
    let out = c.step(&r, 10_000);
    assert!(!out.events.safe_stop);
    assert_eq!(out.action, Action::Forward, "front Far, greedy on zeros");
    assert_eq!(c.counters().sensor_faults, 1);
}

#[test]
fn link_budget_holds_at_100_hz() {
    // All situations enabled, advice answered for every trigger: the busiest case.
    let mut c = Controller::new(ControllerConfig::default(), PolicyKind::QLearning, 11);
    let mut bytes = 0usize;
    let mut telemetry = 0;
    let mut triggers = 0;
    let n = 6000u64; // 60 s
    for k in 0..n {
        // A wall that comes and goes every 2 s keeps the decision function busy.
        let d = if (k / 200) % 2 == 0 { [150, 400, 2000] } else { OPEN };
        let out = c.step(&readings(d, 5.0), k * 10_000);
        bytes += out.frames.len();
        telemetry += usize::from(out.events.telemetry);
        if let Some((id, _)) = out.events.trigger {
            triggers += 1;
            let a = advice_for(id, &[Action::Stop], 200);
            c.receive(&a);
        }
    }
    let per_s = bytes as f64 / 60.0;
    assert!(per_s < 11_520.0 * 0.25, "{per_s} bytes/s");
    assert!(triggers > 10, "{triggers}");
    // 20 Hz telemetry, never more.
    assert!(telemetry <= 60 * 20 && telemetry > 60 * 19, "{telemetry}");
}

#[test]
fn same_seed_same_decisions() {
    let run = |seed| {
        let mut c = Controller::new(ControllerConfig::default(), PolicyKind::QLearning, seed);
        (0..3000u64)
            .map(|k| {
                let d = [(300 + (k * 37) % 1500) as u16, (200 + (k * 11) % 900) as u16, 1200];
                let out = c.step(&readings(d, 5.0 - k as f32 * 0.001), k * 10_000);
                (out.action, out.frames.len())
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(run(42), run(42));
    assert_ne!(run(42), run(43));
}

#[test]
fn the_dqn_policy_drives_the_blob_argmax() {
    let mlp = Mlp::from_blob(dqn::DEFAULT_BLOB).unwrap();
    let mut c = Controller::new(only(None), PolicyKind::Dqn(mlp), 1);
    let out = c.step(&readings([100, 900, 300], 5.0), 0);
    assert_eq!(out.action, Action::Left);
    // DQN never learns: the table stays zero.
    for k in 1..100u64 {
        c.step(&readings(OPEN, 5.0 - 0.003 * k as f32), k * 10_000);
    }
    assert!((0..N_STATES as u8).all(|s| c.table().row(s) == [0.0; 4]));
}

/// A 12-input network that stops when the front reading closes in and drives
/// on otherwise: Q(forward) = 0.1, Q(stop) = −(change of the front reading).
fn stop_when_closing() -> Mlp {
    let mut params = vec![0.0f32; dqn::DQN_HISTORY_INPUTS * N_ACTIONS + N_ACTIONS];
    params[Action::Stop.index() * dqn::DQN_HISTORY_INPUTS + 5] = -1.0;
    params[dqn::DQN_HISTORY_INPUTS * N_ACTIONS + Action::Forward.index()] = 0.1;
    let mut buf = [0u8; 512];
    let n = dqn::write_blob("closing", &[dqn::DQN_HISTORY_INPUTS, N_ACTIONS], &params, 0, &mut buf).unwrap();
    Mlp::from_blob(&buf[..n]).unwrap()
}

#[test]
fn a_history_network_sees_a_reading_close_in_and_forgets_it_with_the_episode() {
    let mut c = Controller::new(only(None), PolicyKind::Dqn(stop_when_closing()), 1);
    let mut t = 0u64;
    let mut step = |c: &mut Controller, front: u16| {
        t += 1;
        c.step(&readings([front, 2000, 2000], 5.0), t * 10_000).action
    };
    // A steady reading: no change, forward.
    for _ in 0..40 {
        assert_eq!(step(&mut c, 1500), Action::Forward);
    }
    // Closing in by 10 mm per step: 200 mm in 200 ms reads as −0.5; the next decision stops.
    let actions: Vec<Action> = (0..30).map(|k| step(&mut c, 1500 - 10 * k)).collect();
    assert_eq!(actions[29], Action::Stop, "{actions:?}");
    // A new episode starts without a past: a first reading far below the last
    // episode's is no change (forward), not a 1 000 mm fall (stop).
    for _ in 0..30 {
        step(&mut c, 2000);
    }
    c.end_episode(EpisodeEnd::Timeout, 0);
    assert_eq!(step(&mut c, 1000), Action::Forward);
}

#[test]
fn telemetry_carries_the_state() {
    let mut c = Controller::new(only(None), PolicyKind::QLearning, 1);
    let mut got = None;
    for k in 0..5u64 {
        let out = c.step(&readings([300, 700, 100], 5.0), k * 10_000);
        for m in decode(out.frames) {
            if let Message::Telemetry(t) = m {
                got = Some(t);
            }
        }
    }
    let t = got.expect("telemetry every 5th step");
    assert_eq!(t.distances_mm, [300, 700, 100]);
    assert_eq!(t.state, State::new([300, 700, 100], Some(0.0), &Default::default()).id());
    assert_eq!(t.seq, 0);
    assert_eq!(t.step, 5);
    assert_eq!(t.epsilon, 1.0);
}

fn advice_msg(advice_id: u32, trigger_id: u32, source: AdviceSource, actions: &[Action], ttl_ms: u16) -> Advice {
    Advice {
        advice_id,
        trigger_id,
        round: 0,
        source,
        actions: HVec::from_slice(actions).unwrap(),
        ttl_ms,
        ..Advice::default()
    }
}

fn horizons(msgs: &[Message]) -> Vec<Horizon> {
    msgs.iter()
        .filter_map(|m| match m {
            Message::Horizon(h) => Some(h.clone()),
            _ => None,
        })
        .collect()
}

#[test]
fn parameter_advice_is_lent_for_its_ttl_and_returned_at_episode_end() {
    let mut c = Controller::new(only(Some(Situation::HighRiskAvoidance)), PolicyKind::QLearning, 11);
    c.set_epsilon(0.4);
    let (id, t) = run_until_trigger(&mut c, [60, 2000, 2000], 0);
    let a = Advice {
        epsilon: Some(0.9),
        speed: Some(0.5),
        alpha: Some(0.3),
        ..advice_msg(7, id, AdviceSource::Llm, &[], 500)
    };
    c.receive(&wire(&Message::Advice(a)));
    let (applied, motor) = {
        let out = c.step(&readings(OPEN, 5.0), t + 10_000);
        (out.events.advice_applied, out.motor)
    };
    assert_eq!(applied, Some(7));
    assert_eq!((c.epsilon(), c.speed(), c.alpha()), (0.9, 0.5, 0.3));
    assert_eq!(c.own_epsilon(), 0.4, "the schedule's own value is kept");
    // The motors run at the lent speed while it lasts.
    assert!(motor.left <= 0.5 && motor.right <= 0.5, "{motor:?}");
    // 500 ms = 50 steps: lent through step 49, returned at step 50.
    for k in 2..=50u64 {
        c.step(&readings(OPEN, 5.0), t + k * 10_000);
    }
    assert_eq!((c.epsilon(), c.speed(), c.alpha()), (0.9, 0.5, 0.3));
    c.step(&readings(OPEN, 5.0), t + 51 * 10_000);
    assert_eq!((c.epsilon(), c.speed(), c.alpha()), (0.4, 1.0, 0.1), "restored after the TTL");
    // Lent again, then the episode ends before the TTL: restored, and ε decays from its own value.
    let (id2, t2) = run_until_trigger(&mut c, [60, 2000, 2000], t + 3_000_000);
    let a = Advice { epsilon: Some(0.9), speed: Some(0.3), ..advice_msg(8, id2, AdviceSource::Llm, &[], 3000) };
    c.receive(&wire(&Message::Advice(a)));
    c.step(&readings(OPEN, 5.0), t2 + 10_000);
    assert_eq!((c.epsilon(), c.speed()), (0.9, 0.3));
    c.end_episode(EpisodeEnd::Timeout, t2 + 20_000);
    assert!((c.epsilon() - 0.4 * 0.995).abs() < 1e-6, "{}", c.epsilon());
    assert_eq!(c.speed(), 1.0);
}

#[test]
fn a_final_advice_confirms_or_replaces_the_provisional_one_while_it_is_driven() {
    let close_front = [60, 2000, 2000];
    // Confirmation: the same content under a new id keeps the running advice.
    let mut c = Controller::new(only(Some(Situation::HighRiskAvoidance)), PolicyKind::QLearning, 5);
    let (id, t) = run_until_trigger(&mut c, close_front, 0);
    c.receive(&wire(&Message::Advice(advice_msg(1, id, AdviceSource::Rules, &[Action::Left], 400))));
    assert_eq!(c.step(&readings(OPEN, 5.0), t + 10_000).events.advice_applied, Some(1));
    for k in 2..10u64 {
        c.step(&readings(OPEN, 5.0), t + k * 10_000);
    }
    c.receive(&wire(&Message::Advice(advice_msg(2, id, AdviceSource::Llm, &[Action::Left], 400))));
    let out = c.step(&readings(OPEN, 5.0), t + 10 * 10_000);
    assert_eq!((out.events.advice_confirmed, out.events.advice_applied), (Some(2), None));
    assert!(outcomes(&decode(out.frames)).is_empty(), "nothing was replaced");
    assert_eq!(out.action, Action::Left);
    assert_eq!(c.active_advice().map(|a| a.advice_id), Some(2));
    let mut hz = Vec::new();
    for k in 11..=400u64 {
        hz.extend(horizons(&decode(c.step(&readings(OPEN, 5.0), t + k * 10_000).frames)));
    }
    assert_eq!(hz.len(), 1, "one horizon per trigger");
    assert_eq!((hz[0].trigger_id, hz[0].advice_id, hz[0].situation), (id, 2, Situation::HighRiskAvoidance));
    assert_eq!(hz[0].elapsed_ms, 3000);

    // Replacement while driven: other content takes over at once.
    let mut c = Controller::new(only(Some(Situation::HighRiskAvoidance)), PolicyKind::QLearning, 5);
    let (id, t) = run_until_trigger(&mut c, close_front, 0);
    c.receive(&wire(&Message::Advice(advice_msg(1, id, AdviceSource::Rules, &[Action::Left], 400))));
    c.step(&readings(OPEN, 5.0), t + 10_000);
    c.receive(&wire(&Message::Advice(advice_msg(2, id, AdviceSource::Llm, &[Action::Right], 400))));
    let out = c.step(&readings(OPEN, 5.0), t + 20_000);
    assert_eq!(out.events.advice_applied, Some(2));
    assert_eq!(out.action, Action::Right);
    assert_eq!(outcomes(&decode(out.frames)).iter().map(|o| o.advice_id).collect::<Vec<_>>(), vec![1]);

    // Too late: the provisional advice is no longer driven, so the final is ignored.
    let mut c = Controller::new(only(Some(Situation::HighRiskAvoidance)), PolicyKind::QLearning, 5);
    let (id, t) = run_until_trigger(&mut c, close_front, 0);
    c.receive(&wire(&Message::Advice(advice_msg(1, id, AdviceSource::Rules, &[Action::Left], 100))));
    for k in 1..=20u64 {
        c.step(&readings(OPEN, 5.0), t + k * 10_000);
    }
    c.receive(&wire(&Message::Advice(advice_msg(2, id, AdviceSource::Llm, &[Action::Right], 400))));
    let out = c.step(&readings(OPEN, 5.0), t + 21 * 10_000);
    assert!(out.events.advice_ignored && out.events.advice_applied.is_none());
    assert!(c.active_advice().is_none_or(|a| a.advice_id == 1));
}

#[test]
fn an_episode_end_closes_every_horizon_with_its_end_and_terminal_reward() {
    let mut c = Controller::new(only(Some(Situation::HighRiskAvoidance)), PolicyKind::QLearning, 5);
    let (id, t) = run_until_trigger(&mut c, [60, 2000, 2000], 0);
    for k in 1..=50u64 {
        c.step(&readings([60, 2000, 2000], 5.0 + 0.001 * k as f32), t + k * 10_000);
    }
    let hz = horizons(&decode(c.end_episode(EpisodeEnd::Collision, t + 51 * 10_000)));
    // The reading stayed critical, so high risk asked again once its cooldown
    // (HIGH_RISK_COOLDOWN_MS) had run out: both horizons close with the episode.
    let again = u64::from(hybridnav_firmware::config::HIGH_RISK_COOLDOWN_MS) / 10;
    assert_eq!(hz.len(), if again <= 50 { 2 } else { 1 }, "one horizon per trigger");
    assert!(hz.iter().all(|h| h.end == HorizonEnd::Collision));
    let h = &hz[0];
    assert_eq!((h.trigger_id, h.advice_id, h.end, h.elapsed_ms), (id, 0, HorizonEnd::Collision, 500));
    assert_eq!(h.progress_mm, -50);
    assert!(h.reward < -10.0, "{}", h.reward);
    assert!(!hybridnav_firmware::horizon::label(h, &Default::default()));
}

/// The `reward_before` of the advice in an Outcome (the mean recent reward when
/// it was applied) of every Outcome over `steps` steps and the episode's end.
fn reward_before_of(c: &mut Controller, msgs: &[u8], t: u64, steps: u64) -> Vec<(u32, f32)> {
    let mut seen: Vec<(u32, f32)> = Vec::new();
    let mut collect = |frames: &[u8]| {
        seen.extend(outcomes(&decode(frames)).iter().map(|o| (o.advice_id, o.reward_before)));
    };
    c.receive(msgs);
    for k in 1..=steps {
        collect(c.step(&readings(OPEN, 5.0), t + k * 10_000).frames);
    }
    collect(c.end_episode(EpisodeEnd::Timeout, t + (steps + 1) * 10_000));
    seen
}

#[test]
fn an_advice_replaced_in_the_step_that_applied_it_reports_the_reward_before_it() {
    let mut c = Controller::new(only(Some(Situation::HighRiskAvoidance)), PolicyKind::QLearning, 4);
    c.set_epsilon(0.0);
    // Rewards to average: progress toward the goal, then a critical reading.
    for k in 0..60u64 {
        c.step(&readings(OPEN, 5.0 - k as f32 * 0.003), k * 10_000);
    }
    let (id, t) = run_until_trigger(&mut c, [2000, 60, 2000], 600_000);
    // One advice alone: its figure, taken where it starts, arrives with its Outcome.
    let mut alone = c.clone();
    let first = wire(&Message::Advice(advice_msg(7, id, AdviceSource::Llm, &[Action::Right], 100)));
    let one = reward_before_of(&mut alone, &first, t, 30);
    assert_eq!(one.len(), 1, "{one:?}");
    assert!(one[0].1 != 0.0, "the recent rewards are not zero: {one:?}");
    // Two in one step: the second replaces the first at once; the first's
    // Outcome still carries the mean of the rewards before it, not a placeholder.
    let mut both = first.clone();
    both.extend(wire(&Message::Advice(advice_msg(8, id, AdviceSource::Llm, &[Action::Left], 100))));
    let two = reward_before_of(&mut c, &both, t, 30);
    assert_eq!(two.len(), 2, "{two:?}");
    assert_eq!(two[0].0, 7);
    assert_eq!(two[0].1.to_bits(), one[0].1.to_bits(), "{two:?} vs {one:?}");
    assert_eq!(two[1].1.to_bits(), one[0].1.to_bits(), "{two:?} vs {one:?}");
}
