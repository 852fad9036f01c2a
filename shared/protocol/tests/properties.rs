//! Property tests: every message round-trips; corruption, truncation, splitting
//! and garbage never panic and are reported as errors.

use heapless::Vec as HVec;
use hybridnav_protocol::*;
use proptest::collection::vec;
use proptest::prelude::*;

fn action() -> impl Strategy<Value = Action> {
    (0usize..4).prop_map(|i| Action::from_index(i).unwrap())
}

fn policy() -> impl Strategy<Value = Policy> {
    prop_oneof![Just(Policy::QLearning), Just(Policy::Dqn)]
}

fn source() -> impl Strategy<Value = AdviceSource> {
    prop_oneof![
        Just(AdviceSource::Llm),
        Just(AdviceSource::Fallback),
        Just(AdviceSource::Correction),
        Just(AdviceSource::Rules)
    ]
}

fn horizon_end() -> impl Strategy<Value = HorizonEnd> {
    prop_oneof![
        Just(HorizonEnd::Elapsed),
        Just(HorizonEnd::Goal),
        Just(HorizonEnd::Collision),
        Just(HorizonEnd::Timeout)
    ]
}

/// Any f32 except NaN (NaN != NaN would make round-trip equality meaningless).
fn f() -> impl Strategy<Value = f32> {
    any::<f32>().prop_filter("not NaN", |x| !x.is_nan())
}

fn hvec<T: core::fmt::Debug + Clone, const N: usize>(s: impl Strategy<Value = T>) -> impl Strategy<Value = HVec<T, N>> {
    vec(s, 0..=N).prop_map(|v| HVec::from_iter(v))
}

fn version() -> impl Strategy<Value = FirmwareVersion> {
    any::<(u8, u8, u8)>().prop_map(|(major, minor, patch)| FirmwareVersion { major, minor, patch })
}

fn context() -> impl Strategy<Value = TriggerContext> {
    prop_oneof![
        (any::<u8>(), any::<u16>()).prop_map(|(critical_mask, threshold_mm)| TriggerContext::HighRiskAvoidance {
            critical_mask,
            threshold_mm
        }),
        (hvec(any::<u8>()), hvec(action()), any::<i16>()).prop_map(|(recent_states, recent_actions, progress_mm)| {
            TriggerContext::DeadlockResolution { recent_states, recent_actions, progress_mm }
        }),
        (hvec(action()), f())
            .prop_map(|(recent_actions, margin)| TriggerContext::NavigationOptimization { recent_actions, margin }),
        hvec((any::<u8>(), action(), f()).prop_map(|(state, action, q)| QEntry { state, action, q }))
            .prop_map(|low_q| TriggerContext::QTableEnhancement { low_q }),
        (f(), hvec(f()))
            .prop_map(|(epsilon, recent_rewards)| TriggerContext::AdaptiveExploration { epsilon, recent_rewards }),
        (f(), f(), f()).prop_map(|(alpha, td_error_abs, td_sign_flips)| TriggerContext::LearningRateOptimization {
            alpha,
            td_error_abs,
            td_sign_flips
        }),
        (f(), f()).prop_map(|(speed, obstacle_density)| TriggerContext::AdaptiveSpeed { speed, obstacle_density }),
    ]
}

