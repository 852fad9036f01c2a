//! # hybridnav-config — the service set's one configuration file
//!
//! Owns the keys, defaults and validation of `configs/hybridnav.toml`, which every
//! service and the supervisor read. Every key is optional (the defaults below
//! apply); an unknown key or a value out of range fails at start with a message
//! naming the key, e.g. `serial.baud: must be between 1200 and 4000000, got 7`.
//! Relative paths are relative to the working directory of the process.

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Why a configuration was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// TOML syntax, an unknown key, or a wrong type (the message names the key).
    #[error("{path}: {message}")]
    Parse {
        /// The file (or `<string>`).
        path: String,
        /// toml's message, which names the key and its line.
        message: String,
    },
    /// A value out of range.
    #[error("{key}: {message}")]
    Invalid {
        /// `section.key`.
        key: &'static str,
        /// What is wrong.
        message: String,
    },
}

/// `[bus]`: the iceoryx2 bus.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct BusConfig {
    /// Prefix of every service name (`<namespace>/telemetry`, …). Default
    /// `hybridnav`. Two instances on one machine need two namespaces.
    pub namespace: String,
    /// An iceoryx2 config file (e.g. `deploy/iceoryx2.toml`) to use instead of
    /// iceoryx2's defaults; empty: defaults.
    pub iceoryx2_config: String,
    /// Heartbeat period of every service in ms. Default 1000.
    pub heartbeat_ms: u64,
}

impl Default for BusConfig {
    fn default() -> Self {
        Self { namespace: "hybridnav".into(), iceoryx2_config: String::new(), heartbeat_ms: 1000 }
    }
}

/// `[serial]`: the UART to the MCU (serial-ingress).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct SerialConfig {
    /// Device path. Default `/dev/ttyAMA0` (the Pi 5's GPIO UART). `--port` overrides.
    pub port: String,
    /// Baud rate. Default 115200.
    pub baud: u32,
    /// First reconnect delay after the port disappears, ms. Default 100.
    pub reconnect_min_ms: u64,
    /// Reconnect delays double up to this, ms. Default 5000.
    pub reconnect_max_ms: u64,
    /// Record both directions to this MCAP capture file; empty: off.
    pub record: String,
    /// Run serial-ingress under the real-time `SCHED_FIFO` policy at this
    /// priority (1–99), so a frame is read as soon as it arrives even when the
    /// model keeps the cores busy; 0: normal scheduling. Best effort: without
    /// the right (`CAP_SYS_NICE` or `LimitRTPRIO=`) it logs a warning and runs
    /// normally. Default 0; the Pi deployment (deploy/hybridnav.toml) sets 10.
    pub realtime_priority: u8,
}

impl Default for SerialConfig {
    fn default() -> Self {
        Self {
            port: "/dev/ttyAMA0".into(),
            baud: 115_200,
            reconnect_min_ms: 100,
            reconnect_max_ms: 5_000,
            record: String::new(),
            realtime_priority: 0,
        }
    }
}

/// `[prompt]`: prompt-builder.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct PromptConfig {
    /// Time from the trigger reaching serial-ingress to the advice deadline the
    /// llm-worker must meet, ms. Default 800, which leaves 200 ms of the 1 s
    /// trigger-to-advice budget for the serial hops and scheduling.
    pub deadline_ms: u64,
    /// Past situations retrieved as few-shot context. Default 2: each adds about
    /// 30 tokens to the prompt, ~0.1 s with SmolLM2 on two Pi/x86 cores.
    pub retrieval_k: usize,
    /// State the rule-based advisor's facts (the more open side, the allowed
    /// actions, the reward trend, …) in every prompt. Default true; false is
    /// the experiment's ablation (the grammar's and the validation's limits stay).
    pub facts: bool,
}

impl Default for PromptConfig {
    fn default() -> Self {
        Self { deadline_ms: 800, retrieval_k: 2, facts: true }
    }
}

