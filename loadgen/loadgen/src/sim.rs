//! `loadgen sim`: the simulated robot with the real firmware in the loop.
//!
//! Every 10 ms of simulated time the world is sensed, the firmware's
//! `Controller::step` runs on the readings (the virtual MCU), and its motor
//! command drives the world. Its frames go — for the `-llm` methods — through a
//! pseudo-terminal to the real service set, whose advice comes back the same
//! way (see [`crate::link`] for how LLM latency is charged in simulated time).
//!
//! Training episodes (`--train-episodes`) run before the measured ones with the
//! local policy alone (unless `--train-llm`); the Q-table carries over between
//! all episodes, and ε decays per episode. Only measured episodes are reported.

use crate::decisions::{DecisionRecord, SituationSummary};
use crate::latency::{Latencies, LatencySummary};
use crate::link::{LinkStats, McuLink, Recorder, advice_in, sim_pose};
use crate::oracle::{self, OracleOptions};
use anyhow::{Context, bail};
use hybridnav_capture::Direction;
use hybridnav_capture::foxglove::Level;
use hybridnav_config::Config;
use hybridnav_firmware::dqn::{DEFAULT_BLOB, Mlp};
use hybridnav_firmware::qlearning::{QTABLE_BYTES, QTable};
use hybridnav_firmware::{Controller, ControllerConfig, PolicyKind, Readings};
use hybridnav_harness::{Link, Pty, ServiceOptions, ServiceSet};
use hybridnav_protocol::Situation;
use hybridnav_sim::collision::Contact;
use hybridnav_sim::geom::wrap_angle;
use hybridnav_sim::metrics::Estimate;
use hybridnav_sim::world::episode_seed;
use hybridnav_sim::{
    EpisodeMetrics, EpisodeTracker, OccupancyGrid, Outcome, Point, Pose, Scenario, Summary, World, WorldConfig,
};
use serde::Serialize;
use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The four methods of the paper's experiment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Tabular Q-learning alone.
    Q,
    /// Q-learning with the LLM services.
    QLlm,
    /// The DQN alone.
    Dqn,
    /// The DQN with the LLM services.
    DqnLlm,
    /// Q-learning with the services, the rule-based advisor answering
    /// everything (`llm.fallback_only`): the hybrid loop without the model.
    QRules,
    /// The DQN with the rule-based advisor answering everything.
    DqnRules,
}

impl Method {
    /// Whether the services take part (the model's, or the rules' alone).
    pub fn llm(self) -> bool {
        matches!(self, Method::QLlm | Method::DqnLlm | Method::QRules | Method::DqnRules)
    }

    /// Whether the rule-based advisor answers everything.
    pub fn rules_only(self) -> bool {
        matches!(self, Method::QRules | Method::DqnRules)
    }

    /// Whether the policy is the DQN.
    pub fn dqn(self) -> bool {
        matches!(self, Method::Dqn | Method::DqnLlm | Method::DqnRules)
    }

    /// The name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Method::Q => "q",
            Method::QLlm => "q-llm",
            Method::Dqn => "dqn",
            Method::DqnLlm => "dqn-llm",
            Method::QRules => "q-rules",
            Method::DqnRules => "dqn-rules",
        }
    }
}

/// Static or dynamic world.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ScenarioArg {
    /// Only the map.
    Static,
    /// The map and moving obstacles.
    Dynamic,
}

/// Everything a simulation run needs.
#[derive(Debug, Clone)]
pub struct SimOptions {
    /// Map YAML.
    pub map: PathBuf,
    /// Start pose.
    pub start: Pose,
    /// Goal.
    pub goal: Point,
    /// Scenario.
    pub scenario: ScenarioArg,
    /// Method.
    pub method: Method,
    /// Measured episodes.
    pub episodes: usize,
    /// Training episodes before them.
    pub train_episodes: usize,
    /// Seed.
    pub seed: u64,
    /// Wall-clock speed.
    pub realtime: bool,
    /// Every answer is charged at least this much simulated time, ms
    /// (`McuLink::with_latency_floor`). Default 0: what it took.
    pub latency_floor_ms: u64,
    /// A serial device whose other end runs the services (instead of starting them).
    pub port: Option<String>,
    /// Capture file.
    pub record: Option<PathBuf>,
    /// Run the live view (`hybridnav up --viz`) serving on this HOST:PORT,
    /// with the map, while the services run.
    pub viz: Option<String>,
    /// Q-table file (loaded if it exists, saved at the end).
    pub q_table: Option<PathBuf>,
    /// DQN weight blob (default: the firmware's).
    pub dqn_blob: Option<PathBuf>,
    /// Service config (base for the services loadgen starts).
    pub service_config: Config,
    /// Where the services' config, store and log go.
    pub work_dir: PathBuf,
    /// Garbage bytes injected per simulated second.
    pub inject_garbage: f64,
    /// Episode timeout, s.
    pub timeout_s: f64,
    /// Ask the LLM during training episodes too.
    pub train_llm: bool,
    /// Show a progress bar.
    pub progress: bool,
    /// Trajectory points kept per episode for plots (every n-th step).
    pub trace_every: usize,
    /// Label every trigger with the oracle's counterfactual rollouts.
    pub oracle: Option<OracleOptions>,
    /// Answer every trigger with the oracle's best candidate
    /// ([`oracle::best_advice`]), handed to the controller at the next step,
    /// and drop the services' answers to it: the most that advice can add
    /// with these triggers, candidates and shield (docs/experiment.md, *The
    /// oracle as the advisor*). Needs an advised method.
    pub oracle_advisor: bool,
    /// With `oracle_advisor`: the situations the oracle answers (empty: all);
    /// the others keep the services' answer.
    pub oracle_situations: Vec<Situation>,
    /// The virtual MCU's configuration (`decision.enabled` is set by the method).
    pub controller: ControllerConfig,
}

