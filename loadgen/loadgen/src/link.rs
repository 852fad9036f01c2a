//! The virtual MCU's serial link to the real services, and the capture recorder.
//!
//! ## Charging LLM latency in simulated time
//!
//! Without `--realtime` the world runs as fast as it can, yet an advice must
//! take effect in simulated time exactly as long after its trigger as it took
//! in wall time. Every frame that asks for an answer opens a *pending window*:
//! a Trigger (answered by round-0 advice) and a Horizon whose label condemns
//! an advice the evaluator corrects, while correction rounds remain
//! (answered by a correction; `hybridnav_advice::wants_correction`). While a
//! window is open the simulation may not run past `T + (now − W)` — the trigger's
//! simulated time `T` plus the wall time elapsed since it was written at `W` —
//! so it waits when it gets there. When the advice arrives, `L = arrival − W`,
//! and it is handed to the controller at simulated time `T + L`. A window
//! closes without an answer after `window` of wall time (the advice, if it
//! still comes, is applied at once and counted `late`).
//!
//! **A latency floor** (`--latency-floor-ms`, default 0): an answer that
//! took less than the floor is charged the floor instead, so answers that do
//! not wait for the model (the rules' ~1 ms through the services) land on
//! the same simulated step in every cell and every run, and two cells differ
//! only where their answers differ in content or take longer than the floor
//! (a model's). What the histograms record stays the measured latency.
//!
//! **Anytime advice.** A provisional advice (source `rules`) answers the window
//! and opens a second one for the same trigger and round, which the final
//! advice answers: both are charged from the trigger (`trigger_to_advice` for
//! the first answer, `trigger_to_final` for the final one), and neither is late.

use crate::decisions::Decisions;
use crate::latency::Latencies;
use anyhow::Context;
use hybridnav_bus::{BusSimPose, Publisher, Subscriber, topic};
use hybridnav_capture::foxglove as fg;
use hybridnav_capture::{CaptureWriter, Direction};
use hybridnav_config::{FeedbackConfig, Labels};
use hybridnav_firmware::controller::Reading;
use hybridnav_harness::Link;
use hybridnav_protocol::{AdviceSource, Decoder, Message};
use hybridnav_sim::movers::Mover;
use hybridnav_sim::sensors::BEAM_MOUNT_RAD;
use hybridnav_sim::{OccupancyGrid, Pose};
use std::collections::{HashMap, VecDeque};
use std::path::Path;
use std::time::{Duration, Instant};

/// Splits concatenated frames (each ending with 0x00) into frames.
pub fn frames(bytes: &[u8]) -> impl Iterator<Item = &[u8]> {
    bytes.split_inclusive(|b| *b == 0).filter(|f| !f.is_empty())
}

/// The Advice messages among the frames in `bytes`, fed through `rx` (which
/// keeps a frame split across reads).
pub fn advice_in(rx: &mut Decoder, bytes: &[u8]) -> Vec<hybridnav_protocol::Advice> {
    rx.feed(bytes)
        .filter_map(|r| match r {
            Ok(Message::Advice(a)) => Some(a),
            _ => None,
        })
        .collect()
}

/// Decodes a single wire frame (delimiter included), if it is one.
pub fn decode(frame: &[u8]) -> Option<Message> {
    let mut d: Decoder = Decoder::new();
    d.feed(frame).find_map(Result::ok)
}

/// The simulated robot as the live view's bus topic carries it.
pub fn sim_pose(t_ns: u64, pose: Pose, tof: &[Reading; 3], movers: &[Mover]) -> BusSimPose {
    let mut p = BusSimPose {
        t_ns,
        pose: [pose.x, pose.y, pose.theta],
        ranges_mm: tof.each_ref().map(|r| r.as_ref().map_or(0, |mm| *mm)),
        n_movers: movers.len().min(hybridnav_bus::MAX_SIM_MOVERS) as u8,
        side_rad: BEAM_MOUNT_RAD[1] as f32,
        ..BusSimPose::default()
    };
    for (slot, m) in p.movers.iter_mut().zip(movers) {
        let (at, v) = (m.position(), m.velocity());
        *slot = [at.x as f32, at.y as f32, v.y.atan2(v.x) as f32];
    }
    p
}

