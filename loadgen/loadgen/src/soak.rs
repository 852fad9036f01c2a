//! `loadgen soak`: the service set under the committed captures, replayed in
//! turn and in a loop as fast as the port takes them, with the model
//! answering, for a stated time.
//!
//! Every `--sample-s` it samples, per service, the resident memory (from the
//! service's own heartbeat, `rss_kb`) and open file descriptors
//! (`/proc/PID/fd`), the drops it counts (bus losses, undelivered or dropped
//! samples, publish errors), the supervisor's restarts, the RAG store's size
//! on disk (database + WAL), and the window's trigger-to-advice percentiles.
//!
//! The run fails (exit status 1) if a frame written never reached the bus, a
//! trigger was never answered, a service was restarted, or a service's memory
//! or descriptors still grew over the run's second half (see
//! [`growth_bounded`]): "nothing grows without bound" can only be judged over
//! a finite run as "the second half's peak exceeds the first half's by less
//! than a small margin". Peaks, not the middle and the last sample: the
//! llm-worker's resident memory swings by ~20 MB as KV snapshots of several
//! megabytes are taken and freed (2026-12-22, `loadgen soak --minutes 5
//! --sample-s 15` on the VM: 273–295 MB after the first 15 s, no trend), so
//! two single samples compare where the swing happened to be; a leak raises
//! the peaks.

use crate::latency::{Latencies, LatencySummary};
use crate::replay::{self, Answers, Ingestion};
use anyhow::Context;
use clap::Args;
use hybridnav_capture::{Direction, Record};
use hybridnav_config::Config;
use hybridnav_harness::Monitor;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// The processes sampled: the four services and the supervisor.
const PROCESSES: [&str; 5] = ["serial-ingress", "prompt-builder", "llm-worker", "feedback-evaluator", "hybridnav"];

/// Counters that mean a sample or frame was lost on its way.
const DROP_COUNTERS: [&str; 5] = ["bus_lost", "bus_undelivered", "advice_dropped", "publish_errors", "store_full"];

/// `loadgen soak` arguments.
#[derive(Args, Debug, Clone)]
pub struct SoakArgs {
    /// Captures to replay in turn (default: `tests/captures/*.mcap`).
    captures: Vec<PathBuf>,
    /// How long to run, minutes.
    #[arg(long, default_value_t = 20.0)]
    minutes: f64,
    /// Seconds between samples.
    #[arg(long, default_value_t = 60)]
    sample_s: u64,
    /// Where `soak.json` and the plots go.
    #[arg(long, default_value = "out/soak")]
    pub out: PathBuf,
    /// Service config (TOML) for the services loadgen starts.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Where the services' config, RAG store and log go (default: a temporary directory).
    #[arg(long)]
    work_dir: Option<PathBuf>,
}

/// One process at one sample.
#[derive(Serialize, Clone, Debug, PartialEq)]
pub struct ProcessSample {
    /// Its pid (a restart changes it).
    pub pid: u32,
    /// Resident memory, KiB, from its heartbeat.
    pub rss_kb: u64,
    /// Open file descriptors (`None`: /proc not readable).
    pub fds: Option<u64>,
    /// Sum of its drop counters.
    pub drops: u64,
}

/// The set at one moment, and the window since the previous sample.
#[derive(Serialize, Clone, Debug, Default)]
pub struct Sample {
    /// Seconds since the soak started.
    pub t_s: f64,
    /// Passes over the captures completed.
    pub loops: u64,
    /// Frames written so far.
    pub frames_sent: u64,
    /// Of them, seen on the bus.
    pub frames_ingested: u64,
    /// Triggers written so far.
    pub triggers: u64,
    /// Triggers never answered so far.
    pub unanswered: u64,
    /// Advice from the model / from the fallback so far.
    pub advice_llm: u64,
    /// Advice from the fallback so far.
    pub advice_fallback: u64,
    /// Trigger-to-advice over the window, µs.
    pub trigger_to_advice: LatencySummary,
    /// The RAG store on disk (database + WAL), bytes.
    pub store_bytes: u64,
    /// Service restarts by the supervisor so far.
    pub restarts: u64,
    /// Per process.
    pub processes: BTreeMap<String, ProcessSample>,
}

/// Growth of one process over the run's second half.
#[derive(Serialize, Clone, Debug, PartialEq)]
pub struct Growth {
    /// Highest RSS in the first half of the samples (up to and including the
    /// middle one) and in the second half, KiB.
    pub rss_kb: (u64, u64),
    /// Most descriptors in the first half and in the second.
    pub fds: (Option<u64>, Option<u64>),
    /// Within the margins of [`growth_bounded`].
    pub bounded: bool,
}

