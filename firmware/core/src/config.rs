//! Every tunable of the control loop, with its default and the reason for it.

use hybridnav_protocol::Situation;

/// Distance bands of the discretiser.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BandThresholds {
    /// A reading at or below this is Close. Default 0.20 m: at the robot's top
    /// speed of 0.30 m/s that is 0.67 s of travel, enough for an arc turn
    /// (3 rad/s) to swing the front sensor off the obstacle before contact.
    pub close_mm: u16,
    /// A reading above this is Far. Default 0.50 m: beyond that, an obstacle needs
    /// no reaction for at least 1.7 s at top speed (17 agent steps).
    pub far_mm: u16,
}

impl Default for BandThresholds {
    fn default() -> Self {
        Self { close_mm: 200, far_mm: 500 }
    }
}

/// Sensor sanitising.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorConfig {
    /// Readings above this (or the VL53L0X's 8190/8191 "no target" codes) mean
    /// "nothing within range" and are clamped to it. Default 2.0 m, the
    /// VL53L0X's long-range limit.
    pub max_range_mm: u16,
    /// Readings below this are unreliable and clamped up to it (the VL53L0X
    /// reports a few mm for targets closer than ~30 mm). Default 30 mm.
    pub min_range_mm: u16,
    /// A failed read reuses the sensor's last good value for this many steps,
    /// then the loop enters safe stop until the sensor answers. Default 3 (30 ms).
    pub fault_hold_steps: u8,
}

impl Default for SensorConfig {
    fn default() -> Self {
        Self { max_range_mm: 2000, min_range_mm: 30, fault_hold_steps: 3 }
    }
}

/// Q-learning hyper-parameters (paper Table 1 and §3.1).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LearningConfig {
    /// Learning rate α. Paper: 0.1.
    pub alpha: f32,
    /// Discount γ. Paper: 0.9.
    pub gamma: f32,
    /// Initial ε. Paper: 1.0.
    pub epsilon_start: f32,
    /// ε multiplier per episode. Paper: 0.995.
    pub epsilon_decay: f32,
    /// ε floor. The paper's algorithm listing says 0.01, its Tables 1 and 4 say
    /// 0.1; default 0.1, the tables' value.
    pub epsilon_min: f32,
    /// 100 Hz steps per agent step: the policy chooses (and the table learns) at
    /// 100 Hz / `agent_period_steps`. Default 10 (10 Hz): with γ = 0.9 the
    /// discounted horizon is ~10 agent steps = 1 s, the time an obstacle takes to
    /// close 0.3 m; at 100 Hz the same γ would see only 0.1 s ahead.
    pub agent_period_steps: u16,
    /// Whether the table learns (false: frozen, for evaluation of a trained table).
    pub learn: bool,
}

impl Default for LearningConfig {
    fn default() -> Self {
        Self {
            alpha: 0.1,
            gamma: 0.9,
            epsilon_start: 1.0,
            epsilon_decay: 0.995,
            epsilon_min: 0.1,
            agent_period_steps: 10,
            learn: true,
        }
    }
}

/// The reward function (see [`crate::reward`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RewardConfig {
    /// Reward per metre of progress toward the goal. Default 10: driving straight
    /// at the goal at full speed earns +0.3 per agent step.
    pub progress_per_m: f32,
    /// Cost per 100 Hz step. Default 0.005 (0.05 per agent step), so standing
    /// still is worse than any progress.
    pub step_cost: f32,
    /// Penalty per 100 Hz step while any reading is at or below `near_miss_mm`.
    /// Default 0.02.
    pub near_miss_penalty: f32,
    /// Near-miss distance. Default 0.12 m.
    pub near_miss_mm: u16,
    /// Terminal reward of a collision. Default −10.
    pub collision: f32,
    /// Terminal reward of reaching the goal. Default +10.
    pub goal: f32,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            progress_per_m: 10.0,
            step_cost: 0.005,
            near_miss_penalty: 0.02,
            near_miss_mm: 120,
            collision: -10.0,
            goal: 10.0,
        }
    }
}

