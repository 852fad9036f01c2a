//! # hybridnav-harness — the real service set, on demand
//!
//! Owns what `loadgen` and the end-to-end tests need to run the real services
//! against a virtual MCU: a pseudo-terminal pair ([`Pty`]) whose slave end
//! serial-ingress opens like a UART, a [`ServiceSet`] that writes an isolated
//! config (its own bus namespace and RAG store under a work directory), starts
//! `hybridnav up` on the pty, waits until every service's heartbeat is on the
//! bus, and stops it (SIGTERM, then SIGKILL) when dropped; and a [`Monitor`]
//! that reads the latest heartbeat counters of each service.

use hybridnav_bus::{Bus, BusHeartbeat, Subscriber, topic};
use hybridnav_config::Config;
use nix::fcntl::{FcntlArg, FdFlag, fcntl};
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use serialport::{SerialPort, TTYPort};
use std::collections::HashMap;
use std::fs::File;
use std::io::{Read, Write};
use std::os::fd::{AsRawFd, BorrowedFd};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::mpsc::{Receiver, channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The four services.
pub const SERVICES: [&str; 4] = ["serial-ingress", "prompt-builder", "llm-worker", "feedback-evaluator"];

/// Why the harness failed.
#[derive(Debug, thiserror::Error)]
pub enum HarnessError {
    /// The pseudo-terminal could not be created.
    #[error("pseudo-terminal: {0}")]
    Pty(#[from] serialport::Error),
    /// File or process I/O.
    #[error("{what}: {source}")]
    Io {
        /// What was attempted.
        what: String,
        /// The error.
        source: std::io::Error,
    },
    /// The config could not be written or read.
    #[error("config: {0}")]
    Config(String),
    /// The bus.
    #[error("bus: {0}")]
    Bus(#[from] hybridnav_bus::BusError),
    /// The services did not come up in time.
    #[error("services not ready after {waited:?}: missing {missing:?} (log: {log})\n{output}")]
    NotReady {
        /// How long we waited.
        waited: Duration,
        /// Who was missing.
        missing: Vec<String>,
        /// The supervisor's log file.
        log: String,
        /// What the log held then.
        output: String,
    },
    /// An existing serial port could not be opened.
    #[error("cannot open {path}: {source}")]
    Port {
        /// The port's path.
        path: String,
        /// The error.
        source: serialport::Error,
    },
}

fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> HarnessError {
    let what = what.into();
    move |source| HarnessError::Io { what, source }
}

/// A pseudo-terminal pair: the master is the virtual MCU's end, the slave's
/// path is what serial-ingress opens.
pub struct Pty {
    master: TTYPort,
    // Kept open so the master never reads EIO while serial-ingress reopens the
    // slave (a pty master reads EIO once no slave fd is open).
    _slave: TTYPort,
    path: String,
}

impl Pty {
    /// A new pair. Both fds are close-on-exec: a service started later must not
    /// inherit the master, or closing it here would not hang the line up.
    pub fn new() -> Result<Pty, HarnessError> {
        let (master, slave) = TTYPort::pair()?;
        for fd in [master.as_raw_fd(), slave.as_raw_fd()] {
            // SAFETY: both fds are open and owned by the ports alive here.
            let fd = unsafe { BorrowedFd::borrow_raw(fd) };
            fcntl(fd, FcntlArg::F_SETFD(FdFlag::FD_CLOEXEC))
                .map_err(|e| HarnessError::Io { what: "set close-on-exec".into(), source: e.into() })?;
        }
        let path = slave.name().ok_or_else(|| HarnessError::Config("pty without a slave name".into()))?;
        Ok(Pty { master, _slave: slave, path })
    }

    /// The slave's path (`/dev/pts/N`).
    pub fn path(&self) -> &str {
        &self.path
    }

    /// Another handle on the master, e.g. for a reader thread; reads time out
    /// after `timeout`.
    pub fn master(&self, timeout: Duration) -> Result<TTYPort, HarnessError> {
        let mut m = self.master.try_clone_native()?;
        m.set_timeout(timeout)?;
        Ok(m)
    }
}

/// The directory of the workspace's binaries: next to the running executable,
/// or its parent when that is cargo's `deps/` (test binaries).
pub fn default_bin_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap_or_default();
    let dir = exe.parent().map(Path::to_path_buf).unwrap_or_default();
    if dir.file_name().is_some_and(|n| n == "deps") { dir.parent().map(Path::to_path_buf).unwrap_or(dir) } else { dir }
}

/// A bus namespace no other run uses (pid + counter + tag).
pub fn unique_namespace(tag: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    let tag: String = tag.chars().filter(|c| c.is_ascii_alphanumeric() || *c == '-').take(24).collect();
    format!("{tag}-{}-{}", std::process::id(), N.fetch_add(1, Ordering::Relaxed))
}

/// How to run a service set.
#[derive(Debug, Clone)]
pub struct ServiceOptions {
    /// The config to start from (its namespace and RAG path are replaced).
    pub config: Config,
    /// Where the config, the RAG store and the log go.
    pub work_dir: PathBuf,
    /// Where the binaries are.
    pub bin_dir: PathBuf,
    /// A tag for the namespace.
    pub tag: String,
    /// More arguments of `hybridnav up` (e.g. `--viz`).
    pub up_args: Vec<String>,
}

impl ServiceOptions {
    /// Defaults: the given config, binaries next to this executable.
    pub fn new(config: Config, work_dir: impl Into<PathBuf>, tag: &str) -> Self {
        Self { config, work_dir: work_dir.into(), bin_dir: default_bin_dir(), tag: tag.into(), up_args: Vec::new() }
    }
}

/// A running `hybridnav up`; stopped when dropped.
pub struct ServiceSet {
    child: Option<Child>,
    /// The config the services run with.
    pub config: Config,
    /// Its file.
    pub config_path: PathBuf,
    /// The supervisor's log (stdout and stderr of all services).
    pub log_path: PathBuf,
    bin_dir: PathBuf,
    port: String,
    up_args: Vec<String>,
}

impl ServiceSet {
    /// Writes the isolated config and starts the supervisor on `port`.
    pub fn start(opts: &ServiceOptions, port: &str) -> Result<ServiceSet, HarnessError> {
        std::fs::create_dir_all(&opts.work_dir).map_err(io(format!("create {}", opts.work_dir.display())))?;
        let mut cfg = opts.config.clone();
        cfg.bus.namespace = unique_namespace(&opts.tag);
        if cfg.rag.path == Config::default().rag.path {
            cfg.rag.path = opts.work_dir.join("rag.sqlite").display().to_string();
        }
        let config_path = opts.work_dir.join("hybridnav.toml");
        let text = toml::to_string(&cfg).map_err(|e| HarnessError::Config(e.to_string()))?;
        std::fs::write(&config_path, text).map_err(io(format!("write {}", config_path.display())))?;
        let log_path = opts.work_dir.join("services.log");
        let mut set = ServiceSet {
            child: None,
            config: cfg,
            config_path,
            log_path,
            bin_dir: opts.bin_dir.clone(),
            port: port.to_string(),
            up_args: opts.up_args.clone(),
        };
        set.spawn()?;
        Ok(set)
    }

    /// Starts the services on a fresh pseudo-terminal and waits until they
    /// are ready (see [`ServiceSet::wait_ready`]); the pty must live as long
    /// as the set.
    pub fn start_on_pty(
        opts: &ServiceOptions,
        ready_timeout: Duration,
        model_warm: bool,
    ) -> Result<(ServiceSet, Pty), HarnessError> {
        let pty = Pty::new()?;
        let set = ServiceSet::start(opts, pty.path())?;
        set.wait_ready(ready_timeout, model_warm)?;
        Ok((set, pty))
    }

    fn spawn(&mut self) -> Result<(), HarnessError> {
        let log = File::options()
            .create(true)
            .append(true)
            .open(&self.log_path)
            .map_err(io(format!("open {}", self.log_path.display())))?;
        let err = log.try_clone().map_err(io("clone log"))?;
        let exe = self.bin_dir.join("hybridnav");
        let mut cmd = Command::new(&exe);
        cmd.arg("--config")
            .arg(&self.config_path)
            .args(["up", "--port", &self.port])
            .args(&self.up_args)
            .stdin(Stdio::null())
            .stdout(log)
            .stderr(err);
        let child = dies_with_this_thread(&mut cmd).spawn().map_err(io(format!("start {}", exe.display())))?;
        self.child = Some(child);
        Ok(())
    }

    /// The supervisor's pid.
    pub fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(Child::id)
    }

    /// Waits until every service has published a heartbeat, and — when
    /// `model_warm` — until the llm-worker has loaded its model and warmed every
    /// prompt prefix (or reports that it runs without a model).
    pub fn wait_ready(&self, timeout: Duration, model_warm: bool) -> Result<(), HarnessError> {
        let mut m = Monitor::new(&self.config, "harness-ready")?;
        let started = Instant::now();
        let warm_needed = hybridnav_service_prefixes();
        loop {
            m.poll(Duration::from_millis(100))?;
            let mut missing: Vec<String> =
                SERVICES.iter().filter(|s| !m.latest.contains_key(**s)).map(|s| s.to_string()).collect();
            if missing.is_empty() && model_warm {
                let c = m.counters("llm-worker");
                let no_model = c.get("model_state") == Some(&2);
                let warm = c.get("warm_prefixes").copied().unwrap_or(0) >= warm_needed;
                if !(warm || no_model) {
                    missing.push("llm-worker warm-up".into());
                }
            }
            if missing.is_empty() {
                return Ok(());
            }
            if started.elapsed() > timeout {
                return Err(HarnessError::NotReady {
                    waited: started.elapsed(),
                    missing,
                    log: self.log_path.display().to_string(),
                    output: self.log(),
                });
            }
        }
    }

    /// Stops the supervisor (SIGTERM; SIGKILL after `timeout`); returns whether
    /// it exited on its own.
    pub fn stop(&mut self, timeout: Duration) -> bool {
        let Some(mut c) = self.child.take() else { return true };
        let _ = kill(Pid::from_raw(c.id() as i32), Signal::SIGTERM);
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if let Ok(Some(_)) = c.try_wait() {
                return true;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = c.kill();
        let _ = c.wait();
        false
    }

    /// Starts the supervisor again after [`ServiceSet::stop`], same config and port.
    pub fn restart(&mut self) -> Result<(), HarnessError> {
        if self.child.is_none() {
            self.spawn()?;
        }
        Ok(())
    }

    /// The log so far.
    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.log_path).unwrap_or_default()
    }
}

