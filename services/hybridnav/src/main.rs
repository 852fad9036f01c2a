//! # hybridnav — the supervisor of the Pi's service set
//!
//! `hybridnav up [--config FILE] [--port PATH]` starts `serial-ingress`,
//! `prompt-builder`, `llm-worker` and `feedback-evaluator` as child processes
//! (found next to this binary, or in `supervisor.bin_dir`), passing the config
//! file on and `--port` to serial-ingress. A child that dies is restarted after
//! a delay that doubles from `restart_min_ms` to `restart_max_ms` (back to the
//! minimum once it has run `stable_after_ms`); every death and restart is
//! logged. A child that is alive but **hung** — its heartbeats stopped for
//! `supervisor.hang_timeout_ms` (a SIGSTOP, a stuck main loop) — is killed
//! (SIGKILL) and restarted like a dead one, so a hang is restarted within
//! `hang_timeout_ms` + the restart delay. A child gets `startup_grace_ms`
//! before its first heartbeat counts as missing. SIGINT/SIGTERM stop all children: SIGTERM first, SIGKILL after
//! `stop_timeout_ms`.
//!
//! `hybridnav up --viz [--viz-bind HOST:PORT]` also runs the live view,
//! `hybridnav-viz` (the bus over Foxglove's WebSocket protocol, default
//! 127.0.0.1:8765), supervised the same way; `hybridnav viz [--bind
//! HOST:PORT]` runs it alone. `status` lists it when it beats, and does not
//! grade on it.
//!
//! `hybridnav status [--config FILE] [--json]` listens to the `heartbeat` topic
//! and prints each service's health, its named counters and the MCU's last
//! Hello/Heartbeat (text, or one JSON object). Exit status: 0 healthy, 1 down
//! (one of the four missing or stopping), 2 degraded (all four up, but one
//! reports degraded or no MCU was seen). Under systemd (see `deploy/`) each
//! service has its own unit and the supervisor is not used; `status` works
//! either way.
//!
//! `hybridnav config check FILE` validates a config file and names the file,
//! line and key of the problem. Every binary finds its config as users expect:
//! `--config`, then `HYBRIDNAV_CONFIG`, then `/etc/hybridnav/hybridnav.toml`,
//! then the defaults, and logs which it used.

use anyhow::Context;
use clap::{Parser, Subcommand};
use hybridnav_bus::{Bus, BusHeartbeat, BusMcuStatus, Subscriber, topic};
use hybridnav_config::Config;
use hybridnav_service::{Health, Shutdown, init_logging, load_config, state};
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};
use tracing::{error, info, warn};

/// The service set, in start order.
pub const SERVICES: [&str; 4] = ["serial-ingress", "prompt-builder", "llm-worker", "feedback-evaluator"];

