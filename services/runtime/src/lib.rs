//! # hybridnav-service — what every Pi service does the same way
//!
//! Owns the common runtime of `serial-ingress`, `prompt-builder`, `llm-worker`,
//! `feedback-evaluator` and the `hybridnav` supervisor: loading the one config
//! file, `tracing` logs (level from `RUST_LOG`, default `info`; text or JSON per
//! `log.format`), SIGINT/SIGTERM turning into a shutdown flag, and the periodic
//! heartbeat that `hybridnav status` reads.

use anyhow::Context;
use hybridnav_bus::{Bus, BusHeartbeat, Publisher, topic};
use hybridnav_config::{Config, LogConfig, LogFormat};
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Finds and loads the config as users expect — `--config`, then
/// `HYBRIDNAV_CONFIG`, then `/etc/hybridnav/hybridnav.toml`, then the defaults
/// ([`Config::discover`]) — naming the file in errors; returns where it came
/// from, for the start-up log.
pub fn load_config(path: Option<&Path>) -> anyhow::Result<(Config, hybridnav_config::Source)> {
    Config::discover(path).context("configuration refused")
}

/// Makes every file this process creates private to its user (umask 0077):
/// the RAG store, captures, logs. iceoryx2's own files are owner-only already;
/// under systemd the units set `UMask=0077` too. Called first by every binary.
pub fn private_files() {
    nix::sys::stat::umask(nix::sys::stat::Mode::from_bits_truncate(0o077));
}

/// Installs the `tracing` subscriber: `RUST_LOG` filter (default `info`), text or
/// JSON lines on stderr, each line tagged with the service name. Under systemd
/// (`JOURNAL_STREAM` set: stderr is the journal) events go to journald natively
/// instead, with their level as the journal priority (ERROR → 3, WARN → 4,
/// INFO → 6, DEBUG/TRACE → 7) and `SYSLOG_IDENTIFIER=hybridnav-<service>`, so
/// `journalctl -p warning` works; if the journal socket cannot be opened, the
/// text or JSON lines on stderr are kept.
pub fn init_logging(cfg: &LogConfig, service: &'static str) {
    use tracing_subscriber::EnvFilter;
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    if std::env::var_os("JOURNAL_STREAM").is_some() {
        match tracing_journald::layer() {
            Ok(journal) => {
                let journal = journal.with_syslog_identifier(format!("hybridnav-{service}"));
                let _ = tracing_subscriber::registry().with(filter).with(journal).try_init();
                tracing::debug!(service, "logging to the journal");
                return;
            }
            Err(e) => eprintln!("{service}: journald unavailable ({e}); logging to stderr"),
        }
    }
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_target(false);
    // A second init (tests calling main twice) is harmless: keep the first.
    let _ = match cfg.format {
        LogFormat::Json => builder.json().flatten_event(true).try_init(),
        LogFormat::Text => builder.with_ansi(false).try_init(),
    };
    tracing::debug!(service, "logging initialised");
}

/// A flag raised by SIGINT or SIGTERM.
#[derive(Clone)]
pub struct Shutdown {
    flag: Arc<AtomicBool>,
}

impl Shutdown {
    /// Registers the handlers.
    pub fn install() -> anyhow::Result<Shutdown> {
        let flag = Arc::new(AtomicBool::new(false));
        for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
            signal_hook::flag::register(sig, flag.clone()).context("cannot install the signal handler")?;
        }
        Ok(Shutdown { flag })
    }

    /// Whether a signal asked the process to stop.
    pub fn requested(&self) -> bool {
        self.flag.load(Ordering::SeqCst)
    }

    /// Asks to stop (as a signal would).
    pub fn request(&self) {
        self.flag.store(true, Ordering::SeqCst);
    }
}

/// Heartbeat state values.
pub mod state {
    /// Working.
    pub const OK: u8 = 0;
    /// Working with a handicap (port down, no model, store failing…).
    pub const DEGRADED: u8 = 1;
    /// Shutting down.
    pub const STOPPING: u8 = 2;
}