/// The decision function that asks the Pi for help (paper §5).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DecisionConfig {
    /// Master switch: false runs the local policy alone (methods `q`, `dqn`).
    pub enabled: bool,
    /// Per-situation switch, by [`Situation::index`].
    pub situation_enabled: [bool; 7],
    /// Per-situation cooldown in ms, by [`Situation::index`]: a situation does not
    /// fire again within this time of its last trigger.
    pub cooldown_ms: [u32; 7],
    /// A trigger waits this long for its advice before another may fire
    /// (HighRiskAvoidance does not wait). Default 1.5 s, above the 1 s budget.
    pub advice_timeout_ms: u32,
    /// HighRiskAvoidance: a reading at or below this. Default 0.08 m.
    pub critical_mm: u16,
    /// DeadlockResolution: agent steps in the window (≤ 16). Default 16 (1.6 s).
    pub deadlock_window: u8,
    /// DeadlockResolution: less progress than this over the window. Default
    /// 0.05 m (a tenth of what driving at the goal covers in 1.6 s).
    pub deadlock_min_progress_mm: u16,
    /// DeadlockResolution: at most this many distinct states in the window.
    pub deadlock_max_distinct_states: u8,
    /// DeadlockResolution: at least this many switches between the same two
    /// actions in the window count as oscillation.
    pub deadlock_min_oscillations: u8,
    /// NavigationOptimization: best − second-best Q below this, while some reading
    /// is not Far. Default 0.02.
    pub navigation_margin: f32,
    /// QTableEnhancement: a visited state whose best Q is below this is "low".
    pub q_low: f32,
    /// QTableEnhancement: fire when at least this share of the last
    /// `deadlock_window` agent steps visited low states.
    pub q_low_share: f32,
    /// AdaptiveExploration / LearningRateOptimization: agent steps per statistics
    /// window. Default 50 (5 s).
    pub stats_window: u16,
    /// AdaptiveExploration: |mean reward change| between consecutive windows
    /// below this is a stall. Default 0.01.
    pub stall_reward_delta: f32,
    /// LearningRateOptimization: share of TD-error sign flips above this, with
    /// mean |TD| above `td_high`, is oscillation.
    pub td_flip_share: f32,
    /// LearningRateOptimization: see `td_flip_share`.
    pub td_high: f32,
    /// LearningRateOptimization: mean |TD| below this is a stall.
    pub td_low: f32,
    /// AdaptiveSpeed: 100 Hz steps in the obstacle-density window. Default 100.
    pub density_window_steps: u16,
    /// AdaptiveSpeed: fire when density moved this far from its value at the last
    /// speed trigger. Default 0.3.
    pub density_change: f32,
}

/// HighRiskAvoidance's default cooldown, ms: one high-risk answer's TTL
/// (400 ms, `hybridnav_advice::answer::HIGH_RISK_TTL_MS`) plus 100 ms, one
/// agent step. High risk is checked at every 10 ms control step, so a reading
/// still at or below `critical_mm` 500 ms after the trigger asks again then:
/// about one agent step of the local policy after the answer has run out,
/// when the answer came within a few ms of the trigger (the rules'
/// provisional answer does). An answer that takes longer than 100 ms (the
/// `rules-delayed` and `no-anytime` ablations) is cut short by the next
/// trigger. With 2 s, the robot drove back into what it had just turned from
/// before it could ask again: on twenty generated worlds (docs/experiment.md,
/// *Asking again when the danger remains*) 24 of Q+rules' 26 static
/// collisions came within 2 s of the last high-risk trigger, only 1 within
/// 0.5 s — after its answer had run out, before it could ask again.
pub const HIGH_RISK_COOLDOWN_MS: u32 = 500;

impl Default for DecisionConfig {
    fn default() -> Self {
        let mut cooldown_ms = [0; 7];
        // The LLM is for hard cases (paper §5): these keep it to a few calls a
        // minute even when every situation keeps firing — but high-risk
        // avoidance, the reflex, asks again as soon as its answer has run out
        // (see HIGH_RISK_COOLDOWN_MS).
        cooldown_ms[Situation::HighRiskAvoidance.index()] = HIGH_RISK_COOLDOWN_MS;
        cooldown_ms[Situation::DeadlockResolution.index()] = 5_000;
        cooldown_ms[Situation::NavigationOptimization.index()] = 5_000;
        cooldown_ms[Situation::QTableEnhancement.index()] = 10_000;
        cooldown_ms[Situation::AdaptiveExploration.index()] = 20_000;
        cooldown_ms[Situation::LearningRateOptimization.index()] = 20_000;
        cooldown_ms[Situation::AdaptiveSpeed.index()] = 10_000;
        Self {
            enabled: true,
            situation_enabled: [true; 7],
            cooldown_ms,
            advice_timeout_ms: 1_500,
            critical_mm: 80,
            deadlock_window: 16,
            deadlock_min_progress_mm: 50,
            deadlock_max_distinct_states: 3,
            deadlock_min_oscillations: 6,
            navigation_margin: 0.02,
            q_low: -0.5,
            q_low_share: 0.5,
            stats_window: 50,
            stall_reward_delta: 0.01,
            td_flip_share: 0.6,
            td_high: 0.5,
            td_low: 0.001,
            density_window_steps: 100,
            density_change: 0.3,
        }
    }
}

