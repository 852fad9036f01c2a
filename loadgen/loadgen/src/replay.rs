//! `loadgen replay`: a capture's MCU → Pi bytes written into a serial port with
//! their recorded timing (or faster), through the real services, with every
//! frame and every trigger accounted for.
//!
//! * `frames_sent`: valid frames written (garbage runs are written too, but not
//!   counted); `frames_ingested`: samples that reached the bus for them, counted
//!   by subscribing to `telemetry`, `trigger`, `outcome` and `mcu`;
//!   `decode_errors`: serial-ingress's bad-frame counters over the replay.
//! * Each Trigger written is matched with the Advice frame read back for it
//!   (round 0): `trigger_to_advice`; with anytime advice, the provisional
//!   rules answer is followed by a final one: `trigger_to_final`. Each frame written is matched with its
//!   sample on the bus: `ingress_hop`. `controller_step` times the firmware's
//!   `Controller::step` on this host, fed with the captured telemetry distances,
//!   by the CPU time of the calling thread: the services still run beside it
//!   and the host may take the core away mid-step, which the MCU never does.
//! * `--corrupt KIND=RATE,...` damages the wire on the way ([`crate::corrupt`]):
//!   the damage is counted by kind (`corrupted`), and serial-ingress must count
//!   at least `expected_bad_frames` bad frames.
//! * A broken budget, a frame that never reached the bus, a trigger without
//!   advice, a provisional answer without its final one, fewer bad frames
//!   counted than damaged, or a service restarted makes the run fail (exit
//!   status 1). A damaged capture file (truncated, a flipped byte, a chunk
//!   that fails its CRC) is replayed around the damage: every intact record,
//!   before and after it; `replay.capture_damaged` names the first damage and
//!   `replay.capture_damage` counts what it cost (regions, bytes skipped,
//!   chunks and orphaned messages dropped).

use crate::corrupt::{Corruption, Corruptor};
use crate::latency::{Budget, BudgetResult, Latencies, LatencySummary, check};
use crate::link::{advice_in, decode, frames};
use anyhow::Context;
use hybridnav_bus::{Bus, Subscriber, topic};
use hybridnav_capture::Direction;
use hybridnav_config::Config;
use hybridnav_firmware::dqn::{DEFAULT_BLOB, Mlp};
use hybridnav_firmware::{Controller, ControllerConfig, GoalFix, PolicyKind, Readings};
use hybridnav_harness::{Link, Monitor, Pty, ServiceOptions, ServiceSet};
use hybridnav_protocol::{AdviceSource, Decoder, Message, Policy};
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

/// What `loadgen replay` needs.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    /// The capture.
    pub file: PathBuf,
    /// A serial device whose other end runs the services (else loadgen starts them on a pty).
    pub port: Option<String>,
    /// Time scale: 1 = as recorded, 10 = ten times faster; `None` = as fast as possible.
    pub speed: Option<f64>,
    /// Budgets to check.
    pub budgets: Vec<Budget>,
    /// Config of the services (loadgen's own, or that of the ones behind `--port`).
    pub service_config: Config,
    /// Work directory of the services loadgen starts.
    pub work_dir: PathBuf,
    /// Damage the wire (`--corrupt`).
    pub corrupt: Option<Corruption>,
    /// `budgets` are the defaults, not the user's.
    pub default_budgets: bool,
    /// How long the services loadgen starts may take to be ready (model warm).
    pub ready_timeout: Duration,
}

/// How long a started service set may take to be ready by default: the model
/// loads and warms every prompt prefix in a few seconds on the VM or a Pi 5.
pub(crate) const READY_TIMEOUT: Duration = Duration::from_secs(120);