/// The soak report (`soak.json`).
#[derive(Serialize, Debug)]
pub struct SoakReport {
    /// Minutes asked for, and run.
    pub minutes: f64,
    /// Seconds actually run.
    pub seconds: f64,
    /// The captures, in replay order.
    pub captures: Vec<String>,
    /// Every sample, the first before any load.
    pub samples: Vec<Sample>,
    /// Per process, the second half's growth.
    pub growth: BTreeMap<String, Growth>,
    /// Trigger-to-advice over the whole run, µs.
    pub trigger_to_advice: LatencySummary,
    /// Frames written that never reached the bus.
    pub frames_lost: u64,
    /// Everything held (see the module docs).
    pub ok: bool,
}

/// Whether a process's memory and descriptors stayed put over the run's
/// second half, given one process's samples of the first half (`first`, up
/// to and including the middle sample) and of the second (`second`): the
/// second half's highest RSS is at most 5 % or 4 MiB (whichever is larger;
/// the allocator and SQLite's page cache settle in steps) above the first
/// half's, its most descriptors at most 2 above. With either half empty
/// there is nothing to compare, and it is bounded.
pub fn growth_bounded(first: &[&ProcessSample], second: &[&ProcessSample]) -> Growth {
    let rss = |h: &[&ProcessSample]| h.iter().map(|p| p.rss_kb).max();
    let fds = |h: &[&ProcessSample]| h.iter().filter_map(|p| p.fds).max();
    let (rss_first, rss_second) = (rss(first), rss(second));
    let (fds_first, fds_second) = (fds(first), fds(second));
    let rss_ok = match (rss_first, rss_second) {
        (Some(a), Some(b)) => b <= a + (a / 20).max(4096),
        _ => true,
    };
    let fds_ok = match (fds_first, fds_second) {
        (Some(a), Some(b)) => b <= a + 2,
        _ => true,
    };
    Growth {
        rss_kb: (rss_first.unwrap_or(0), rss_second.unwrap_or(0)),
        fds: (fds_first, fds_second),
        bounded: rss_ok && fds_ok,
    }
}

fn fds_of(pid: u32) -> Option<u64> {
    std::fs::read_dir(format!("/proc/{pid}/fd")).ok().map(|d| d.count() as u64)
}

fn file_len(p: &Path) -> u64 {
    std::fs::metadata(p).map_or(0, |m| m.len())
}

/// The RAG store's size on disk: the database and its WAL.
fn store_bytes(cfg: &Config) -> u64 {
    let db = PathBuf::from(&cfg.rag.path);
    let mut wal = db.clone().into_os_string();
    wal.push("-wal");
    file_len(&db) + file_len(Path::new(&wal))
}

fn processes(m: &Monitor) -> BTreeMap<String, ProcessSample> {
    PROCESSES
        .iter()
        .filter_map(|name| {
            let h = m.latest.get(*name)?;
            let c = m.counters(name);
            let drops = DROP_COUNTERS.iter().filter_map(|k| c.get(*k)).sum();
            let rss_kb = c.get("rss_kb").copied().unwrap_or(0);
            Some((name.to_string(), ProcessSample { pid: h.pid, rss_kb, fds: fds_of(h.pid), drops }))
        })
        .collect()
}

/// The captures' MCU → Pi records, in order.
fn load_captures(files: &[PathBuf]) -> anyhow::Result<Vec<(String, Vec<Record>)>> {
    files
        .iter()
        .map(|f| {
            let cap = hybridnav_capture::read(f).with_context(|| format!("cannot read capture {}", f.display()))?;
            Ok((f.display().to_string(), cap.direction(Direction::McuToPi).cloned().collect()))
        })
        .collect()
}