/// Advice application.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdviceConfig {
    /// Advice for a trigger older than this is ignored (corrections arrive a few
    /// seconds after their trigger). Default 8 s.
    pub max_age_ms: u32,
    /// Longest TTL honoured, for actions and for parameter changes alike (an
    /// advised ε, α or speed holds for its TTL, then the controller's own value
    /// returns). Default 3 s.
    pub max_ttl_ms: u16,
    /// TTL used when an advice gives 0. Default 1 s.
    pub default_ttl_ms: u16,
    /// After an advice expires, rewards are still attributed to it for this long
    /// before its Outcome is sent. Default 1 s.
    pub tail_ms: u16,
    /// Q adjustments are clamped to ±this. Default 1.0.
    pub max_q_delta: f32,
    /// Agent steps of reward history behind `reward_before`. Default 10 (1 s).
    pub before_window: u8,
    /// Allowed ε range.
    pub epsilon_range: (f32, f32),
    /// Allowed α range.
    pub alpha_range: (f32, f32),
    /// Allowed speed range (share of top speed).
    pub speed_range: (f32, f32),
    /// How long after each trigger its consequences are measured and sent as a
    /// Horizon frame (see [`crate::horizon`]). Default 3 s: the time a turn
    /// needs to clear an obstacle and the robot to drive ~0.5 m past it.
    pub horizon_ms: u16,
    /// Whether advised ε, α and speed are lent for the advice's TTL (true) or
    /// kept until another advice changes them (false: the behaviour before
    /// parameters were lent, for the experiment's ablation). Default true.
    pub lend_parameters: bool,
}

impl Default for AdviceConfig {
    fn default() -> Self {
        Self {
            max_age_ms: 8_000,
            max_ttl_ms: 3_000,
            default_ttl_ms: 1_000,
            tail_ms: 1_000,
            max_q_delta: 1.0,
            before_window: 10,
            epsilon_range: (0.01, 1.0),
            alpha_range: (0.01, 0.5),
            speed_range: (0.2, 1.0),
            horizon_ms: 3_000,
            lend_parameters: true,
        }
    }
}

/// The serial link budget.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LinkConfig {
    /// UART bytes per second: baud / 10 for 8N1. Default 11 520 (115 200 baud).
    pub bytes_per_s: u32,
    /// Send telemetry every this many 100 Hz steps. Default 5 (20 Hz).
    pub telemetry_every: u16,
    /// Telemetry is only sent while the byte credit exceeds the frame plus this
    /// reserve, kept for triggers and outcomes. Default 256 bytes.
    pub reserve_bytes: u32,
    /// Heartbeat period. Default 1 s.
    pub heartbeat_ms: u32,
}

impl Default for LinkConfig {
    fn default() -> Self {
        Self { bytes_per_s: 11_520, telemetry_every: 5, reserve_bytes: 256, heartbeat_ms: 1_000 }
    }
}

/// Everything the [`crate::Controller`] needs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ControllerConfig {
    /// Discretiser bands.
    pub bands: BandThresholds,
    /// Sensor sanitising.
    pub sensors: SensorConfig,
    /// Q-learning.
    pub learning: LearningConfig,
    /// Reward function.
    pub reward: RewardConfig,
    /// Decision function.
    pub decision: DecisionConfig,
    /// Advice application.
    pub advice: AdviceConfig,
    /// Serial link.
    pub link: LinkConfig,
    /// Initial speed scale in (0, 1] of the top wheel speed. Default 1.0.
    pub initial_speed: f32,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            bands: BandThresholds::default(),
            sensors: SensorConfig::default(),
            learning: LearningConfig::default(),
            reward: RewardConfig::default(),
            decision: DecisionConfig::default(),
            advice: AdviceConfig::default(),
            link: LinkConfig::default(),
            initial_speed: 1.0,
        }
    }
}
