//! Retrieval of the 2 (the default k) nearest past situations from a store of
//! 10 000 and 100 000 situations (each with an answer), as prompt-builder does
//! per trigger, two ways:
//!
//! * `spread`: the rows cycle over the 11 (situation, policy) pairs the
//!   policies use (seven for Q-learning, four for the DQN), with varied
//!   readings, so the queried partition holds an eleventh of them;
//! * `one group`: every row in the queried partition — the worst case, a
//!   store that only ever saw one situation.
use criterion::{Criterion, criterion_group, criterion_main};
use hybridnav_advice::samples;
use hybridnav_protocol::{Policy, Trigger};
use hybridnav_rag::{Store, StoreOptions};
use std::hint::black_box;

fn rows(n: usize, one_group: bool) -> Vec<(Trigger, String)> {
    let mut base: Vec<Trigger> = [Policy::QLearning, Policy::Dqn].into_iter().flat_map(samples::all).collect();
    if one_group {
        base.truncate(1);
    }
    (0..n)
        .map(|i| {
            let mut t = base[i % base.len()].clone();
            t.id = i as u32;
            t.distances_mm = [(37 * i % 2000) as u16, (53 * i % 2000) as u16, (71 * i % 2000) as u16];
            t.goal_bearing_cdeg = (((i * 97) % 36000) as i32 - 18000) as i16;
            (t, r#"{"action":"left"}"#.to_string())
        })
        .collect()
}

fn retrieval(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("temp dir");
    for (n, one_group) in [(10_000usize, false), (100_000, false), (10_000, true), (100_000, true)] {
        let how = if one_group { "one group" } else { "spread" };
        let path = dir.path().join(format!("rag-{n}-{one_group}.sqlite"));
        let opts = StoreOptions { max_situations: n as u64 * 2, ..StoreOptions::default() };
        let mut store = Store::open(&path, opts).expect("store");
        store.import(&rows(n, one_group), 0).expect("import");
        drop(store);
        let store = Store::open(&path, opts).expect("reopen");
        let query = {
            let mut t = samples::all(Policy::QLearning).remove(0);
            t.distances_mm = [150, 900, 400];
            t
        };
        c.bench_function(&format!("retrieve k=2 of {n} ({how})"), |b| {
            b.iter(|| black_box(store.retrieve(black_box(&query), 2).expect("retrieve").len()))
        });
    }
}

criterion_group!(benches, retrieval);
criterion_main!(benches);