/// The firmware's controller defaults, advice measured over `horizon_ms`
/// where given (`--horizon-ms` on `loadgen sim` and `loadgen experiment`).
pub fn controller_with_horizon(horizon_ms: Option<u16>) -> ControllerConfig {
    let mut c = ControllerConfig::default();
    if let Some(ms) = horizon_ms {
        c.advice.horizon_ms = ms;
    }
    c
}

impl SimOptions {
    /// A static plain-Q run of 10 episodes on `map`, everything else at its
    /// command-line default; callers change what they need.
    pub fn new(map: PathBuf, start: Pose, goal: Point, service_config: Config, work_dir: PathBuf) -> SimOptions {
        SimOptions {
            map,
            start,
            goal,
            scenario: ScenarioArg::Static,
            method: Method::Q,
            episodes: 10,
            train_episodes: 0,
            seed: 1,
            realtime: false,
            latency_floor_ms: 0,
            port: None,
            record: None,
            viz: None,
            q_table: None,
            dqn_blob: None,
            service_config,
            work_dir,
            inject_garbage: 0.0,
            timeout_s: 100.0,
            train_llm: false,
            progress: false,
            trace_every: 10,
            oracle: None,
            oracle_advisor: false,
            oracle_situations: Vec::new(),
            controller: ControllerConfig::default(),
        }
    }
}

/// One measured episode, as reported.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeRecord {
    /// Index among all episodes (training included).
    pub episode: usize,
    /// `success`, `collision` or `timeout`.
    pub outcome: &'static str,
    /// Simulated duration, s.
    pub duration_s: f64,
    /// Time to goal (successes), s.
    pub time_to_goal_s: Option<f64>,
    /// Deadlocks (trajectory metric).
    pub deadlocks: usize,
    /// Of which recovered.
    pub deadlocks_recovered: usize,
    /// BARN score.
    pub barn_score: f64,
    /// Distance driven, m.
    pub distance_m: f64,
    /// Triggers sent.
    pub triggers: u64,
    /// Advice received.
    pub advice: u64,
    /// Of which from the fallback.
    pub fallbacks: u64,
    /// ε at the end.
    pub epsilon: f32,
    /// The episode's return (sum of the controller's rewards).
    #[serde(rename = "return")]
    pub episode_return: f32,
    /// Collisions: what the robot hit, `obstacle` (a map cell or edge) or `mover`.
    pub hit: Option<&'static str>,
    /// Collisions: the closest valid reading of any sensor over the last
    /// second before the contact, mm (`None`: no valid reading at all). A
    /// contact that no reading came near was invisible to the decision
    /// function and to any advisor that reads the sensors.
    pub closest_seen_mm: Option<u16>,
    /// Collisions with a mover: where the mover's centre was at contact, in
    /// degrees from the robot's heading (positive to the left, ±180 behind).
    /// The sensors look ±42.5° (the side beams' cone edges,
    /// `experiment::sensor_view_deg`); beyond that a mover arrives unseen.
    pub hit_bearing_deg: Option<f64>,
}