/// The Foxglove messages of a [`BusSimPose`] at `t_ns` (the capture's and the
/// live view's).
pub fn robot_of(p: &BusSimPose, t_ns: u64) -> anyhow::Result<Vec<fg::Encoded>> {
    let pose = (p.pose[0], p.pose[1], p.pose[2]);
    Ok(fg::robot_view(t_ns, pose, p.ranges_m(), f64::from(p.side_rad), &p.movers())?)
}

/// The map as the Foxglove grid of `/sim/map`.
pub fn map_of(grid: &OccupancyGrid, t_ns: u64) -> anyhow::Result<fg::Encoded> {
    let o = grid.origin();
    let cells = grid.occupancy_bytes();
    Ok(fg::map_view(t_ns, (o.x, o.y), grid.resolution(), grid.width() as u32, &cells)?)
}

/// Records the link into an MCAP capture; timestamps are simulated time since
/// `epoch_ns` (so a capture replays with the robot's real timing).
pub struct Recorder {
    writer: CaptureWriter,
    epoch_ns: u64,
}

impl Recorder {
    /// Creates the capture.
    pub fn create(path: &Path, meta: &[(&str, String)]) -> anyhow::Result<Recorder> {
        let writer = CaptureWriter::create(path, "loadgen sim", meta)
            .with_context(|| format!("cannot create capture {}", path.display()))?;
        Ok(Recorder { writer, epoch_ns: hybridnav_capture::now_ns() })
    }

    /// Attaches the map the run drives on: its YAML, the image it names, and
    /// the files beside the YAML with its stem (the start/goal file).
    pub fn attach_map(&mut self, yaml: &Path) -> anyhow::Result<()> {
        let dir = yaml.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
        let meta =
            hybridnav_sim::map::MapMeta::load(yaml).with_context(|| format!("cannot read {}", yaml.display()))?;
        let mut files =
            vec![yaml.to_path_buf(), if meta.image.is_relative() { dir.join(&meta.image) } else { meta.image }];
        let siblings = std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))?;
        files.extend(siblings.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.file_stem() == yaml.file_stem()));
        files.sort();
        files.dedup();
        for f in files {
            let media_type = match f.extension().and_then(|e| e.to_str()) {
                Some("yaml") => "application/yaml",
                Some("pgm") => "image/x-portable-graymap",
                Some("png") => "image/png",
                _ => "text/plain",
            };
            let data = std::fs::read(&f).with_context(|| format!("cannot read {}", f.display()))?;
            let name = f.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            self.writer.attach(&name, media_type, self.epoch_ns, data)?;
        }
        Ok(())
    }

    /// Records the map as a Foxglove grid (`/sim/map`, frame `map`: 0 free,
    /// 100 occupied, 50 unknown per cell), at the start of the recording.
    pub fn map(&mut self, grid: &OccupancyGrid) -> anyhow::Result<()> {
        let e = map_of(grid, self.epoch_ns)?;
        self.writer.encoded(self.epoch_ns, &e)?;
        Ok(())
    }

    /// Records where the robot is and what its sensors read at simulated time
    /// `sim_us` ([`fg::robot_view`]: pose, tf, the beams, the movers).
    pub fn robot(&mut self, sim_us: u64, view: &BusSimPose) -> anyhow::Result<()> {
        let t = self.t_ns(sim_us);
        for e in robot_of(view, t)? {
            self.writer.encoded(t, &e)?;
        }
        Ok(())
    }

    /// Records an event of the run (a trigger, an advice applied, the end of
    /// an episode) as a Foxglove log line on `/sim/events`.
    pub fn event(&mut self, sim_us: u64, level: fg::Level, message: String) -> anyhow::Result<()> {
        let t = self.t_ns(sim_us);
        let e = fg::encode("/sim/events", &fg::Log::new(t, level, "loadgen sim", message))?;
        self.writer.encoded(t, &e)?;
        Ok(())
    }

    /// The recording's time of simulated time `sim_us`, ns since the Unix epoch.
    pub fn t_ns(&self, sim_us: u64) -> u64 {
        self.epoch_ns + sim_us * 1000
    }

    /// Records bytes at simulated time `sim_us`, frame by frame.
    pub fn record(&mut self, d: Direction, sim_us: u64, bytes: &[u8]) -> anyhow::Result<()> {
        let t = self.t_ns(sim_us);
        for f in frames(bytes) {
            self.writer.raw(d, t, f)?;
            if let Some(m) = decode(f) {
                self.writer.decoded(t, &m)?;
            }
        }
        Ok(())
    }

    /// Writes the footer.
    pub fn finish(self) -> anyhow::Result<()> {
        self.writer.finish()?;
        Ok(())
    }
}

