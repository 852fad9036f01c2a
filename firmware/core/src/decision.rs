//! The decision function (paper §5): when to ask the Pi for help, and which of
//! the seven prompt situations applies.
//!
//! HighRiskAvoidance is checked every 100 Hz step; the others at agent steps
//! (10 Hz). The first situation in [`Situation::ALL`] order that fires wins. A
//! situation stays quiet for its cooldown after firing, and while a trigger waits
//! for its advice (up to `advice_timeout_ms`) only HighRiskAvoidance may fire.
//!
//! | situation | fires when |
//! |---|---|
//! | HighRiskAvoidance | a reading ≤ `critical_mm` |
//! | DeadlockResolution | the window (`deadlock_window` agent steps) is full, progress toward the goal < `deadlock_min_progress_mm`, and either ≤ `deadlock_max_distinct_states` distinct states or ≥ `deadlock_min_oscillations` A-B-A action switches |
//! | NavigationOptimization | best − second-best Q (or DQN output) < `navigation_margin` and some reading is not Far |
//! | QTableEnhancement (Q) | ≥ `q_low_share` of the window's states have best Q < `q_low` |
//! | AdaptiveExploration (Q) | at the end of a `stats_window`, mean reward moved less than `stall_reward_delta` since the previous window |
//! | LearningRateOptimization (Q) | at the end of a `stats_window`, TD errors flip sign in > `td_flip_share` of updates with mean \|TD\| > `td_high` (oscillation), or mean \|TD\| < `td_low` (stall) |
//! | AdaptiveSpeed | the share of Close/Medium readings over `density_window_steps` moved more than `density_change` since the last speed trigger |

use crate::config::DecisionConfig;
use crate::discretise::{Band, State};
use crate::qlearning::{QTable, margin};
use heapless::{Deque, Vec};
use hybridnav_protocol::{
    Action, MAX_LOW_Q, MAX_REWARDS, MAX_WINDOW, N_ACTIONS, Policy, QEntry, Situation, TriggerContext,
};

/// One agent step, as the decision function remembers it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AgentSample {
    /// State id.
    pub state: u8,
    /// Action driven.
    pub action: Action,
    /// Distance to the goal in mm, if known.
    pub goal_mm: Option<u32>,
    /// Whether the state's best Q-value was below `q_low` (Q policy).
    pub low_q: bool,
}

/// What the decision function looks at in one step.
pub struct Observation<'a> {
    /// MCU time in ms.
    pub now_ms: u64,
    /// Sanitised distances.
    pub distances_mm: [u16; 3],
    /// The current state.
    pub state: State,
    /// Q-values (or DQN outputs) of the current state.
    pub q: [f32; N_ACTIONS],
    /// The policy that runs.
    pub policy: Policy,
    /// The table (for QTableEnhancement).
    pub table: &'a QTable,
    /// ε, α, speed.
    pub epsilon: f32,
    /// Learning rate.
    pub alpha: f32,
    /// Speed scale.
    pub speed: f32,
    /// Whether this step is an agent step.
    pub agent_step: bool,
}

/// Running mean over a fixed number of samples, then reset.
#[derive(Clone, Copy, Debug, Default)]
struct Batch {
    sum: f32,
    n: u16,
}

/// The decision function's state.
#[derive(Clone)]
pub struct DecisionFunction {
    cfg: DecisionConfig,
    last_fired_ms: [Option<u64>; 7],
    awaiting: Option<(u32, u64)>,
    window: Deque<AgentSample, MAX_WINDOW>,
    reward_batch: Batch,
    reward_means: Deque<f32, MAX_REWARDS>,
    reward_window_done: bool,
    td_abs: Batch,
    td_flips: u16,
    td_last_sign: i8,
    td_window_done: Option<(f32, f32)>,
    density_ring: [u8; 256],
    density_at: usize,
    density_len: usize,
    density_sum: u32,
    density_ref: Option<f32>,
}

