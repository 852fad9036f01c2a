use super::*;
use heapless::Vec as HVec;
use hybridnav_protocol::{Action, AdviceSource};

fn trigger(id: u32, d: [u16; 3], ctx: TriggerContext) -> Trigger {
    Trigger {
        id,
        t_us: 0,
        policy: Policy::QLearning,
        state: 0,
        distances_mm: d,
        goal_bearing_cdeg: 0,
        last_action: Action::Forward,
        q: [0.0; 4],
        episode: 0,
        context: ctx,
    }
}

fn high_risk(id: u32, d: [u16; 3]) -> Trigger {
    trigger(id, d, TriggerContext::HighRiskAvoidance { critical_mask: 1, threshold_mm: 80 })
}

fn advice(advice_id: u32, trigger_id: u32) -> Advice {
    Advice {
        advice_id,
        trigger_id,
        source: AdviceSource::Llm,
        actions: HVec::from_slice(&[Action::Left]).unwrap(),
        ttl_ms: 500,
        ..Advice::default()
    }
}

fn outcome(advice_id: u32, trigger_id: u32, before: f32, after: f32) -> Outcome {
    Outcome {
        advice_id,
        trigger_id,
        reward_before: before,
        reward_after: after,
        refused: false,
        steps_active: 50,
        t_us: 0,
    }
}

fn open(dir: &tempfile::TempDir, max: u64) -> Store {
    Store::open(&dir.path().join("rag.sqlite"), StoreOptions { max_situations: max, ..StoreOptions::default() })
        .unwrap()
}