struct Pending {
    trigger_id: u32,
    round: u8,
    sim_us: u64,
    wall: Instant,
    /// A provisional advice came; the final one is awaited.
    awaiting_final: bool,
}

/// What crossed the link.
#[derive(Debug, Default, Clone, Copy, serde::Serialize)]
pub struct LinkStats {
    /// MCU frames written.
    pub frames_sent: u64,
    /// Triggers written.
    pub triggers: u64,
    /// Advice received.
    pub advice: u64,
    /// Of which from the model (first answers and corrections).
    pub llm: u64,
    /// Of which from the fallback.
    pub fallback: u64,
    /// Of which provisional rules answers (anytime advice).
    pub rules: u64,
    /// Of which corrections.
    pub corrections: u64,
    /// Advice that arrived after its window closed (or matched nothing).
    pub late: u64,
    /// Windows that closed without an answer.
    pub unanswered: u64,
    /// Garbage bytes injected.
    pub garbage_bytes: u64,
}

/// The virtual MCU's end of the link.
pub struct McuLink {
    link: Link,
    rx: Decoder,
    pending: Vec<Pending>,
    due: VecDeque<(u64, Vec<u8>)>,
    advice_rounds: HashMap<u32, (u32, u8)>,
    window: Duration,
    max_rounds: u8,
    labels: Labels,
    realtime: bool,
    latency_floor: Duration,
    garbage: Option<(oorandom::Rand32, f64, f64)>,
    /// Counters.
    pub stats: LinkStats,
    /// What became of every trigger.
    pub decisions: Decisions,
    /// The services' advice topic, for what frames do not carry (the model's
    /// margin, the fallback's reason); absent on a foreign port.
    advice_bus: Option<(hybridnav_bus::Bus, Subscriber<topic::Advice>)>,
    /// Where the simulated robot is published for the live view.
    pose_pub: Option<Publisher<topic::SimPose>>,
}

impl McuLink {
    /// A link over `link`. `feedback` is the evaluator's (its correction limit
    /// and labels decide which frames a correction answers); `garbage_per_s`
    /// injects that many random bytes per simulated second.
    pub fn new(
        link: Link,
        window: Duration,
        feedback: &FeedbackConfig,
        realtime: bool,
        garbage_per_s: f64,
        seed: u64,
    ) -> Self {
        let garbage = (garbage_per_s > 0.0).then(|| (oorandom::Rand32::new(seed ^ 0x9a7b), garbage_per_s / 100.0, 0.0));
        McuLink {
            link,
            rx: Decoder::new(),
            pending: Vec::new(),
            due: VecDeque::new(),
            advice_rounds: HashMap::new(),
            window,
            max_rounds: feedback.max_correction_rounds,
            labels: feedback.labels,
            realtime,
            latency_floor: Duration::ZERO,
            garbage,
            stats: LinkStats::default(),
            decisions: Decisions::default(),
            advice_bus: None,
            pose_pub: None,
        }
    }