/// Publishes this service's heartbeat every period.
pub struct Health {
    service: &'static str,
    started: Instant,
    period: Duration,
    last: Option<Instant>,
    publisher: Publisher<topic::Heartbeat>,
}

impl Health {
    /// A heartbeat publisher for `service` on `bus`.
    pub fn new(bus: &Bus, service: &'static str, period: Duration) -> anyhow::Result<Health> {
        let publisher = bus.publisher::<topic::Heartbeat>().context("heartbeat publisher")?;
        Ok(Health { service, started: Instant::now(), period, last: None, publisher })
    }

    /// Whether a heartbeat is due.
    pub fn due(&self) -> bool {
        self.last.is_none_or(|t| t.elapsed() >= self.period)
    }

    /// Time until the next heartbeat is due.
    pub fn until_due(&self) -> Duration {
        self.last.map_or(Duration::ZERO, |t| self.period.saturating_sub(t.elapsed()))
    }

    /// Publishes a heartbeat now; the process's resident memory (`rss_kb`) is
    /// added to `counters` unless they already carry it.
    pub fn beat(&mut self, state: u8, counters: &[(&str, u64)]) {
        let mut all = counters.to_vec();
        if !all.iter().any(|(k, _)| *k == "rss_kb") {
            all.push(("rss_kb", rss_kb()));
        }
        // More would be cut off the heartbeat unseen (a programming error).
        debug_assert!(all.len() <= hybridnav_bus::MAX_COUNTERS, "{}: {} counters", self.service, all.len());
        let hb = BusHeartbeat::new(self.service, self.started.elapsed().as_millis() as u64, state, &all);
        if let Err(e) = self.publisher.publish(&hb, 0) {
            tracing::warn!(error = %e, "heartbeat not published");
        }
        systemd_notify(self.last.is_none(), state);
        self.last = Some(Instant::now());
    }

    /// Publishes a heartbeat if one is due.
    pub fn tick(&mut self, state: u8, counters: &[(&str, u64)]) {
        if self.due() {
            self.beat(state, counters);
        }
    }
}

/// Under systemd (`Type=notify`, `NOTIFY_SOCKET` set) every heartbeat is also
/// a watchdog ping (`WATCHDOG=1`, so `WatchdogSec` restarts a service whose
/// main loop hangs) and the first one says `READY=1`; a stopping service says
/// `STOPPING=1`. Without systemd this does nothing.
fn systemd_notify(first: bool, state: u8) {
    use sd_notify::NotifyState;
    if std::env::var_os("NOTIFY_SOCKET").is_none() {
        return;
    }
    let mut states = vec![NotifyState::Watchdog];
    if first {
        states.push(NotifyState::Ready);
    }
    if state == crate::state::STOPPING {
        states.push(NotifyState::Stopping);
    }
    if let Err(e) = sd_notify::notify(false, &states) {
        tracing::warn!(error = %e, "systemd notification failed");
    }
}

/// Lets something happen at most once per period (rate-limited logging).
pub struct Every {
    period: Duration,
    last: Option<Instant>,
}

impl Every {
    /// At most once per `period`.
    pub fn new(period: Duration) -> Every {
        Every { period, last: None }
    }

    /// True at most once per period.
    pub fn ready(&mut self) -> bool {
        if self.last.is_none_or(|t| t.elapsed() >= self.period) {
            self.last = Some(Instant::now());
            true
        } else {
            false
        }
    }
}

/// Puts the calling thread — and the threads it starts afterwards — under
/// the real-time `SCHED_FIFO` policy at `priority` (1–99; 0 leaves the
/// scheduling alone). A woken FIFO thread preempts every normal one, so a
/// short I/O hop is not kept waiting behind a busy core (serial-ingress:
/// docs/benchmarks.md *The serial hop under load*). Needs `CAP_SYS_NICE` or an
/// `RLIMIT_RTPRIO` of at least `priority` (the unit's `LimitRTPRIO=`).
///
/// nix wraps no `sched_setscheduler`, hence the one `libc` call.
///
/// # Errors
/// The OS error (`EPERM` without the right, `EINVAL` for a bad priority).
pub fn realtime(priority: u8) -> std::io::Result<()> {
    if priority == 0 {
        return Ok(());
    }
    let param = libc::sched_param { sched_priority: i32::from(priority) };
    // SAFETY: `param` is a valid, initialised sched_param that outlives the
    // call; pid 0 is the calling thread. The call reads nothing else.
    let r = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if r == 0 { Ok(()) } else { Err(std::io::Error::last_os_error()) }
}

