//! What happened after a trigger: the measurement behind every advice label.
//!
//! Judging an advice by "the mean reward rose" condemns correct evasions: the
//! reward is mostly progress toward the goal, and a turn away from a wall or a
//! slow-down earns less than the straight run that preceded it. Instead, each
//! trigger opens a **horizon** of `advice.horizon_ms` (default 3 s) during which
//! the controller measures what the advice was for:
//!
//! | measured | how |
//! |---|---|
//! | `end` | goal reached, collision or timeout within the horizon (told by [`crate::Controller::end_episode`]) |
//! | `min_distance_mm`, `final_distance_mm` | smallest reading over the horizon, and at its end |
//! | `near_miss_steps` | 100 Hz steps with a reading ≤ the reward's near-miss distance (0.12 m) |
//! | `progress_mm` | distance to the goal at the trigger minus at the end |
//! | `reward` | the sum of the step rewards over the horizon, terminal reward included |
//!
//! The horizon is sent as a [`hybridnav_protocol::Horizon`] frame when it ends
//! (or when the episode ends first), tagged with the last advice applied for
//! that trigger. The horizon starts at the trigger, not at the advice, so the
//! latency of the answer is part of what is measured — exactly as in the
//! simulator's counterfactual rollouts, which use the same [`label`] and
//! [`score`].
//!
//! ## Labels ([`label`])
//!
//! A collision within the horizon condemns every advice; reaching the goal
//! vindicates it. Otherwise, per situation:
//!
//! | situation | good when |
//! |---|---|
//! | HighRiskAvoidance | clearance restored: the final reading is above the near-miss distance |
//! | DeadlockResolution | escaped: at least `escape_progress_mm` (0.1 m) of progress toward the goal |
//! | NavigationOptimization | no near miss and some progress |
//! | AdaptiveSpeed | no near miss and some progress |
//! | QTableEnhancement, AdaptiveExploration, LearningRateOptimization | some progress |

use crate::config::RewardConfig;
use hybridnav_protocol::{Horizon, HorizonEnd, Situation};

/// Thresholds of the labels (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LabelRules {
    /// A final reading at or below this is no restored clearance; also the
    /// near-miss distance counted by the controller. Default 0.12 m (the reward's).
    pub near_miss_mm: u16,
    /// Progress toward the goal over the horizon that counts as escaping a
    /// deadlock. Default 0.1 m: twice the decision function's "no progress"
    /// limit of 0.05 m per 1.6 s window, over a 3 s horizon.
    pub escape_progress_mm: i16,
}

impl Default for LabelRules {
    fn default() -> Self {
        Self { near_miss_mm: RewardConfig::default().near_miss_mm, escape_progress_mm: 100 }
    }
}

/// Whether the advice behind `h` did what its situation asks (module docs).
pub fn label(h: &Horizon, rules: &LabelRules) -> bool {
    match h.end {
        HorizonEnd::Collision => return false,
        HorizonEnd::Goal => return true,
        HorizonEnd::Elapsed | HorizonEnd::Timeout => {}
    }
    let progress = h.progress_mm > 0;
    match h.situation {
        Situation::HighRiskAvoidance => h.final_distance_mm > rules.near_miss_mm,
        Situation::DeadlockResolution => h.progress_mm >= rules.escape_progress_mm,
        Situation::NavigationOptimization | Situation::AdaptiveSpeed => h.near_miss_steps == 0 && progress,
        Situation::QTableEnhancement | Situation::AdaptiveExploration | Situation::LearningRateOptimization => progress,
    }
}

/// The scalar by which alternative answers to one trigger are ranked: the
/// horizon's return (the controller's own reward, summed, collision and goal
/// included). Comparable only between horizons of the same trigger.
pub fn score(h: &Horizon) -> f32 {
    h.reward
}

/// One horizon being measured.
#[derive(Clone, Debug, PartialEq)]
pub struct HorizonTracker {
    h: Horizon,
    start_step: u64,
    steps: u64,
    goal_at_start_m: Option<f32>,
}

impl HorizonTracker {
    /// Starts measuring after trigger `trigger_id` at step `now_step`, lasting
    /// `horizon_ms`. `goal_m` is the distance to the goal then.
    pub fn start(trigger_id: u32, situation: Situation, now_step: u64, horizon_ms: u16, goal_m: Option<f32>) -> Self {
        Self {
            h: Horizon {
                trigger_id,
                advice_id: 0,
                situation,
                elapsed_ms: 0,
                end: HorizonEnd::Elapsed,
                min_distance_mm: u16::MAX,
                final_distance_mm: u16::MAX,
                near_miss_steps: 0,
                progress_mm: 0,
                reward: 0.0,
            },
            start_step: now_step,
            steps: u64::from(horizon_ms).div_ceil(10).max(1),
            goal_at_start_m: goal_m,
        }
    }