    /// Writes one step's frames (at simulated time `sim_us`); returns the bytes
    /// written, garbage included.
    pub fn send(&mut self, bytes: &[u8], sim_us: u64) -> anyhow::Result<Vec<u8>> {
        let mut out = Vec::with_capacity(bytes.len());
        for f in frames(bytes) {
            match decode(f) {
                Some(Message::Trigger(t)) => {
                    self.stats.triggers += 1;
                    self.decisions.trigger(&t, sim_us);
                    self.pending.push(Pending {
                        trigger_id: t.id,
                        round: 0,
                        sim_us,
                        wall: Instant::now(),
                        awaiting_final: false,
                    });
                }
                Some(Message::Horizon(h)) => {
                    self.decisions.horizon(&h);
                    let good = hybridnav_firmware::horizon::label(&h, &Default::default());
                    if self.labels == Labels::Horizon && hybridnav_advice::wants_correction(h.situation, good) {
                        self.await_correction(h.advice_id, sim_us);
                    }
                }
                // The reward label: ineffective unless the reward rose and
                // the advice was applied.
                Some(Message::Outcome(o))
                    if self.labels == Labels::Reward && (o.reward_after <= o.reward_before || o.refused) =>
                {
                    self.await_correction(o.advice_id, sim_us);
                }
                _ => {}
            }
            self.stats.frames_sent += 1;
            out.extend_from_slice(f);
        }
        if let Some((rng, per_step, acc)) = self.garbage.as_mut() {
            *acc += *per_step;
            while *acc >= 1.0 {
                // Garbage never contains the delimiter, then ends with one, so
                // it corrupts exactly one "frame" and no real one.
                let n = (*acc as usize).min(64);
                *acc -= n as f64;
                out.extend((0..n).map(|_| rng.rand_range(1..256) as u8));
                out.push(0);
                self.stats.garbage_bytes += n as u64 + 1;
            }
        }
        if !out.is_empty() {
            self.link.write(&out)?;
        }
        Ok(out)
    }

    /// Follows the services' advice topic on `bus` (margins and reasons into
    /// the decision records).
    pub fn follow_advice(&mut self, bus: &hybridnav_config::BusConfig) -> anyhow::Result<()> {
        let b = hybridnav_bus::Bus::open("loadgen-advice", bus).context("advice probe")?;
        let sub = b.subscriber().context("advice probe")?;
        self.pose_pub = Some(b.publisher().context("sim pose publisher")?);
        self.advice_bus = Some((b, sub));
        Ok(())
    }

    /// Publishes the simulated robot for the live view (`hybridnav-viz`); a
    /// sample nobody takes is dropped by the bus, counted there.
    pub fn publish_pose(&mut self, p: &BusSimPose) {
        if let Some(publ) = self.pose_pub.as_mut() {
            let _ = publ.publish(p, 0);
        }
    }

    /// The evaluator will correct advice `advice_id` (if rounds remain): a
    /// window opens for the correction.
    fn await_correction(&mut self, advice_id: u32, sim_us: u64) {
        if let Some((trigger, round)) = self.advice_rounds.get(&advice_id).copied()
            && round < self.max_rounds
        {
            self.pending.push(Pending {
                trigger_id: trigger,
                round: round + 1,
                sim_us,
                wall: Instant::now(),
                awaiting_final: false,
            });
        }
    }

    /// Charges every answer at least `floor` of simulated time (see the
    /// module docs); zero, the default, charges what it took.
    pub fn with_latency_floor(mut self, floor: Duration) -> Self {
        self.latency_floor = floor;
        self
    }