/// What a run produced, beyond the report numbers: what the plots draw.
#[derive(Debug, Clone, Default)]
pub struct Traces {
    /// Per measured episode: outcome and (x, y) samples.
    pub paths: Vec<(&'static str, Vec<(f64, f64)>)>,
    /// Where triggers fired: (x, y, situation).
    pub triggers: Vec<(f64, f64, Situation)>,
    /// Movers' paths (dynamic), per mover.
    pub movers: Vec<Vec<(f64, f64)>>,
}

/// The JSON report of `loadgen sim`.
#[derive(Debug, Clone, Serialize)]
pub struct SimReport {
    /// Method.
    pub method: Method,
    /// Scenario.
    pub scenario: ScenarioArg,
    /// Seed.
    pub seed: u64,
    /// Measured episodes.
    pub episodes: usize,
    /// Training episodes.
    pub train_episodes: usize,
    /// Success rate.
    pub success_rate: Option<f64>,
    /// Collision rate.
    pub collision_rate: Option<f64>,
    /// Timeout rate.
    pub timeout_rate: Option<f64>,
    /// Mean time to goal of successful episodes, s.
    pub mean_time_to_goal_s: Option<f64>,
    /// Deadlocks (trajectory metric).
    pub deadlocks: usize,
    /// Recovered deadlocks.
    pub deadlocks_recovered: usize,
    /// Recovered / deadlocks.
    pub deadlock_recovery_rate: Option<f64>,
    /// Mean BARN score.
    pub barn_score: Option<f64>,
    /// Advice frames received from the services, every source.
    pub advice_received: u64,
    /// Of which the model's (first answers and corrections).
    pub advice_llm: u64,
    /// Of which the fallback's (the model missed, failed, was below its margin, or is off).
    pub advice_fallback: u64,
    /// Of which provisional rules answers (anytime advice).
    pub advice_rules: u64,
    /// Triggers the oracle answered in their stead (`--oracle-advisor`;
    /// the services' answers to them were received, counted above, and not
    /// handed to the controller).
    pub advice_oracle: u64,
    /// Deprecated alias of `advice_received` (it always counted fallbacks too);
    /// kept for one release, see docs/loadgen.md.
    pub llm_calls: u64,
    /// Deprecated alias of `advice_fallback`.
    pub fallbacks: u64,
    /// Triggers sent.
    pub triggers: u64,
    /// Corrections received.
    pub corrections: u64,
    /// Advice that arrived after the sim stopped waiting.
    pub late_advice: u64,
    /// Answers awaited in vain.
    pub unanswered: u64,
    /// Latency paths, µs.
    pub latency_us: BTreeMap<String, LatencySummary>,
    /// Per situation (measured episodes): triggers, horizon labels by the
    /// advisor whose answer was driven, the model's overrides of the rules,
    /// and — with `--oracle` — agreement and regret against the oracle.
    pub advice_by_situation: BTreeMap<String, SituationSummary>,
    /// 95 % intervals of the rates and means.
    pub confidence: BTreeMap<&'static str, Option<(f64, f64)>>,
    /// What ran: map, start, goal, policy, blob, table.
    pub setup: BTreeMap<&'static str, serde_json::Value>,
    /// Simulated and wall time.
    pub timing: BTreeMap<&'static str, f64>,
    /// The measured episodes.
    pub per_episode: Vec<EpisodeRecord>,
}

fn value(e: &Option<Estimate>) -> Option<f64> {
    e.as_ref().map(|x| x.value)
}

fn ci(e: &Option<Estimate>) -> Option<(f64, f64)> {
    e.as_ref().and_then(|x| x.ci95)
}

/// What a recording shows of a step's events besides the serial traffic.
fn record_events(
    r: &mut Recorder,
    now_us: u64,
    (trigger, applied, refused): (Option<(u32, Situation)>, Option<u32>, bool),
) -> anyhow::Result<()> {
    if let Some((id, s)) = trigger {
        r.event(now_us, Level::Info, format!("trigger {id}: {}", s.name()))?;
    }
    if let Some(id) = applied {
        r.event(now_us, Level::Info, format!("advice {id} applied"))?;
    }
    if refused {
        r.event(now_us, Level::Warning, "the shield refused the advised action".into())?;
    }
    Ok(())
}

/// Where `p` lies seen from `pose`, degrees from its heading (positive to the
/// left, in (−180, 180]).
fn bearing_deg(pose: Pose, p: Point) -> f64 {
    wrap_angle((p.y - pose.y).atan2(p.x - pose.x) - pose.theta).to_degrees()
}

fn contact_name(c: Contact) -> &'static str {
    match c {
        Contact::Static => "obstacle",
        Contact::Mover(_) => "mover",
    }
}

fn outcome_name(o: Outcome) -> &'static str {
    match o {
        Outcome::Success => "success",
        Outcome::Collision => "collision",
        Outcome::Timeout => "timeout",
    }
}

/// The DQN blob: the shipped one, or a file's bytes.
fn load_blob(path: Option<&Path>) -> anyhow::Result<std::borrow::Cow<'static, [u8]>> {
    match path {
        None => Ok(DEFAULT_BLOB.into()),
        Some(p) => {
            let bytes = std::fs::read(p).with_context(|| format!("cannot read DQN blob {}", p.display()))?;
            Ok(bytes.into())
        }
    }
}

/// Loads a Q-table file if it exists.
pub fn load_table(path: &Path) -> anyhow::Result<Option<(QTable, f32)>> {
    if !path.exists() {
        return Ok(None);
    }
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let t = QTable::from_bytes(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(Some(t))
}

/// Saves a Q-table in the flash format.
pub fn save_table(path: &Path, t: &QTable, epsilon: f32) -> anyhow::Result<()> {
    let mut buf = [0u8; QTABLE_BYTES];
    t.to_bytes(epsilon, &mut buf);
    if let Some(d) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
    }
    std::fs::write(path, buf).with_context(|| format!("cannot write {}", path.display()))
}