/// `[rag]`: the retrieval store (SQLite).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct RagConfig {
    /// Database file. Default `var/rag.sqlite`.
    pub path: String,
    /// Situations kept; beyond this the oldest are deleted. Default 100 000.
    pub max_situations: u64,
    /// SQLite busy timeout, ms: how long a writer waits for a lock held by the
    /// other process before giving up (and counting the failed write). Default 200.
    pub busy_timeout_ms: u64,
    /// Hard cap of the database file, MiB (SQLite `max_page_count`): beyond it
    /// writes fail as on a full disk, are counted, and retrieval keeps working.
    /// Default 512.
    pub max_db_mb: u64,
}

impl Default for RagConfig {
    fn default() -> Self {
        Self { path: "var/rag.sqlite".into(), max_situations: 100_000, busy_timeout_ms: 200, max_db_mb: 512 }
    }
}

/// `[llm]`: llm-worker.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct LlmConfig {
    /// GGUF model file. Default `models/SmolLM2-135M-Instruct.Q4_1.gguf`.
    pub model: String,
    /// Inference threads. Default 2.
    pub threads: u32,
    /// Context size in tokens. Default 2048.
    pub context: u32,
    /// Most tokens generated per answer. Default 48.
    pub max_tokens: u32,
    /// The worker gives up on the model this long before the request's deadline
    /// and lets the fallback answer, ms. Default 30.
    pub deadline_margin_ms: u64,
    /// Run without a model: every request is answered by the fallback. Default false.
    pub fallback_only: bool,
    /// Situations (snake_case names) answered **anytime**: the rule-based
    /// advisor answers at once (a provisional advice, source `rules`), then the
    /// model's answer follows as the final one and replaces it while it is
    /// still being driven, if it differs. Default: the three action situations,
    /// `high_risk_avoidance`, `deadlock_resolution`, `navigation_optimization`
    /// (the model's ~0.1–0.5 s comes too late for them otherwise). Empty: off.
    pub anytime: Vec<String>,
    /// Anytime advice: true, the model works on a request only while its
    /// answer could still replace the provisional one — the firmware ignores
    /// a final advice that arrives after the provisional advice's TTL (400 ms
    /// for high risk, 500 ms for a navigation turn, 400 ms per step of a
    /// deadlock sequence) — so the model's deadline becomes the earlier of the
    /// request's and that TTL from the request's arrival (less
    /// `deadline_margin_ms`, as every deadline). Default false, the request's
    /// deadline (`prompt.deadline_ms`): with true, the calibration saw no
    /// high-risk answer in time, so it never learnt to keep the model off high
    /// risk, and the model spent 400 ms on every high-risk trigger instead
    /// (docs/experiment.md, *Asking again when the danger remains*;
    /// `configs/final-within-ttl.toml`).
    pub final_within_ttl: bool,
    /// A request of a situation calibrated to "never the model" (a
    /// `min_margin` of at least [`MARGIN_NEVER`]) is answered by the rules as
    /// it arrives, never queued behind the model's work on other requests or
    /// its loading (without a model it queues and is answered `no_model`).
    /// Default true; false, an ablation, queues it like any request (then
    /// it waits while the model answers another situation).
    pub never_waits: bool,
    /// With `fallback_only`: hold every answer back this long after the request
    /// arrived, ms — the rules at the model's latency, an ablation that separates
    /// timing from content. Default 0.
    pub rules_delay_ms: u64,
    /// The rule-based advisor's AdaptiveSpeed answers (share of top speed) at
    /// high, medium and low obstacle density. Default `[0.5, 0.7, 1.0]`.
    pub rules_speed: [f32; 3],
    /// How many steps of the rule-based advisor's DeadlockResolution sequence
    /// (turn toward the more open side, turn again, then forward) it answers:
    /// 1, the single turn, or 3, the whole sequence (two steps are not among
    /// the candidate answers the oracle and the model choose from). Default 3.
    pub rules_deadlock_steps: u8,
    /// Which escape the rule-based advisor answers a deadlock with:
    /// `open-turn-turn-forward` (turn toward the more open side, turn again,
    /// then forward) or `goal-turn-forward-forward` (turn once toward the
    /// goal's side, then forward twice). Either falls back to turns alone
    /// when the front is close, and to the other side when the chosen one
    /// is close. Default `open-turn-turn-forward`.
    pub rules_deadlock_escape: DeadlockEscape,
    /// How the model answers: `score` ranks the candidate answers by the
    /// model's own probabilities at the end of the prompt (one evaluation, no
    /// generation) where the candidates' first tokens tell them apart, and
    /// generates under the grammar elsewhere; `walk` ranks them the same way
    /// and, where they share first tokens, follows the likeliest next token
    /// among theirs until one candidate is left (greedy generation restricted
    /// to the candidates, evaluating only the chosen path; llm-worker's
    /// `engine::walk`); `generate` always generates. Default `score`.
    pub choice: Choice,
    /// Per situation (snake_case name): the model's answer is used only when
    /// its log-probability margin over the next candidate is at least this;
    /// otherwise the rules' answer is (source `fallback`, reason `margin`).
    /// Calibrated on training maps (docs/experiment.md; a situation with
    /// fewer than five labelled decisions keeps the value given here).
    /// Default: empty (the model's answer is always used).
    pub min_margin: std::collections::BTreeMap<String, f32>,
    /// A LoRA adapter (GGUF, `make lora`: docs/lora.md) applied to the model
    /// at `lora_scale`. Default empty: none.
    pub lora: String,
    /// The adapter's scale (llama.cpp multiplies it by the adapter's
    /// alpha / rank). Default 1.0.
    pub lora_scale: f32,
    /// Situations (snake_case) whose candidate scoring uses the adapter —
    /// those it was trained on; the others are scored by the base model.
    /// Default: what `lora` distils by default, `high_risk_avoidance`,
    /// `deadlock_resolution`, `navigation_optimization`.
    pub lora_situations: Vec<String>,
    /// A directory where the worker keeps the prompt prefixes' KV states
    /// across runs, so that it starts warm (llm-worker's `prefix_store`;
    /// 3–4 MB per prefix, ~71 MB for all of SmolLM2's). Not used with a
    /// LoRA adapter. Default `var/prefix-cache`; empty: off.
    pub prefix_cache: String,
    /// What `prefix_cache` is cut back to when the worker starts, MiB: it
    /// removes the least recently used states beyond it (those of an older
    /// model, prompt or build). During a run the worker may store more. A
    /// limit below one model's states makes every start compute some again.
    /// Default 256 (SmolLM2's take ~71 MB); 0: no limit; at most 1 048 576.
    pub prefix_cache_mb: u64,
}