/// `tests/captures/*.mcap`, sorted.
fn default_captures() -> anyhow::Result<Vec<PathBuf>> {
    let dir = Path::new("tests/captures");
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("no captures given and {} not found (run from the checkout)", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    v.sort();
    anyhow::ensure!(!v.is_empty(), "no .mcap files in {}", dir.display());
    Ok(v)
}

/// What the soak has counted so far.
#[derive(Default)]
struct Totals {
    loops: u64,
    triggers: u64,
    unanswered: u64,
}

/// Takes a sample: the monitor's latest heartbeats and the window's latencies.
fn sample(
    t0: Instant,
    m: &mut Monitor,
    cfg: &Config,
    totals: &Totals,
    ing: &Ingestion,
    answers: &Answers,
    window: &Latencies,
) -> anyhow::Result<Sample> {
    m.poll(Duration::from_millis(2 * cfg.bus.heartbeat_ms))?;
    let summary = window.summary();
    Ok(Sample {
        t_s: t0.elapsed().as_secs_f64(),
        loops: totals.loops,
        frames_sent: ing.sent,
        frames_ingested: ing.ingested(),
        triggers: totals.triggers,
        unanswered: totals.unanswered,
        advice_llm: answers.llm,
        advice_fallback: answers.fallback,
        trigger_to_advice: summary.get("trigger_to_advice").cloned().unwrap_or_default(),
        store_bytes: store_bytes(cfg),
        restarts: replay::restarts(m),
        processes: processes(m),
    })
}

/// One process's samples in `half`.
fn of<'a>(half: &'a [Sample], name: &str) -> Vec<&'a ProcessSample> {
    half.iter().filter_map(|s| s.processes.get(name)).collect()
}

/// The second half's growth per process: the samples up to and including
/// the middle one against those after it (with 4 samples, 3 against 1: the
/// first half holds the load's start, where the caches fill). With fewer
/// than 3 samples the second half is empty and nothing is judged.
fn growth(samples: &[Sample]) -> BTreeMap<String, Growth> {
    let (first, second) = samples.split_at((samples.len() / 2 + 1).min(samples.len()));
    PROCESSES
        .iter()
        .map(|&name| (name, of(first, name), of(second, name)))
        .filter(|(_, a, b)| !a.is_empty() && !b.is_empty())
        .map(|(name, a, b)| (name.to_string(), growth_bounded(&a, &b)))
        .collect()
}

fn plots(out: &Path, samples: &[Sample]) -> anyhow::Result<()> {
    let minutes = |s: &Sample| s.t_s / 60.0;
    let latency: Vec<(String, Vec<(f64, f64)>)> = [("p50", 0usize), ("p99", 1), ("max", 2)]
        .iter()
        .map(|(name, i)| {
            let pts = samples
                .iter()
                .filter(|s| s.trigger_to_advice.count > 0)
                .map(|s| {
                    let l = &s.trigger_to_advice;
                    (minutes(s), [l.p50, l.p99, l.max][*i] as f64 / 1000.0)
                })
                .collect();
            (name.to_string(), pts)
        })
        .collect();
    crate::plot::curves(&out.join("latency.svg"), "trigger to advice, per window", ("minutes", "ms"), &latency)?;
    let rss: Vec<(String, Vec<(f64, f64)>)> = PROCESSES
        .iter()
        .map(|p| {
            let pts = samples
                .iter()
                .filter_map(|s| Some((minutes(s), s.processes.get(*p)?.rss_kb as f64 / 1024.0)))
                .collect();
            (p.to_string(), pts)
        })
        .collect();
    crate::plot::curves(&out.join("rss.svg"), "resident memory", ("minutes", "MiB"), &rss)
}