/// The services side of an `-llm` run.
struct Services {
    link: McuLink,
    /// Services started here (and their pty); none on an existing port.
    _started: Option<(ServiceSet, Pty)>,
}

fn start_services(o: &SimOptions) -> anyhow::Result<Services> {
    let window = Duration::from_millis(o.service_config.prompt.deadline_ms + 700);
    let (link, started) = match &o.port {
        Some(path) => (Link::open_port(path, o.service_config.serial.baud).context("serial link")?, None),
        None => {
            let mut cfg = o.service_config.clone();
            cfg.llm.fallback_only |= o.method.rules_only();
            let mut opts = ServiceOptions::new(cfg, &o.work_dir, "loadgen");
            if let Some(bind) = &o.viz {
                let map = std::fs::canonicalize(&o.map).unwrap_or_else(|_| o.map.clone());
                opts.up_args = vec!["--viz".into(), "--viz-bind".into(), bind.clone()];
                opts.up_args.extend(["--viz-map".into(), map.display().to_string()]);
            }
            let (set, pty) = ServiceSet::start_on_pty(&opts, Duration::from_secs(120), true)?;
            (Link::open(&pty)?, Some((set, pty)))
        }
    };
    let mut link = McuLink::new(link, window, &o.service_config.feedback, o.realtime, o.inject_garbage, o.seed)
        .with_latency_floor(Duration::from_millis(o.latency_floor_ms));
    link.decisions.set_rules(hybridnav_advice::Rules::from(&o.service_config.llm));
    if let Some((set, _)) = &started {
        link.follow_advice(&set.config.bus)?;
    }
    Ok(Services { link, _started: started })
}

/// A finished run.
pub struct SimRun {
    /// The report.
    pub report: SimReport,
    /// What the plots draw.
    pub traces: Traces,
    /// The map.
    pub grid: Arc<OccupancyGrid>,
    /// The latency histograms.
    pub latencies: Latencies,
    /// What became of every trigger (training episodes included).
    pub decisions: Vec<DecisionRecord>,
}

/// The policy of a run, recorded in `setup`.
fn policy_of(o: &SimOptions, setup: &mut BTreeMap<&'static str, serde_json::Value>) -> anyhow::Result<PolicyKind> {
    if !o.method.dqn() {
        return Ok(PolicyKind::QLearning);
    }
    let blob = load_blob(o.dqn_blob.as_deref())?;
    let mlp = Mlp::from_blob(&blob).map_err(|e| anyhow::anyhow!("DQN blob: {e}"))?;
    setup.insert(
        "dqn_blob",
        serde_json::json!({
            "name": mlp.name(),
            "crc32": format!("{:08x}", mlp.crc()),
            "params": mlp.params(),
            "widths": mlp.widths(),
            "trained": mlp.trained(),
        }),
    );
    Ok(PolicyKind::Dqn(mlp))
}

/// The virtual MCU, with the Q-table loaded when one is given.
fn controller_of(
    o: &SimOptions,
    policy: PolicyKind,
    setup: &mut BTreeMap<&'static str, serde_json::Value>,
) -> anyhow::Result<Controller> {
    let mut ccfg = o.controller;
    ccfg.decision.enabled = o.method.llm();
    let mut ctl = Controller::new(ccfg, policy, o.seed);
    if let (false, Some(p)) = (o.method.dqn(), &o.q_table) {
        let path = p.display().to_string();
        match load_table(p)? {
            Some((t, eps)) => {
                setup.insert(
                    "q_table",
                    serde_json::json!({"path": path, "episodes_trained": t.episodes, "epsilon": eps}),
                );
                ctl.load_table(t, eps);
            }
            None => {
                setup.insert("q_table", serde_json::json!({"path": path, "episodes_trained": 0}));
            }
        }
    }
    Ok(ctl)
}

