//! Bus hop between two processes: iceoryx2 publish → event-driven receive
//! (Listener wait, as the services do) against a blocking Unix-domain stream
//! socket, in the same run. Ping-pong of N round trips; the one-way hop is half
//! the round trip. HDR histograms, microseconds.
//!
//! Both are run with the two processes pinned to one core and to two cores: on
//! a VM, waking a process on another (idle) vCPU costs tens of microseconds,
//! which dominates both mechanisms and differs between runs if left to the
//! scheduler.
//!
//! A third iceoryx2 variant spins for a bounded time (`SPIN`) polling for the
//! sample before it blocks on the listener: issue 11's "short bounded spin".
//! A fourth runs the same bus code on [`SemaphoreSvc`] (the listener woken by
//! a semaphore in shared memory instead of a Unix datagram socket; it cannot
//! join a WaitSet, see hybridnav_bus::semaphore).
//!
//! Run: `cargo bench -p hybridnav-benches --bench bus_hop` (`make bench`).
use hdrhistogram::Histogram;
use hybridnav_bus::{Bus, BusOutcome, BusService, BusTelemetry, SemaphoreSvc, Subscriber, Svc, topic};
use hybridnav_config::BusConfig;
use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

fn cfg(ns: &str) -> BusConfig {
    BusConfig { namespace: ns.into(), ..BusConfig::default() }
}

fn pin(cpu: usize) {
    let mut set = nix::sched::CpuSet::new();
    if set.set(cpu).is_ok() {
        let _ = nix::sched::sched_setaffinity(nix::unistd::Pid::from_raw(0), &set);
    }
}

fn spawn(role: &str, arg: &str, cpu: usize) -> Child {
    Command::new(std::env::current_exe().expect("exe"))
        .env("HYBRIDNAV_BENCH_ROLE", role)
        .env("HYBRIDNAV_BENCH_ARG", arg)
        .env("HYBRIDNAV_BENCH_CPU", cpu.to_string())
        .spawn()
        .expect("spawn echo")
}

/// How a side waits for the other's sample.
#[derive(Clone, Copy, PartialEq)]
enum Wait {
    /// Block on the listener (what the services do).
    Event,
    /// Block on the listener of [`SemaphoreSvc`].
    Semaphore,
    /// Poll without ever blocking.
    Poll,
    /// Poll for up to `SPIN`, then block.
    Spin,
}

/// The bounded spin before blocking: a little more than one event-driven hop
/// across cores on this VM, so a prompt answer is caught spinning.
const SPIN: Duration = Duration::from_micros(50);

impl Wait {
    const ALL: [Wait; 4] = [Wait::Event, Wait::Semaphore, Wait::Poll, Wait::Spin];

    /// The service type this way of waiting runs on.
    fn semaphore(self) -> bool {
        self == Wait::Semaphore
    }

    /// The echo process's role (`HYBRIDNAV_BENCH_ROLE`).
    fn role(self) -> &'static str {
        match self {
            Wait::Event => "iox-echo",
            Wait::Semaphore => "iox-sem-echo",
            Wait::Poll => "iox-poll",
            Wait::Spin => "iox-spin",
        }
    }

    /// Receives what is there, waiting this way up to `timeout`.
    fn receive<T: hybridnav_bus::Topic, S: BusService>(
        self,
        sub: &Subscriber<T, S>,
        timeout: Duration,
        mut f: impl FnMut(&T::Payload),
    ) -> Result<usize, hybridnav_bus::BusError> {
        match self {
            Wait::Poll => sub.drain(|_, x| f(x)),
            Wait::Event | Wait::Semaphore => sub.wait_and_drain(timeout, |_, x| f(x)),
            Wait::Spin => {
                let start = Instant::now();
                while start.elapsed() < SPIN {
                    let n = sub.drain(|_, x| f(x))?;
                    if n > 0 {
                        return Ok(n);
                    }
                    std::hint::spin_loop();
                }
                sub.wait_and_drain(timeout, |_, x| f(x))
            }
        }
    }
}

fn echo_iox<S: BusService>(ns: &str, wait: Wait) {
    let bus = Bus::<S>::open("bench-echo", &cfg(ns)).expect("bus");
    let ping: Subscriber<topic::Telemetry, S> = bus.subscriber().expect("sub");
    let mut pong = bus.publisher::<topic::Outcome>().expect("pub");
    let mut idle = Instant::now();
    while idle.elapsed() < Duration::from_secs(5) {
        let mut seqs = Vec::new();
        let _ = wait.receive(&ping, Duration::from_millis(100), |t| seqs.push(t.seq));
        for s in seqs {
            let _ = pong.publish(&BusOutcome { advice_id: s, ..BusOutcome::default() }, 0);
            idle = Instant::now();
        }
    }
}

fn echo_uds(path: &str) {
    let mut s = UnixStream::connect(path).expect("connect");
    let mut buf = [0u8; 32];
    while s.read_exact(&mut buf).is_ok() {
        if s.write_all(&buf).is_err() {
            break;
        }
    }
}

