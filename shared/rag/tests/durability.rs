//! What the store promises about durability: it opens in WAL mode with
//! `synchronous = FULL` (a committed write is on disk before it returns), and
//! a writer killed with SIGKILL in the middle of a burst loses none of the
//! writes it had acknowledged.

use hybridnav_advice::samples;
use hybridnav_protocol::Policy;
use hybridnav_rag::{Store, StoreOptions};
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

const CHILD: &str = "HYBRIDNAV_RAG_WRITER";

#[test]
fn the_store_opens_in_wal_mode_with_synchronous_full() {
    let dir = tempfile::tempdir().unwrap();
    let s = Store::open(&dir.path().join("rag.sqlite"), StoreOptions::default()).unwrap();
    assert_eq!(s.durability().unwrap(), ("wal".to_string(), 2), "WAL, synchronous = FULL (2)");
}

/// The writer: inserts situations as fast as it can, printing the trigger id
/// of each insert that returned Ok. Does nothing unless run as the child.
#[test]
fn writer_child() {
    let Ok(path) = std::env::var(CHILD) else { return };
    let mut s = Store::open(std::path::Path::new(&path), StoreOptions::default()).unwrap();
    let mut t = samples::all(Policy::QLearning).remove(0);
    for id in 1.. {
        t.id = id;
        s.insert_situation(&t, 1, i64::from(id)).unwrap();
        println!("ack {id}");
    }
}

#[test]
fn every_acknowledged_write_survives_a_kill_9_mid_burst() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("rag.sqlite");
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "writer_child", "--nocapture", "--test-threads", "1"])
        .env(CHILD, &path)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut acked = 0u32;
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    while acked < 300 {
        match lines.next() {
            Some(Ok(l)) => {
                if let Some(id) = l.strip_prefix("ack ").and_then(|x| x.parse().ok()) {
                    acked = id;
                }
            }
            _ => panic!("the writer stopped before 300 writes"),
        }
    }
    // Mid-burst: the writer is inside its next transaction now.
    child.kill().unwrap();
    let _ = child.wait();
    let s = Store::open(&path, StoreOptions::default()).unwrap();
    let n = s.counts().unwrap().situations;
    assert!(n >= u64::from(acked), "{n} situations on disk, {acked} acknowledged");
}