#[test]
fn a_situation_its_advice_and_outcome_are_retrieved() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = open(&dir, 1000);
    s.insert_situation(&high_risk(1, [50, 2000, 300]), 7, 1).unwrap();
    s.insert_advice(&advice(11, 1), r#"{"action":"left"}"#, 2).unwrap();
    assert_eq!(s.insert_outcome(&outcome(11, 1, -0.2, 0.1), 3).unwrap(), Some(true));
    assert_eq!(s.insert_outcome(&outcome(99, 1, 0.0, 1.0), 3).unwrap(), None, "unknown advice");
    assert_eq!(s.counts().unwrap(), Counts { situations: 1, advice: 1, outcomes: 1, horizons: 0, deadlocks: 0 });
    let got = s.retrieve(&high_risk(2, [60, 1900, 350]), 3).unwrap();
    assert_eq!(got.len(), 1);
    assert_eq!(got[0].answer, r#"{"action":"left"}"#);
    assert_eq!(got[0].effective, Some(true));
    assert_eq!(got[0].source, "llm");
    assert!(got[0].summary.starts_with("front close, left far, right medium"));
    // Another situation or policy does not match.
    let mut other = high_risk(3, [50, 2000, 300]);
    other.policy = Policy::Dqn;
    assert!(s.retrieve(&other, 3).unwrap().is_empty());
}

/// The evaluator stores an advice the moment it arrives, which can be before
/// the prompt builder has stored its situation: the outcome links the two, so
/// the example is retrieved all the same.
#[test]
fn an_advice_stored_before_its_situation_is_linked_by_its_outcome() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = open(&dir, 1000);
    s.insert_advice(&advice(11, 1), r#"{"action":"left"}"#, 1).unwrap();
    s.insert_situation(&high_risk(1, [50, 2000, 300]), 7, 2).unwrap();
    assert_eq!(s.insert_outcome(&outcome(11, 1, -0.2, 0.1), 3).unwrap(), Some(true));
    let got = s.retrieve(&high_risk(2, [60, 1900, 350]), 3).unwrap();
    assert_eq!(got.len(), 1, "{got:?}");
    assert_eq!(got[0].effective, Some(true));
}

/// The prompt builder stores the situation after publishing the prompt, so
/// the advice and its outcome can both be stored first (the e2e RAG-restart
/// test met this order): the situation links them when it arrives, and a
/// deadlock takes the outcome's verdict — but not an orphan of an earlier
/// boot's trigger with the same id.
#[test]
fn an_advice_and_its_outcome_stored_before_the_situation_are_linked_by_it() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = open(&dir, 1000);
    s.insert_advice(&advice(7, 1), r#"{"action":"right"}"#, 1_000).unwrap();
    s.insert_advice(&advice(11, 1), r#"{"action":"left"}"#, 60_000).unwrap();
    assert_eq!(s.insert_outcome(&outcome(11, 1, -0.2, 0.1), 60_001).unwrap(), Some(true));
    s.insert_situation(&high_risk(1, [50, 2000, 300]), 7, 60_002).unwrap();
    let got = s.retrieve(&high_risk(2, [60, 1900, 350]), 3).unwrap();
    assert_eq!(got.len(), 1, "{got:?}");
    assert_eq!((got[0].answer.as_str(), got[0].effective), (r#"{"action":"left"}"#, Some(true)));
    let orphans: i64 =
        s.conn.query_row("SELECT count(*) FROM advice WHERE situation_id IS NULL", [], |r| r.get(0)).unwrap();
    assert_eq!(orphans, 1, "the old advice 7 stays unlinked");
    // A deadlock whose escape was judged before its situation was stored.
    let ctx = TriggerContext::DeadlockResolution {
        recent_states: HVec::from_slice(&[1, 2, 1, 2]).unwrap(),
        recent_actions: HVec::from_slice(&[Action::Left, Action::Right, Action::Left, Action::Right]).unwrap(),
        progress_mm: 0,
    };
    s.insert_advice(&advice(50, 5), "escape", 70_000).unwrap();
    s.insert_outcome(&outcome(50, 5, -0.1, 0.2), 70_001).unwrap();
    s.insert_situation(&trigger(5, [300, 300, 300], ctx), 0, 70_002).unwrap();
    assert_eq!(s.deadlock_stats().unwrap(), (1, 1));
}

/// Trigger ids restart at every MCU boot: an advice that beats its
/// situation into the store must not be linked — by its own insert or by its
/// outcome — to an earlier boot's situation of the same id, but to its own
/// when that arrives.
#[test]
fn an_early_advice_is_not_linked_to_an_earlier_boots_situation_of_the_same_trigger_id() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = open(&dir, 1000);
    let old = s.insert_situation(&high_risk(1, [50, 2000, 300]), 1, 1_000).unwrap();
    s.insert_advice(&advice(11, 1), r#"{"action":"right"}"#, 1_100).unwrap();
    // A minute later, the next boot's trigger 1: advice and outcome first.
    s.insert_advice(&advice(21, 1), r#"{"action":"left"}"#, 61_000).unwrap();
    assert_eq!(s.insert_outcome(&outcome(21, 1, -0.2, 0.1), 61_001).unwrap(), Some(true));
    let new = s.insert_situation(&high_risk(1, [60, 1900, 350]), 2, 61_002).unwrap();
    let linked = |sid: i64| -> Vec<u32> {
        let mut q = s.conn.prepare("SELECT advice_id FROM advice WHERE situation_id = ?1 ORDER BY id").unwrap();
        q.query_map([sid], |r| r.get(0)).unwrap().map(Result::unwrap).collect()
    };
    assert_eq!(linked(old), vec![11]);
    assert_eq!(linked(new), vec![21]);
}

#[test]
fn verified_good_first_then_unmeasured_then_failures() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = open(&dir, 1000);
    // 1: far from the query, measured. 2: identical to the query, unmeasured.
    // 3: near, measured and ineffective.
    s.insert_situation(&high_risk(1, [50, 2000, 2000]), 0, 0).unwrap();
    s.insert_situation(&high_risk(2, [50, 100, 100]), 0, 0).unwrap();
    s.insert_situation(&high_risk(3, [50, 100, 300]), 0, 0).unwrap();
    for t in 1..=3 {
        s.insert_advice(&advice(10 + t, t), &format!("answer {t}"), 0).unwrap();
    }
    s.insert_outcome(&outcome(11, 1, 0.0, 1.0), 0).unwrap();
    s.insert_outcome(&outcome(13, 3, 0.0, -1.0), 0).unwrap();
    let got = s.retrieve(&high_risk(9, [50, 100, 100]), 3).unwrap();
    let answers: Vec<_> = got.iter().map(|r| (r.answer.as_str(), r.effective)).collect();
    assert_eq!(answers, vec![("answer 1", Some(true)), ("answer 2", None), ("answer 3", Some(false))]);
    assert_eq!(s.retrieve(&high_risk(9, [50, 100, 100]), 1).unwrap()[0].answer, "answer 1");
}

fn horizon(advice_id: u32, trigger_id: u32, end: hybridnav_protocol::HorizonEnd) -> Horizon {
    Horizon {
        trigger_id,
        advice_id,
        situation: Situation::HighRiskAvoidance,
        elapsed_ms: 3000,
        end,
        min_distance_mm: 50,
        final_distance_mm: 400,
        near_miss_steps: 10,
        progress_mm: -40,
        reward: -0.8,
    }
}

#[test]
fn a_horizon_label_outranks_the_reward_comparison() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = open(&dir, 1000);
    s.insert_situation(&high_risk(1, [50, 2000, 300]), 0, 0).unwrap();
    s.insert_advice(&advice(11, 1), "evasive turn", 0).unwrap();
    // The reward fell (the turn lost progress): the old comparison calls it a failure…
    assert_eq!(s.insert_outcome(&outcome(11, 1, 0.2, -0.1), 0).unwrap(), Some(false));
    assert_eq!(s.retrieve(&high_risk(2, [50, 2000, 300]), 1).unwrap()[0].effective, Some(false));
    // …the horizon says clearance was restored without a collision: good.
    assert!(s.insert_horizon(&horizon(11, 1, hybridnav_protocol::HorizonEnd::Elapsed), true, 0).unwrap());
    assert!(!s.insert_horizon(&horizon(99, 1, hybridnav_protocol::HorizonEnd::Elapsed), true, 0).unwrap(), "unknown");
    assert_eq!(s.retrieve(&high_risk(2, [50, 2000, 300]), 1).unwrap()[0].effective, Some(true));
    assert_eq!(s.counts().unwrap().horizons, 1);
}

#[test]
fn a_version_1_store_is_migrated_with_its_rows() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("rag.sqlite");
    {
        let c = Connection::open(&path).unwrap();
        c.execute_batch(SCHEMA).unwrap();
        c.pragma_update(None, "user_version", 1).unwrap();
    }
    let mut s = Store::open(&path, StoreOptions::default()).unwrap();
    s.insert_situation(&high_risk(1, [50, 2000, 300]), 0, 0).unwrap();
    s.insert_advice(&advice(11, 1), "a", 0).unwrap();
    assert!(s.insert_horizon(&horizon(11, 1, hybridnav_protocol::HorizonEnd::Collision), false, 0).unwrap());
    drop(s);
    let v: i64 = Connection::open(&path).unwrap().pragma_query_value(None, "user_version", |r| r.get(0)).unwrap();
    assert_eq!(v, SCHEMA_VERSION);
}

#[test]
fn everything_acknowledged_survives_a_reopen() {
    let dir = tempfile::tempdir().unwrap();
    {
        let mut s = open(&dir, 1000);
        s.insert_situation(&high_risk(1, [50, 2000, 300]), 0, 0).unwrap();
        s.insert_advice(&advice(11, 1), "a", 0).unwrap();
        s.insert_outcome(&outcome(11, 1, 0.0, 1.0), 0).unwrap();
    }
    let s = open(&dir, 1000);
    assert_eq!(s.counts().unwrap().outcomes, 1);
    assert_eq!(s.retrieve(&high_risk(2, [50, 2000, 300]), 1).unwrap().len(), 1, "index reloaded");
}

#[test]
fn retention_deletes_the_oldest_with_their_rows() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = open(&dir, 10);
    for i in 1..=25u32 {
        s.insert_situation(&high_risk(i, [50, 2000, 300]), 0, 0).unwrap();
        s.insert_advice(&advice(100 + i, i), &format!("a{i}"), 0).unwrap();
    }
    let c = s.counts().unwrap();
    assert!(c.situations <= 10 + 1, "{c:?}");
    assert!(c.advice <= 25 - 10, "advice of deleted situations go with them: {c:?}");
    let got = s.retrieve(&high_risk(99, [50, 2000, 300]), 16).unwrap();
    assert!(got.iter().all(|r| r.answer != "a1"), "oldest gone from the index too");
    assert!(got.iter().any(|r| r.answer == "a25"));
}

#[test]
fn deadlock_episodes_are_recorded_and_resolved_by_an_effective_outcome() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = open(&dir, 1000);
    let ctx = TriggerContext::DeadlockResolution {
        recent_states: HVec::from_slice(&[1, 2, 1, 2]).unwrap(),
        recent_actions: HVec::from_slice(&[Action::Left, Action::Right, Action::Left, Action::Right]).unwrap(),
        progress_mm: 0,
    };
    s.insert_situation(&trigger(5, [300, 300, 300], ctx), 0, 0).unwrap();
    assert_eq!(s.deadlock_stats().unwrap(), (1, 0));
    s.insert_advice(&advice(50, 5), "escape", 0).unwrap();
    s.insert_outcome(&outcome(50, 5, -0.1, 0.2), 0).unwrap();
    assert_eq!(s.deadlock_stats().unwrap(), (1, 1));
}