fn progress_bar(o: &SimOptions, total: usize) -> Option<indicatif::ProgressBar> {
    o.progress.then(|| {
        let b = indicatif::ProgressBar::new(total as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template("{spinner} {msg} [{bar:30}] {pos}/{len} episodes ({elapsed})")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b
    })
}

/// The first Trigger among a step's frames.
fn trigger_in(frames: &[u8]) -> Option<hybridnav_protocol::Trigger> {
    let mut d: hybridnav_protocol::Decoder = hybridnav_protocol::Decoder::new();
    d.feed(frames).find_map(|r| match r {
        Ok(hybridnav_protocol::Message::Trigger(t)) => Some(t),
        _ => None,
    })
}

/// What a run gathers over its episodes.
#[derive(Default)]
struct Gathered {
    lat: Latencies,
    metrics: Vec<EpisodeMetrics>,
    records: Vec<EpisodeRecord>,
    traces: Traces,
    mcu_us: u64,
    sim_s: f64,
}

/// A played episode: how it ended, the trajectory kept for plots, its metrics.
struct Played {
    outcome: Outcome,
    path: Vec<(f64, f64)>,
    tracker: EpisodeTracker,
    /// What a collision touched (`None` for any other end: a contact always
    /// ends the episode as a collision).
    hit: Option<Contact>,
    /// A collision: the closest valid reading over the last second before it.
    closest_seen_mm: Option<u16>,
    /// A mover hit: its bearing from the heading at contact, degrees.
    hit_bearing_deg: Option<f64>,
}

/// Steps of closest readings kept for [`Played::closest_seen_mm`]: 1 s at 100 Hz.
const SEEN_WINDOW_STEPS: usize = 100;

/// The closest valid reading of each of the last [`SEEN_WINDOW_STEPS`] steps.
#[derive(Default)]
struct ClosestSeen(VecDeque<Option<u16>>);

impl ClosestSeen {
    fn push(&mut self, readings: &Readings) {
        if self.0.len() == SEEN_WINDOW_STEPS {
            self.0.pop_front();
        }
        self.0.push_back(readings.tof.iter().filter_map(|r| r.ok()).min());
    }

    /// The closest over the window (`None`: no valid reading in it).
    fn min(&self) -> Option<u16> {
        self.0.iter().flatten().min().copied()
    }
}

/// A snapshot at a trigger, for the oracle.
struct Fork {
    trigger: hybridnav_protocol::Trigger,
    ctl: Controller,
    world: World,
    motor: hybridnav_firmware::MotorCommand,
    now_us: u64,
}

/// Everything a running simulation holds.
struct Rig<'o> {
    o: &'o SimOptions,
    world: World,
    ctl: Controller,
    services: Option<Services>,
    recorder: Option<Recorder>,
    g: Gathered,
    forks: Vec<Fork>,
    /// With the oracle: per trigger, every advice the controller received for
    /// it (the step it arrived, its frame), for the model's delivered score.
    deliveries: HashMap<u32, Vec<(u64, Vec<u8>)>>,
    /// With the oracle as the advisor: its answers on their way (the step
    /// they reach the controller, their bytes), and the triggers it answered.
    oracle_answers: VecDeque<(u64, Vec<u8>)>,
    oracle_answered: HashSet<u32>,
}

/// Advice ids of the oracle's answers (`--oracle-advisor`): apart from the
/// worker's and the rollouts'.
const ORACLE_ADVICE_ID: u32 = 0xffe0_0000;

