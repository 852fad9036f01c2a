//! Latency paths measured into HDR histograms, and budgets checked against them.
//!
//! | path | from | to |
//! |---|---|---|
//! | `trigger_to_advice` | a Trigger frame written to the serial port | the first Advice frame answering it read back (with anytime advice: the rules' provisional one) |
//! | `trigger_to_final` | the same | the final Advice that follows a provisional one (the model's, or the rules' again) |
//! | `ingress_hop` | an MCU frame written to the serial port | its sample received from the bus (serial-ingress decoded and published it) |
//! | `controller_step` | `Controller::step` called | it returned (the firmware core on this host, timed by the thread's CPU time) |
//!
//! Values are microseconds. Histograms keep 3 significant digits (HDR), so a
//! reported quantile is within 0.1 % of the exact one.

use anyhow::{Context, bail};
use hdrhistogram::Histogram;
use serde::Serialize;
use std::collections::BTreeMap;
use std::time::Duration;

/// The CPU time this thread has used. The firmware's step on this host (the
/// `controller_step` path of replay and sim) is timed by it, not by the wall
/// clock: with the model working on the same two cores, one preemption (a
/// few ms) would read as a step over the 2 ms budget — a cost of the host's
/// scheduler, not of the code that runs on the MCU.
/// By hand because std has no per-thread clock; libc is already in the tree.
pub fn thread_cpu_time() -> anyhow::Result<Duration> {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `ts` is a valid, writable timespec for the call's duration.
    let r = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    anyhow::ensure!(r == 0, "clock_gettime(CLOCK_THREAD_CPUTIME_ID): {}", std::io::Error::last_os_error());
    Ok(Duration::new(u64::try_from(ts.tv_sec)?, u32::try_from(ts.tv_nsec)?))
}

/// Summary of one path, µs.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct LatencySummary {
    /// Samples.
    pub count: u64,
    /// Median.
    pub p50: u64,
    /// 90th percentile.
    pub p90: u64,
    /// 99th percentile.
    pub p99: u64,
    /// 99.9th percentile.
    pub p999: u64,
    /// Largest.
    pub max: u64,
}

/// The measured paths.
pub struct Latencies {
    hists: BTreeMap<&'static str, Histogram<u64>>,
}

impl Default for Latencies {
    fn default() -> Self {
        Self::new()
    }
}

impl Latencies {
    /// Empty histograms for the four paths.
    pub fn new() -> Latencies {
        let mut hists = BTreeMap::new();
        for p in PATHS {
            if let Ok(h) = Histogram::<u64>::new(3) {
                hists.insert(p, h);
            }
        }
        Latencies { hists }
    }

    /// Records a sample of `path`.
    pub fn record(&mut self, path: &'static str, d: Duration) {
        if let Some(h) = self.hists.get_mut(path) {
            let _ = h.record(d.as_micros().min(u64::MAX as u128) as u64);
        }
    }

    /// The histogram of a path.
    pub fn hist(&self, path: &str) -> Option<&Histogram<u64>> {
        self.hists.get(path)
    }

    /// Adds `other`'s samples to these (a soak's windows into its total).
    pub fn merge(&mut self, other: &Latencies) {
        for (k, h) in &mut self.hists {
            if let Some(o) = other.hists.get(k) {
                let _ = h.add(o);
            }
        }
    }

    /// Summaries of every path.
    pub fn summary(&self) -> BTreeMap<String, LatencySummary> {
        self.hists
            .iter()
            .map(|(k, h)| {
                let q = |x: f64| if h.is_empty() { 0 } else { h.value_at_quantile(x) };
                (
                    k.to_string(),
                    LatencySummary {
                        count: h.len(),
                        p50: q(0.5),
                        p90: q(0.9),
                        p99: q(0.99),
                        p999: q(0.999),
                        max: if h.is_empty() { 0 } else { h.max() },
                    },
                )
            })
            .collect()
    }
}

/// A budget: `path` must stay within `limit` at `quantile`.
#[derive(Debug, Clone, PartialEq)]
pub struct Budget {
    /// The path.
    pub name: String,
    /// The limit.
    pub limit: Duration,
    /// In [0, 1]; 1 is the maximum.
    pub quantile: f64,
}

/// A checked budget, as reported.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct BudgetResult {
    /// The path.
    pub name: String,
    /// The limit, µs.
    pub limit_us: u64,
    /// The quantile, e.g. "p99".
    pub quantile: String,
    /// The observed value at that quantile, µs (0 without samples).
    pub observed_us: u64,
    /// Samples on the path.
    pub samples: u64,
    /// `ok`, `broken` (observed > limit) or `no samples` (nothing measured:
    /// never a pass).
    pub status: &'static str,
    /// Whether observed ≤ limit over at least one sample.
    pub ok: bool,
}

/// The system's budgets: `controller_step=2ms@p100`, `trigger_to_advice=1s@p99`.
pub fn default_budgets() -> Vec<Budget> {
    vec![
        Budget { name: "controller_step".into(), limit: Duration::from_millis(2), quantile: 1.0 },
        Budget { name: "trigger_to_advice".into(), limit: Duration::from_secs(1), quantile: 0.99 },
    ]
}