/// The rule-based advisor's AdaptiveSpeed answers at high, medium and low
/// obstacle density: the default of `llm.rules_speed`, and what
/// `hybridnav_advice::fallback` answers.
pub const DEFAULT_RULES_SPEED: [f32; 3] = [0.5, 0.7, 1.0];

/// The default of `llm.rules_deadlock_steps`: the rules answer a deadlock
/// with the whole turn, turn, forward sequence.
pub const DEFAULT_RULES_DEADLOCK_STEPS: u8 = 3;

/// The rule-based advisor's deadlock escape (`llm.rules_deadlock_escape`).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub enum DeadlockEscape {
    /// Turn toward the more open side, turn again, then forward (a third
    /// turn when the front is close).
    #[default]
    OpenTurnTurnForward,
    /// Turn toward the goal's side (the other side if that one is close),
    /// then forward twice (three turns when the front is close).
    GoalTurnForwardForward,
}

/// An `llm.min_margin` at or above this means "never the model" for that
/// situation: the rules answer, the model does not run (at once, without
/// waiting in the queue, with `llm.never_waits`).
pub const MARGIN_NEVER: f32 = 1e6;

/// How the model answers (`llm.choice`).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum Choice {
    /// Rank the candidates by the model's log-probabilities.
    #[default]
    Score,
    /// Rank them, walking the tokens they share.
    Walk,
    /// Generate under the grammar.
    Generate,
}