/// Command line.
#[derive(Parser, Debug)]
#[command(version, about = "hybridnav supervisor: run and watch the Pi service set")]
struct Cli {
    /// Configuration file (TOML), passed on to every service.
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Start the four services and keep them running.
    Up {
        /// Serial device for serial-ingress, overriding `serial.port`.
        #[arg(long)]
        port: Option<String>,
        /// Also run the live view (`hybridnav-viz`, Foxglove's WebSocket
        /// protocol), supervised like the services.
        #[arg(long)]
        viz: bool,
        /// Where the live view serves, HOST:PORT.
        #[arg(long, default_value = VIZ_BIND)]
        viz_bind: String,
        /// A map (YAML) for the live view to serve (a simulation's).
        #[arg(long)]
        viz_map: Option<PathBuf>,
    },
    /// Run the live view alone (`hybridnav-viz` from this binary's folder):
    /// the bus over Foxglove's WebSocket protocol.
    Viz {
        /// Where to serve, HOST:PORT (0.0.0.0:8765 to let another machine connect).
        #[arg(long, default_value = VIZ_BIND)]
        bind: String,
        /// A map (YAML) to serve as `/sim/map`.
        #[arg(long)]
        map: Option<PathBuf>,
    },
    /// Print each service's health from its heartbeats on the bus.
    Status {
        /// How long to listen, ms (at least one heartbeat period).
        #[arg(long, default_value_t = 2500)]
        wait_ms: u64,
        /// One JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Configuration tools.
    Config {
        #[command(subcommand)]
        what: ConfigCmd,
    },
}

#[derive(Subcommand, Debug)]
enum ConfigCmd {
    /// Validate a config file: every problem with its file, line and key.
    Check {
        /// The file.
        file: PathBuf,
    },
}

/// The live view's process, and where it serves by default (Foxglove's port).
const VIZ: &str = "hybridnav-viz";
const VIZ_BIND: &str = "127.0.0.1:8765";

/// `hybridnav status` exit codes.
const EXIT_DOWN: i32 = 1;
const EXIT_DEGRADED: i32 = 2;

/// The names of [`BusMcuStatus::counters`], in `McuCounters` field order.
const MCU_COUNTERS: [&str; 8] = [
    "rx_frames",
    "rx_errors",
    "advice_applied",
    "advice_refused",
    "advice_ignored",
    "telemetry_skipped",
    "sensor_faults",
    "safe_stop_steps",
];

struct Managed {
    name: &'static str,
    args: Vec<String>,
    child: Option<Child>,
    started: Instant,
    restart_at: Option<Instant>,
    delay: Duration,
    restarts: u64,
    /// Its last heartbeat (from its current process).
    last_beat: Option<Instant>,
    hangs: u64,
    /// The current process was killed as hung and has not been reaped yet:
    /// it is not counted or killed again.
    killed: bool,
}

impl Managed {
    /// Whether the running child has stopped beating: no heartbeat for
    /// `timeout` (counted from the start plus `grace` before the first one).
    fn hung(&self, timeout: Duration, grace: Duration, now: Instant) -> bool {
        if self.child.is_none() || self.killed || timeout.is_zero() {
            return false;
        }
        match self.last_beat {
            Some(t) => now.saturating_duration_since(t) > timeout,
            None => now.saturating_duration_since(self.started) > grace + timeout,
        }
    }
}

fn bin_dir(cfg: &Config) -> anyhow::Result<PathBuf> {
    if !cfg.supervisor.bin_dir.is_empty() {
        return Ok(PathBuf::from(&cfg.supervisor.bin_dir));
    }
    let exe = std::env::current_exe().context("cannot locate the hybridnav binary")?;
    exe.parent().map(Path::to_path_buf).context("the hybridnav binary has no directory")
}

fn spawn(dir: &Path, m: &mut Managed) {
    let path = dir.join(m.name);
    match Command::new(&path).args(&m.args).spawn() {
        Ok(c) => {
            info!(service = m.name, pid = c.id(), "started");
            m.child = Some(c);
            m.started = Instant::now();
            m.restart_at = None;
            m.last_beat = None;
            m.killed = false;
        }
        Err(e) => {
            error!(service = m.name, path = %path.display(), error = %e, "cannot start; retrying");
            m.restart_at = Some(Instant::now() + m.delay);
        }
    }
}

/// The live view's arguments under `hybridnav up --viz`: where it serves and the map.
struct VizArgs {
    bind: String,
    map: Option<PathBuf>,
}

/// When a service counts as hung, and how soon a dead one is started again
/// (`[supervisor]`).
struct RestartPolicy {
    /// No heartbeat for this long: hung (0: never).
    hang: Duration,
    /// Extra time before a fresh process's first heartbeat.
    grace: Duration,
    /// The first restart delay.
    min: Duration,
    /// The most the delay doubles to while a service keeps dying early.
    max: Duration,
    /// A process that ran this long restarts after `min` again.
    stable: Duration,
}

impl RestartPolicy {
    fn of(cfg: &Config) -> RestartPolicy {
        let ms = Duration::from_millis;
        let s = &cfg.supervisor;
        RestartPolicy {
            hang: ms(s.hang_timeout_ms),
            grace: ms(s.startup_grace_ms),
            min: ms(s.restart_min_ms),
            max: ms(s.restart_max_ms),
            stable: ms(s.stable_after_ms),
        }
    }
}

impl Managed {
    /// A service not started yet, with its command line.
    fn new(
        name: &'static str,
        config: Option<&Path>,
        port: Option<&str>,
        viz: Option<&VizArgs>,
        delay: Duration,
    ) -> Managed {
        let mut args = Vec::new();
        if let Some(c) = config {
            args.extend(["--config".to_string(), c.display().to_string()]);
        }
        if name == "serial-ingress"
            && let Some(p) = port
        {
            args.extend(["--port".to_string(), p.to_string()]);
        }
        if name == VIZ
            && let Some(b) = viz
        {
            args.extend(["--bind".to_string(), b.bind.clone()]);
            if let Some(m) = &b.map {
                args.extend(["--map".to_string(), m.display().to_string()]);
            }
        }
        Managed {
            name,
            args,
            child: None,
            started: Instant::now(),
            restart_at: None,
            delay,
            restarts: 0,
            last_beat: None,
            hangs: 0,
            killed: false,
        }
    }