impl DecisionFunction {
    /// A decision function with nothing observed.
    pub fn new(cfg: DecisionConfig) -> Self {
        Self {
            cfg,
            last_fired_ms: [None; 7],
            awaiting: None,
            window: Deque::new(),
            reward_batch: Batch::default(),
            reward_means: Deque::new(),
            reward_window_done: false,
            td_abs: Batch::default(),
            td_flips: 0,
            td_last_sign: 0,
            td_window_done: None,
            density_ring: [0; 256],
            density_at: 0,
            density_len: 0,
            density_sum: 0,
            density_ref: None,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &DecisionConfig {
        &self.cfg
    }

    /// Turns asking for help on or off (the `enabled` master switch).
    pub fn set_enabled(&mut self, on: bool) {
        self.cfg.enabled = on;
    }

    /// Forgets the windows (new episode); cooldowns and the density reference stay.
    pub fn reset_windows(&mut self) {
        self.window.clear();
        self.reward_batch = Batch::default();
        self.reward_window_done = false;
        self.td_abs = Batch::default();
        self.td_flips = 0;
        self.td_last_sign = 0;
        self.td_window_done = None;
    }

    /// Records the obstacle density of one 100 Hz step.
    pub fn observe_step(&mut self, bands: [Band; 3]) {
        let n = self.cfg.density_window_steps.clamp(1, 255) as usize;
        let v = bands.iter().filter(|b| **b != Band::Far).count() as u8;
        if self.density_len == n {
            let old = (self.density_at + 256 - n) % 256;
            self.density_sum -= u32::from(self.density_ring[old]);
        } else {
            self.density_len += 1;
        }
        self.density_ring[self.density_at] = v;
        self.density_sum += u32::from(v);
        self.density_at = (self.density_at + 1) % 256;
    }

    /// Share of readings in Close or Medium over the density window.
    pub fn obstacle_density(&self) -> f32 {
        if self.density_len == 0 { 0.0 } else { self.density_sum as f32 / (3 * self.density_len) as f32 }
    }

    /// Records one agent step: its sample and its reward.
    pub fn observe_agent_step(&mut self, sample: AgentSample, reward: f32) {
        let len = usize::from(self.cfg.deadlock_window).clamp(2, MAX_WINDOW);
        while self.window.len() >= len {
            self.window.pop_front();
        }
        let _ = self.window.push_back(sample);
        self.reward_batch.sum += reward;
        self.reward_batch.n += 1;
        if self.reward_batch.n >= self.cfg.stats_window.max(1) {
            let mean = self.reward_batch.sum / f32::from(self.reward_batch.n);
            if self.reward_means.is_full() {
                self.reward_means.pop_front();
            }
            let _ = self.reward_means.push_back(mean);
            self.reward_batch = Batch::default();
            self.reward_window_done = true;
        }
    }

    /// Records the TD error of one Q update.
    pub fn observe_td(&mut self, td: f32) {
        let sign = if td > 0.0 {
            1
        } else if td < 0.0 {
            -1
        } else {
            0
        };
        if sign != 0 && self.td_last_sign != 0 && sign != self.td_last_sign {
            self.td_flips += 1;
        }
        if sign != 0 {
            self.td_last_sign = sign;
        }
        self.td_abs.sum += libm::fabsf(td);
        self.td_abs.n += 1;
        if self.td_abs.n >= self.cfg.stats_window.max(1) {
            let n = f32::from(self.td_abs.n);
            self.td_window_done = Some((self.td_abs.sum / n, f32::from(self.td_flips) / (n - 1.0).max(1.0)));
            self.td_abs = Batch::default();
            self.td_flips = 0;
        }
    }

    /// Marks a trigger as sent and waiting for advice.
    pub fn fired(&mut self, situation: Situation, trigger_id: u32, now_ms: u64) {
        self.last_fired_ms[situation.index()] = Some(now_ms);
        self.awaiting = Some((trigger_id, now_ms));
        match situation {
            Situation::DeadlockResolution => self.window.clear(),
            Situation::AdaptiveSpeed => self.density_ref = Some(self.obstacle_density()),
            _ => {}
        }
    }

    /// An advice for `trigger_id` arrived: stop waiting for it.
    pub fn answered(&mut self, trigger_id: u32) {
        if matches!(self.awaiting, Some((id, _)) if id == trigger_id) {
            self.awaiting = None;
        }
    }

    /// Whether a trigger waits for advice at `now_ms`.
    pub fn awaiting(&self, now_ms: u64) -> bool {
        matches!(self.awaiting, Some((_, t)) if now_ms.saturating_sub(t) < u64::from(self.cfg.advice_timeout_ms))
    }

    fn ready(&self, s: Situation, policy: Policy, now_ms: u64) -> bool {
        if !self.cfg.situation_enabled[s.index()] || (policy == Policy::Dqn && !s.applies_to_dqn()) {
            return false;
        }
        match self.last_fired_ms[s.index()] {
            Some(t) => now_ms.saturating_sub(t) >= u64::from(self.cfg.cooldown_ms[s.index()]),
            None => true,
        }
    }

    /// Decides whether to ask for help now. Window statistics that completed in
    /// this step are consumed whether or not they fire.
    pub fn evaluate(&mut self, o: &Observation<'_>) -> Option<TriggerContext> {
        let reward_done = core::mem::take(&mut self.reward_window_done);
        let td_done = self.td_window_done.take();
        if !self.cfg.enabled {
            return None;
        }
        if self.ready(Situation::HighRiskAvoidance, o.policy, o.now_ms) {
            let mut mask = 0u8;
            for (i, d) in o.distances_mm.iter().enumerate() {
                if *d <= self.cfg.critical_mm {
                    mask |= 1 << i;
                }
            }
            if mask != 0 {
                return Some(TriggerContext::HighRiskAvoidance {
                    critical_mask: mask,
                    threshold_mm: self.cfg.critical_mm,
                });
            }
        }
        if !o.agent_step || self.awaiting(o.now_ms) {
            return None;
        }
        for s in &Situation::ALL[1..] {
            if !self.ready(*s, o.policy, o.now_ms) {
                continue;
            }
            let ctx = match s {
                Situation::DeadlockResolution => self.deadlock(),
                Situation::NavigationOptimization => self.navigation(o),
                Situation::QTableEnhancement => self.q_enhancement(o),
                Situation::AdaptiveExploration if reward_done => self.exploration(o),
                Situation::LearningRateOptimization => td_done.and_then(|td| self.learning_rate(o, td)),
                Situation::AdaptiveSpeed => self.speed(o),
                _ => None,
            };
            if ctx.is_some() {
                return ctx;
            }
        }
        None
    }

    fn deadlock(&self) -> Option<TriggerContext> {
        if self.window.len() < usize::from(self.cfg.deadlock_window).clamp(2, MAX_WINDOW) {
            return None;
        }
        let first = self.window.front()?;
        let last = self.window.back()?;
        let progress_mm: i64 = match (first.goal_mm, last.goal_mm) {
            (Some(a), Some(b)) => i64::from(a) - i64::from(b),
            _ => 0,
        };
        if progress_mm >= i64::from(self.cfg.deadlock_min_progress_mm) {
            return None;
        }
        let mut distinct: Vec<u8, MAX_WINDOW> = Vec::new();
        for s in self.window.iter() {
            if !distinct.contains(&s.state) {
                let _ = distinct.push(s.state);
            }
        }
        let actions: Vec<Action, MAX_WINDOW> = self.window.iter().map(|s| s.action).collect();
        let oscillations = actions.windows(3).filter(|w| w[0] == w[2] && w[0] != w[1]).count();
        let repeated = distinct.len() <= usize::from(self.cfg.deadlock_max_distinct_states);
        if !repeated && oscillations < usize::from(self.cfg.deadlock_min_oscillations) {
            return None;
        }
        Some(TriggerContext::DeadlockResolution {
            recent_states: self.window.iter().map(|s| s.state).collect(),
            recent_actions: actions,
            progress_mm: progress_mm.clamp(i64::from(i16::MIN), i64::from(i16::MAX)) as i16,
        })
    }

    fn recent_actions(&self) -> Vec<Action, MAX_WINDOW> {
        let skip = self.window.len().saturating_sub(4);
        self.window.iter().skip(skip).map(|s| s.action).collect()
    }

    fn navigation(&self, o: &Observation<'_>) -> Option<TriggerContext> {
        let m = margin(&o.q);
        if m < self.cfg.navigation_margin && !o.state.all_far() {
            Some(TriggerContext::NavigationOptimization { recent_actions: self.recent_actions(), margin: m })
        } else {
            None
        }
    }

    fn q_enhancement(&self, o: &Observation<'_>) -> Option<TriggerContext> {
        let n = usize::from(self.cfg.deadlock_window).clamp(2, MAX_WINDOW);
        if o.policy != Policy::QLearning || self.window.len() < n {
            return None;
        }
        let low = self.window.iter().filter(|s| s.low_q).count();
        if (low as f32) < self.cfg.q_low_share * n as f32 {
            return None;
        }
        // The lowest entries among the distinct states visited in the window.
        let mut entries: Vec<QEntry, { MAX_WINDOW * N_ACTIONS }> = Vec::new();
        let mut seen: Vec<u8, MAX_WINDOW> = Vec::new();
        for s in self.window.iter() {
            if seen.contains(&s.state) {
                continue;
            }
            let _ = seen.push(s.state);
            for a in Action::ALL {
                let _ = entries.push(QEntry { state: s.state, action: a, q: o.table.get(s.state, a) });
            }
        }
        entries.sort_unstable_by(|a, b| a.q.total_cmp(&b.q));
        Some(TriggerContext::QTableEnhancement { low_q: entries.iter().take(MAX_LOW_Q).copied().collect() })
    }

    fn exploration(&self, o: &Observation<'_>) -> Option<TriggerContext> {
        if o.policy != Policy::QLearning || self.reward_means.len() < 2 {
            return None;
        }
        let n = self.reward_means.len();
        let (prev, now) = (self.reward_means.iter().nth(n - 2)?, self.reward_means.back()?);
        if libm::fabsf(now - prev) < self.cfg.stall_reward_delta {
            Some(TriggerContext::AdaptiveExploration {
                epsilon: o.epsilon,
                recent_rewards: self.reward_means.iter().copied().collect(),
            })
        } else {
            None
        }
    }

    fn learning_rate(&self, o: &Observation<'_>, (td_abs, flips): (f32, f32)) -> Option<TriggerContext> {
        if o.policy != Policy::QLearning {
            return None;
        }
        let oscillating = flips > self.cfg.td_flip_share && td_abs > self.cfg.td_high;
        let stalled = td_abs < self.cfg.td_low;
        if oscillating || stalled {
            Some(TriggerContext::LearningRateOptimization {
                alpha: o.alpha,
                td_error_abs: td_abs,
                td_sign_flips: flips,
            })
        } else {
            None
        }
    }

    fn speed(&mut self, o: &Observation<'_>) -> Option<TriggerContext> {
        if self.density_len < usize::from(self.cfg.density_window_steps.clamp(1, 255)) {
            return None;
        }
        let d = self.obstacle_density();
        match self.density_ref {
            None => {
                self.density_ref = Some(d);
                None
            }
            Some(r) if libm::fabsf(d - r) > self.cfg.density_change => {
                Some(TriggerContext::AdaptiveSpeed { speed: o.speed, obstacle_density: d })
            }
            Some(_) => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::BandThresholds;

    fn obs<'a>(t: &'a QTable, now_ms: u64, d: [u16; 3], q: [f32; 4], agent_step: bool) -> Observation<'a> {
        Observation {
            now_ms,
            distances_mm: d,
            state: State::new(d, Some(0.0), &BandThresholds::default()),
            q,
            policy: Policy::QLearning,
            table: t,
            epsilon: 0.5,
            alpha: 0.1,
            speed: 1.0,
            agent_step,
        }
    }

    const OPEN: [u16; 3] = [2000, 2000, 2000];
    const DECISIVE: [f32; 4] = [1.0, 0.0, 0.0, 0.0];

    fn only(s: Situation) -> DecisionConfig {
        let mut situation_enabled = [false; 7];
        situation_enabled[s.index()] = true;
        DecisionConfig { situation_enabled, ..DecisionConfig::default() }
    }

    fn sample(state: u8, action: Action, goal_mm: u32) -> AgentSample {
        AgentSample { state, action, goal_mm: Some(goal_mm), low_q: false }
    }

    #[test]
    fn high_risk_fires_on_a_critical_reading_and_respects_its_cooldown() {
        let t = QTable::new();
        let mut d = DecisionFunction::new(only(Situation::HighRiskAvoidance));
        assert_eq!(d.evaluate(&obs(&t, 0, [81, 2000, 2000], DECISIVE, false)), None);
        let fired = d.evaluate(&obs(&t, 0, [2000, 80, 50], DECISIVE, false));
        assert_eq!(fired, Some(TriggerContext::HighRiskAvoidance { critical_mask: 0b110, threshold_mm: 80 }));
        d.fired(Situation::HighRiskAvoidance, 1, 0);
        let cd = u64::from(crate::config::HIGH_RISK_COOLDOWN_MS);
        assert_eq!(d.evaluate(&obs(&t, cd - 1, [50, 2000, 2000], DECISIVE, false)), None, "cooldown");
        assert!(d.evaluate(&obs(&t, cd, [50, 2000, 2000], DECISIVE, false)).is_some());
    }

    #[test]
    fn deadlock_fires_on_repeated_states_without_progress() {
        let t = QTable::new();
        let mut d = DecisionFunction::new(only(Situation::DeadlockResolution));
        for i in 0..16u32 {
            let a = if i % 2 == 0 { Action::Left } else { Action::Right };
            d.observe_agent_step(sample(40 + (i % 2) as u8, a, 5000 - i), 0.0);
            let r = d.evaluate(&obs(&t, u64::from(i) * 100, OPEN, DECISIVE, true));
            if i < 15 {
                assert_eq!(r, None, "window not full at {i}");
            } else {
                match r {
                    Some(TriggerContext::DeadlockResolution { recent_states, recent_actions, progress_mm }) => {
                        assert_eq!(recent_states.len(), 16);
                        assert_eq!(recent_actions[0], Action::Left);
                        assert_eq!(progress_mm, 15);
                    }
                    other => panic!("{other:?}"),
                }
            }
        }
    }

    #[test]
    fn deadlock_stays_quiet_while_progressing_or_exploring() {
        let t = QTable::new();
        let mut d = DecisionFunction::new(only(Situation::DeadlockResolution));
        // Same states, but 20 mm of progress per agent step: 300 mm over the window.
        for i in 0..16u32 {
            d.observe_agent_step(sample(40, Action::Forward, 5000 - 20 * i), 0.0);
        }
        assert_eq!(d.evaluate(&obs(&t, 0, OPEN, DECISIVE, true)), None);
        // No progress, but many different states and no oscillation.
        let mut d = DecisionFunction::new(only(Situation::DeadlockResolution));
        for i in 0..16u32 {
            d.observe_agent_step(sample(i as u8, Action::Forward, 5000), 0.0);
        }
        assert_eq!(d.evaluate(&obs(&t, 0, OPEN, DECISIVE, true)), None);
    }

    #[test]
    fn deadlock_fires_on_oscillation_across_many_states() {
        let t = QTable::new();
        let mut d = DecisionFunction::new(only(Situation::DeadlockResolution));
        for i in 0..16u32 {
            let a = if i % 2 == 0 { Action::Left } else { Action::Right };
            d.observe_agent_step(sample(i as u8, a, 5000), 0.0);
        }
        assert!(matches!(
            d.evaluate(&obs(&t, 0, OPEN, DECISIVE, true)),
            Some(TriggerContext::DeadlockResolution { .. })
        ));
    }

    #[test]
    fn navigation_fires_on_a_flat_q_near_obstacles_only() {
        let t = QTable::new();
        let mut d = DecisionFunction::new(only(Situation::NavigationOptimization));
        assert_eq!(d.evaluate(&obs(&t, 0, OPEN, [0.0; 4], true)), None, "all far");
        assert_eq!(d.evaluate(&obs(&t, 0, [400, 2000, 2000], DECISIVE, true)), None, "decisive");
        assert_eq!(d.evaluate(&obs(&t, 0, [400, 2000, 2000], [0.0; 4], false)), None, "not an agent step");
        assert!(matches!(
            d.evaluate(&obs(&t, 0, [400, 2000, 2000], [0.1, 0.11, 0.0, 0.0], true)),
            Some(TriggerContext::NavigationOptimization { .. })
        ));
    }

    #[test]
    fn waiting_for_advice_holds_back_all_but_high_risk() {
        let t = QTable::new();
        let mut situation_enabled = [false; 7];
        situation_enabled[Situation::NavigationOptimization.index()] = true;
        situation_enabled[Situation::HighRiskAvoidance.index()] = true;
        let mut d = DecisionFunction::new(DecisionConfig { situation_enabled, ..DecisionConfig::default() });
        d.fired(Situation::QTableEnhancement, 9, 0);
        assert!(d.awaiting(100));
        assert_eq!(d.evaluate(&obs(&t, 100, [400, 2000, 2000], [0.0; 4], true)), None);
        assert!(d.evaluate(&obs(&t, 100, [50, 2000, 2000], [0.0; 4], true)).is_some());
        d.answered(9);
        assert!(!d.awaiting(100));
        assert!(d.evaluate(&obs(&t, 100, [400, 2000, 2000], [0.0; 4], true)).is_some());
        // Unanswered triggers stop blocking after the advice timeout.
        d.fired(Situation::NavigationOptimization, 10, 200);
        assert!(d.awaiting(1699));
        assert!(!d.awaiting(1700));
    }

    #[test]
    fn q_enhancement_reports_the_lowest_entries_of_visited_states() {
        let mut t = QTable::new();
        t.set(3, Action::Forward, -2.0);
        t.set(3, Action::Left, -1.0);
        t.set(4, Action::Stop, -3.0);
        t.set(9, Action::Right, -9.0); // not visited
        let mut d = DecisionFunction::new(only(Situation::QTableEnhancement));
        for i in 0..16u32 {
            let s = if i % 2 == 0 { 3 } else { 4 };
            d.observe_agent_step(AgentSample { state: s, action: Action::Forward, goal_mm: None, low_q: i >= 9 }, 0.0);
        }
        assert_eq!(d.evaluate(&obs(&t, 0, OPEN, DECISIVE, true)), None, "7 of 16 low");
        d.observe_agent_step(AgentSample { state: 3, action: Action::Forward, goal_mm: None, low_q: true }, 0.0);
        d.observe_agent_step(AgentSample { state: 4, action: Action::Forward, goal_mm: None, low_q: true }, 0.0);
        match d.evaluate(&obs(&t, 0, OPEN, DECISIVE, true)) {
            Some(TriggerContext::QTableEnhancement { low_q }) => {
                let got: std::vec::Vec<_> = low_q.iter().map(|e| (e.state, e.action, e.q)).collect();
                assert_eq!(got[0], (4, Action::Stop, -3.0));
                assert_eq!(got[1], (3, Action::Forward, -2.0));
                assert_eq!(got[2], (3, Action::Left, -1.0));
                assert_eq!(got.len(), 4);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn exploration_fires_when_reward_stalls_between_windows() {
        let t = QTable::new();
        let mut c = only(Situation::AdaptiveExploration);
        c.stats_window = 5;
        let mut d = DecisionFunction::new(c);
        let mut fired = std::vec::Vec::new();
        // Window 1 mean 0.0, window 2 mean 0.5 (improving), window 3 mean 0.505 (stalled).
        for (i, r) in [[0.0; 5], [0.5; 5], [0.505; 5]].iter().flatten().enumerate() {
            d.observe_agent_step(sample(1, Action::Forward, 0), *r);
            if let Some(ctx) = d.evaluate(&obs(&t, i as u64 * 100, OPEN, DECISIVE, true)) {
                fired.push((i, ctx));
            }
        }
        assert_eq!(fired.len(), 1, "{fired:?}");
        assert_eq!(fired[0].0, 14);
        match &fired[0].1 {
            TriggerContext::AdaptiveExploration { epsilon, recent_rewards } => {
                assert_eq!(*epsilon, 0.5);
                assert_eq!(recent_rewards.len(), 3);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn learning_rate_fires_on_oscillating_or_stalled_td_errors() {
        let t = QTable::new();
        let mut c = only(Situation::LearningRateOptimization);
        c.stats_window = 10;
        let mut d = DecisionFunction::new(c);
        // Steady, moderate TD errors of one sign: quiet.
        for _ in 0..10 {
            d.observe_td(0.2);
        }
        assert_eq!(d.evaluate(&obs(&t, 0, OPEN, DECISIVE, true)), None);
        // Large alternating errors: oscillation.
        for i in 0..10 {
            d.observe_td(if i % 2 == 0 { 1.0 } else { -1.0 });
        }
        match d.evaluate(&obs(&t, 0, OPEN, DECISIVE, true)) {
            Some(TriggerContext::LearningRateOptimization { td_error_abs, td_sign_flips, alpha }) => {
                assert_eq!((td_error_abs, td_sign_flips, alpha), (1.0, 1.0, 0.1));
            }
            other => panic!("{other:?}"),
        }
        // Tiny errors: stall (cooldown waived by a later time).
        for _ in 0..10 {
            d.observe_td(0.0001);
        }
        assert!(d.evaluate(&obs(&t, 30_000, OPEN, DECISIVE, true)).is_some());
    }

    #[test]
    fn speed_fires_when_density_changes() {
        let t = QTable::new();
        let mut c = only(Situation::AdaptiveSpeed);
        c.density_window_steps = 10;
        let mut d = DecisionFunction::new(c);
        let far = [Band::Far; 3];
        let near = [Band::Medium, Band::Close, Band::Far];
        for _ in 0..10 {
            d.observe_step(far);
        }
        assert_eq!(d.evaluate(&obs(&t, 0, OPEN, DECISIVE, true)), None, "sets the reference");
        for _ in 0..10 {
            d.observe_step(near);
        }
        assert!((d.obstacle_density() - 2.0 / 3.0).abs() < 1e-6);
        match d.evaluate(&obs(&t, 100, OPEN, DECISIVE, true)) {
            Some(TriggerContext::AdaptiveSpeed { obstacle_density, speed }) => {
                assert!((obstacle_density - 2.0 / 3.0).abs() < 1e-6);
                assert_eq!(speed, 1.0);
            }
            other => panic!("{other:?}"),
        }
        d.fired(Situation::AdaptiveSpeed, 1, 100);
        assert_eq!(d.evaluate(&obs(&t, 10_000, OPEN, DECISIVE, true)), None, "density unchanged since");
    }

    #[test]
    fn dqn_uses_only_its_four_situations() {
        let t = QTable::new();
        let mut d = DecisionFunction::new(only(Situation::QTableEnhancement));
        for _ in 0..16 {
            d.observe_agent_step(AgentSample { state: 1, action: Action::Forward, goal_mm: None, low_q: true }, 0.0);
        }
        let mut o = obs(&t, 0, OPEN, DECISIVE, true);
        o.policy = Policy::Dqn;
        assert_eq!(d.evaluate(&o), None);
        o.policy = Policy::QLearning;
        assert!(d.evaluate(&o).is_some());
    }

    #[test]
    fn disabled_means_silent() {
        let t = QTable::new();
        let mut d = DecisionFunction::new(DecisionConfig { enabled: false, ..DecisionConfig::default() });
        assert_eq!(d.evaluate(&obs(&t, 0, [10, 10, 10], [0.0; 4], true)), None);
    }
}