impl LlmConfig {
    /// Whether `situation` is answered anytime.
    pub fn is_anytime(&self, situation: hybridnav_protocol::Situation) -> bool {
        self.anytime.iter().any(|s| s == situation.name())
    }

    /// Whether `situation`'s candidate scoring uses the LoRA adapter (when one is loaded).
    pub fn lora_applies(&self, situation: hybridnav_protocol::Situation) -> bool {
        self.lora_situations.iter().any(|s| s == situation.name())
    }

    /// The margin threshold of `situation`, if one is set.
    pub fn margin_for(&self, situation: hybridnav_protocol::Situation) -> Option<f32> {
        self.min_margin.get(situation.name()).copied()
    }

    /// Whether the rules always answer `situation` (its margin is "never").
    pub fn never_model(&self, situation: hybridnav_protocol::Situation) -> bool {
        self.margin_for(situation).is_some_and(|m| m >= MARGIN_NEVER)
    }
}

impl Default for LlmConfig {
    fn default() -> Self {
        Self {
            model: "models/SmolLM2-135M-Instruct.Q4_1.gguf".into(),
            threads: 2,
            context: 2048,
            max_tokens: 48,
            deadline_margin_ms: 30,
            fallback_only: false,
            anytime: ["high_risk_avoidance", "deadlock_resolution", "navigation_optimization"]
                .map(String::from)
                .to_vec(),
            final_within_ttl: false,
            never_waits: true,
            rules_delay_ms: 0,
            rules_speed: DEFAULT_RULES_SPEED,
            rules_deadlock_steps: DEFAULT_RULES_DEADLOCK_STEPS,
            rules_deadlock_escape: DeadlockEscape::OpenTurnTurnForward,
            choice: Choice::Score,
            min_margin: std::collections::BTreeMap::new(),
            lora: String::new(),
            lora_scale: 1.0,
            lora_situations: ["high_risk_avoidance", "deadlock_resolution", "navigation_optimization"]
                .map(String::from)
                .to_vec(),
            prefix_cache: "var/prefix-cache".into(),
            prefix_cache_mb: 256,
        }
    }
}

/// `[feedback]`: feedback-evaluator.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct FeedbackConfig {
    /// Correction prompts per trigger at most. Default 1.
    pub max_correction_rounds: u8,
    /// Period of the LLM-dependence report (bus and log), s. Default 10.
    pub report_every_s: u64,
    /// An advice without an Outcome after this long is given up on, ms. Default 10 000.
    pub outcome_timeout_ms: u64,
    /// What says whether an advice worked: `horizon` (what followed its
    /// trigger, labelled per situation; corrections only for condemned
    /// parameter advice) or `reward` (the mean reward after it exceeds the mean
    /// before; every ineffective advice corrected — the behaviour before
    /// horizons, kept for the experiment's ablation). Default `horizon`.
    pub labels: Labels,
}

/// How advice is judged (`feedback.labels`).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum Labels {
    /// The horizon's label.
    #[default]
    Horizon,
    /// Mean reward after > before.
    Reward,
}

impl Default for FeedbackConfig {
    fn default() -> Self {
        Self { max_correction_rounds: 1, report_every_s: 10, outcome_timeout_ms: 10_000, labels: Labels::Horizon }
    }
}