    /// Takes in what the services sent back. `sim_us` is the current simulated time.
    pub fn poll(&mut self, sim_us: u64, lat: &mut Latencies) {
        if let Some((_, sub)) = &self.advice_bus {
            let decisions = &mut self.decisions;
            let _ = sub.drain(|_, a| decisions.bus_advice(a));
        }
        while let Some((at, frame)) = self.link.try_recv() {
            let advice = advice_in(&mut self.rx, &frame);
            for a in advice {
                self.stats.advice += 1;
                let provisional = a.source == AdviceSource::Rules;
                self.decisions.advice(&a);
                match a.source {
                    AdviceSource::Fallback => self.stats.fallback += 1,
                    AdviceSource::Correction => {
                        self.stats.llm += 1;
                        self.stats.corrections += 1;
                    }
                    AdviceSource::Llm => self.stats.llm += 1,
                    AdviceSource::Rules => self.stats.rules += 1,
                }
                self.advice_rounds.insert(a.advice_id, (a.trigger_id, a.round));
                let matched = self.pending.iter().position(|p| p.trigger_id == a.trigger_id && p.round == a.round);
                let due = match matched {
                    Some(i) => {
                        let p = self.pending.remove(i);
                        let l = at.saturating_duration_since(p.wall);
                        if p.round == 0 {
                            lat.record(if p.awaiting_final { "trigger_to_final" } else { "trigger_to_advice" }, l);
                        }
                        let charged = l.max(self.latency_floor);
                        let due = if self.realtime { sim_us } else { p.sim_us + charged.as_micros() as u64 };
                        if provisional && !p.awaiting_final {
                            self.pending.push(Pending { awaiting_final: true, ..p });
                        }
                        due
                    }
                    None => {
                        self.stats.late += 1;
                        sim_us
                    }
                };
                self.due.push_back((due, frame.clone()));
            }
        }
    }

    /// Fast mode: blocks until the simulation may advance to `next_us` (see the
    /// module docs), taking in advice meanwhile.
    pub fn wait_to_advance(&mut self, next_us: u64, lat: &mut Latencies) {
        if self.realtime {
            return;
        }
        loop {
            self.poll(next_us, lat);
            let window = self.window;
            let before = self.pending.len();
            self.pending.retain(|p| p.wall.elapsed() < window);
            self.stats.unanswered += (before - self.pending.len()) as u64;
            let cap = self.pending.iter().map(|p| p.sim_us + p.wall.elapsed().as_micros() as u64).min();
            match cap {
                Some(c) if next_us > c => std::thread::sleep(Duration::from_micros((next_us - c).min(1000))),
                _ => return,
            }
        }
    }

    /// Advice frames due at or before `sim_us`, in arrival order.
    pub fn take_due(&mut self, sim_us: u64) -> Vec<(u64, Vec<u8>)> {
        let mut out = Vec::new();
        let mut keep = VecDeque::new();
        while let Some((due, f)) = self.due.pop_front() {
            if due <= sim_us { out.push((due, f)) } else { keep.push_back((due, f)) }
        }
        self.due = keep;
        out
    }