fn report(name: &str, h: &Histogram<u64>) {
    let q = |x| h.value_at_quantile(x) as f64 / 1000.0;
    println!(
        "{name:<34} round trip p50 {:>7.1} p90 {:>7.1} p99 {:>7.1} max {:>8.1} us | one-way p50 {:>6.1} p99 {:>6.1} us (n={})",
        q(0.5),
        q(0.9),
        q(0.99),
        h.max() as f64 / 1000.0,
        q(0.5) / 2.0,
        q(0.99) / 2.0,
        h.len()
    );
}

fn iox(child_cpu: usize, wait: Wait) -> Histogram<u64> {
    if wait.semaphore() { iox_on::<SemaphoreSvc>(child_cpu, wait) } else { iox_on::<Svc>(child_cpu, wait) }
}

/// The echo side of [`iox`], on the same service type.
fn echo(ns: &str, wait: Wait) {
    if wait.semaphore() { echo_iox::<SemaphoreSvc>(ns, wait) } else { echo_iox::<Svc>(ns, wait) }
}

fn iox_on<S: BusService>(child_cpu: usize, wait: Wait) -> Histogram<u64> {
    let ns = format!("bench-hop-{}-{child_cpu}-{}", std::process::id(), wait.role());
    let bus = Bus::<S>::open("bench-parent", &cfg(&ns)).expect("bus");
    let pong: Subscriber<topic::Outcome, S> = bus.subscriber().expect("sub");
    let mut ping = bus.publisher::<topic::Telemetry>().expect("pub");
    let mut child = spawn(wait.role(), &ns, child_cpu);
    let mut h = Histogram::<u64>::new(3).expect("hist");
    let mut seq = 0u32;
    let deadline = Instant::now() + Duration::from_secs(10);
    // Until the echo is connected.
    while Instant::now() < deadline {
        seq += 1;
        let _ = ping.publish(&BusTelemetry { seq, ..BusTelemetry::default() }, 0);
        if pong.wait_and_drain(Duration::from_millis(50), |_, _| {}).unwrap_or(0) > 0 {
            break;
        }
    }
    for i in 0..n_samples() + warmup() {
        seq += 1;
        let t = Instant::now();
        let _ = ping.publish(&BusTelemetry { seq, ..BusTelemetry::default() }, 0);
        let mut got = false;
        let start = Instant::now();
        while !got && start.elapsed() < Duration::from_secs(1) {
            let r = wait.receive(&pong, Duration::from_secs(1), |o| got |= o.advice_id == seq);
            if r.is_err() {
                break;
            }
        }
        if i >= warmup() {
            let _ = h.record(t.elapsed().as_nanos() as u64);
        }
    }
    let _ = child.kill();
    let _ = child.wait();
    h
}

fn uds(child_cpu: usize) -> Histogram<u64> {
    let dir = tempfile::tempdir().expect("dir");
    let path = dir.path().join("hop.sock");
    let l = UnixListener::bind(&path).expect("bind");
    let mut child = spawn("uds-echo", &path.display().to_string(), child_cpu);
    let (mut s, _) = l.accept().expect("accept");
    let mut h = Histogram::<u64>::new(3).expect("hist");
    let mut buf = [7u8; 32];
    for i in 0..n_samples() + warmup() {
        let t = Instant::now();
        s.write_all(&buf).expect("write");
        s.read_exact(&mut buf).expect("read");
        if i >= warmup() {
            let _ = h.record(t.elapsed().as_nanos() as u64);
        }
    }
    drop(s);
    let _ = child.wait();
    h
}

fn warmup() -> u32 {
    hybridnav_benches::samples(1_000)
}

fn n_samples() -> u32 {
    hybridnav_benches::samples(20_000)
}

fn main() {
    if let Some(cpu) = std::env::var("HYBRIDNAV_BENCH_CPU").ok().and_then(|c| c.parse().ok()) {
        pin(cpu);
    }
    let role = std::env::var("HYBRIDNAV_BENCH_ROLE").unwrap_or_default();
    let arg = std::env::var("HYBRIDNAV_BENCH_ARG").unwrap_or_default();
    if role == "uds-echo" {
        return echo_uds(&arg);
    }
    if let Some(w) = Wait::ALL.into_iter().find(|w| w.role() == role) {
        return echo(&arg, w);
    }
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    pin(0);
    let placements: &[(usize, &str)] =
        if cores > 1 { &[(0, "one core"), (1, "two cores")] } else { &[(0, "one core")] };
    // Same run, same machine state: alternate twice to expose drift.
    let rounds = if hybridnav_benches::measuring() { 2 } else { 1 };
    for round in 1..=rounds {
        for (cpu, place) in placements {
            report(&format!("iceoryx2 event-driven, {place} ({round})"), &iox(*cpu, Wait::Event));
            report(&format!("iceoryx2 semaphore event, {place} ({round})"), &iox(*cpu, Wait::Semaphore));
            report(
                &format!("iceoryx2 spin {} us, then event, {place} ({round})", SPIN.as_micros()),
                &iox(*cpu, Wait::Spin),
            );
            report(&format!("unix stream socket, {place} ({round})"), &uds(*cpu));
            if *cpu == 1 {
                // Busy polling needs a core per side; the services never poll.
                report(&format!("iceoryx2 busy polling, {place} ({round})"), &iox(*cpu, Wait::Poll));
            }
        }
    }
}