/// `[supervisor]`: the `hybridnav` supervisor.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct SupervisorConfig {
    /// First restart delay of a service that died, ms. Default 200.
    pub restart_min_ms: u64,
    /// Restart delays double up to this, ms. Default 10 000.
    pub restart_max_ms: u64,
    /// A service that ran this long before dying restarts at the minimum delay, ms.
    /// Default 30 000.
    pub stable_after_ms: u64,
    /// On shutdown, SIGKILL what has not exited after SIGTERM within this, ms.
    /// Default 3000.
    pub stop_timeout_ms: u64,
    /// Directory of the service binaries; empty: next to the `hybridnav` binary.
    pub bin_dir: String,
    /// A running service whose heartbeats stop for this long is hung: it is
    /// killed and restarted like a dead one, ms. Default 5000 (five heartbeats
    /// at the default period); 0 turns the check off.
    pub hang_timeout_ms: u64,
    /// Time a started service gets before its first heartbeat, on top of
    /// `hang_timeout_ms`, ms. Default 30 000 (a model loading on a Pi).
    pub startup_grace_ms: u64,
}

impl Default for SupervisorConfig {
    fn default() -> Self {
        Self {
            restart_min_ms: 200,
            restart_max_ms: 10_000,
            stable_after_ms: 30_000,
            stop_timeout_ms: 3_000,
            bin_dir: String::new(),
            hang_timeout_ms: 5_000,
            startup_grace_ms: 30_000,
        }
    }
}

/// Log output format.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    /// Human-readable lines.
    #[default]
    Text,
    /// One JSON object per line.
    Json,
}

/// `[log]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(default, deny_unknown_fields)]
pub struct LogConfig {
    /// `text` or `json`. Default text. Levels come from `RUST_LOG` (default `info`).
    pub format: LogFormat,
}

/// The whole file.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// `[bus]`.
    pub bus: BusConfig,
    /// `[serial]`.
    pub serial: SerialConfig,
    /// `[prompt]`.
    pub prompt: PromptConfig,
    /// `[rag]`.
    pub rag: RagConfig,
    /// `[llm]`.
    pub llm: LlmConfig,
    /// `[feedback]`.
    pub feedback: FeedbackConfig,
    /// `[supervisor]`.
    pub supervisor: SupervisorConfig,
    /// `[log]`.
    pub log: LogConfig,
}

/// The config a deployment installs (`deploy/`), found when no `--config` and
/// no `HYBRIDNAV_CONFIG` name one.
pub const SYSTEM_CONFIG: &str = "/etc/hybridnav/hybridnav.toml";

/// Where [`Config::discover`] found the config.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Source {
    /// `--config FILE`.
    Flag(PathBuf),
    /// `HYBRIDNAV_CONFIG`.
    Env(PathBuf),
    /// [`SYSTEM_CONFIG`].
    System(PathBuf),
    /// No file: the defaults.
    Defaults,
}

impl std::fmt::Display for Source {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Source::Flag(p) => write!(f, "{} (--config)", p.display()),
            Source::Env(p) => write!(f, "{} (HYBRIDNAV_CONFIG)", p.display()),
            Source::System(p) => write!(f, "{} (system config)", p.display()),
            Source::Defaults => f.write_str("the defaults (no config file)"),
        }
    }
}

/// A problem in a config file, located.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{file}{}{}: {message}", line.map(|l| format!(":{l}")).unwrap_or_default(), key.as_ref().map(|k| format!(": {k}")).unwrap_or_default())]
pub struct CheckError {
    /// The file.
    pub file: String,
    /// Line (1-based), when known.
    pub line: Option<usize>,
    /// `section.key`, when the problem is a value.
    pub key: Option<String>,
    /// What is wrong.
    pub message: String,
}

/// The line of `section.key` in a TOML text: the first `key =` after the
/// `[section]` header (or the section header itself for a table-valued key).
fn line_of(text: &str, dotted: &str) -> Option<usize> {
    let (section, key) = dotted.split_once('.')?;
    let mut in_section = false;
    for (i, l) in text.lines().enumerate() {
        let t = l.trim();
        if t.starts_with('[') {
            let name = t.trim_start_matches('[').trim_end_matches(']').trim();
            in_section = name == section;
            if name == dotted {
                return Some(i + 1);
            }
            continue;
        }
        if in_section && t.split('=').next().is_some_and(|k| k.trim() == key) {
            return Some(i + 1);
        }
    }
    None
}