/// The replay report (JSON keys are a contract).
#[derive(Debug, Clone, Serialize)]
pub struct ReplayReport {
    /// Valid frames written.
    pub frames_sent: u64,
    /// Their samples seen on the bus.
    pub frames_ingested: u64,
    /// serial-ingress's bad-frame count over the replay.
    pub decode_errors: u64,
    /// Triggers written.
    pub triggers_sent: u64,
    /// Advice frames read back.
    pub advice_received: u64,
    /// Of which from the model.
    pub advice_llm: u64,
    /// Of which from the fallback.
    pub advice_fallback: u64,
    /// Of which provisional rules answers (anytime advice; each is followed by
    /// a final one, counted as llm or fallback).
    pub advice_rules: u64,
    /// Triggers never answered.
    pub unanswered_triggers: u64,
    /// Triggers answered provisionally whose final answer never came.
    pub finals_missing: u64,
    /// Damage done by `--corrupt`, by kind.
    pub corrupted: BTreeMap<&'static str, u64>,
    /// Of it, what serial-ingress must count as bad frames (at least).
    pub expected_bad_frames: u64,
    /// Services the supervisor restarted during the replay (must be 0).
    pub service_restarts: u64,
    /// Latency paths, µs.
    pub latency_us: BTreeMap<String, LatencySummary>,
    /// Budgets checked.
    pub budgets: Vec<BudgetResult>,
    /// Everything held.
    pub ok: bool,
    /// The capture, its metadata, and how fast it went.
    pub replay: BTreeMap<&'static str, serde_json::Value>,
}