/// Runs the soak; returns the report (check `ok`).
pub fn run(a: &SoakArgs) -> anyhow::Result<SoakReport> {
    anyhow::ensure!(a.minutes > 0.0 && a.minutes.is_finite(), "--minutes {} must be positive", a.minutes);
    anyhow::ensure!(a.sample_s > 0, "--sample-s must be positive");
    let files = if a.captures.is_empty() { default_captures()? } else { a.captures.clone() };
    let captures = load_captures(&files)?;
    let (dir, _keep) = crate::work_dir(a.work_dir.clone())?;
    let service_config = crate::service_config(a.config.as_deref())?;
    let replay::Connected { _started, mut link, cfg } =
        replay::connect(None, &service_config, &dir, "soak", replay::READY_TIMEOUT)?;
    let stop = Arc::new(AtomicBool::new(false));
    let bus = replay::probe(cfg.clone(), stop.clone())?;
    let mut monitor = Monitor::new(&cfg, "loadgen-soak-monitor")?;
    let (mut ing, mut answers, mut totals) = (Ingestion::default(), Answers::default(), Totals::default());
    let (mut window, mut total) = (Latencies::new(), Latencies::new());
    let t0 = Instant::now();
    let mut samples = vec![sample(t0, &mut monitor, &cfg, &totals, &ing, &answers, &window)?];
    let period = Duration::from_secs(a.sample_s);
    let end = t0 + Duration::from_secs_f64(a.minutes * 60.0);
    let mut next = t0 + period;
    'run: loop {
        for (_, records) in &captures {
            let sent = replay::send_records(records, None, None, &mut link, &bus, &mut ing, &mut answers, &mut window)?;
            totals.triggers += sent.triggers;
            replay::settle(&cfg, &link, &bus, &mut ing, &mut answers, &mut window);
            // Trigger ids repeat on the next pass: what is still open now is
            // unanswered for good.
            totals.unanswered += answers.open.len() as u64;
            answers.open.clear();
            answers.finals.clear();
            let now = Instant::now();
            if now >= next || now >= end {
                samples.push(sample(t0, &mut monitor, &cfg, &totals, &ing, &answers, &window)?);
                total.merge(&window);
                window = Latencies::new();
                next = now + period;
            }
            if now >= end {
                break 'run;
            }
        }
        totals.loops += 1;
    }
    stop.store(true, Ordering::Relaxed);
    let growth = growth(&samples);
    let frames_lost = ing.sent.saturating_sub(ing.ingested());
    let restarts = samples.last().map_or(0, |s| s.restarts).saturating_sub(samples[0].restarts);
    let ok = frames_lost == 0 && totals.unanswered == 0 && restarts == 0 && growth.values().all(|g| g.bounded);
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    plots(&a.out, &samples)?;
    Ok(SoakReport {
        minutes: a.minutes,
        seconds: t0.elapsed().as_secs_f64(),
        captures: captures.into_iter().map(|(n, _)| n).collect(),
        samples,
        growth,
        trigger_to_advice: total.summary().get("trigger_to_advice").cloned().unwrap_or_default(),
        frames_lost,
        ok,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(rss_kb: u64, fds: u64) -> ProcessSample {
        ProcessSample { pid: 1, rss_kb, fds: Some(fds), drops: 0 }
    }

    fn bounded(first: &[ProcessSample], second: &[ProcessSample]) -> bool {
        growth_bounded(&first.iter().collect::<Vec<_>>(), &second.iter().collect::<Vec<_>>()).bounded
    }

    #[test]
    fn growth_within_the_margins_is_bounded_and_beyond_them_is_not() {
        assert!(bounded(&[p(200_000, 20)], &[p(209_000, 22)]), "4.5 % and two descriptors");
        assert!(!bounded(&[p(200_000, 20)], &[p(211_000, 20)]), "5.5 % of RSS");
        assert!(bounded(&[p(12_000, 9)], &[p(16_000, 9)]), "4 MiB on a small process");
        assert!(!bounded(&[p(12_000, 9)], &[p(16_200, 9)]));
        assert!(!bounded(&[p(12_000, 9)], &[p(12_000, 12)]), "a leaked descriptor or three");
        assert!(bounded(&[p(12_000, 9)], &[p(11_000, 8)]), "shrinking is fine");
        assert!(bounded(&[], &[p(12_000, 9)]) && bounded(&[p(12_000, 9)], &[]), "nothing to compare");
    }

    /// The llm-worker's swing, as the 5-minute soak of 2026-12-22 sampled it
    /// (a dip to 273 MB at the middle sample, 288 MB at the last: the old
    /// middle-against-last check called that growth); a leak that lifts
    /// every sample of the second half is still caught.
    #[test]
    fn a_swing_is_not_growth_but_a_rising_peak_is() {
        let first = [250_000, 281_700, 291_300, 285_000, 273_300].map(|kb| p(kb, 77));
        let swing = [279_700, 292_300, 289_400, 294_700, 288_500].map(|kb| p(kb, 77));
        assert!(bounded(&first, &swing));
        let leak = swing.clone().map(|s| p(s.rss_kb + 12_000, 77));
        assert!(!bounded(&first, &leak), "second half 12 MB higher throughout");
        let fd_leak = [p(280_000, 77), p(280_000, 80)];
        assert!(!bounded(&first, &fd_leak));
    }

    #[test]
    fn the_halves_split_at_the_middle_sample() {
        let sample = |kb: u64| Sample {
            processes: [("llm-worker".to_string(), p(kb, 9))].into_iter().collect(),
            ..Sample::default()
        };
        let g = growth(&[sample(100_000), sample(300_000), sample(280_000), sample(310_000)]);
        assert_eq!(g["llm-worker"].rss_kb, (300_000, 310_000));
        assert!(g["llm-worker"].bounded);
        let g = growth(&[sample(100_000), sample(120_000), sample(300_000)]);
        assert_eq!(g["llm-worker"].rss_kb, (120_000, 300_000));
        assert!(!g["llm-worker"].bounded);
    }
}