#[test]
fn a_locked_database_is_a_busy_error_not_a_hang() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("rag.sqlite");
    let mut s = Store::open(&path, StoreOptions { busy_timeout: Duration::from_millis(20), ..StoreOptions::default() })
        .unwrap();
    let other = Connection::open(&path).unwrap();
    other.execute_batch("BEGIN IMMEDIATE; INSERT INTO deadlocks (situation_id, states, actions, created_ms) VALUES (NULL, x'', x'', 0);").unwrap();
    let e = s.insert_situation(&high_risk(1, [50, 2000, 300]), 0, 0).unwrap_err();
    assert!(e.is_busy(), "{e}");
    other.execute_batch("ROLLBACK").unwrap();
    s.insert_situation(&high_risk(1, [50, 2000, 300]), 0, 0).unwrap();
}

#[test]
fn a_foreign_schema_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("rag.sqlite");
    Connection::open(&path).unwrap().pragma_update(None, "user_version", 42).unwrap();
    assert!(matches!(Store::open(&path, StoreOptions::default()), Err(RagError::Schema(42))));
}

#[test]
fn a_database_at_its_size_cap_fails_as_full_and_still_retrieves() {
    let dir = tempfile::tempdir().unwrap();
    let opts = StoreOptions { max_db_bytes: 64 << 10, ..StoreOptions::default() };
    let mut s = Store::open(&dir.path().join("rag.sqlite"), opts).unwrap();
    s.insert_situation(&high_risk(1, [50, 2000, 300]), 0, 0).unwrap();
    s.insert_advice(&advice(11, 1), "kept", 0).unwrap();
    let mut full = None;
    for i in 2..10_000u32 {
        if let Err(e) = s.insert_situation(&high_risk(i, [50, 2000, 300]), 0, 0) {
            full = Some(e);
            break;
        }
    }
    let e = full.expect("the cap is reached");
    assert!(e.is_disk_full(), "{e}");
    let got = s.retrieve(&high_risk(99, [50, 2000, 300]), 3).unwrap();
    assert!(got.iter().any(|r| r.answer == "kept"), "{got:?}");
}

