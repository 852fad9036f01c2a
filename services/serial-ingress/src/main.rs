//! # serial-ingress — the Pi's end of the UART
//!
//! Owns the serial port to the MCU. It opens the port (path and baud from
//! `[serial]`, `--port` overrides; raw 8N1, no flow control, exclusive), decodes
//! frames with the protocol's streaming decoder and publishes them on the bus
//! (Telemetry → `telemetry`, Trigger → `trigger`, Outcome → `outcome`,
//! Horizon → `horizon`, Hello/Heartbeat → `mcu`), and writes every Advice from the bus back as a frame.
//!
//! * **The port disappears** (USB-serial unplugged, pty closed: a read of 0 bytes
//!   or an I/O error): logged, then reopened with a backoff doubling from
//!   `reconnect_min_ms` to `reconnect_max_ms`; decoding resumes with a clean
//!   decoder. Advice that arrives meanwhile cannot be delivered and is counted
//!   (`advice_dropped`).
//! * **Bad bytes**: each failed frame is counted by kind (COBS, CRC, length,
//!   version, postcard) and logged at debug; a warning summarises them at most
//!   every 5 s. Decoding resynchronises at the next delimiter, so garbage never
//!   stops the frames after it.
//! * **Recording** (`--record FILE.mcap` or `serial.record`): both directions,
//!   frame by frame, with receive/send timestamps, in the capture format of
//!   `hybridnav-capture`.
//! * **Scheduling**: with `serial.realtime_priority` > 0 it runs under
//!   `SCHED_FIFO` (best effort), so a frame is read as soon as it arrives even
//!   with the model on every core; the heartbeat's `realtime_priority` says
//!   whether it got it.
//! * Counters go out in the service heartbeat every `bus.heartbeat_ms`.

use anyhow::Context;
use clap::Parser;
use hybridnav_bus::{
    Bus, BusAdvice, BusHorizon, BusMcuStatus, BusOutcome, BusTelemetry, BusTrigger, Publisher, Subscriber, now_ns,
    topic,
};
use hybridnav_capture::{CaptureWriter, Direction};
use hybridnav_config::Config;
use hybridnav_protocol::{Decoder, DecoderStats, Message, encode_to_vec};
use hybridnav_service::{Every, Health, init_logging, load_config, state};
use std::os::fd::{AsRawFd, RawFd};
use std::path::PathBuf;
use std::time::Duration;
use tokio::io::unix::AsyncFd;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::signal::unix::{SignalKind, signal};
use tokio::sync::mpsc;
use tokio_serial::SerialPortBuilderExt;
use tracing::{debug, error, info, warn};

/// Command line.
#[derive(Parser, Debug)]
#[command(version, about = "hybridnav serial-ingress: MCU UART <-> iceoryx2 bus")]
struct Cli {
    /// Configuration file (TOML); defaults apply without one.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Serial device, overriding `serial.port`.
    #[arg(long)]
    port: Option<String>,
    /// Record both directions to this MCAP capture, overriding `serial.record`.
    #[arg(long)]
    record: Option<PathBuf>,
}

/// Counters published in the heartbeat.
#[derive(Default, Debug)]
struct Counters {
    telemetry: u64,
    triggers: u64,
    outcomes: u64,
    horizons: u64,
    mcu: u64,
    unexpected: u64,
    advice_out: u64,
    advice_dropped: u64,
    reconnects: u64,
    bus_errors: u64,
    record_errors: u64,
}

struct Fd(RawFd);

impl AsRawFd for Fd {
    fn as_raw_fd(&self) -> RawFd {
        self.0
    }
}

struct Ingress {
    telemetry: Publisher<topic::Telemetry>,
    trigger: Publisher<topic::Trigger>,
    outcome: Publisher<topic::Outcome>,
    horizon: Publisher<topic::Horizon>,
    mcu: Publisher<topic::Mcu>,
    advice: Subscriber<topic::Advice>,
    health: Health,
    decoder: Decoder,
    recorder: Option<CaptureWriter>,
    record_buf: Vec<u8>,
    counters: Counters,
    warn_every: Every,
    reported: DecoderStats,
    connected: bool,
}