    /// One supervision round for this service: kills it if it hung, reaps
    /// it if it died (doubling the restart delay unless it ran `stable`),
    /// and starts it again once the delay has passed.
    fn tend(&mut self, dir: &Path, policy: &RestartPolicy, now: Instant) {
        if self.hung(policy.hang, policy.grace, now)
            && let Some(c) = self.child.as_mut()
        {
            self.hangs += 1;
            self.killed = true;
            warn!(
                service = self.name,
                pid = c.id(),
                silent_ms = policy.hang.as_millis() as u64,
                "service hung (no heartbeats); killing it"
            );
            let _ = c.kill();
        }
        if let Some(c) = self.child.as_mut() {
            match c.try_wait() {
                Ok(Some(status)) => {
                    let ran = self.started.elapsed();
                    self.delay = if ran >= policy.stable { policy.min } else { (self.delay * 2).min(policy.max) };
                    warn!(service = self.name, %status, ran_ms = ran.as_millis() as u64, restart_in_ms = self.delay.as_millis() as u64, "service died");
                    self.child = None;
                    self.restart_at = Some(Instant::now() + self.delay);
                }
                Ok(None) => {}
                Err(e) => warn!(service = self.name, error = %e, "cannot poll child"),
            }
        }
        if self.child.is_none() && self.restart_at.is_some_and(|t| Instant::now() >= t) {
            self.restarts += 1;
            spawn(dir, self);
        }
    }
}

/// Notes the heartbeats of the set's current processes (one from a process
/// that was replaced does not count).
fn note_heartbeats(beats: &Subscriber<topic::Heartbeat>, set: &mut [Managed], now: Instant) {
    let _ = beats.drain(|_, h| {
        if let Some(m) = set.iter_mut().find(|m| m.name == h.service())
            && m.child.as_ref().is_some_and(|c| c.id() == h.pid)
        {
            m.last_beat = Some(now);
        }
    });
}

/// The supervisor's heartbeat counters: restarts by service (what `loadgen
/// replay` sums), and hangs killed.
fn supervisor_counters(set: &[Managed]) -> Vec<(&'static str, u64)> {
    let mut counters: Vec<(&str, u64)> = set.iter().map(|m| (m.name, m.restarts)).collect();
    counters.push(("hangs", set.iter().map(|m| m.hangs).sum()));
    counters
}

/// Asks every running service to stop (SIGTERM), waits up to `timeout` for
/// them, kills what is still running, and reaps all.
fn stop_all(set: &mut [Managed], timeout: Duration) {
    for m in set.iter() {
        if let Some(c) = &m.child {
            let _ = kill(Pid::from_raw(c.id() as i32), Signal::SIGTERM);
        }
    }
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline
        && set.iter_mut().any(|m| m.child.as_mut().is_some_and(|c| matches!(c.try_wait(), Ok(None))))
    {
        std::thread::sleep(Duration::from_millis(20));
    }
    for m in set.iter_mut() {
        if let Some(c) = m.child.as_mut() {
            if matches!(c.try_wait(), Ok(None)) {
                warn!(service = m.name, "did not stop in time; killing");
                let _ = c.kill();
            }
            let _ = c.wait();
        }
    }
}

fn up(cfg: &Config, config: Option<&Path>, port: Option<String>, viz: Option<VizArgs>) -> anyhow::Result<()> {
    let shutdown = Shutdown::install()?;
    let dir = bin_dir(cfg)?;
    let bus = Bus::open("hybridnav", &cfg.bus).context("cannot join the bus")?;
    let mut health = Health::new(&bus, "hybridnav", Duration::from_millis(cfg.bus.heartbeat_ms))?;
    let beats: Subscriber<topic::Heartbeat> = bus.subscriber()?;
    let policy = RestartPolicy::of(cfg);
    let mut set: Vec<Managed> = SERVICES
        .iter()
        .chain(viz.is_some().then_some(&VIZ))
        .map(|name| Managed::new(name, config, port.as_deref(), viz.as_ref(), policy.min))
        .collect();
    info!(bin_dir = %dir.display(), namespace = %cfg.bus.namespace, "hybridnav up");
    for m in &mut set {
        spawn(&dir, m);
    }
    while !shutdown.requested() {
        std::thread::sleep(Duration::from_millis(50));
        let now = Instant::now();
        note_heartbeats(&beats, &mut set, now);
        for m in &mut set {
            m.tend(&dir, &policy, now);
        }
        if health.due() {
            health.beat(state::OK, &supervisor_counters(&set));
        }
    }
    info!("stopping the service set");
    health.beat(state::STOPPING, &[]);
    stop_all(&mut set, Duration::from_millis(cfg.supervisor.stop_timeout_ms));
    info!("all services stopped");
    Ok(())
}

/// What `hybridnav status` saw.
struct Seen {
    services: BTreeMap<String, BusHeartbeat>,
    mcu: Option<BusMcuStatus>,
}

fn listen(cfg: &Config, wait: Duration) -> anyhow::Result<Seen> {
    let bus = Bus::open("hybridnav-status", &cfg.bus).context("cannot join the bus")?;
    let hb: Subscriber<topic::Heartbeat> = bus.subscriber()?;
    let mcu: Subscriber<topic::Mcu> = bus.subscriber()?;
    let mut services: BTreeMap<String, BusHeartbeat> = BTreeMap::new();
    let mut last_mcu: Option<BusMcuStatus> = None;
    let end = Instant::now() + wait;
    while Instant::now() < end {
        let left = end.saturating_duration_since(Instant::now()).min(Duration::from_millis(100));
        hb.wait_and_drain(left, |_, h| {
            let keep = services.get(h.service()).is_none_or(|old| h.uptime_ms >= old.uptime_ms || h.pid != old.pid);
            if keep {
                services.insert(h.service().to_string(), *h);
            }
        })?;
        mcu.drain(|_, m| last_mcu = Some(*m))?;
    }
    Ok(Seen { services, mcu: last_mcu })
}

fn state_name(s: u8) -> &'static str {
    match s {
        state::OK => "ok",
        state::DEGRADED => "degraded",
        _ => "stopping",
    }
}