fn message() -> impl Strategy<Value = Message> {
    let counters = any::<[u32; 8]>().prop_map(|c| McuCounters {
        rx_frames: c[0],
        rx_errors: c[1],
        advice_applied: c[2],
        advice_refused: c[3],
        advice_ignored: c[4],
        telemetry_skipped: c[5],
        sensor_faults: c[6],
        safe_stop_steps: c[7],
    });
    prop_oneof![
        (version(), any::<u32>(), policy(), any::<u64>()).prop_map(|(firmware, boot_id, policy, uptime_ms)| {
            Message::Hello(Hello { firmware, boot_id, policy, uptime_ms })
        }),
        (version(), any::<u64>(), counters).prop_map(|(firmware, uptime_ms, counters)| Message::Heartbeat(Heartbeat {
            firmware,
            uptime_ms,
            counters
        })),
        (
            (any::<u32>(), any::<u64>(), any::<[u16; 3]>(), any::<u8>(), action(), f()),
            ([f(), f(), f(), f()], f(), f(), f(), any::<u32>(), any::<u32>(), any::<u8>())
        )
            .prop_map(
                |(
                    (seq, t_us, distances_mm, state, action, reward),
                    (q, epsilon, alpha, speed, episode, step, flags),
                )| {
                    Message::Telemetry(Telemetry {
                        seq,
                        t_us,
                        distances_mm,
                        state,
                        action,
                        reward,
                        q,
                        epsilon,
                        alpha,
                        speed,
                        episode,
                        step,
                        flags,
                    })
                }
            ),
        (
            (any::<u32>(), any::<u64>(), policy(), any::<u8>(), any::<[u16; 3]>(), any::<i16>()),
            (action(), [f(), f(), f(), f()], any::<u32>(), context())
        )
            .prop_map(
                |((id, t_us, policy, state, distances_mm, goal_bearing_cdeg), (last_action, q, episode, context))| {
                    Message::Trigger(Trigger {
                        id,
                        t_us,
                        policy,
                        state,
                        distances_mm,
                        goal_bearing_cdeg,
                        last_action,
                        q,
                        episode,
                        context,
                    })
                }
            ),
        (
            (any::<u32>(), any::<u32>(), any::<u8>(), source(), hvec(action()), any::<u16>()),
            (
                hvec((any::<u8>(), action(), f()).prop_map(|(state, action, delta)| QAdjust { state, action, delta })),
                proptest::option::of(f()),
                proptest::option::of(f()),
                proptest::option::of(f())
            )
        )
            .prop_map(
                |((advice_id, trigger_id, round, source, actions, ttl_ms), (q_adjust, epsilon, alpha, speed))| {
                    Message::Advice(Advice {
                        advice_id,
                        trigger_id,
                        round,
                        source,
                        actions,
                        ttl_ms,
                        q_adjust,
                        epsilon,
                        alpha,
                        speed,
                    })
                }
            ),
        (any::<u32>(), any::<u32>(), f(), f(), any::<bool>(), any::<u16>(), any::<u64>()).prop_map(
            |(advice_id, trigger_id, reward_before, reward_after, refused, steps_active, t_us)| {
                Message::Outcome(Outcome {
                    advice_id,
                    trigger_id,
                    reward_before,
                    reward_after,
                    refused,
                    steps_active,
                    t_us,
                })
            }
        ),
        (
            (any::<u32>(), any::<u32>(), 0usize..7, any::<u16>(), horizon_end()),
            (any::<u16>(), any::<u16>(), any::<u16>(), any::<i16>(), f())
        )
            .prop_map(
                |(
                    (trigger_id, advice_id, situation, elapsed_ms, end),
                    (min_distance_mm, final_distance_mm, near_miss_steps, progress_mm, reward),
                )| {
                    Message::Horizon(Horizon {
                        trigger_id,
                        advice_id,
                        situation: Situation::from_index(situation).unwrap(),
                        elapsed_ms,
                        end,
                        min_distance_mm,
                        final_distance_mm,
                        near_miss_steps,
                        progress_mm,
                        reward,
                    })
                }
            ),
    ]
}