/// A frame's identity on the bus: (topic, key).
pub(crate) type Key = (&'static str, u64);

fn key_of(m: &Message) -> Option<Key> {
    match m {
        Message::Telemetry(t) => Some(("telemetry", u64::from(t.seq))),
        Message::Trigger(t) => Some(("trigger", u64::from(t.id))),
        Message::Outcome(o) => Some(("outcome", u64::from(o.advice_id))),
        Message::Horizon(h) => Some(("horizon", u64::from(h.trigger_id))),
        Message::Hello(h) => Some(("mcu", h.uptime_ms)),
        Message::Heartbeat(h) => Some(("mcu", h.uptime_ms)),
        Message::Advice(_) => None,
    }
}

/// Subscribes to the MCU topics in a thread; reports each sample's key and arrival.
pub(crate) fn probe(cfg: Config, stop: Arc<AtomicBool>) -> anyhow::Result<Receiver<(Key, Instant)>> {
    let (tx, rx) = channel();
    let (ready_tx, ready_rx) = channel::<anyhow::Result<()>>();
    std::thread::Builder::new().name("bus-probe".into()).spawn(move || {
        let setup = || -> anyhow::Result<_> {
            let bus = Bus::open("loadgen-probe", &cfg.bus)?;
            let t: Subscriber<topic::Telemetry> = bus.subscriber()?;
            let g: Subscriber<topic::Trigger> = bus.subscriber()?;
            let o: Subscriber<topic::Outcome> = bus.subscriber()?;
            let h: Subscriber<topic::Horizon> = bus.subscriber()?;
            let m: Subscriber<topic::Mcu> = bus.subscriber()?;
            Ok((bus, t, g, o, h, m))
        };
        let (bus, t, g, o, h, m) = match setup() {
            Ok(x) => {
                let _ = ready_tx.send(Ok(()));
                x
            }
            Err(e) => {
                let _ = ready_tx.send(Err(e));
                return;
            }
        };
        let ws = match bus.waitset() {
            Ok(w) => w,
            Err(_) => return,
        };
        let _guards: Vec<_> = [t.listener(), g.listener(), o.listener(), h.listener(), m.listener()]
            .into_iter()
            .filter_map(|l| ws.attach_notification(l).ok())
            .collect();
        while !stop.load(Ordering::Relaxed) {
            let _ = ws.wait_and_process_once_with_timeout(
                |_| hybridnav_bus::CallbackProgression::Continue,
                Duration::from_millis(20),
            );
            let now = Instant::now();
            let _ = t.drain(|_, x| {
                let _ = tx.send((("telemetry", u64::from(x.seq)), now));
            });
            let _ = g.drain(|_, x| {
                let _ = tx.send((("trigger", u64::from(x.id)), now));
            });
            let _ = o.drain(|_, x| {
                let _ = tx.send((("outcome", u64::from(x.advice_id)), now));
            });
            let _ = h.drain(|_, x| {
                let _ = tx.send((("horizon", u64::from(x.trigger_id)), now));
            });
            let _ = m.drain(|_, x| {
                let _ = tx.send((("mcu", x.uptime_ms), now));
            });
        }
    })?;
    ready_rx.recv().context("bus probe thread died")??;
    Ok(rx)
}

/// Restarts of the four services, from the supervisor's heartbeat.
pub(crate) fn restarts(m: &Monitor) -> u64 {
    let c = m.counters("hybridnav");
    hybridnav_harness::SERVICES.iter().filter_map(|s| c.get(*s)).sum()
}

fn decode_errors(m: &Monitor) -> u64 {
    let c = m.counters("serial-ingress");
    ["err_cobs", "err_crc", "err_length", "err_version", "err_postcard"]
        .iter()
        .map(|k| c.get(*k).copied().unwrap_or(0))
        .sum()
}

/// The advice read back, matched to the triggers written.
#[derive(Default)]
pub(crate) struct Answers {
    decoder: Decoder,
    /// Triggers written and not answered yet: when.
    pub(crate) open: HashMap<u32, Instant>,
    /// Triggers answered provisionally (anytime) whose final answer is awaited.
    pub(crate) finals: HashMap<u32, Instant>,
    pub(crate) received: u64,
    pub(crate) llm: u64,
    pub(crate) fallback: u64,
    pub(crate) rules: u64,
}

impl Answers {
    fn written(&mut self, trigger_id: u32, at: Instant) {
        self.open.insert(trigger_id, at);
    }

    fn take(&mut self, link: &Link, lat: &mut Latencies) {
        while let Some((at, frame)) = link.try_recv() {
            let advice = advice_in(&mut self.decoder, &frame);
            for a in advice {
                self.received += 1;
                match a.source {
                    AdviceSource::Fallback => self.fallback += 1,
                    AdviceSource::Rules => self.rules += 1,
                    AdviceSource::Llm | AdviceSource::Correction => self.llm += 1,
                }
                if a.round != 0 {
                    continue;
                }
                if let Some(w) = self.open.remove(&a.trigger_id) {
                    lat.record("trigger_to_advice", at.saturating_duration_since(w));
                    if a.source == AdviceSource::Rules {
                        self.finals.insert(a.trigger_id, w);
                    }
                } else if a.source != AdviceSource::Rules
                    && let Some(w) = self.finals.remove(&a.trigger_id)
                {
                    lat.record("trigger_to_final", at.saturating_duration_since(w));
                }
            }
        }
    }

    fn waiting(&self) -> bool {
        !self.open.is_empty() || !self.finals.is_empty()
    }
}

/// The frames written, and their samples seen on the bus.
#[derive(Default)]
pub(crate) struct Ingestion {
    /// Last write time per key (for the hop) and how often each key was
    /// written (a key may repeat, e.g. two heartbeats of one uptime).
    written: HashMap<Key, (Instant, u64)>,
    seen: HashMap<Key, u64>,
    pub(crate) sent: u64,
}

impl Ingestion {
    fn written(&mut self, k: Key, at: Instant) {
        self.sent += 1;
        let e = self.written.entry(k).or_insert((at, 0));
        *e = (at, e.1 + 1);
    }

    fn take(&mut self, bus: &Receiver<(Key, Instant)>, lat: &mut Latencies) {
        while let Ok((k, at)) = bus.try_recv() {
            if let Some((w, _)) = self.written.get(&k) {
                lat.record("ingress_hop", at.saturating_duration_since(*w));
            }
            *self.seen.entry(k).or_default() += 1;
        }
    }

    pub(crate) fn ingested(&self) -> u64 {
        self.written.iter().map(|(k, (_, n))| (*n).min(self.seen.get(k).copied().unwrap_or(0))).sum()
    }
}

/// What the capture carried besides its frames.
pub(crate) struct Sent {
    pub(crate) triggers: u64,
    policy: Policy,
    distances: Vec<[u16; 3]>,
    seconds: f64,
}

/// Writes the capture's records with their timing (scaled by `speed`),
/// taking in answers and bus samples meanwhile.
#[allow(clippy::too_many_arguments)]
pub(crate) fn send_records(
    records: &[hybridnav_capture::Record],
    speed: Option<f64>,
    mut corrupt: Option<&mut Corruptor>,
    link: &mut Link,
    bus: &Receiver<(Key, Instant)>,
    ing: &mut Ingestion,
    answers: &mut Answers,
    lat: &mut Latencies,
) -> anyhow::Result<Sent> {
    let started = Instant::now();
    let t0 = records.first().map_or(0, |r| r.t_ns);
    let mut sent = Sent { triggers: 0, policy: Policy::QLearning, distances: Vec::new(), seconds: 0.0 };
    for r in records {
        if let Some(speed) = speed {
            let target = started + Duration::from_nanos(((r.t_ns.saturating_sub(t0)) as f64 / speed) as u64);
            while let Some(left) = target.checked_duration_since(Instant::now()) {
                ing.take(bus, lat);
                answers.take(link, lat);
                std::thread::sleep(left.min(Duration::from_millis(2)));
            }
        }
        let now = Instant::now();
        let damaged;
        let bytes = match corrupt.as_deref_mut() {
            Some(c) => {
                damaged = c.apply(&r.bytes);
                &damaged
            }
            None => &r.bytes,
        };
        link.write(bytes)?;
        for f in frames(bytes) {
            let Some(m) = decode(f) else { continue };
            let Some(k) = key_of(&m) else { continue };
            ing.written(k, now);
            match &m {
                Message::Trigger(t) => {
                    sent.triggers += 1;
                    answers.written(t.id, now);
                }
                Message::Hello(h) => sent.policy = h.policy,
                Message::Telemetry(t) => sent.distances.push(t.distances_mm),
                _ => {}
            }
        }
        ing.take(bus, lat);
        answers.take(link, lat);
    }
    sent.seconds = started.elapsed().as_secs_f64();
    Ok(sent)
}

/// Times the firmware core on this host, fed the captured distances.
fn time_controller(policy: Policy, distances: &[[u16; 3]], lat: &mut Latencies) -> anyhow::Result<()> {
    let mlp = Mlp::from_blob(DEFAULT_BLOB).map_err(|e| anyhow::anyhow!("{e}"))?;
    let kind = if policy == Policy::Dqn { PolicyKind::Dqn(mlp) } else { PolicyKind::QLearning };
    let mut ctl = Controller::new(ControllerConfig::default(), kind, 1);
    for (k, d) in distances.iter().enumerate() {
        let r =
            Readings { tof: [Ok(d[0]), Ok(d[1]), Ok(d[2])], goal: Some(GoalFix { bearing_rad: 0.0, distance_m: 5.0 }) };
        let t = crate::latency::thread_cpu_time()?;
        let _ = ctl.step(&r, k as u64 * 10_000);
        lat.record("controller_step", crate::latency::thread_cpu_time()?.saturating_sub(t));
    }
    Ok(())
}

/// The link to the services: those loadgen started on a pty (kept for as long
/// as this lives), or those behind an existing port.
pub(crate) struct Connected {
    /// The services loadgen started, if it did (bind it: dropping it stops them).
    pub(crate) _started: Option<(ServiceSet, Pty)>,
    /// The serial link.
    pub(crate) link: Link,
    /// The services' config.
    pub(crate) cfg: Config,
}

/// Opens `port`, or starts the service set on a fresh pty (model warm, within
/// `ready_timeout`).
pub(crate) fn connect(
    port: Option<&str>,
    service_config: &Config,
    work_dir: &Path,
    tag: &str,
    ready_timeout: Duration,
) -> anyhow::Result<Connected> {
    match port {
        Some(path) => Ok(Connected {
            _started: None,
            link: Link::open_port(path, service_config.serial.baud)?,
            cfg: service_config.clone(),
        }),
        None => {
            let opts = ServiceOptions::new(service_config.clone(), work_dir, tag);
            let (set, pty) = ServiceSet::start_on_pty(&opts, ready_timeout, true)?;
            let link = Link::open(&pty)?;
            let cfg = set.config.clone();
            Ok(Connected { _started: Some((set, pty)), link, cfg })
        }
    }
}

/// Waits for the last answers and bus samples: the advice deadline and a margin.
pub(crate) fn settle(
    cfg: &Config,
    link: &Link,
    bus: &Receiver<(Key, Instant)>,
    ing: &mut Ingestion,
    answers: &mut Answers,
    lat: &mut Latencies,
) {
    let end = Instant::now() + Duration::from_millis(cfg.prompt.deadline_ms + 1500);
    while Instant::now() < end && (answers.waiting() || ing.ingested() < ing.sent) {
        ing.take(bus, lat);
        answers.take(link, lat);
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// The budgets that apply: a default budget over triggers does not apply to
/// a capture that has none; one the user asked for does, and fails without
/// samples.
fn applicable_budgets(o: &ReplayOptions, triggers: u64) -> Vec<Budget> {
    o.budgets
        .iter()
        .filter(|b| !o.default_budgets || triggers > 0 || !b.name.starts_with("trigger_to"))
        .cloned()
        .collect()
}

/// The report's `replay` section: what was replayed (capture, its metadata
/// and damage, records, corruption asked for) and how fast it was sent.
fn replay_section(
    o: &ReplayOptions,
    cap: &hybridnav_capture::Capture,
    records: usize,
    sent: &Sent,
    frames_sent: u64,
) -> anyhow::Result<BTreeMap<&'static str, serde_json::Value>> {
    let mut replay = BTreeMap::new();
    replay.insert("capture", o.file.display().to_string().into());
    replay.insert("metadata", serde_json::to_value(&cap.metadata)?);
    replay.insert("records", records.into());
    replay.insert("speed", o.speed.map_or("max".into(), |s| s.into()));
    replay.insert("send_time_s", sent.seconds.into());
    let rate = if sent.seconds > 0.0 { frames_sent as f64 / sent.seconds } else { 0.0 };
    replay.insert("frame_rate_hz", rate.into());
    replay.insert("capture_damaged", cap.damaged.clone().map_or(serde_json::Value::Null, Into::into));
    replay.insert("capture_damage", serde_json::to_value(cap.damage)?);
    if let Some(c) = &o.corrupt {
        replay.insert("corrupt", serde_json::to_value(c)?);
    }
    Ok(replay)
}

/// Replays; returns the report (check `ok`).
pub fn run(o: &ReplayOptions) -> anyhow::Result<ReplayReport> {
    let cap = hybridnav_capture::read(&o.file).with_context(|| format!("cannot read capture {}", o.file.display()))?;
    let records: Vec<_> = cap.direction(Direction::McuToPi).cloned().collect();
    let Connected { _started, mut link, cfg } =
        connect(o.port.as_deref(), &o.service_config, &o.work_dir, "replay", o.ready_timeout)?;
    let stop = Arc::new(AtomicBool::new(false));
    let bus_rx = probe(cfg.clone(), stop.clone())?;
    let mut monitor = Monitor::new(&cfg, "loadgen-replay-monitor")?;
    monitor.poll(Duration::from_millis(2 * cfg.bus.heartbeat_ms))?;
    let errors_before = decode_errors(&monitor);
    let restarts_before = restarts(&monitor);
    let mut corruptor = o.corrupt.clone().map(Corruptor::new);

    let mut lat = Latencies::new();
    let mut ing = Ingestion::default();
    let mut answers = Answers::default();
    let sent =
        send_records(&records, o.speed, corruptor.as_mut(), &mut link, &bus_rx, &mut ing, &mut answers, &mut lat)?;
    settle(&cfg, &link, &bus_rx, &mut ing, &mut answers, &mut lat);
    stop.store(true, Ordering::Relaxed);
    monitor.poll(Duration::from_millis(2 * cfg.bus.heartbeat_ms))?;
    let errors = decode_errors(&monitor).saturating_sub(errors_before);
    let service_restarts = restarts(&monitor).saturating_sub(restarts_before);
    let expected_bad_frames = corruptor.as_ref().map_or(0, Corruptor::expected_bad_frames);
    time_controller(sent.policy, &sent.distances, &mut lat)?;

    let frames_ingested = ing.ingested();
    let budgets = check(&applicable_budgets(o, sent.triggers), &lat);
    let unanswered = answers.open.len() as u64;
    let finals_missing = answers.finals.len() as u64;
    let ok = budgets.iter().all(|b| b.ok)
        && frames_ingested == ing.sent
        && unanswered == 0
        && finals_missing == 0
        && errors >= expected_bad_frames
        && service_restarts == 0;
    let replay = replay_section(o, &cap, records.len(), &sent, ing.sent)?;
    Ok(ReplayReport {
        frames_sent: ing.sent,
        frames_ingested,
        decode_errors: errors,
        triggers_sent: sent.triggers,
        advice_received: answers.received,
        advice_llm: answers.llm,
        advice_fallback: answers.fallback,
        advice_rules: answers.rules,
        unanswered_triggers: unanswered,
        finals_missing,
        corrupted: corruptor.map(|c| c.counts).unwrap_or_default(),
        expected_bad_frames,
        service_restarts,
        latency_us: lat.summary(),
        budgets,
        ok,
        replay,
    })
}