/// 0 healthy, [`EXIT_DOWN`], or [`EXIT_DEGRADED`] (see the crate docs).
fn grade(seen: &Seen) -> i32 {
    let down = SERVICES.iter().any(|n| seen.services.get(*n).is_none_or(|h| h.state == state::STOPPING));
    let degraded = SERVICES.iter().any(|n| seen.services.get(*n).is_some_and(|h| h.state == state::DEGRADED));
    if down {
        EXIT_DOWN
    } else if degraded || seen.mcu.is_none() {
        EXIT_DEGRADED
    } else {
        0
    }
}

fn status_json(cfg: &Config, seen: &Seen, code: i32) -> serde_json::Value {
    let services: serde_json::Map<String, serde_json::Value> = SERVICES
        .iter()
        .copied()
        .chain(["hybridnav", VIZ])
        .filter_map(|n| {
            let h = seen.services.get(n)?;
            let counters: serde_json::Map<String, serde_json::Value> =
                h.counters().iter().map(|c| (c.name().to_string(), c.value.into())).collect();
            Some((
                n.to_string(),
                serde_json::json!({"state": state_name(h.state), "pid": h.pid, "uptime_ms": h.uptime_ms, "counters": counters}),
            ))
        })
        .collect();
    let mcu = seen.mcu.map(|m| {
        let counters: serde_json::Map<String, serde_json::Value> =
            MCU_COUNTERS.iter().zip(m.counters).map(|(k, v)| (k.to_string(), v.into())).collect();
        serde_json::json!({
            "firmware": format!("{}.{}.{}", m.firmware[0], m.firmware[1], m.firmware[2]),
            "uptime_ms": m.uptime_ms,
            "counters": counters,
        })
    });
    let health = match code {
        0 => "healthy",
        EXIT_DEGRADED => "degraded",
        _ => "down",
    };
    let missing: Vec<&str> = SERVICES.iter().copied().filter(|n| !seen.services.contains_key(*n)).collect();
    serde_json::json!({
        "namespace": cfg.bus.namespace,
        "health": health,
        "services": services,
        "missing": missing,
        "mcu": mcu,
    })
}

