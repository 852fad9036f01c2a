//! serial-ingress hop: a Telemetry frame written to the pseudo-terminal → its
//! sample received from the bus, with the real serial-ingress binary (release
//! build: `cargo build --release -p serial-ingress`, which `make bench` does).
//! Frames are written 1 ms apart (10× the real telemetry rate). Also the bare
//! pty hop (master → slave, in this process): loadgen's own share of any
//! latency it measures through a pty. The ingress hop is also split in three
//! by the sample's own stamps (serial-ingress writes the frame's read time as
//! `origin_ns` and its publish time as `publish_ns`; one clock, one machine):
//! write → read (the pty and tokio's wake-up), read → publish (COBS, CRC,
//! postcard, the bus write), publish → received (the bus hop and the
//! subscriber's wake-up).
//!
//! The ingress hop runs twice: with normal scheduling, then with
//! serial-ingress under `SCHED_FIFO` 10 (`serial.realtime_priority`) and the
//! bench's receiving thread at the same priority (a consumer that wants the
//! hop short runs so too). The second is skipped, and says so, where this
//! process may not take real-time priority (no `CAP_SYS_NICE`).
//!
//! Run: `cargo bench -p hybridnav-benches --bench serial_hop` (`make bench`).
use hdrhistogram::Histogram;
use hybridnav_bus::{Bus, Subscriber, now_ns, topic};
use hybridnav_config::Config;
use hybridnav_harness::{Link, Monitor, Pty, default_bin_dir, unique_namespace};
use hybridnav_protocol::{Message, encode_to_vec};
use serialport::SerialPort;
use std::io::Read;
use std::process::Command;
use std::time::{Duration, Instant};

fn telemetry(seq: u32) -> Vec<u8> {
    encode_to_vec(&Message::Telemetry(hybridnav_advice::samples::telemetry(seq))).expect("encode")
}

fn report(name: &str, h: &Histogram<u64>) {
    let q = |x| h.value_at_quantile(x) as f64 / 1000.0;
    println!(
        "{name:<28} p50 {:>7.1} p90 {:>7.1} p99 {:>7.1} p99.9 {:>7.1} max {:>8.1} us (n={})",
        q(0.5),
        q(0.9),
        q(0.99),
        q(0.999),
        h.max() as f64 / 1000.0,
        h.len()
    );
}

/// The whole hop and its three parts (see the crate docs).
struct Hops {
    whole: Histogram<u64>,
    to_read: Histogram<u64>,
    to_publish: Histogram<u64>,
    to_received: Histogram<u64>,
}

/// Real-time priority of the second run (serial-ingress and the receiver).
const FIFO_PRIORITY: u8 = 10;

fn ingress(realtime: bool) -> Hops {
    let bin = default_bin_dir().join("serial-ingress");
    let dir = tempfile::tempdir().expect("dir");
    let mut cfg = Config::default();
    cfg.bus.namespace = unique_namespace("bench-ingress");
    cfg.bus.heartbeat_ms = 200;
    let cfg_path = dir.path().join("c.toml");
    let priority = if realtime { FIFO_PRIORITY } else { 0 };
    std::fs::write(&cfg_path, toml_of(&cfg, priority)).expect("config");
    let pty = Pty::new().expect("pty");
    let mut child =
        Command::new(&bin).arg("--config").arg(&cfg_path).args(["--port", pty.path()]).spawn().expect("spawn");
    let mut m = Monitor::new(&cfg, "bench-ingress-mon").expect("monitor");
    assert!(m.wait_for("serial-ingress", Duration::from_secs(10), |c| !c.is_empty()).expect("poll"));
    let got = m.counters("serial-ingress").get("realtime_priority").copied().unwrap_or(0);
    assert_eq!(got, u64::from(priority), "serial-ingress did not get the priority asked for");
    let bus = Bus::open("bench-ingress-sub", &cfg.bus).expect("bus");
    let sub: Subscriber<topic::Telemetry> = bus.subscriber().expect("sub");
    let mut link = Link::open(&pty).expect("link");
    let hist = || Histogram::<u64>::new(3).expect("hist");
    let mut h = Hops { whole: hist(), to_read: hist(), to_publish: hist(), to_received: hist() };
    let frames: Vec<Vec<u8>> = (0..n_samples()).map(telemetry).collect();
    for (i, f) in frames.iter().enumerate() {
        let (t, written_ns) = (Instant::now(), now_ns());
        link.write(f).expect("write");
        let mut got = None;
        while got.is_none() {
            let n = sub
                .wait_and_drain(Duration::from_secs(1), |s, x| {
                    if x.seq == i as u32 {
                        got = Some((*s, now_ns()));
                    }
                })
                .unwrap_or(0);
            if n == 0 && got.is_none() {
                break;
            }
        }
        let _ = h.whole.record(t.elapsed().as_nanos() as u64);
        if let Some((s, received_ns)) = got {
            let _ = h.to_read.record(s.origin_ns.saturating_sub(written_ns));
            let _ = h.to_publish.record(s.publish_ns.saturating_sub(s.origin_ns));
            let _ = h.to_received.record(received_ns.saturating_sub(s.publish_ns));
        }
        let pause = Duration::from_millis(1).saturating_sub(t.elapsed());
        std::thread::sleep(pause);
    }
    let _ = child.kill();
    let _ = child.wait();
    h
}

