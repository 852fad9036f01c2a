//! # hybridnav-e2e — fixtures of the end-to-end tests
//!
//! The tests in `tests/` run the real binaries (built by `cargo build
//! --workspace --bins`, which `make test` does first) against a test MCU that
//! writes protocol frames into a real pseudo-terminal, with the real bus and
//! the default model (`make model`). This crate holds what they share: the
//! base config, one service set at a time (they would otherwise compete for the
//! two cores the model needs), and a test MCU.

use hybridnav_config::Config;
use hybridnav_harness::{Link, Pty, ServiceOptions, ServiceSet, default_bin_dir};
use hybridnav_protocol::{Advice, Decoder, Message, encode_to_vec};
use std::path::PathBuf;
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// The repository root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).parent().map(PathBuf::from).unwrap_or_default()
}

/// Serialises the tests that run a service set.
pub fn exclusive() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|p| p.into_inner())
}

/// A plain telemetry frame ([`hybridnav_advice::samples::telemetry`]).
pub fn telemetry(seq: u32) -> Message {
    Message::Telemetry(hybridnav_advice::samples::telemetry(seq))
}

/// The base config of the tests: the default model and prefix cache (absolute paths), 200 ms
/// heartbeats, everything else default.
pub fn base_config() -> Config {
    let mut c = Config::default();
    let model = root().join(&c.llm.model);
    assert!(model.is_file(), "the default model {} is missing: run `make model` (make test does it)", model.display());
    c.llm.model = model.display().to_string();
    // One prefix cache for every test, where the repository's own runs keep it.
    c.llm.prefix_cache = root().join(&c.llm.prefix_cache).display().to_string();
    c.bus.heartbeat_ms = 200;
    c
}

/// Fails with a clear message when the binaries have not been built.
pub fn require_binaries() {
    for b in ["hybridnav", "serial-ingress", "prompt-builder", "llm-worker", "feedback-evaluator", "hybridnav-viz"] {
        let p = default_bin_dir().join(b);
        assert!(p.is_file(), "{} is missing: run `cargo build --workspace --bins` first (make test does)", p.display());
    }
}

/// A running service set on its own pty, with a test MCU on the other end.
pub struct Rig {
    /// The services.
    pub services: ServiceSet,
    /// The MCU end.
    pub mcu: TestMcu,
    /// Keeps the work directory.
    pub dir: tempfile::TempDir,
    /// Keeps the pty.
    pub pty: Pty,
}

impl Rig {
    /// Starts the services with `config` and waits for them (and, when
    /// `model_warm`, for the model's warm-up).
    pub fn start(config: Config, tag: &str, model_warm: bool) -> Rig {
        Rig::start_with(config, tag, model_warm, &[])
    }

    /// [`Rig::start`] with more arguments of `hybridnav up` (e.g. `--viz`).
    pub fn start_with(config: Config, tag: &str, model_warm: bool, up_args: &[&str]) -> Rig {
        require_binaries();
        let dir = tempfile::tempdir().expect("temp dir");
        let mut opts = ServiceOptions::new(config, dir.path(), tag);
        opts.up_args = up_args.iter().map(|a| a.to_string()).collect();
        let (services, pty) = ServiceSet::start_on_pty(&opts, Duration::from_secs(60), model_warm)
            .unwrap_or_else(|e| panic!("services did not start: {e}"));
        let mcu = TestMcu::new(&pty);
        Rig { services, mcu, dir, pty }
    }
}

/// A test MCU: writes messages into the pty, decodes what comes back.
pub struct TestMcu {
    link: Link,
    decoder: Decoder,
}

impl TestMcu {
    /// On `pty`.
    pub fn new(pty: &Pty) -> TestMcu {
        TestMcu { link: Link::open(pty).expect("pty link"), decoder: Decoder::new() }
    }

    /// Sends one message as a frame.
    pub fn send(&mut self, msg: &Message) {
        let f = encode_to_vec(msg).expect("encodes");
        self.link.write(&f).expect("pty write");
    }

    /// Sends raw bytes.
    pub fn send_raw(&mut self, bytes: &[u8]) {
        self.link.write(bytes).expect("pty write");
    }

    /// The final advice for a trigger within `timeout`: the first advice that
    /// is not a provisional (anytime) rules answer, with its arrival time, and
    /// the provisional one if one came first.
    pub fn final_advice(&mut self, timeout: Duration) -> Option<(Instant, Advice, Option<Advice>)> {
        let end = Instant::now() + timeout;
        let mut provisional = None;
        while let Some((t, a)) = self.advice(end.saturating_duration_since(Instant::now())) {
            if a.source == hybridnav_protocol::AdviceSource::Rules {
                provisional = Some(a);
            } else {
                return Some((t, a, provisional));
            }
        }
        None
    }

    /// The next advice frame within `timeout`, with its arrival time.
    pub fn advice(&mut self, timeout: Duration) -> Option<(Instant, Advice)> {
        let end = Instant::now() + timeout;
        while let Some((t, frame)) = self.link.recv(end.saturating_duration_since(Instant::now())) {
            for r in self.decoder.feed(&frame) {
                if let Ok(Message::Advice(a)) = r {
                    return Some((t, a));
                }
            }
        }
        None
    }
}
