//! Scheduling and deciding: which request next, and which answer it gets.
//!
//! Requests wait in a priority queue ordered by situation (HighRiskAvoidance
//! first, the order of `Situation::ALL`), then by deadline, then by arrival. A
//! request whose deadline (minus the configured margin) has passed when it is
//! taken — or already when it arrives — is answered by the fallback, never by
//! the model. A model answer that does not parse or validate, a model error and
//! a missed deadline are answered by the fallback too; each case is counted by
//! its [`FallbackReason`]. An anytime request, answered provisionally by the
//! rules, keeps the model only while the model's answer could still replace
//! the provisional one ([`Job::cap_deadline`]).

use crate::engine::{Engine, EngineError, Generation};
use hybridnav_advice::{Answer, Rules, candidates, fallback_with, parse, to_advice};
use hybridnav_bus::{FallbackReason, PromptRequest, now_ns};
use hybridnav_config::{Choice, LlmConfig};
use hybridnav_protocol::{Advice, AdviceSource, Trigger};
use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

/// A queued request.
#[derive(Debug, Clone)]
pub struct Job {
    /// The request.
    pub req: PromptRequest,
    /// When it arrived.
    pub received: Instant,
    /// Arrival order.
    pub seq: u64,
}

impl Job {
    fn key(&self) -> (u8, u64, u64) {
        (self.req.header.priority, self.req.header.deadline_ns, self.seq)
    }

    /// Anytime advice (`llm.final_within_ttl`): the model's answer can replace
    /// the provisional one only while that one is driven, for its `ttl` — the
    /// firmware ignores a final advice after it (controller docs, *Anytime
    /// advice*). So the model's deadline for this job becomes the earlier of
    /// the request's and `ttl` from now; past it the queue and the deadline
    /// answer the job with the rules as for any deadline. Never later than
    /// the request's own deadline.
    pub fn cap_deadline(&mut self, ttl: Duration) {
        let useful_until = now_ns().saturating_add(ttl.as_nanos() as u64);
        let d = &mut self.req.header.deadline_ns;
        *d = (*d).min(useful_until);
    }
}

impl PartialEq for Job {
    fn eq(&self, other: &Self) -> bool {
        self.key() == other.key()
    }
}

impl Eq for Job {}

impl PartialOrd for Job {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Job {
    /// `BinaryHeap` pops the greatest: the smallest key is the greatest job.
    fn cmp(&self, other: &Self) -> Ordering {
        other.key().cmp(&self.key())
    }
}

/// The queue between the bus thread and the inference thread, and the job
/// the model is working on: the bus thread answers both at their deadlines,
/// since a batch of the model's evaluation cannot be interrupted (a
/// TinyLlama-sized tail takes seconds on 2 cores, docs/benchmarks.md).
#[derive(Default)]
pub struct Queue {
    heap: Mutex<(BinaryHeap<Job>, bool)>,
    ready: Condvar,
    /// The job the model works on, and whether its deadline already answered it.
    in_flight: Mutex<Option<(Job, bool)>>,
}

impl Queue {
    /// Adds a job; returns the queue length.
    pub fn push(&self, job: Job) -> usize {
        let mut g = self.heap.lock().unwrap_or_else(|p| p.into_inner());
        g.0.push(job);
        let n = g.0.len();
        self.ready.notify_one();
        n
    }

    /// Takes the most urgent job, waiting up to `timeout`; `None` on timeout or
    /// once closed and empty.
    pub fn pop(&self, timeout: Duration) -> Option<Job> {
        let mut g = self.heap.lock().unwrap_or_else(|p| p.into_inner());
        if g.0.is_empty() && !g.1 {
            g = self.ready.wait_timeout(g, timeout).unwrap_or_else(|p| p.into_inner()).0;
        }
        g.0.pop()
    }

    /// Removes and returns the jobs whose deadline (less `margin`) has passed,
    /// so they are answered by the fallback now instead of waiting for the model.
    pub fn take_expired(&self, margin: Duration) -> Vec<Job> {
        let mut g = self.heap.lock().unwrap_or_else(|p| p.into_inner());
        if g.0.is_empty() {
            return Vec::new();
        }
        let (expired, keep): (Vec<Job>, Vec<Job>) =
            std::mem::take(&mut g.0).into_vec().into_iter().partition(|j| deadline_of(&j.req, margin).is_none());
        g.0 = keep.into();
        expired
    }