fn toml_of(c: &Config, realtime_priority: u8) -> String {
    // The harness writes configs the same way; a bench need not pull toml in.
    format!(
        "[bus]\nnamespace = \"{}\"\nheartbeat_ms = {}\n[serial]\nrealtime_priority = {realtime_priority}\n[llm]\nfallback_only = true\n",
        c.bus.namespace, c.bus.heartbeat_ms
    )
}

fn pty_only() -> Histogram<u64> {
    let (mut master, slave) = serialport::TTYPort::pair().expect("pty");
    let mut slave = slave;
    slave.set_timeout(Duration::from_secs(1)).expect("timeout");
    let (tx, rx) = std::sync::mpsc::channel::<Instant>();
    let reader = std::thread::spawn(move || {
        let mut buf = [0u8; 64];
        let mut n = 0;
        while n < n_samples() {
            let Ok(k) = slave.read(&mut buf) else { break };
            for b in &buf[..k] {
                if *b == 0 {
                    let _ = tx.send(Instant::now());
                    n += 1;
                }
            }
        }
    });
    let mut h = Histogram::<u64>::new(3).expect("hist");
    let f = telemetry(1);
    for _ in 0..n_samples() {
        let t = Instant::now();
        std::io::Write::write_all(&mut master, &f).expect("write");
        if let Ok(at) = rx.recv_timeout(Duration::from_secs(1)) {
            let _ = h.record(at.duration_since(t).as_nanos() as u64);
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let _ = reader.join();
    h
}

fn n_samples() -> u32 {
    hybridnav_benches::samples(5_000)
}

fn main() {
    // Before any work: the binary this bench drives must be there.
    let bin = default_bin_dir().join("serial-ingress");
    if !bin.is_file() {
        eprintln!("{} missing: `make bench` builds it (cargo build --release -p serial-ingress)", bin.display());
        std::process::exit(2);
    }
    report("pty hop (master -> slave)", &pty_only());
    print_hops("serial-ingress hop", &ingress(false));
    // In a thread of its own, so the policy stays with it.
    let fifo = std::thread::spawn(|| match hybridnav_service::realtime(FIFO_PRIORITY) {
        Ok(()) => Some(ingress(true)),
        Err(e) => {
            println!("serial-ingress hop, SCHED_FIFO {FIFO_PRIORITY}: skipped ({e}: needs CAP_SYS_NICE)");
            None
        }
    });
    if let Some(h) = fifo.join().expect("the SCHED_FIFO run panicked") {
        print_hops(&format!("serial-ingress hop, SCHED_FIFO {FIFO_PRIORITY}"), &h);
    }
}

fn print_hops(name: &str, h: &Hops) {
    report(name, &h.whole);
    report("  write -> read (pty, tokio)", &h.to_read);
    report("  read -> publish (decode)", &h.to_publish);
    report("  publish -> received (bus)", &h.to_received);
}