/// The calling thread's `SCHED_FIFO` priority, 0 when it runs under another
/// policy (for the heartbeat).
pub fn realtime_priority() -> u8 {
    // SAFETY: plain queries of the calling thread (pid 0); `param` is written
    // by the kernel before it is read.
    unsafe {
        if libc::sched_getscheduler(0) != libc::SCHED_FIFO {
            return 0;
        }
        let mut param = libc::sched_param { sched_priority: 0 };
        if libc::sched_getparam(0, &mut param) != 0 {
            return 0;
        }
        u8::try_from(param.sched_priority).unwrap_or(0)
    }
}

/// Has the allocator serve every block of `bytes` or more with a mapping of
/// its own, given back to the OS when the block is freed. Returns whether the
/// allocator took the setting (only glibc's has it; elsewhere: false).
///
/// glibc does this by default, but raises the threshold (up to 32 MiB) each
/// time such a block is freed; from then on multi-megabyte blocks come from
/// the heap, and the holes they leave stay resident. The llm-worker takes and
/// frees KV snapshots of 3–10 MB on every prefix switch: with the moving
/// threshold its RSS swung between 273 and 295 MB over a 5-minute soak, with
/// it fixed at 1 MiB it stayed at 257–264 MB (docs/benchmarks.md *Soak*).
///
/// Call it before the process starts any thread: glibc's `mallopt` is
/// MT-unsafe (it changes settings other threads' allocations read unlocked).
///
/// The one `libc` call: no crate wraps glibc's `mallopt`.
pub fn map_large_blocks(bytes: usize) -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        let Ok(bytes) = libc::c_int::try_from(bytes) else { return false };
        // SAFETY: mallopt only sets an allocator parameter and reads no memory
        // of ours; called, as documented, before other threads allocate.
        unsafe { libc::mallopt(libc::M_MMAP_THRESHOLD, bytes) == 1 }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        let _ = bytes;
        false
    }
}

/// Resident memory of this process in KiB (`memory-stats`: VmRSS on Linux),
/// 0 when unknown.
pub fn rss_kb() -> u64 {
    memory_stats::memory_stats().map_or(0, |m| m.physical_mem as u64 / 1024)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn realtime_scheduling_is_taken_where_permitted_and_reported() {
        // In a thread of its own: the policy must not leak into other tests.
        std::thread::spawn(|| {
            assert_eq!(realtime_priority(), 0);
            realtime(0).unwrap();
            assert_eq!(realtime_priority(), 0, "priority 0 changed the policy");
            match realtime(7) {
                Ok(()) => assert_eq!(realtime_priority(), 7),
                // Not permitted here (no CAP_SYS_NICE, RLIMIT_RTPRIO 0): the
                // error says so and nothing changed.
                Err(e) => {
                    assert_eq!(e.raw_os_error(), Some(libc::EPERM), "{e}");
                    assert_eq!(realtime_priority(), 0);
                }
            }
            assert!(realtime(100).is_err(), "priority 100 is out of SCHED_FIFO's range");
        })
        .join()
        .unwrap();
    }

    #[test]
    fn resident_memory_is_read_and_follows_what_the_process_touches() {
        let before = rss_kb();
        assert!(before > 0, "no RSS read");
        // 64 MiB, every page written: resident now.
        let mut big = vec![0u8; 64 << 20];
        for i in (0..big.len()).step_by(4096) {
            big[i] = 1;
        }
        let after = rss_kb();
        assert!(after >= before + 32 * 1024, "{before} KiB -> {after} KiB");
        std::hint::black_box(&big);
    }
}