#[test]
fn an_import_is_retrievable_and_bounded() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = open(&dir, 50);
    let rows: Vec<_> = (0..80).map(|i| (high_risk(i, [50, 2000, 300 + i as u16]), format!("a{i}"))).collect();
    assert_eq!(s.import(&rows, 0).unwrap(), 80);
    assert!(s.counts().unwrap().situations <= 50);
    let got = s.retrieve(&high_risk(999, [50, 2000, 379]), 2).unwrap();
    assert_eq!(got.len(), 2);
    assert!(got.iter().all(|r| r.answer != "a0"), "the oldest went with retention");
}

#[test]
fn labelled_examples_are_retrieved_as_verified_with_their_source() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = open(&dir, 1000);
    let rows = vec![
        (high_risk(1, [50, 2000, 300]), r#"{"action":"left"}"#.to_string(), true),
        (high_risk(2, [50, 300, 2000]), r#"{"action":"stop"}"#.to_string(), false),
    ];
    assert_eq!(s.import_labelled(&rows, 0).unwrap(), 2);
    assert_eq!(s.counts().unwrap().horizons, 2);
    let got = s.retrieve(&high_risk(3, [50, 1900, 300]), 2).unwrap();
    assert_eq!(
        (got[0].answer.as_str(), got[0].effective, got[0].source.as_str()),
        (r#"{"action":"left"}"#, Some(true), "oracle")
    );
    assert_eq!(got[1].effective, Some(false), "the failure comes last");
    // Reopened, the index is rebuilt from the file.
    drop(s);
    let s = open(&dir, 1000);
    assert_eq!(s.retrieve(&high_risk(3, [50, 1900, 300]), 1).unwrap()[0].source, "oracle");
}