fn status_text(cfg: &Config, seen: &Seen) {
    println!("namespace {}", cfg.bus.namespace);
    let mut t = comfy_table::Table::new();
    t.load_preset(comfy_table::presets::NOTHING).set_header(["service", "state", "pid", "uptime_s", "counters"]);
    for c in [2, 3] {
        if let Some(col) = t.column_mut(c) {
            col.set_cell_alignment(comfy_table::CellAlignment::Right);
        }
    }
    for name in SERVICES.iter().copied().chain(["hybridnav", VIZ]) {
        match seen.services.get(name) {
            Some(h) => {
                let c: Vec<String> = h.counters().iter().map(|c| format!("{}={}", c.name(), c.value)).collect();
                t.add_row([
                    name.to_string(),
                    state_name(h.state).to_string(),
                    h.pid.to_string(),
                    format!("{:.1}", h.uptime_ms as f64 / 1000.0),
                    c.join(" "),
                ]);
            }
            None if name == "hybridnav" || name == VIZ => {}
            None => {
                t.add_row([name, "missing"]);
            }
        }
    }
    println!("{t}");
    match seen.mcu {
        Some(m) => {
            let c: Vec<String> = MCU_COUNTERS.iter().zip(m.counters).map(|(k, v)| format!("{k}={v}")).collect();
            println!(
                "mcu: firmware {}.{}.{} uptime {:.1} s {}",
                m.firmware[0],
                m.firmware[1],
                m.firmware[2],
                m.uptime_ms as f64 / 1000.0,
                c.join(" ")
            );
        }
        None => println!("mcu: no hello or heartbeat seen"),
    }
}

fn main() -> anyhow::Result<()> {
    hybridnav_service::private_files();
    let cli = Cli::parse();
    if let Cmd::Config { what: ConfigCmd::Check { file } } = &cli.command {
        return match Config::check_file(file) {
            Ok(_) => {
                println!("{}: ok", file.display());
                Ok(())
            }
            Err(e) => {
                eprintln!("{e}");
                std::process::exit(EXIT_DOWN)
            }
        };
    }
    let (cfg, source) = load_config(cli.config.as_deref())?;
    init_logging(&cfg.log, "hybridnav");
    match cli.command {
        Cmd::Up { port, viz, viz_bind, viz_map } => {
            info!(config = %source, "configuration");
            up(&cfg, cli.config.as_deref(), port, viz.then_some(VizArgs { bind: viz_bind, map: viz_map }))
        }
        Cmd::Viz { bind, map } => {
            use std::os::unix::process::CommandExt;
            let exe = bin_dir(&cfg)?.join(VIZ);
            let mut cmd = Command::new(&exe);
            if let Some(c) = &cli.config {
                cmd.arg("--config").arg(c);
            }
            cmd.args(["--bind", &bind]);
            if let Some(m) = &map {
                cmd.arg("--map").arg(m);
            }
            let e = cmd.exec();
            Err(anyhow::Error::new(e).context(format!("cannot run {}", exe.display())))
        }
        Cmd::Status { wait_ms, json } => {
            let seen = listen(&cfg, Duration::from_millis(wait_ms))?;
            let code = grade(&seen);
            if json {
                println!("{}", status_json(&cfg, &seen, code));
            } else {
                println!("config {source}");
                status_text(&cfg, &seen);
            }
            std::process::exit(code)
        }
        Cmd::Config { .. } => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hung_child_is_counted_once_until_it_is_replaced() {
        let child = Command::new("sleep").arg("5").spawn().expect("the test needs `sleep`");
        let long_ago = Instant::now().checked_sub(Duration::from_secs(3)).unwrap_or_else(Instant::now);
        let mut m = Managed {
            name: "prompt-builder",
            args: Vec::new(),
            child: Some(child),
            started: long_ago,
            restart_at: None,
            delay: Duration::from_millis(100),
            restarts: 0,
            last_beat: Some(long_ago),
            hangs: 0,
            killed: false,
        };
        let (timeout, grace) = (Duration::from_secs(1), Duration::ZERO);
        assert!(m.hung(timeout, grace, Instant::now()), "silent for 3 s with a 1 s timeout");
        // Killed but not reaped yet (a stopped process dies a little later):
        // not hung again, so not counted or killed twice.
        m.killed = true;
        assert!(!m.hung(timeout, grace, Instant::now()));
        if let Some(c) = m.child.as_mut() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}