/// Makes the process `cmd` starts receive SIGTERM when the thread that
/// starts it ends (`PR_SET_PDEATHSIG`), so that a loadgen killed before its
/// `Drop` runs leaves no service set behind. One did, once: its supervisor
/// kept restarting a serial-ingress that reopened its old pty path, which the
/// kernel gave to the next run, and took that run's link away from its own
/// services. The thread, not the process: a `ServiceSet` is started and
/// dropped by the thread that owns it.
fn dies_with_this_thread(cmd: &mut Command) -> &mut Command {
    use std::os::unix::process::CommandExt;
    let parent = nix::unistd::getpid();
    // SAFETY: between fork and exec the closure makes two system calls
    // (prctl, getppid), both async-signal-safe, and allocates nothing.
    unsafe {
        cmd.pre_exec(move || {
            nix::sys::prctl::set_pdeathsig(Signal::SIGTERM)?;
            // The parent may have died before the call: then no signal comes.
            if nix::unistd::getppid() != parent {
                return Err(std::io::Error::other("the parent exited before the child started"));
            }
            Ok(())
        })
    }
}

impl Drop for ServiceSet {
    fn drop(&mut self) {
        self.stop(Duration::from_secs(5));
    }
}

/// How many prompt prefixes the llm-worker warms (every situation × policy ×
/// first/correction it can be asked).
fn hybridnav_service_prefixes() -> u64 {
    hybridnav_advice::prefixes().len() as u64
}