impl Ingress {
    /// The ingress's publishers and advice subscriber on `bus`, not connected
    /// to a port yet.
    fn new(bus: &Bus, cfg: &Config, recorder: Option<CaptureWriter>) -> anyhow::Result<Ingress> {
        Ok(Ingress {
            telemetry: bus.publisher()?,
            trigger: bus.publisher()?,
            outcome: bus.publisher()?,
            horizon: bus.publisher()?,
            mcu: bus.publisher()?,
            advice: bus.subscriber()?,
            health: Health::new(bus, "serial-ingress", Duration::from_millis(cfg.bus.heartbeat_ms))?,
            decoder: Decoder::new(),
            recorder,
            record_buf: Vec::new(),
            counters: Counters::default(),
            warn_every: Every::new(Duration::from_secs(5)),
            reported: DecoderStats::default(),
            connected: false,
        })
    }

    fn publish(&mut self, msg: Message, origin_ns: u64) {
        let c = &mut self.counters;
        let r = match &msg {
            Message::Telemetry(t) => {
                c.telemetry += 1;
                self.telemetry.publish(&BusTelemetry::from(t), origin_ns)
            }
            Message::Trigger(t) => {
                c.triggers += 1;
                debug!(id = t.id, situation = t.situation().name(), "trigger");
                self.trigger.publish(&BusTrigger::from(t), origin_ns)
            }
            Message::Outcome(o) => {
                c.outcomes += 1;
                self.outcome.publish(&BusOutcome::from(o), origin_ns)
            }
            Message::Horizon(h) => {
                c.horizons += 1;
                self.horizon.publish(&BusHorizon::from(h), origin_ns)
            }
            Message::Hello(h) => {
                c.mcu += 1;
                info!(boot_id = h.boot_id, policy = h.policy.name(), firmware = ?h.firmware, "MCU hello");
                self.mcu.publish(&BusMcuStatus::hello(h), origin_ns)
            }
            Message::Heartbeat(h) => {
                c.mcu += 1;
                self.mcu.publish(&BusMcuStatus::heartbeat(h), origin_ns)
            }
            Message::Advice(_) => {
                c.unexpected += 1;
                debug!("advice frame from the MCU side ignored");
                Ok(0)
            }
        };
        if let Err(e) = r {
            self.counters.bus_errors += 1;
            warn!(error = %e, kind = msg.kind(), "bus publish failed");
        }
    }

    fn record(&mut self, d: Direction, t_ns: u64, bytes: &[u8]) {
        if let Some(rec) = self.recorder.as_mut()
            && let Err(e) = rec.raw(d, t_ns, bytes)
        {
            self.counters.record_errors += 1;
            warn!(error = %e, "capture write failed; recording stops");
            self.recorder = None;
        }
    }

    fn record_decoded(&mut self, t_ns: u64, msg: &Message) {
        if let Some(rec) = self.recorder.as_mut()
            && rec.decoded(t_ns, msg).is_err()
        {
            self.counters.record_errors += 1;
        }
    }

    /// Handles bytes read from the port at `t_ns`.
    fn on_bytes(&mut self, chunk: &[u8], t_ns: u64) {
        if self.recorder.is_some() {
            for &b in chunk {
                self.record_buf.push(b);
                if b == 0 || self.record_buf.len() >= 4096 {
                    let frame = std::mem::take(&mut self.record_buf);
                    self.record(Direction::McuToPi, t_ns, &frame);
                }
            }
        }
        let mut msgs = Vec::new();
        for r in self.decoder.feed(chunk) {
            match r {
                Ok(m) => msgs.push(m),
                Err(e) => debug!(error = %e, "bad frame"),
            }
        }
        for m in msgs {
            self.record_decoded(t_ns, &m);
            self.publish(m, t_ns);
        }
        let st = *self.decoder.stats();
        if st.errors() != self.reported.errors() && self.warn_every.ready() {
            warn!(
                cobs = st.cobs_errors,
                crc = st.crc_errors,
                length = st.length_errors,
                version = st.version_errors,
                postcard = st.postcard_errors,
                bytes_discarded = st.bytes_discarded,
                "bad frames from the MCU (totals)"
            );
            self.reported = st;
        }
    }