    /// Whether answers are still awaited.
    pub fn waiting(&self) -> bool {
        !self.pending.is_empty() || !self.due.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_split_at_delimiters() {
        let v: Vec<&[u8]> = frames(&[1, 2, 0, 3, 0, 0]).collect();
        assert_eq!(v, vec![&[1, 2, 0][..], &[3, 0][..], &[0][..]]);
        assert_eq!(frames(&[]).count(), 0);
    }

    /// The fake Pi: the other end of the pty, answering each trigger after
    /// `delays` (one advice per delay, the first as the provisional rules
    /// answer when there are two).
    fn fake_pi(path: String, delays: Vec<u64>) -> std::thread::JoinHandle<()> {
        std::thread::spawn(move || {
            use hybridnav_protocol::{Action, Advice, AdviceSource, encode_to_vec};
            use std::io::{Read, Write};
            let mut port = serialport::new(&path, 115_200).timeout(Duration::from_millis(20)).open_native().unwrap();
            let mut dec: Decoder = Decoder::new();
            let mut buf = [0u8; 512];
            let t = loop {
                let n = port.read(&mut buf).unwrap_or(0);
                if let Some(t) = dec.feed(&buf[..n]).find_map(|r| match r {
                    Ok(Message::Trigger(t)) => Some(t),
                    _ => None,
                }) {
                    break t;
                }
            };
            let start = Instant::now();
            let n = delays.len();
            for (i, d) in delays.into_iter().enumerate() {
                std::thread::sleep(Duration::from_millis(d).saturating_sub(start.elapsed()));
                let source = if n > 1 && i == 0 { AdviceSource::Rules } else { AdviceSource::Llm };
                let a = Advice {
                    advice_id: 10 + i as u32,
                    trigger_id: t.id,
                    source,
                    actions: heapless::Vec::from_slice(&[Action::Left]).unwrap(),
                    ttl_ms: 400,
                    ..Advice::default()
                };
                port.write_all(&encode_to_vec(&Message::Advice(a)).unwrap()).unwrap();
            }
        })
    }

    /// Steps simulated time from `t0` in 10 ms steps as fast as the link lets
    /// it, until `n` advice frames are due; returns their due times.
    fn run_until(link: &mut McuLink, t0: u64, n: usize) -> Vec<u64> {
        let mut lat = Latencies::new();
        let mut due = Vec::new();
        let mut t = t0;
        while due.len() < n && t < t0 + 5_000_000 {
            t += 10_000;
            link.wait_to_advance(t, &mut lat);
            link.poll(t, &mut lat);
            due.extend(link.take_due(t).into_iter().map(|(d, _)| d));
        }
        due
    }

    fn trigger_frame() -> Vec<u8> {
        let t = hybridnav_advice::samples::all(hybridnav_protocol::Policy::QLearning).remove(0);
        hybridnav_protocol::encode_to_vec(&Message::Trigger(t)).unwrap()
    }

    #[test]
    fn an_advice_that_takes_l_is_due_at_simulated_t_plus_l() {
        let pty = hybridnav_harness::Pty::new().unwrap();
        let pi = fake_pi(pty.path().to_string(), vec![200]);
        let fb = FeedbackConfig::default();
        let mut link = McuLink::new(Link::open(&pty).unwrap(), Duration::from_secs(2), &fb, false, 0.0, 1);
        let t0 = 1_000_000;
        link.send(&trigger_frame(), t0).unwrap();
        let due = run_until(&mut link, t0, 1);
        pi.join().unwrap();
        assert_eq!(due.len(), 1, "{:?}", link.stats);
        let l = due[0] - t0;
        // Charged what it took in wall time: at least the 200 ms the Pi waited,
        // plus the hop and a thread wake-up (well under 100 ms).
        assert!((200_000..300_000).contains(&l), "due {l} µs after the trigger");
        assert_eq!((link.stats.late, link.stats.unanswered), (0, 0));
    }

    #[test]
    fn a_provisional_and_a_final_advice_are_both_charged_from_the_trigger_and_neither_is_late() {
        let pty = hybridnav_harness::Pty::new().unwrap();
        let pi = fake_pi(pty.path().to_string(), vec![0, 250]);
        let fb = FeedbackConfig::default();
        let mut link = McuLink::new(Link::open(&pty).unwrap(), Duration::from_secs(2), &fb, false, 0.0, 1);
        let t0 = 5_000_000;
        link.send(&trigger_frame(), t0).unwrap();
        let due = run_until(&mut link, t0, 2);
        pi.join().unwrap();
        assert_eq!(due.len(), 2);
        assert!(due[0] - t0 < 100_000, "provisional due {} µs after", due[0] - t0);
        assert!((250_000..350_000).contains(&(due[1] - t0)), "final due {} µs after", due[1] - t0);
        assert_eq!((link.stats.rules, link.stats.llm, link.stats.late, link.stats.unanswered), (1, 1, 0, 0));
        assert!(!link.waiting());
    }

    #[test]
    fn an_answer_faster_than_the_floor_is_charged_the_floor_and_a_slower_one_what_it_took() {
        let pty = hybridnav_harness::Pty::new().unwrap();
        let pi = fake_pi(pty.path().to_string(), vec![0, 250]);
        let fb = FeedbackConfig::default();
        let mut link = McuLink::new(Link::open(&pty).unwrap(), Duration::from_secs(2), &fb, false, 0.0, 1)
            .with_latency_floor(Duration::from_millis(100));
        let t0 = 2_000_000;
        link.send(&trigger_frame(), t0).unwrap();
        let due = run_until(&mut link, t0, 2);
        pi.join().unwrap();
        assert_eq!(due.len(), 2);
        assert_eq!(due[0] - t0, 100_000, "the provisional answer is charged exactly the floor");
        assert!((250_000..350_000).contains(&(due[1] - t0)), "final due {} µs after", due[1] - t0);
        assert_eq!((link.stats.late, link.stats.unanswered), (0, 0));
    }
}