fn check(ok: bool, key: &'static str, message: impl FnOnce() -> String) -> Result<(), ConfigError> {
    if ok { Ok(()) } else { Err(ConfigError::Invalid { key, message: message() }) }
}

fn range<T: PartialOrd + std::fmt::Display + Copy>(key: &'static str, v: T, lo: T, hi: T) -> Result<(), ConfigError> {
    check(v >= lo && v <= hi, key, || format!("must be between {lo} and {hi}, got {v}"))
}

impl Config {
    /// Parses and validates TOML text; `origin` names it in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<Config, ConfigError> {
        let cfg: Config =
            toml::from_str(text).map_err(|e| ConfigError::Parse { path: origin.into(), message: e.to_string() })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Reads, parses and validates a file.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.to_path_buf(), source })?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// Finds the config as users expect: `explicit` (a `--config` flag), else
    /// the file named by `HYBRIDNAV_CONFIG`, else [`SYSTEM_CONFIG`] if it
    /// exists, else the defaults. Returns it with where it came from.
    pub fn discover(explicit: Option<&Path>) -> Result<(Config, Source), ConfigError> {
        if let Some(p) = explicit {
            return Ok((Self::load(p)?, Source::Flag(p.to_path_buf())));
        }
        if let Some(p) = std::env::var_os("HYBRIDNAV_CONFIG").filter(|v| !v.is_empty()) {
            let p = PathBuf::from(p);
            return Ok((Self::load(&p)?, Source::Env(p)));
        }
        let sys = Path::new(SYSTEM_CONFIG);
        if sys.is_file() {
            return Ok((Self::load(sys)?, Source::System(sys.to_path_buf())));
        }
        Ok((Config::default(), Source::Defaults))
    }

    /// Checks a file and says where each problem is: TOML syntax and unknown
    /// keys come with toml's line and column; a value out of range with the
    /// line of its key in the file.
    pub fn check_file(path: &Path) -> Result<Config, CheckError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| CheckError {
            file: file.clone(),
            line: None,
            key: None,
            message: e.to_string(),
        })?;
        match toml::from_str::<Config>(&text) {
            Err(e) => {
                // 1-based: the newlines before the span's start, plus one.
                let line = e
                    .span()
                    .map(|sp| text.as_bytes()[..sp.start.min(text.len())].iter().filter(|&&b| b == b'\n').count() + 1);
                Err(CheckError { file, line, key: None, message: e.message().to_string() })
            }
            Ok(cfg) => match cfg.validate() {
                Ok(()) => Ok(cfg),
                Err(ConfigError::Invalid { key, message }) => {
                    Err(CheckError { file, line: line_of(&text, key), key: Some(key.to_string()), message })
                }
                Err(other) => Err(CheckError { file, line: None, key: None, message: other.to_string() }),
            },
        }
    }

    /// Loads `path` if given, else the defaults.
    pub fn load_or_default(path: Option<&Path>) -> Result<Config, ConfigError> {
        match path {
            Some(p) => Self::load(p),
            None => Ok(Config::default()),
        }
    }

    /// Checks every value range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let ns = &self.bus.namespace;
        check(
            !ns.is_empty() && ns.len() <= 64 && ns.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c)),
            "bus.namespace",
            || format!("must be 1-64 characters of [A-Za-z0-9._-], got {ns:?}"),
        )?;
        range("bus.heartbeat_ms", self.bus.heartbeat_ms, 50, 60_000)?;
        check(!self.serial.port.is_empty(), "serial.port", || "must not be empty".into())?;
        range("serial.baud", self.serial.baud, 1_200, 4_000_000)?;
        range("serial.reconnect_min_ms", self.serial.reconnect_min_ms, 1, 60_000)?;
        range("serial.reconnect_max_ms", self.serial.reconnect_max_ms, self.serial.reconnect_min_ms, 600_000)?;
        range("serial.realtime_priority", self.serial.realtime_priority, 0, 99)?;
        range("prompt.deadline_ms", self.prompt.deadline_ms, 10, 60_000)?;
        range("prompt.retrieval_k", self.prompt.retrieval_k, 0, 16)?;
        check(!self.rag.path.is_empty(), "rag.path", || "must not be empty".into())?;
        range("rag.max_situations", self.rag.max_situations, 10, 100_000_000)?;
        range("rag.busy_timeout_ms", self.rag.busy_timeout_ms, 0, 60_000)?;
        range("rag.max_db_mb", self.rag.max_db_mb, 1, 1_048_576)?;
        range("llm.threads", self.llm.threads, 1, 256)?;
        range("llm.context", self.llm.context, 256, 131_072)?;
        range("llm.max_tokens", self.llm.max_tokens, 4, 512)?;
        range("llm.deadline_margin_ms", self.llm.deadline_margin_ms, 0, 10_000)?;
        range("llm.prefix_cache_mb", self.llm.prefix_cache_mb, 0, 1_048_576)?;
        let known = |n: &str| hybridnav_protocol::Situation::ALL.iter().any(|s| s.name() == n);
        for n in &self.llm.anytime {
            check(known(n), "llm.anytime", || format!("unknown situation {n:?}"))?;
        }
        for n in &self.llm.lora_situations {
            check(known(n), "llm.lora_situations", || format!("unknown situation {n:?}"))?;
        }
        for (n, m) in &self.llm.min_margin {
            check(known(n), "llm.min_margin", || format!("unknown situation {n:?}"))?;
            check(m.is_finite() && *m >= 0.0, "llm.min_margin", || format!("{n}: must be a number >= 0, got {m}"))?;
        }
        range("llm.rules_delay_ms", self.llm.rules_delay_ms, 0, 10_000)?;
        let steps = self.llm.rules_deadlock_steps;
        check(matches!(steps, 1 | 3), "llm.rules_deadlock_steps", || format!("must be 1 or 3, got {steps}"))?;
        for v in self.llm.rules_speed {
            check(v.is_finite() && v > 0.0 && v <= 1.0, "llm.rules_speed", || format!("must be in (0, 1], got {v}"))?;
        }
        let ls = self.llm.lora_scale;
        check(ls.is_finite() && (0.0..=16.0).contains(&ls), "llm.lora_scale", || {
            format!("must be in [0, 16], got {ls}")
        })?;
        range("feedback.max_correction_rounds", self.feedback.max_correction_rounds, 0, 8)?;
        range("feedback.report_every_s", self.feedback.report_every_s, 1, 3_600)?;
        range("feedback.outcome_timeout_ms", self.feedback.outcome_timeout_ms, 100, 600_000)?;
        range("supervisor.restart_min_ms", self.supervisor.restart_min_ms, 1, 60_000)?;
        range("supervisor.restart_max_ms", self.supervisor.restart_max_ms, self.supervisor.restart_min_ms, 3_600_000)?;
        range("supervisor.stop_timeout_ms", self.supervisor.stop_timeout_ms, 10, 600_000)?;
        range("supervisor.hang_timeout_ms", self.supervisor.hang_timeout_ms, 0, 600_000)?;
        range("supervisor.startup_grace_ms", self.supervisor.startup_grace_ms, 0, 600_000)?;
        check(
            self.supervisor.hang_timeout_ms == 0 || self.supervisor.hang_timeout_ms >= 2 * self.bus.heartbeat_ms,
            "supervisor.hang_timeout_ms",
            || format!("must be 0 or at least two heartbeats ({} ms)", 2 * self.bus.heartbeat_ms),
        )?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_file_is_the_defaults() {
        let text = include_str!("../../../configs/hybridnav.toml");
        assert_eq!(Config::from_toml(text, "hybridnav.toml").unwrap(), Config::default());
    }

    #[test]
    fn the_deployed_file_is_valid() {
        let text = include_str!("../../../deploy/hybridnav.toml");
        let c = Config::from_toml(text, "deploy/hybridnav.toml").unwrap();
        assert_eq!(c.bus.iceoryx2_config, "/etc/hybridnav/iceoryx2.toml");
        assert_eq!(c.llm.threads, 3);
        assert_eq!(c.llm.prefix_cache, "/var/lib/hybridnav/prefix-cache");
    }

    #[test]
    fn a_checked_file_names_the_file_line_and_key_of_the_problem() {
        let dir = std::env::temp_dir().join(format!("hybridnav-config-check-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("c.toml");
        std::fs::write(&f, "[bus]\nheartbeat_ms = 1000\n\n[serial]\nport = \"/dev/x\"\nbaud = 7\n").unwrap();
        let e = Config::check_file(&f).unwrap_err();
        assert_eq!((e.line, e.key.as_deref()), (Some(6), Some("serial.baud")), "{e}");
        assert!(e.to_string().contains("c.toml:6: serial.baud: must be between"), "{e}");
        std::fs::write(&f, "[serial]\nbaud = 9600\nbaudrate = 1\n").unwrap();
        let e = Config::check_file(&f).unwrap_err();
        assert_eq!(e.line, Some(3), "{e}");
        assert!(e.message.contains("baudrate"), "{e}");
        std::fs::write(&f, "[serial]\nbaud = 9600\n").unwrap();
        assert!(Config::check_file(&f).is_ok());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn an_unknown_key_is_named() {
        let e = Config::from_toml("[serial]\nbaudrate = 9600\n", "x.toml").unwrap_err().to_string();
        assert!(e.contains("baudrate"), "{e}");
        let e = Config::from_toml("[seriall]\n", "x.toml").unwrap_err().to_string();
        assert!(e.contains("seriall"), "{e}");
    }

    #[test]
    fn a_bad_value_is_named() {
        let e = Config::from_toml("[serial]\nbaud = 7\n", "x.toml").unwrap_err().to_string();
        assert_eq!(e, "serial.baud: must be between 1200 and 4000000, got 7");
        let e = Config::from_toml("[llm]\nthreads = \"two\"\n", "x.toml").unwrap_err().to_string();
        assert!(e.contains("threads"), "{e}");
        let e = Config::from_toml("[bus]\nnamespace = \"a b\"\n", "x.toml").unwrap_err().to_string();
        assert!(e.starts_with("bus.namespace"), "{e}");
        let e = Config::from_toml("[log]\nformat = \"xml\"\n", "x.toml").unwrap_err().to_string();
        assert!(e.contains("format") || e.contains("xml"), "{e}");
        let e = Config::from_toml("[llm]\nrules_deadlock_steps = 2\n", "x.toml").unwrap_err().to_string();
        assert_eq!(e, "llm.rules_deadlock_steps: must be 1 or 3, got 2");
    }

    #[test]
    fn the_deadlock_escape_is_read_by_its_name() {
        let c = Config::from_toml("[llm]\nrules_deadlock_escape = \"goal-turn-forward-forward\"\n", "x.toml").unwrap();
        assert_eq!(c.llm.rules_deadlock_escape, DeadlockEscape::GoalTurnForwardForward);
        assert_eq!(Config::default().llm.rules_deadlock_escape, DeadlockEscape::OpenTurnTurnForward);
        assert!(Config::from_toml("[llm]\nrules_deadlock_escape = \"goal\"\n", "x.toml").is_err());
    }

    #[test]
    fn a_config_survives_a_toml_round_trip() {
        let mut c = Config::default();
        c.bus.namespace = "x-1".into();
        c.llm.threads = 1;
        let text = toml::to_string(&c).unwrap();
        assert_eq!(Config::from_toml(&text, "t").unwrap(), c);
    }

    #[test]
    fn a_missing_file_is_a_clear_error() {
        let e = Config::load(Path::new("/nonexistent/h.toml")).unwrap_err().to_string();
        assert!(e.starts_with("cannot read /nonexistent/h.toml"), "{e}");
    }
}