/// The virtual MCU's end of the serial link: writes bytes into the pty master,
/// and a reader thread splits what comes back into frames (delimiter
/// included), each with its arrival time.
pub struct Link {
    writer: TTYPort,
    frames: Receiver<(Instant, Vec<u8>)>,
    stop: Arc<AtomicBool>,
    reader: Option<JoinHandle<()>>,
}

impl Link {
    /// Opens the link on `pty`.
    pub fn open(pty: &Pty) -> Result<Link, HarnessError> {
        Link::from_port(pty.master(Duration::from_secs(1))?)
    }

    /// Opens the serial device at `path` (e.g. one end of a null-modem pair
    /// whose other end runs the services) at `baud`.
    pub fn open_port(path: &str, baud: u32) -> Result<Link, HarnessError> {
        let port = serialport::new(path, baud)
            .timeout(Duration::from_millis(20))
            .open_native()
            .map_err(|source| HarnessError::Port { path: path.to_string(), source })?;
        Link::from_port(port)
    }

    /// A link over any serial port (e.g. one end of a null-modem pair whose other
    /// end runs the services).
    pub fn from_port(mut writer: TTYPort) -> Result<Link, HarnessError> {
        writer.set_timeout(Duration::from_secs(1))?;
        let mut reader = writer.try_clone_native()?;
        reader.set_timeout(Duration::from_millis(20))?;
        let (tx, frames) = channel();
        let stop = Arc::new(AtomicBool::new(false));
        let stop2 = stop.clone();
        let handle = std::thread::Builder::new()
            .name("pty-reader".into())
            .spawn(move || {
                let mut buf = [0u8; 4096];
                let mut frame = Vec::new();
                while !stop2.load(Ordering::Relaxed) {
                    match reader.read(&mut buf) {
                        Ok(0) => std::thread::sleep(Duration::from_millis(5)),
                        Ok(n) => {
                            let now = Instant::now();
                            for &b in &buf[..n] {
                                frame.push(b);
                                if b == 0 && tx.send((now, std::mem::take(&mut frame))).is_err() {
                                    return;
                                }
                            }
                        }
                        Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                        // EIO: no slave open right now (serial-ingress restarting).
                        Err(_) => std::thread::sleep(Duration::from_millis(5)),
                    }
                }
            })
            .map_err(io("start the pty reader"))?;
        Ok(Link { writer, frames, stop, reader: Some(handle) })
    }