    /// Drains advice from the bus into encoded frames.
    fn take_advice(&mut self) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        let mut bad = 0;
        let r = self.advice.drain(|_, a: &BusAdvice| match a.to_protocol() {
            Ok(p) => match encode_to_vec(&Message::Advice(p)) {
                Ok(f) => out.push(f),
                Err(_) => bad += 1,
            },
            Err(_) => bad += 1,
        });
        if let Err(e) = r {
            self.counters.bus_errors += 1;
            warn!(error = %e, "advice receive failed");
        }
        if bad > 0 {
            self.counters.bus_errors += bad;
            warn!(bad, "advice that does not encode was dropped");
        }
        out
    }

    fn beat(&mut self) {
        let st = *self.decoder.stats();
        let c = &self.counters;
        let undelivered = self.telemetry.undelivered()
            + self.trigger.undelivered()
            + self.outcome.undelivered()
            + self.horizon.undelivered()
            + self.mcu.undelivered();
        let counters = [
            ("bytes_in", st.bytes),
            ("frames", u64::from(st.frames)),
            ("err_cobs", u64::from(st.cobs_errors)),
            ("err_crc", u64::from(st.crc_errors)),
            ("err_length", u64::from(st.length_errors)),
            ("err_version", u64::from(st.version_errors)),
            ("err_postcard", u64::from(st.postcard_errors)),
            ("telemetry", c.telemetry),
            ("triggers", c.triggers),
            ("outcomes", c.outcomes),
            ("horizons", c.horizons),
            ("mcu", c.mcu + c.unexpected),
            ("advice_out", c.advice_out),
            ("advice_dropped", c.advice_dropped),
            ("reconnects", c.reconnects),
            ("bus_undelivered", undelivered),
            ("bus_lost", self.advice.lost() + c.bus_errors),
            ("realtime_priority", u64::from(hybridnav_service::realtime_priority())),
        ];
        let s = if self.connected { state::OK } else { state::DEGRADED };
        self.health.beat(s, &counters);
        if let Some(rec) = self.recorder.as_mut() {
            let _ = rec.flush();
        }
    }
}

/// Why serving the port, or waiting for it, ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Exit {
    /// The port went away (or is still away); reopen it.
    PortLost,
    /// A signal asked us to stop.
    Shutdown,
}

/// Waits `backoff` with the port down, still serving heartbeats, advice
/// (counted as dropped: it cannot be delivered) and signals. `Shutdown` if a
/// signal came, else `PortLost` (try the port again).
async fn wait_out_backoff(
    ing: &mut Ingress,
    backoff: Duration,
    advice_fd: &AsyncFd<Fd>,
    hb: &mut tokio::time::Interval,
    stop: &mut (impl std::future::Future<Output = ()> + Unpin),
) -> Exit {
    let sleep = tokio::time::sleep(backoff);
    tokio::pin!(sleep);
    loop {
        tokio::select! {
            _ = &mut sleep => return Exit::PortLost,
            _ = hb.tick() => ing.beat(),
            g = advice_fd.readable() => {
                if let Ok(mut g) = g {
                    g.clear_ready();
                }
                let n = ing.take_advice().len() as u64;
                if n > 0 {
                    ing.counters.advice_dropped += n;
                    warn!(n, "advice dropped: the port is down");
                }
            },
            _ = &mut *stop => return Exit::Shutdown,
        }
    }
}

async fn serve(
    ing: &mut Ingress,
    port: tokio_serial::SerialStream,
    advice_fd: &AsyncFd<Fd>,
    hb: &mut tokio::time::Interval,
    stop: &mut (impl std::future::Future<Output = ()> + Unpin),
) -> Exit {
    let (mut reader, mut writer) = tokio::io::split(port);
    let (tx, mut rx) = mpsc::channel::<Vec<u8>>(256);
    let (lost_tx, mut lost_rx) = mpsc::channel::<()>(1);
    let writer_task = tokio::spawn(async move {
        while let Some(frame) = rx.recv().await {
            if let Err(e) = writer.write_all(&frame).await {
                warn!(error = %e, "write to the port failed");
                let _ = lost_tx.try_send(());
                break;
            }
        }
    });
    let mut buf = vec![0u8; 4096];
    let exit = loop {
        tokio::select! {
            r = reader.read(&mut buf) => match r {
                Ok(0) => {
                    warn!("port closed (hangup)");
                    break Exit::PortLost;
                }
                Ok(n) => ing.on_bytes(&buf[..n], now_ns()),
                Err(e) => {
                    warn!(error = %e, "read from the port failed");
                    break Exit::PortLost;
                }
            },
            g = advice_fd.readable() => {
                if let Ok(mut g) = g {
                    g.clear_ready();
                }
                for frame in ing.take_advice() {
                    let t = now_ns();
                    match tx.try_send(frame.clone()) {
                        Ok(()) => {
                            ing.counters.advice_out += 1;
                            ing.record(Direction::PiToMcu, t, &frame);
                            // The decoded channel too, as for the MCU's frames.
                            let mut d: Decoder = Decoder::new();
                            if let Some(Ok(m)) = d.feed(&frame).next() {
                                ing.record_decoded(t, &m);
                            }
                        }
                        Err(_) => ing.counters.advice_dropped += 1,
                    }
                }
            },
            _ = lost_rx.recv() => break Exit::PortLost,
            _ = hb.tick() => ing.beat(),
            _ = &mut *stop => break Exit::Shutdown,
        }
    };
    writer_task.abort();
    exit
}