    /// The model starts on `job`: from now on [`Queue::take_overdue`] answers it
    /// at its deadline if the model has not by then.
    pub fn begin(&self, job: &Job) {
        *self.in_flight.lock().unwrap_or_else(|p| p.into_inner()) = Some((job.clone(), false));
    }

    /// The model is done with its job; returns whether the deadline answered it
    /// already (the model's decision is then too late and must not be published).
    pub fn end(&self) -> bool {
        self.in_flight.lock().unwrap_or_else(|p| p.into_inner()).take().is_some_and(|(_, answered)| answered)
    }

    /// The job the model works on, once, if its deadline (less `margin`) has
    /// passed: the caller answers it with the rules now.
    pub fn take_overdue(&self, margin: Duration) -> Option<Job> {
        let mut g = self.in_flight.lock().unwrap_or_else(|p| p.into_inner());
        match g.as_mut() {
            Some((job, answered)) if !*answered && deadline_of(&job.req, margin).is_none() => {
                *answered = true;
                Some(job.clone())
            }
            _ => None,
        }
    }

    /// Whether the model works on a job.
    pub fn busy(&self) -> bool {
        self.in_flight.lock().map(|g| g.is_some()).unwrap_or(false)
    }

    /// Whether no job waits.
    pub fn is_empty(&self) -> bool {
        self.heap.lock().map(|g| g.0.is_empty()).unwrap_or(true)
    }