/// A budget's limit, `humantime`'s syntax (`2ms`, `1s`, `0.5ms`, `500us`).
fn parse_duration(s: &str) -> anyhow::Result<Duration> {
    humantime::parse_duration(s.trim()).with_context(|| format!("bad duration {s:?} (e.g. 2ms, 1s, 500us)"))
}

fn parse_quantile(s: &str) -> anyhow::Result<f64> {
    let p: f64 = s
        .strip_prefix('p')
        .with_context(|| format!("quantile {s:?} must look like p99"))?
        .parse()
        .with_context(|| format!("bad quantile {s:?}"))?;
    if !(0.0..=100.0).contains(&p) {
        bail!("quantile {s:?} outside p0..p100");
    }
    Ok(p / 100.0)
}

/// The latency paths.
pub const PATHS: [&str; 4] = ["trigger_to_advice", "trigger_to_final", "ingress_hop", "controller_step"];

/// Parses `NAME=DURATION@QUANTILE`, e.g. `trigger_to_advice=1s@p99`.
pub fn parse_budget(s: &str) -> anyhow::Result<Budget> {
    let (name, rest) = s.split_once('=').with_context(|| format!("budget {s:?} must be NAME=DURATION@QUANTILE"))?;
    let (d, q) = rest.split_once('@').with_context(|| format!("budget {s:?} must be NAME=DURATION@QUANTILE"))?;
    if !PATHS.contains(&name) {
        bail!("unknown latency path {name:?} ({})", PATHS.join(", "));
    }
    Ok(Budget { name: name.to_string(), limit: parse_duration(d)?, quantile: parse_quantile(q)? })
}

fn quantile_name(q: f64) -> String {
    let p = (q * 100_000.0).round() / 1000.0;
    if (p - p.round()).abs() < 1e-9 { format!("p{}", p.round() as u64) } else { format!("p{p}") }
}

/// Checks budgets against the histograms. A budget over a path without a
/// sample is `no samples`, not ok.
pub fn check(budgets: &[Budget], lat: &Latencies) -> Vec<BudgetResult> {
    budgets
        .iter()
        .map(|b| {
            let samples = lat.hist(&b.name).map_or(0, |h| h.len());
            let observed = lat.hist(&b.name).map_or(0, |h| {
                if h.is_empty() {
                    0
                } else if b.quantile >= 1.0 {
                    h.max()
                } else {
                    h.value_at_quantile(b.quantile)
                }
            });
            let limit_us = b.limit.as_micros() as u64;
            let status = if samples == 0 {
                "no samples"
            } else if observed <= limit_us {
                "ok"
            } else {
                "broken"
            };
            BudgetResult {
                name: b.name.clone(),
                limit_us,
                quantile: quantile_name(b.quantile),
                observed_us: observed,
                samples,
                status,
                ok: status == "ok",
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn budgets_parse() {
        assert_eq!(
            parse_budget("trigger_to_advice=1s@p99").unwrap(),
            Budget { name: "trigger_to_advice".into(), limit: Duration::from_secs(1), quantile: 0.99 }
        );
        assert_eq!(parse_budget("controller_step=2ms@p100").unwrap().limit, Duration::from_millis(2));
        let b = parse_budget("ingress_hop=500us@p99.9").unwrap();
        assert!((b.quantile - 0.999).abs() < 1e-12);
        assert_eq!(quantile_name(b.quantile), "p99.9");
        assert!(parse_budget("nope=1s@p99").is_err());
        assert_eq!(parse_budget("ingress_hop=0.5ms@p99").unwrap().limit, Duration::from_micros(500));
        assert!(parse_budget("ingress_hop=1parsec@p99").is_err());
        assert!(parse_budget("ingress_hop=ms@p99").is_err());
        assert!(parse_budget("ingress_hop=1s@99").is_err());
        assert!(parse_budget("ingress_hop=1s@p101").is_err());
    }

    #[test]
    fn checks_compare_the_quantile_with_the_limit() {
        let mut l = Latencies::new();
        for us in 1..=100u64 {
            l.record("trigger_to_advice", Duration::from_micros(us * 10_000));
        }
        let r = check(&default_budgets(), &l);
        // p99 of 10..1000 ms is 990 ms: within 1 s. No controller samples:
        // reported as such and not ok.
        assert_eq!(r[1].quantile, "p99");
        assert!(r[1].ok && (989_000..=991_000).contains(&r[1].observed_us), "{r:?}");
        assert!(!r[0].ok && r[0].samples == 0 && r[0].status == "no samples", "{r:?}");
        assert_eq!(r[1].status, "ok");
        let tight = [parse_budget("trigger_to_advice=500ms@p50").unwrap()];
        assert!(!check(&tight, &l)[0].ok);
        assert_eq!(check(&tight, &l)[0].status, "broken");
        assert_eq!(l.summary()["trigger_to_advice"].count, 100);
    }
}