impl Rig<'_> {
    /// Before a step at `next_us`: waits as latency charging demands, takes in
    /// advice, hands what is due to the controller.
    fn take_advice(&mut self, next_us: u64) -> anyhow::Result<()> {
        let Some(s) = self.services.as_mut() else { return Ok(()) };
        s.link.wait_to_advance(next_us, &mut self.g.lat);
        s.link.poll(next_us, &mut self.g.lat);
        for (due, f) in s.link.take_due(next_us) {
            // A frame that does not decode carries no advice: the controller
            // counts it, the oracle has nothing to replay or to stand in for.
            let advice = if self.o.oracle.is_some() || self.o.oracle_advisor {
                advice_in(&mut hybridnav_protocol::Decoder::new(), &f)
            } else {
                Vec::new()
            };
            if advice.iter().any(|a| self.oracle_answered.contains(&a.trigger_id)) {
                // The oracle answered this trigger; the services' answer stays on the Pi.
                continue;
            }
            self.ctl.receive(&f);
            if let Some(r) = self.recorder.as_mut() {
                r.record(Direction::PiToMcu, due.min(next_us), &f)?;
            }
            if self.o.oracle.is_some() {
                for a in advice {
                    self.deliveries.entry(a.trigger_id).or_default().push((next_us, f.clone()));
                }
            }
        }
        while let Some((at, _)) = self.oracle_answers.front()
            && *at <= next_us
        {
            let Some((at, f)) = self.oracle_answers.pop_front() else { break };
            self.ctl.receive(&f);
            if let Some(r) = self.recorder.as_mut() {
                r.record(Direction::PiToMcu, at, &f)?;
            }
        }
        Ok(())
    }

    /// With the oracle as the advisor: its best answer to `t`, sent at
    /// `now_us` by the step whose motor command is `motor`, queued for the
    /// next step.
    fn oracle_answer(&mut self, t: &hybridnav_protocol::Trigger, motor: hybridnav_firmware::MotorCommand, now_us: u64) {
        let id = ORACLE_ADVICE_ID.wrapping_add(self.oracle_answered.len() as u32);
        let Some(a) = oracle::best_advice(&self.ctl, &self.world, motor, now_us, t, id) else { return };
        if let Ok(bytes) = hybridnav_protocol::encode_to_vec(&hybridnav_protocol::Message::Advice(a)) {
            let at = oracle::delivery_us(now_us, oracle::OracleOptions::default().delay_ms);
            self.oracle_answers.push_back((at, bytes));
            self.oracle_answered.insert(t.id);
        }
    }

    /// Sends the controller's frames (through the services, if any) and records them.
    fn send(&mut self, frames: Vec<u8>) -> anyhow::Result<()> {
        let written = match self.services.as_mut() {
            Some(s) => s.link.send(&frames, self.g.mcu_us)?,
            None => frames,
        };
        if let Some(r) = self.recorder.as_mut() {
            r.record(Direction::McuToPi, self.g.mcu_us, &written)?;
        }
        Ok(())
    }

    /// The robot at 10 Hz: into the recording and onto the bus for the live view.
    fn show_robot(&mut self, now_us: u64, pose: Pose, readings: &Readings) -> anyhow::Result<()> {
        if self.recorder.is_none() && self.services.is_none() {
            return Ok(());
        }
        let t_ns = self.recorder.as_ref().map_or_else(hybridnav_capture::now_ns, |r| r.t_ns(now_us));
        let view = sim_pose(t_ns, pose, &readings.tof, self.world.movers());
        if let Some(s) = self.services.as_mut() {
            s.link.publish_pose(&view);
        }
        if let Some(r) = self.recorder.as_mut() {
            r.robot(now_us, &view)?;
        }
        Ok(())
    }

    /// Where the mover the robot touches is, degrees from the heading (`None`
    /// for no contact or an obstacle).
    fn mover_bearing(&self, contact: Option<Contact>, pose: Pose) -> Option<f64> {
        match contact {
            Some(Contact::Mover(i)) => self.world.movers().get(i).map(|m| bearing_deg(pose, m.position())),
            _ => None,
        }
    }

    /// One episode; returns its outcome and the trajectory kept for plots.
    fn episode(&mut self, training: bool) -> anyhow::Result<Played> {
        let mut tracker = self.world.tracker();
        let mut path = Vec::new();
        let mut step = 0usize;
        let mut seen = ClosestSeen::default();
        let realtime_start = (Instant::now(), self.g.mcu_us);
        loop {
            let next_us = self.g.mcu_us + 10_000;
            self.take_advice(next_us)?;
            if self.o.realtime {
                let target = realtime_start.0 + Duration::from_micros(next_us - realtime_start.1);
                if let Some(d) = target.checked_duration_since(Instant::now()) {
                    std::thread::sleep(d);
                }
            }
            self.g.mcu_us = next_us;
            let readings = self.world.sense();
            seen.push(&readings);
            let t0 = crate::latency::thread_cpu_time()?;
            let out = self.ctl.step(&readings, next_us);
            self.g.lat.record("controller_step", crate::latency::thread_cpu_time()?.saturating_sub(t0));
            let (motor, trigger, frames) = (out.motor, out.events.trigger, out.frames.to_vec());
            let (applied, refused) = (out.events.advice_applied, out.events.shield_refused);
            // The trigger itself, decoded only on a step that sent one and
            // only for the oracle.
            let sent = trigger
                .filter(|_| self.o.oracle.is_some() || self.o.oracle_advisor)
                .and_then(|(_, situation)| Some((trigger_in(&frames)?, situation)));
            // The oracle forks here: the controller after this step, the world
            // before it moves. The rollouts run after the run (`label_forks`),
            // so that they never take the cores from the model while it answers.
            if let (Some(_), Some((t, _))) = (&self.o.oracle, &sent) {
                self.forks.push(Fork {
                    trigger: t.clone(),
                    ctl: self.ctl.clone(),
                    world: self.world.clone(),
                    motor,
                    now_us: next_us,
                });
            }
            if self.o.oracle_advisor
                && let Some((t, situation)) = &sent
                && (self.o.oracle_situations.is_empty() || self.o.oracle_situations.contains(situation))
            {
                self.oracle_answer(t, motor, next_us);
            }
            self.send(frames)?;
            let res = self.world.step(motor, 0.01);
            let pose = self.world.pose();
            tracker.record(res.time_s, pose);
            if step.is_multiple_of(10) {
                self.show_robot(next_us, pose, &readings)?;
            }
            if let Some(r) = self.recorder.as_mut() {
                record_events(r, next_us, (trigger, applied, refused))?;
            }
            if let Some((_, s)) = trigger
                && !training
            {
                self.g.traces.triggers.push((pose.x, pose.y, s));
            }
            if !training && step.is_multiple_of(self.o.trace_every.max(1)) {
                path.push((pose.x, pose.y));
            }
            step += 1;
            if let (Some(end), Some(outcome)) = (res.end(), res.outcome()) {
                if let Some(r) = self.recorder.as_mut() {
                    let level = if outcome == Outcome::Success { Level::Info } else { Level::Warning };
                    r.event(next_us, level, format!("episode ends: {}", outcome_name(outcome)))?;
                }
                let frames = self.ctl.end_episode(end, next_us).to_vec();
                self.send(frames)?;
                self.g.sim_s += res.time_s;
                path.push((pose.x, pose.y));
                let hit_bearing_deg = self.mover_bearing(res.contact, pose);
                let (hit, closest_seen_mm) = (res.contact, seen.min().filter(|_| res.collision));
                return Ok(Played { outcome, path, tracker, hit, closest_seen_mm, hit_bearing_deg });
            }
        }
    }

    /// Keeps a measured episode's figures.
    fn keep(&mut self, ep: usize, played: Played, before: LinkStats) {
        let Played { outcome, path, tracker, hit, closest_seen_mm, hit_bearing_deg } = played;
        let m = tracker.finish(outcome);
        let after = self.link_stats();
        self.g.records.push(EpisodeRecord {
            episode: ep,
            outcome: outcome_name(outcome),
            duration_s: m.duration_s,
            time_to_goal_s: m.time_to_goal_s,
            deadlocks: m.n_deadlocks(),
            deadlocks_recovered: m.n_recovered(),
            barn_score: m.barn_score,
            distance_m: m.distance_m,
            triggers: after.triggers - before.triggers,
            advice: after.advice - before.advice,
            fallbacks: after.fallback - before.fallback,
            epsilon: self.ctl.epsilon(),
            episode_return: self.ctl.last_episode_return(),
            hit: hit.map(contact_name),
            closest_seen_mm,
            hit_bearing_deg,
        });
        self.g.traces.paths.push((outcome_name(outcome), path));
        if self.o.scenario == ScenarioArg::Dynamic && self.g.traces.movers.is_empty() {
            self.g.traces.movers = self
                .world
                .movers()
                .iter()
                .map(|m| {
                    let (a, b) = m.track();
                    vec![(a.x, a.y), (b.x, b.y)]
                })
                .collect();
        }
        self.g.metrics.push(m);
    }

    fn link_stats(&self) -> LinkStats {
        self.services.as_ref().map(|s| s.link.stats).unwrap_or_default()
    }

    /// Rolls out every fork's candidates and attaches the labels.
    fn label_forks(&mut self) {
        let (Some(opts), Some(s)) = (&self.o.oracle, self.services.as_mut()) else { return };
        for f in self.forks.drain(..) {
            if let Some(mut l) = oracle::label_trigger(&f.ctl, &f.world, f.motor, f.now_us, &f.trigger, opts) {
                if s.link.decisions.model_answered(f.trigger.id) {
                    // What reached the controller, if anything did: an answer
                    // still on its way when the run ended never helped.
                    let d = self.deliveries.get(&f.trigger.id).map_or(&[][..], Vec::as_slice);
                    l.model_delivered = oracle::delivered_score(&f.ctl, &f.world, f.motor, f.now_us, f.trigger.id, d);
                }
                s.link.decisions.oracle(f.trigger.id, l);
            }
        }
    }

    /// Lets answers still on their way arrive, so they are counted.
    fn drain(&mut self) {
        let Some(s) = self.services.as_mut() else { return };
        let end = Instant::now() + Duration::from_millis(self.o.service_config.prompt.deadline_ms + 700);
        while s.link.waiting() && Instant::now() < end {
            s.link.wait_to_advance(u64::MAX, &mut self.g.lat);
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

fn report_of(
    o: &SimOptions,
    rig: &Rig<'_>,
    setup: BTreeMap<&'static str, serde_json::Value>,
    wall_s: f64,
) -> SimReport {
    let g = &rig.g;
    let stats = rig.link_stats();
    let sum = Summary::from_episodes(&g.metrics);
    let mut confidence = BTreeMap::new();
    confidence.insert("success_rate", ci(&sum.success));
    confidence.insert("collision_rate", ci(&sum.collision));
    confidence.insert("timeout_rate", ci(&sum.timeout));
    confidence.insert("mean_time_to_goal_s", ci(&sum.time_to_goal_s));
    confidence.insert("deadlock_recovery_rate", ci(&sum.recovery));
    confidence.insert("barn_score", ci(&sum.barn_score));
    let mut timing = BTreeMap::new();
    timing.insert("sim_time_s", g.sim_s);
    timing.insert("wall_time_s", wall_s);
    timing.insert("speedup", if wall_s > 0.0 { g.sim_s / wall_s } else { 0.0 });
    let advice_by_situation =
        rig.services.as_ref().map(|s| s.link.decisions.summary(o.train_episodes)).unwrap_or_default();
    SimReport {
        method: o.method,
        scenario: o.scenario,
        seed: o.seed,
        episodes: o.episodes,
        train_episodes: o.train_episodes,
        success_rate: value(&sum.success),
        collision_rate: value(&sum.collision),
        timeout_rate: value(&sum.timeout),
        mean_time_to_goal_s: value(&sum.time_to_goal_s),
        deadlocks: sum.deadlocks,
        deadlocks_recovered: sum.recovered,
        deadlock_recovery_rate: value(&sum.recovery),
        barn_score: value(&sum.barn_score),
        advice_received: stats.advice,
        advice_llm: stats.llm,
        advice_fallback: stats.fallback,
        advice_rules: stats.rules,
        advice_oracle: rig.oracle_answered.len() as u64,
        llm_calls: stats.advice,
        fallbacks: stats.fallback,
        triggers: stats.triggers,
        corrections: stats.corrections,
        late_advice: stats.late,
        unanswered: stats.unanswered,
        latency_us: g.lat.summary(),
        advice_by_situation,
        confidence,
        setup,
        timing,
        per_episode: g.records.clone(),
    }
}

/// Runs the simulation.
pub fn run(o: &SimOptions) -> anyhow::Result<SimRun> {
    if o.episodes == 0 && o.train_episodes == 0 {
        bail!("nothing to run: --episodes and --train-episodes are both 0");
    }
    if o.oracle_advisor && !o.method.llm() {
        bail!("--oracle-advisor answers triggers, which only the advised methods send");
    }
    let wall = Instant::now();
    let grid = Arc::new(OccupancyGrid::load(&o.map).with_context(|| format!("cannot load map {}", o.map.display()))?);
    let scenario = match o.scenario {
        ScenarioArg::Static => Scenario::Static,
        ScenarioArg::Dynamic => Scenario::Dynamic,
    };
    let wcfg = WorldConfig { timeout_s: o.timeout_s, ..WorldConfig::default() };
    let world = World::with_config(grid.clone(), o.start, o.goal, scenario, o.seed, wcfg)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut setup: BTreeMap<&'static str, serde_json::Value> = BTreeMap::new();
    setup.insert("map", o.map.display().to_string().into());
    setup.insert("start", serde_json::json!([o.start.x, o.start.y, o.start.theta]));
    setup.insert("goal", serde_json::json!([o.goal.x, o.goal.y]));
    let policy = policy_of(o, &mut setup)?;
    let ctl = controller_of(o, policy, &mut setup)?;
    let services = if o.method.llm() { Some(start_services(o)?) } else { None };
    let mut meta =
        vec![("method", o.method.name().into()), ("seed", o.seed.to_string()), ("map", o.map.display().to_string())];
    if o.method.llm() && !o.method.rules_only() {
        meta.push(("model", o.service_config.llm.model.clone()));
    }
    let mut recorder = o.record.as_ref().map(|p| Recorder::create(p, &meta)).transpose()?;
    if let Some(r) = recorder.as_mut() {
        r.attach_map(&o.map)?;
        r.map(&grid)?;
    }
    let mut rig = Rig {
        o,
        world,
        ctl,
        services,
        recorder,
        g: Gathered::default(),
        forks: Vec::new(),
        deliveries: HashMap::new(),
        oracle_answers: VecDeque::new(),
        oracle_answered: HashSet::new(),
    };
    let total = o.train_episodes + o.episodes;
    let bar = progress_bar(o, total);
    for ep in 0..total {
        let training = ep < o.train_episodes;
        rig.ctl.set_assistance(o.method.llm() && (!training || o.train_llm));
        rig.world.reset(episode_seed(o.seed, ep as u64));
        if let Some(s) = rig.services.as_mut() {
            s.link.decisions.set_episode(ep);
        }
        let before = rig.link_stats();
        let played = rig.episode(training)?;
        if let Some(b) = &bar {
            let what = if training { "training" } else { o.method.name() };
            b.set_message(format!("{what} {}", outcome_name(played.outcome)));
            b.inc(1);
        }
        if !training {
            rig.keep(ep, played, before);
        }
    }
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    rig.drain();
    rig.label_forks();
    if let Some(r) = rig.recorder.take() {
        r.finish()?;
    }
    if let (false, Some(p)) = (o.method.dqn(), &o.q_table) {
        save_table(p, rig.ctl.table(), rig.ctl.own_epsilon())?;
    }
    let report = report_of(o, &rig, setup, wall.elapsed().as_secs_f64());
    let decisions = rig.services.as_ref().map(|s| s.link.decisions.records().to_vec()).unwrap_or_default();
    let Rig { g, .. } = rig;
    Ok(SimRun { report, traces: g.traces, grid, latencies: g.lat, decisions })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bearing_is_measured_from_the_heading_positive_to_the_left() {
        let east = Pose { x: 1.0, y: 1.0, theta: 0.0 };
        assert!((bearing_deg(east, Point { x: 2.0, y: 1.0 })).abs() < 1e-9);
        assert!((bearing_deg(east, Point { x: 1.0, y: 2.0 }) - 90.0).abs() < 1e-9);
        assert!((bearing_deg(east, Point { x: 1.0, y: 0.0 }) + 90.0).abs() < 1e-9);
        let north = Pose { theta: core::f64::consts::FRAC_PI_2, ..east };
        assert!(
            (bearing_deg(north, Point { x: 2.0, y: 1.0 }) + 90.0).abs() < 1e-9,
            "east of a robot facing north: its right"
        );
        assert!((bearing_deg(north, Point { x: 1.0, y: 0.0 }).abs() - 180.0).abs() < 1e-9, "behind");
    }
}