fn open_port(path: &str, baud: u32) -> tokio_serial::Result<tokio_serial::SerialStream> {
    tokio_serial::new(path, baud)
        .data_bits(tokio_serial::DataBits::Eight)
        .parity(tokio_serial::Parity::None)
        .stop_bits(tokio_serial::StopBits::One)
        .flow_control(tokio_serial::FlowControl::None)
        .exclusive(true)
        .open_native_async()
}

async fn run(cfg: Config, cli: Cli) -> anyhow::Result<()> {
    let path = cli.port.unwrap_or_else(|| cfg.serial.port.clone());
    let record = cli.record.or_else(|| (!cfg.serial.record.is_empty()).then(|| PathBuf::from(&cfg.serial.record)));
    let bus = Bus::open("serial-ingress", &cfg.bus).context("cannot join the bus")?;
    let recorder = match &record {
        Some(p) => Some(
            CaptureWriter::create(p, "serial-ingress", &[("port", path.clone())])
                .with_context(|| format!("cannot create capture {}", p.display()))?,
        ),
        None => None,
    };
    let mut ing = Ingress::new(&bus, &cfg, recorder)?;
    // SAFETY: the fd belongs to the advice listener, which `ing` keeps open and
    // unchanged until after `advice_fd` is dropped at the end of this function.
    let advice_fd = unsafe { AsyncFd::register_with_interest(Fd(ing.advice.raw_fd()), tokio::io::Interest::READABLE) }
        .map_err(|e| anyhow::anyhow!("cannot watch the advice listener: {e}"))?;
    let mut hb = tokio::time::interval(Duration::from_millis(cfg.bus.heartbeat_ms));
    hb.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut sigterm = signal(SignalKind::terminate()).context("SIGTERM handler")?;
    let mut sigint = signal(SignalKind::interrupt()).context("SIGINT handler")?;
    let mut stop = Box::pin(async move {
        tokio::select! {
            _ = sigterm.recv() => {},
            _ = sigint.recv() => {},
        }
    });
    let min = Duration::from_millis(cfg.serial.reconnect_min_ms);
    let max = Duration::from_millis(cfg.serial.reconnect_max_ms);
    let mut backoff = min;
    let mut failing_since_logged = false;
    info!(port = %path, baud = cfg.serial.baud, namespace = %cfg.bus.namespace, "serial-ingress starting");
    loop {
        match open_port(&path, cfg.serial.baud) {
            Ok(port) => {
                info!(port = %path, "port open");
                ing.connected = true;
                ing.decoder.reset();
                failing_since_logged = false;
                backoff = min;
                match serve(&mut ing, port, &advice_fd, &mut hb, &mut stop).await {
                    Exit::Shutdown => break,
                    Exit::PortLost => {
                        ing.connected = false;
                        ing.counters.reconnects += 1;
                    }
                }
            }
            Err(e) => {
                if !failing_since_logged {
                    warn!(port = %path, error = %e, "cannot open the port; retrying with backoff");
                    failing_since_logged = true;
                } else {
                    debug!(port = %path, error = %e, ?backoff, "port still unavailable");
                }
            }
        }
        if wait_out_backoff(&mut ing, backoff, &advice_fd, &mut hb, &mut stop).await == Exit::Shutdown {
            break;
        }
        backoff = (backoff * 2).min(max);
    }
    info!("serial-ingress stopping");
    ing.health.beat(state::STOPPING, &[]);
    if let Some(rec) = ing.recorder.take() {
        rec.finish().context("cannot finish the capture")?;
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    hybridnav_service::private_files();
    let cli = Cli::parse();
    let (cfg, source) = load_config(cli.config.as_deref())?;
    init_logging(&cfg.log, "serial-ingress");
    tracing::info!(config = %source, "configuration");
    // Before the runtime: the threads it starts inherit the policy.
    let priority = cfg.serial.realtime_priority;
    match hybridnav_service::realtime(priority) {
        Ok(()) if priority > 0 => info!(priority, "real-time scheduling (SCHED_FIFO)"),
        Ok(()) => {}
        Err(e) => warn!(priority, error = %e, "real-time scheduling refused; running with normal scheduling"),
    }
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().context("tokio runtime")?;
    let r = rt.block_on(run(cfg, cli));
    if let Err(e) = &r {
        error!(error = format!("{e:#}"), "serial-ingress failed");
    }
    r
}