    /// Writes bytes to serial-ingress.
    pub fn write(&mut self, bytes: &[u8]) -> Result<(), HarnessError> {
        self.writer.write_all(bytes).map_err(io("write to the pty"))
    }

    /// The next frame from serial-ingress, waiting up to `timeout`.
    pub fn recv(&self, timeout: Duration) -> Option<(Instant, Vec<u8>)> {
        self.frames.recv_timeout(timeout).ok()
    }

    /// The next frame, if one is waiting.
    pub fn try_recv(&self) -> Option<(Instant, Vec<u8>)> {
        self.frames.try_recv().ok()
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.reader.take() {
            let _ = h.join();
        }
    }
}

/// Reads the services' heartbeats.
pub struct Monitor {
    _bus: Bus,
    heartbeats: Subscriber<topic::Heartbeat>,
    /// The latest heartbeat of each service, by name.
    pub latest: HashMap<String, BusHeartbeat>,
}

impl Monitor {
    /// A monitor on the bus of `cfg`; `node` names it.
    pub fn new(cfg: &Config, node: &str) -> Result<Monitor, HarnessError> {
        let bus = Bus::open(node, &cfg.bus)?;
        let heartbeats = bus.subscriber::<topic::Heartbeat>()?;
        Ok(Monitor { _bus: bus, heartbeats, latest: HashMap::new() })
    }

    /// Takes in the heartbeats that arrive during `wait`.
    pub fn poll(&mut self, wait: Duration) -> Result<(), HarnessError> {
        let end = Instant::now() + wait;
        let latest = &mut self.latest;
        loop {
            let left = end.saturating_duration_since(Instant::now());
            self.heartbeats.wait_and_drain(left, |_, h| {
                if h.state != hybridnav_service::state::STOPPING {
                    latest.insert(h.service().to_string(), *h);
                }
            })?;
            if Instant::now() >= end {
                return Ok(());
            }
        }
    }

    /// Polls until every service in `names` has been heard from, or `timeout`;
    /// returns whether all were.
    pub fn wait_for_all(&mut self, names: &[&str], timeout: Duration) -> Result<bool, HarnessError> {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if names.iter().all(|n| self.latest.contains_key(*n)) {
                return Ok(true);
            }
            self.poll(Duration::from_millis(100))?;
        }
        Ok(names.iter().all(|n| self.latest.contains_key(*n)))
    }

    /// The latest counters of a service.
    pub fn counters(&self, service: &str) -> HashMap<String, u64> {
        self.latest
            .get(service)
            .map(|h| h.counters().iter().map(|c| (c.name().to_string(), c.value)).collect())
            .unwrap_or_default()
    }

    /// Polls until `cond` holds on the counters of `service`, or `timeout`.
    pub fn wait_for(
        &mut self,
        service: &str,
        timeout: Duration,
        mut cond: impl FnMut(&HashMap<String, u64>) -> bool,
    ) -> Result<bool, HarnessError> {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            self.poll(Duration::from_millis(100))?;
            if cond(&self.counters(service)) {
                return Ok(true);
            }
        }
        Ok(false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::process::ExitStatusExt;

    /// What PR_SET_PDEATHSIG promises, on a `sleep` started from a thread
    /// that ends at once: the process gets SIGTERM (bounded wait, so a
    /// missing signal fails the test instead of hanging it).
    #[test]
    fn a_started_process_ends_with_the_thread_that_started_it() {
        let mut child = std::thread::spawn(|| {
            let mut c = Command::new("sleep");
            c.arg("30");
            dies_with_this_thread(&mut c).spawn().unwrap()
        })
        .join()
        .unwrap();
        let end = Instant::now() + Duration::from_secs(10);
        let status = loop {
            if let Some(s) = child.try_wait().unwrap() {
                break Some(s);
            }
            if Instant::now() > end {
                break None;
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let _ = child.kill();
        let _ = child.wait();
        assert_eq!(status.and_then(|s| s.signal()), Some(Signal::SIGTERM as i32), "{status:?}");
    }
}