    /// The trigger it follows.
    pub fn trigger_id(&self) -> u32 {
        self.h.trigger_id
    }

    /// An advice for its trigger was applied.
    pub fn advice_applied(&mut self, advice_id: u32) {
        self.h.advice_id = advice_id;
    }

    /// Records one 100 Hz step: the readings, the step's reward and the goal distance.
    pub fn observe(&mut self, distances_mm: [u16; 3], step_reward: f32, near_miss_mm: u16, goal_m: Option<f32>) {
        let min = distances_mm.iter().copied().min().unwrap_or(0);
        self.h.min_distance_mm = self.h.min_distance_mm.min(min);
        self.h.final_distance_mm = min;
        if min <= near_miss_mm {
            self.h.near_miss_steps = self.h.near_miss_steps.saturating_add(1);
        }
        self.h.reward += step_reward;
        if let (Some(a), Some(b)) = (self.goal_at_start_m, goal_m) {
            self.h.progress_mm = libm::roundf((a - b) * 1000.0).clamp(f32::from(i16::MIN), f32::from(i16::MAX)) as i16;
        }
    }

    /// Whether it has run its length at step `now_step`.
    pub fn due(&self, now_step: u64) -> bool {
        now_step.saturating_sub(self.start_step) >= self.steps
    }

    /// The measurement, ended at `now_step` by `end` (with the terminal reward
    /// of an episode end).
    pub fn finish(mut self, now_step: u64, end: HorizonEnd, terminal_reward: f32) -> Horizon {
        let ms = now_step.saturating_sub(self.start_step) * 10;
        self.h.elapsed_ms = ms.min(u64::from(u16::MAX)) as u16;
        self.h.end = end;
        self.h.reward += terminal_reward;
        self.h
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn h(situation: Situation, end: HorizonEnd, final_mm: u16, near: u16, progress: i16) -> Horizon {
        Horizon {
            trigger_id: 1,
            advice_id: 2,
            situation,
            elapsed_ms: 3000,
            end,
            min_distance_mm: final_mm.min(60),
            final_distance_mm: final_mm,
            near_miss_steps: near,
            progress_mm: progress,
            reward: 0.0,
        }
    }

    #[test]
    fn labels_measure_what_each_situation_asks() {
        let r = LabelRules::default();
        use HorizonEnd::*;
        use Situation::*;
        // An evasive turn that lost progress but restored clearance is good.
        assert!(label(&h(HighRiskAvoidance, Elapsed, 400, 30, -50), &r));
        assert!(!label(&h(HighRiskAvoidance, Elapsed, 100, 30, 200), &r), "still too close");
        assert!(!label(&h(HighRiskAvoidance, Collision, 400, 0, 200), &r));
        assert!(label(&h(DeadlockResolution, Elapsed, 300, 0, 150), &r));
        assert!(!label(&h(DeadlockResolution, Elapsed, 300, 0, 40), &r), "not escaped");
        assert!(label(&h(DeadlockResolution, Goal, 300, 0, 40), &r));
        assert!(!label(&h(NavigationOptimization, Elapsed, 300, 1, 300), &r), "near miss");
        assert!(label(&h(NavigationOptimization, Elapsed, 300, 0, 1), &r));
        assert!(!label(&h(AdaptiveExploration, Elapsed, 300, 5, 0), &r));
        assert!(label(&h(AdaptiveExploration, Elapsed, 300, 5, 10), &r));
    }

    #[test]
    fn a_tracker_measures_its_horizon() {
        let mut t = HorizonTracker::start(9, Situation::HighRiskAvoidance, 100, 50, Some(2.0));
        t.advice_applied(4);
        assert!(!t.due(104));
        for (i, d) in
            [[70, 900, 900], [90, 900, 900], [150, 900, 900], [300, 900, 900], [500, 900, 900]].iter().enumerate()
        {
            t.observe(*d, 0.01, 120, Some(2.0 - 0.01 * (i as f32 + 1.0)));
        }
        assert!(t.due(105));
        let h = t.finish(105, HorizonEnd::Elapsed, 0.0);
        assert_eq!((h.trigger_id, h.advice_id, h.elapsed_ms), (9, 4, 50));
        assert_eq!((h.min_distance_mm, h.final_distance_mm, h.near_miss_steps), (70, 500, 2));
        assert_eq!(h.progress_mm, 50);
        assert!((h.reward - 0.05).abs() < 1e-6);
        assert!(label(&h, &LabelRules::default()));
    }
}