fn decode_all(dec: &mut Decoder, bytes: &[u8]) -> (Vec<Message>, Vec<FrameError>) {
    let mut ok = Vec::new();
    let mut err = Vec::new();
    for r in dec.feed(bytes) {
        match r {
            Ok(m) => ok.push(m),
            Err(e) => err.push(e),
        }
    }
    (ok, err)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn every_message_round_trips(msg in message()) {
        let wire = to_wire(&msg).unwrap();
        prop_assert!(wire.len() <= MAX_WIRE_LEN);
        prop_assert_eq!(wire.last(), Some(&DELIMITER));
        prop_assert!(!wire[..wire.len() - 1].contains(&DELIMITER));
        let mut dec: Decoder = Decoder::new();
        let (ok, err) = decode_all(&mut dec, &wire);
        prop_assert!(err.is_empty(), "errors: {:?}", err);
        prop_assert_eq!(ok, vec![msg]);
        prop_assert_eq!(dec.stats().frames, 1);
    }

    #[test]
    fn any_split_of_a_stream_decodes_the_same(msgs in vec(message(), 1..6), cuts in vec(any::<usize>(), 0..10)) {
        let wire: Vec<u8> = msgs.iter().flat_map(|m| to_wire(m).unwrap()).collect();
        let mut cuts: Vec<usize> = cuts.into_iter().map(|c| c % (wire.len() + 1)).collect();
        cuts.sort_unstable();
        let mut dec: Decoder = Decoder::new();
        let mut got = Vec::new();
        let mut start = 0;
        for c in cuts.into_iter().chain([wire.len()]) {
            let (ok, err) = decode_all(&mut dec, &wire[start..c]);
            prop_assert!(err.is_empty());
            got.extend(ok);
            start = c;
        }
        prop_assert_eq!(got, msgs);
    }

    #[test]
    fn a_corrupted_byte_is_an_error_and_the_next_frame_survives(
        a in message(), b in message(), pos in any::<usize>(), flip in 1u8..=255
    ) {
        let mut first = to_wire(&a).unwrap();
        let body_len = first.len() - 1;
        let i = pos % body_len;
        first[i] ^= flip;
        let second = to_wire(&b).unwrap();
        let mut dec: Decoder = Decoder::new();
        let (ok, err) = decode_all(&mut dec, &[first, second].concat());
        // The flip may have created a delimiter, splitting the frame in two: every
        // piece must fail. A flipped data byte is an error burst of at most 8 bits,
        // which CRC-16 always detects; a flipped COBS code byte moves zeros around
        // and is missed with probability 2^-16 per case (proptest would keep such a
        // case as a regression; none has been seen).
        prop_assert!(!err.is_empty());
        prop_assert_eq!(ok.last(), Some(&b));
        prop_assert_eq!(ok.len(), 1);
        prop_assert_eq!(dec.stats().errors() as usize, err.len());
    }

    #[test]
    fn truncated_frames_are_errors(msg in message(), keep in any::<usize>()) {
        let wire = to_wire(&msg).unwrap();
        let keep = keep % (wire.len() - 1);
        if keep > 0 {
            let mut t = wire[..keep].to_vec();
            t.push(DELIMITER);
            let mut dec: Decoder = Decoder::new();
            let (ok, err) = decode_all(&mut dec, &t);
            prop_assert!(ok.is_empty());
            prop_assert_eq!(err.len(), 1);
        }
    }

    #[test]
    fn garbage_never_panics_and_is_counted(garbage in vec(any::<u8>(), 0..2048), msg in message()) {
        let mut dec: Decoder = Decoder::new();
        let (ok, err) = decode_all(&mut dec, &garbage);
        let st = *dec.stats();
        prop_assert_eq!(st.errors() as usize, err.len());
        prop_assert_eq!(st.frames as usize, ok.len());
        // A delimiter after the garbage resynchronises; the next frame decodes.
        let mut tail = vec![DELIMITER];
        tail.extend(to_wire(&msg).unwrap());
        let (ok2, _) = decode_all(&mut dec, &tail);
        prop_assert_eq!(ok2.last(), Some(&msg));
    }

    #[test]
    fn decode_frame_never_panics(mut bytes in vec(any::<u8>(), 0..400)) {
        let _ = decode_frame(&mut bytes);
    }
}

/// Encodes one message as a wire frame (the `std` feature's `encode_to_vec`,
/// written here so the tests also run without features).
fn to_wire(msg: &Message) -> Result<Vec<u8>, EncodeError> {
    let mut buf = [0u8; MAX_WIRE_LEN];
    let n = encode(msg, &mut buf)?;
    Ok(buf[..n].to_vec())
}