    /// Wakes the consumer for good (shutdown).
    pub fn close(&self) {
        let mut g = self.heap.lock().unwrap_or_else(|p| p.into_inner());
        g.1 = true;
        self.ready.notify_all();
    }
}

/// The answer to one request.
#[derive(Debug, Clone)]
pub struct Decision {
    /// The advice.
    pub advice: Advice,
    /// Its text (the model's answer, or the fallback's canonical JSON).
    pub answer: String,
    /// Why the fallback answered (`None`: the model did).
    pub reason: FallbackReason,
    /// What the model did, if it ran.
    pub generation: Option<Generation>,
    /// The model's answer that was not used: rejected by validation
    /// (`Invalid`) or below the margin threshold (`Margin`).
    pub rejected: Option<String>,
    /// The model's log-probability margin, when it chose by scoring.
    pub margin: Option<f32>,
}

/// What the rules answer, as a decision (with `cfg`'s rules settings).
fn rules_decision(
    t: &Trigger,
    cfg: &LlmConfig,
    round: u8,
    advice_id: u32,
    reason: FallbackReason,
    source: AdviceSource,
) -> Decision {
    let a = fallback_with(t, &Rules::from(cfg));
    Decision {
        advice: to_advice(t, &a, advice_id, round, source),
        answer: a.text(),
        reason,
        generation: None,
        rejected: None,
        margin: None,
    }
}

fn fallback_decision(t: &Trigger, cfg: &LlmConfig, round: u8, advice_id: u32, reason: FallbackReason) -> Decision {
    rules_decision(t, cfg, round, advice_id, reason, AdviceSource::Fallback)
}

/// The rules' answer to a request whose deadline passed while the model was
/// still working on it (reason `deadline`). `None` for a malformed trigger.
pub fn overdue(req: &PromptRequest, cfg: &LlmConfig, advice_id: u32) -> Option<Decision> {
    let t = Trigger::try_from(&req.header.trigger).ok()?;
    Some(fallback_decision(&t, cfg, req.header.round, advice_id, FallbackReason::Deadline))
}

/// The provisional answer of anytime advice: the rules' at once, source `rules`.
/// `None` for a request whose trigger does not decode.
pub fn provisional(req: &PromptRequest, cfg: &LlmConfig, advice_id: u32) -> Option<Decision> {
    let t = Trigger::try_from(&req.header.trigger).ok()?;
    Some(rules_decision(&t, cfg, req.header.round, advice_id, FallbackReason::Anytime, AdviceSource::Rules))
}

/// The rules' answer (reason `margin`) to a request of a situation calibrated
/// to "never the model", for the bus thread to publish as the request arrives
/// (`llm.never_waits`): `decide` would give the same answer, but only once
/// the request reached the head of the queue. `None` for any other request —
/// another situation, `never_waits` off, or a trigger that does not decode.
/// `advice_id` is called only for an answer, so a request that queues takes
/// no id.
pub fn calibrated_away(req: &PromptRequest, cfg: &LlmConfig, advice_id: impl FnOnce() -> u32) -> Option<Decision> {
    let t = Trigger::try_from(&req.header.trigger).ok()?;
    (cfg.never_waits && cfg.never_model(t.situation()))
        .then(|| fallback_decision(&t, cfg, req.header.round, advice_id(), FallbackReason::Margin))
}

/// The deadline of a request as an `Instant`, `margin` earlier; `None` if passed.
pub fn deadline_of(req: &PromptRequest, margin: Duration) -> Option<Instant> {
    let d = req.header.deadline_ns.checked_sub(margin.as_nanos() as u64)?;
    let left = d.checked_sub(now_ns())?;
    (left > 0).then(|| Instant::now() + Duration::from_nanos(left))
}

/// Decides the answer to `req`: the model's when it can, else the fallback's.
/// `None` only for a request whose trigger does not decode (counted by the caller).
pub fn decide(
    engine: Option<&mut dyn Engine>,
    req: &PromptRequest,
    cfg: &LlmConfig,
    advice_id: u32,
) -> Option<Decision> {
    let t = Trigger::try_from(&req.header.trigger).ok()?;
    let round = req.header.round;
    let Some(deadline) = deadline_of(req, Duration::from_millis(cfg.deadline_margin_ms)) else {
        return Some(fallback_decision(&t, cfg, round, advice_id, FallbackReason::Expired));
    };
    let Some(engine) = engine else {
        return Some(fallback_decision(&t, cfg, round, advice_id, FallbackReason::NoModel));
    };
    if cfg.never_model(t.situation()) {
        // Calibrated: the model never beat the rules here, or was too slow to judge.
        return Some(fallback_decision(&t, cfg, round, advice_id, FallbackReason::Margin));
    }
    let source = if round == 0 { AdviceSource::Llm } else { AdviceSource::Correction };
    // Corrections generate: their grammar excludes the answer that failed.
    if matches!(cfg.choice, Choice::Score | Choice::Walk)
        && round == 0
        && let Some(d) = score_choice(engine, req, &t, deadline, cfg, advice_id)
    {
        return Some(d);
    }
    Some(match engine.answer(req.prefix(), req.tail(), &req.prefill, &req.grammar, deadline) {
        Ok(g) => match parse(&t, &g.text) {
            Ok(a) => Decision {
                advice: to_advice(&t, &a, advice_id, round, source),
                answer: g.text.trim().to_string(),
                reason: FallbackReason::None,
                generation: Some(g),
                rejected: None,
                margin: None,
            },
            Err(_) => {
                let mut d = fallback_decision(&t, cfg, round, advice_id, FallbackReason::Invalid);
                d.rejected = Some(g.text.clone());
                d.generation = Some(g);
                d
            }
        },
        Err(e) => engine_failed(&t, cfg, round, advice_id, &e),
    })
}

fn engine_failed(t: &Trigger, cfg: &LlmConfig, round: u8, advice_id: u32, e: &EngineError) -> Decision {
    let reason = match e {
        EngineError::Deadline(_) => FallbackReason::Deadline,
        EngineError::Llama(_) => FallbackReason::ModelError,
    };
    fallback_decision(t, cfg, round, advice_id, reason)
}

/// The candidate answers the model is scored on for `t` — those that pass
/// validation — and each one's continuation after `prefill`; `None` when
/// there are none or one does not start with the prefill.
pub fn scoring_candidates(t: &Trigger, prefill: &str) -> Option<(Vec<Answer>, Vec<String>)> {
    let cands: Vec<Answer> = candidates(t).into_iter().filter(|a| parse(t, &a.text()).is_ok()).collect();
    let conts: Vec<String> =
        cands.iter().map(|a| a.text().strip_prefix(prefill).map(str::to_string)).collect::<Option<_>>()?;
    (!conts.is_empty()).then_some((cands, conts))
}

/// The model's choice among the candidate answers that pass validation, by
/// its probabilities after one evaluation of the prompt; the rules answer
/// when its margin is below the situation's threshold. `None` when the
/// candidates cannot be told apart by their first token (then it generates).
fn score_choice(
    engine: &mut dyn Engine,
    req: &PromptRequest,
    t: &Trigger,
    deadline: Instant,
    cfg: &LlmConfig,
    advice_id: u32,
) -> Option<Decision> {
    let (cands, conts) = scoring_candidates(t, &req.prefill)?;
    engine.adapt(cfg.lora_applies(t.situation()));
    let sc = match engine.score(req.prefix(), req.tail(), &req.prefill, &conts, deadline) {
        Ok(Some(sc)) => sc,
        Ok(None) => return None,
        Err(e) => return Some(engine_failed(t, cfg, 0, advice_id, &e)),
    };
    let chosen = cands.get(sc.best)?;
    let generation = Generation {
        text: chosen.text(),
        prompt_tokens: sc.prompt_tokens,
        cached_tokens: sc.cached_tokens,
        generated: 0,
        elapsed: sc.elapsed,
    };
    if cfg.margin_for(t.situation()).is_some_and(|th| sc.margin < th) {
        let mut d = fallback_decision(t, cfg, 0, advice_id, FallbackReason::Margin);
        d.rejected = Some(chosen.text());
        d.generation = Some(generation);
        d.margin = Some(sc.margin);
        return Some(d);
    }
    Some(Decision {
        advice: to_advice(t, chosen, advice_id, 0, AdviceSource::Llm),
        answer: chosen.text(),
        reason: FallbackReason::None,
        generation: Some(generation),
        rejected: None,
        margin: Some(sc.margin),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::Warmed;
    use hybridnav_advice::samples::all;
    use hybridnav_bus::{BusTrigger, PromptHeader};
    use hybridnav_protocol::{Action, Policy, Situation};

    /// A scripted engine: answers with `reply`, or fails.
    struct Scripted {
        reply: Result<String, &'static str>,
        calls: usize,
        /// Log-probabilities of the candidates, for `score`; `None`: cannot score.
        scores: Option<Vec<f32>>,
        /// What each `adapt` call asked.
        adapted: Vec<bool>,
    }

    impl Engine for Scripted {
        fn answer(&mut self, _: &str, _: &str, _: &str, _: &str, _: Instant) -> Result<Generation, EngineError> {
            self.calls += 1;
            match &self.reply {
                Ok(t) => Ok(Generation {
                    text: t.clone(),
                    prompt_tokens: 10,
                    cached_tokens: 8,
                    generated: 3,
                    elapsed: Duration::from_millis(1),
                }),
                Err("deadline") => Err(EngineError::Deadline(Duration::from_millis(5))),
                Err(e) => Err(EngineError::Llama(e.to_string())),
            }
        }
        fn score(
            &mut self,
            _: &str,
            _: &str,
            _: &str,
            c: &[String],
            _: Instant,
        ) -> Result<Option<crate::engine::Scored>, EngineError> {
            self.calls += 1;
            let Some(lp) = self.scores.clone() else { return Ok(None) };
            assert_eq!(lp.len(), c.len(), "{c:?}");
            let ids: Vec<usize> = (0..lp.len()).collect();
            let (best, logprobs, margin) = crate::engine::rank(&lp, &ids).unwrap();
            let _ = logprobs;
            Ok(Some(crate::engine::Scored {
                best,
                logprobs: lp,
                margin,
                prompt_tokens: 10,
                cached_tokens: 8,
                elapsed: Duration::from_millis(1),
            }))
        }
        fn adapt(&mut self, on: bool) {
            self.adapted.push(on);
        }
        fn warm(&mut self, _: &str) -> Result<Warmed, EngineError> {
            Ok(Warmed::Kept)
        }
        fn is_warm(&self, _: &str) -> bool {
            true
        }
        fn token_counts(&self, _: &str, _: &str) -> (usize, usize) {
            (0, 0)
        }
    }

    fn cfg(margin_ms: u64) -> LlmConfig {
        LlmConfig { deadline_margin_ms: margin_ms, choice: Choice::Generate, ..LlmConfig::default() }
    }

    fn request(s: Situation, round: u8, deadline_in: i64) -> PromptRequest {
        let t = all(Policy::QLearning).into_iter().find(|t| t.situation() == s).unwrap();
        let deadline_ns = (now_ns() as i64 + deadline_in * 1_000_000) as u64;
        PromptRequest {
            header: PromptHeader {
                trigger: BusTrigger::from(&t),
                deadline_ns,
                round,
                priority: s as u8,
                ..PromptHeader::default()
            },
            prompt: "p".into(),
            prefill: String::new(),
            grammar: "g".into(),
        }
    }

    #[test]
    fn the_model_answers_when_valid_and_in_time() {
        let mut e = Scripted { reply: Ok(r#"{"action":"left"}"#.into()), calls: 0, scores: None, adapted: Vec::new() };
        let d = decide(Some(&mut e), &request(Situation::HighRiskAvoidance, 0, 500), &cfg(0), 1).unwrap();
        assert_eq!(d.reason, FallbackReason::None);
        assert_eq!(d.advice.source, AdviceSource::Llm);
        assert_eq!(d.advice.actions.as_slice(), &[Action::Left]);
        let d = decide(Some(&mut e), &request(Situation::HighRiskAvoidance, 1, 500), &cfg(0), 2).unwrap();
        assert_eq!(d.advice.source, AdviceSource::Correction);
        assert_eq!(d.advice.round, 1);
    }

    #[test]
    fn scoring_picks_the_most_probable_valid_candidate_and_the_margin_gates_it() {
        let mut req = request(Situation::HighRiskAvoidance, 0, 500);
        req.prefill = "{\"action\":\"".into();
        // Front close: the valid candidates are left, right, stop.
        let mut e =
            Scripted { reply: Err("unused"), calls: 0, scores: Some(vec![-3.0, -0.5, -2.0]), adapted: Vec::new() };
        let mut c = cfg(0);
        c.choice = Choice::Score;
        let d = decide(Some(&mut e), &req, &c, 1).unwrap();
        assert_eq!((d.reason, d.advice.source), (FallbackReason::None, AdviceSource::Llm));
        assert_eq!(d.advice.actions.as_slice(), &[Action::Right]);
        assert!((d.margin.unwrap() - 1.5).abs() < 1e-6);
        // Below the calibrated margin, the rules answer (left, the more open side).
        c.min_margin.insert("high_risk_avoidance".into(), 2.0);
        let d = decide(Some(&mut e), &req, &c, 2).unwrap();
        assert_eq!((d.reason, d.advice.source), (FallbackReason::Margin, AdviceSource::Fallback));
        assert_eq!(d.advice.actions.as_slice(), &[Action::Left]);
        assert_eq!(d.rejected.as_deref(), Some(r#"{"action":"right"}"#));
        // An engine that cannot tell the candidates apart generates instead.
        let mut e = Scripted { reply: Ok(r#"{"action":"stop"}"#.into()), calls: 0, scores: None, adapted: Vec::new() };
        let d = decide(Some(&mut e), &req, &c, 3).unwrap();
        assert_eq!((d.advice.actions.as_slice(), d.margin), (&[Action::Stop][..], None));
        assert_eq!(e.calls, 2, "score, then answer");
        // `walk` scores too (the engine decides how); `generate` does not.
        c.min_margin.clear();
        c.choice = Choice::Walk;
        let mut e =
            Scripted { reply: Err("unused"), calls: 0, scores: Some(vec![-3.0, -0.5, -2.0]), adapted: Vec::new() };
        let d = decide(Some(&mut e), &req, &c, 4).unwrap();
        assert_eq!((d.advice.actions.as_slice(), d.reason), (&[Action::Right][..], FallbackReason::None));
        c.choice = Choice::Generate;
        let mut e = Scripted {
            reply: Ok(r#"{"action":"stop"}"#.into()),
            calls: 0,
            scores: Some(vec![-3.0, -0.5, -2.0]),
            adapted: Vec::new(),
        };
        let d = decide(Some(&mut e), &req, &c, 5).unwrap();
        assert_eq!((d.advice.actions.as_slice(), d.margin, e.calls), (&[Action::Stop][..], None, 1));
    }

    #[test]
    fn a_situation_calibrated_to_never_is_answered_by_the_rules_without_the_queue() {
        let mut c = cfg(0);
        c.min_margin.insert("adaptive_speed".into(), hybridnav_config::MARGIN_NEVER);
        let req = request(Situation::AdaptiveSpeed, 0, 500);
        let at_once = calibrated_away(&req, &c, || 7).unwrap();
        assert_eq!((at_once.reason, at_once.advice.source), (FallbackReason::Margin, AdviceSource::Fallback));
        // The same answer as the queue's, and the model never ran for it.
        let mut e = Scripted { reply: Ok(r#"{"speed":0.1}"#.into()), calls: 0, scores: None, adapted: Vec::new() };
        let queued = decide(Some(&mut e), &req, &c, 7).unwrap();
        assert_eq!((queued.reason, &queued.advice), (at_once.reason, &at_once.advice));
        assert_eq!(e.calls, 0);
        // Another situation, a finite margin, or the key off: it queues.
        assert!(calibrated_away(&request(Situation::HighRiskAvoidance, 0, 500), &c, || 8).is_none());
        c.min_margin.insert("adaptive_speed".into(), 2.0);
        assert!(calibrated_away(&req, &c, || 9).is_none());
        c.min_margin.insert("adaptive_speed".into(), hybridnav_config::MARGIN_NEVER);
        c.never_waits = false;
        assert!(calibrated_away(&req, &c, || 10).is_none());
    }

    #[test]
    fn the_adapter_is_asked_for_only_where_it_was_trained() {
        let mut c = cfg(0);
        c.choice = Choice::Score;
        c.lora_situations = vec!["high_risk_avoidance".into()];
        let mut e = Scripted { reply: Ok(r#"{"action":"left"}"#.into()), calls: 0, scores: None, adapted: Vec::new() };
        for s in [Situation::HighRiskAvoidance, Situation::NavigationOptimization] {
            let mut req = request(s, 0, 500);
            req.prefill = "{\"action\":\"".into();
            decide(Some(&mut e), &req, &c, 1).unwrap();
        }
        assert_eq!(e.adapted, [true, false]);
    }

    #[test]
    fn every_failure_is_answered_by_the_fallback_with_its_reason() {
        let req = request(Situation::HighRiskAvoidance, 0, 500);
        // Unsafe answer (front is close): rejected by validation.
        let mut e =
            Scripted { reply: Ok(r#"{"action":"forward"}"#.into()), calls: 0, scores: None, adapted: Vec::new() };
        let d = decide(Some(&mut e), &req, &cfg(0), 1).unwrap();
        assert_eq!((d.reason, d.advice.source), (FallbackReason::Invalid, AdviceSource::Fallback));
        assert_eq!(d.rejected.as_deref(), Some(r#"{"action":"forward"}"#));
        let mut e = Scripted { reply: Err("deadline"), calls: 0, scores: None, adapted: Vec::new() };
        assert_eq!(decide(Some(&mut e), &req, &cfg(0), 1).unwrap().reason, FallbackReason::Deadline);
        let mut e = Scripted { reply: Err("boom"), calls: 0, scores: None, adapted: Vec::new() };
        assert_eq!(decide(Some(&mut e), &req, &cfg(0), 1).unwrap().reason, FallbackReason::ModelError);
        assert_eq!(decide(None, &req, &cfg(0), 1).unwrap().reason, FallbackReason::NoModel);
    }

    #[test]
    fn an_expired_request_never_reaches_the_model() {
        let mut e = Scripted { reply: Ok(r#"{"action":"left"}"#.into()), calls: 0, scores: None, adapted: Vec::new() };
        let d = decide(Some(&mut e), &request(Situation::HighRiskAvoidance, 0, -1), &cfg(0), 1).unwrap();
        assert_eq!(d.reason, FallbackReason::Expired);
        // The margin counts: 100 ms left, 200 ms margin.
        let d = decide(Some(&mut e), &request(Situation::HighRiskAvoidance, 0, 100), &cfg(200), 1).unwrap();
        assert_eq!(d.reason, FallbackReason::Expired);
        assert_eq!(e.calls, 0);
    }

    #[test]
    fn the_queue_serves_high_risk_first_then_by_deadline() {
        let q = Queue::default();
        let jobs = [
            (Situation::AdaptiveSpeed, 100),
            (Situation::NavigationOptimization, 900),
            (Situation::HighRiskAvoidance, 800),
            (Situation::NavigationOptimization, 300),
        ];
        for (i, (s, d)) in jobs.iter().enumerate() {
            q.push(Job { req: request(*s, 0, *d), received: Instant::now(), seq: i as u64 });
        }
        let order: Vec<(u8, u64)> =
            std::iter::from_fn(|| q.pop(Duration::ZERO)).map(|j| (j.req.header.priority, j.seq)).collect();
        assert_eq!(
            order,
            vec![
                (Situation::HighRiskAvoidance as u8, 2),
                (Situation::NavigationOptimization as u8, 3),
                (Situation::NavigationOptimization as u8, 1),
                (Situation::AdaptiveSpeed as u8, 0),
            ]
        );
        q.close();
        assert!(q.pop(Duration::from_secs(5)).is_none(), "closed: no wait");
    }

    #[test]
    fn an_anytime_job_leaves_the_queue_when_its_provisional_answer_runs_out_not_at_the_request_deadline() {
        let q = Queue::default();
        let mut job = Job { req: request(Situation::NavigationOptimization, 0, 800), received: Instant::now(), seq: 0 };
        job.cap_deadline(Duration::ZERO);
        q.push(job);
        let mut long = Job { req: request(Situation::HighRiskAvoidance, 0, 800), received: Instant::now(), seq: 1 };
        let before = long.req.header.deadline_ns;
        long.cap_deadline(Duration::from_secs(10));
        assert_eq!(long.req.header.deadline_ns, before, "a TTL longer than the deadline must not lengthen it");
        q.push(long);
        let expired = q.take_expired(Duration::ZERO);
        assert_eq!(expired.iter().map(|j| j.seq).collect::<Vec<_>>(), [0], "only the job past its provisional's TTL");
        assert!(!q.is_empty(), "the job within its deadline waits for the model");
    }

    #[test]
    fn expired_jobs_are_taken_out_of_the_queue() {
        let q = Queue::default();
        q.push(Job { req: request(Situation::AdaptiveSpeed, 0, -5), received: Instant::now(), seq: 0 });
        q.push(Job { req: request(Situation::AdaptiveSpeed, 0, 5000), received: Instant::now(), seq: 1 });
        let e = q.take_expired(Duration::ZERO);
        assert_eq!(e.iter().map(|j| j.seq).collect::<Vec<_>>(), vec![0]);
        assert!(!q.is_empty());
        assert_eq!(q.pop(Duration::ZERO).map(|j| j.seq), Some(1));
    }

    #[test]
    fn the_job_the_model_works_on_is_answered_once_at_its_deadline_and_its_late_answer_dropped() {
        let q = Queue::default();
        // In time: nothing overdue, the model's answer counts.
        q.begin(&Job { req: request(Situation::HighRiskAvoidance, 0, 5000), received: Instant::now(), seq: 0 });
        assert!(q.busy());
        assert!(q.take_overdue(Duration::ZERO).is_none());
        assert!(!q.end(), "answered in time: publish it");
        assert!(!q.busy());
        // Past its deadline: taken once for the rules, then the model's answer is dropped.
        q.begin(&Job { req: request(Situation::HighRiskAvoidance, 0, -5), received: Instant::now(), seq: 1 });
        assert_eq!(q.take_overdue(Duration::ZERO).map(|j| j.seq), Some(1));
        assert!(q.take_overdue(Duration::ZERO).is_none(), "answered once");
        assert!(q.end(), "too late: drop it");
        assert!(q.take_overdue(Duration::ZERO).is_none());
    }
}
