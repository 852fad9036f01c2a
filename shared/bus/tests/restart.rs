//! Wake-ups across a restart: a subscriber process killed with SIGKILL while
//! it blocks on its listener must leave nothing that keeps the next one from
//! being woken — neither the Unix datagram socket of [`Svc`] (the services')
//! nor the shared-memory semaphore of [`SemaphoreSvc`] (issue 11 §2).
//!
//! The test binary runs itself as the subscriber (`restart_child`, selected by
//! an environment variable); every wait has a deadline, so a stuck wake-up
//! fails the test instead of hanging it.

use hybridnav_bus::{Bus, BusService, BusTelemetry, SemaphoreSvc, Subscriber, Svc, topic};
use hybridnav_config::BusConfig;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const ROLE: &str = "HYBRIDNAV_BUS_RESTART_ROLE";
const NS: &str = "HYBRIDNAV_BUS_RESTART_NS";

fn cfg(ns: &str) -> BusConfig {
    BusConfig { namespace: ns.into(), ..BusConfig::default() }
}

/// The child: subscribes and blocks on its listener. `once`: one wait of 30 s
/// — longer than the parent waits — so only a wake-up, not a timeout, brings
/// its sample in time (exit 0; 3 without one). Otherwise it blocks, sample
/// after sample, until it is killed.
fn listen<S: BusService>(ns: &str, once: bool) -> i32 {
    let Ok(bus) = Bus::<S>::open("restart-child", &cfg(ns)) else { return 2 };
    let Ok(sub): Result<Subscriber<topic::Telemetry, S>, _> = bus.subscriber() else { return 2 };
    if once {
        return if sub.wait_and_drain(Duration::from_secs(30), |_, _| {}).unwrap_or(0) > 0 { 0 } else { 3 };
    }
    loop {
        let _ = sub.wait_and_drain(Duration::from_secs(1), |_, _| {});
    }
}

#[test]
fn restart_child() {
    let (Ok(role), Ok(ns)) = (std::env::var(ROLE), std::env::var(NS)) else { return };
    let code = match role.as_str() {
        "socket-block" => listen::<Svc>(&ns, false),
        "socket-once" => listen::<Svc>(&ns, true),
        "semaphore-block" => listen::<SemaphoreSvc>(&ns, false),
        "semaphore-once" => listen::<SemaphoreSvc>(&ns, true),
        _ => 2,
    };
    std::process::exit(code);
}

fn child(role: &str, ns: &str) -> Child {
    Command::new(std::env::current_exe().expect("test binary"))
        .args(["--exact", "restart_child", "--nocapture", "--test-threads", "1"])
        .env(ROLE, role)
        .env(NS, ns)
        .stdout(Stdio::null())
        .spawn()
        .expect("spawn the subscriber")
}

/// Publishes until a subscriber is reached (its queue took a sample) or 10 s.
fn until_reached<S: BusService>(p: &mut hybridnav_bus::Publisher<topic::Telemetry, S>, seq: &mut u32) -> bool {
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(10) {
        *seq += 1;
        if p.publish(&BusTelemetry { seq: *seq, ..BusTelemetry::default() }, 0).unwrap_or(0) > 0 {
            return true;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    false
}

fn a_killed_listener_does_not_stop_the_next_from_waking<S: BusService>(kind: &str) {
    let ns = format!("restart-{kind}-{}", std::process::id());
    let bus = Bus::<S>::open("restart-parent", &cfg(&ns)).expect("bus");
    let mut p = bus.publisher::<topic::Telemetry>().expect("publisher");
    let mut seq = 0;
    // A subscriber that blocks on its listener, killed while it waits.
    let mut first = child(&format!("{kind}-block"), &ns);
    assert!(until_reached(&mut p, &mut seq), "{kind}: the first subscriber never connected");
    std::thread::sleep(Duration::from_millis(100));
    first.kill().expect("SIGKILL");
    let _ = first.wait();
    // Its replacement is woken by the next samples, well before its own 30 s wait ends.
    let mut second = child(&format!("{kind}-once"), &ns);
    let start = Instant::now();
    let mut code = None;
    while start.elapsed() < Duration::from_secs(10) && code.is_none() {
        seq += 1;
        let _ = p.publish(&BusTelemetry { seq, ..BusTelemetry::default() }, 0);
        std::thread::sleep(Duration::from_millis(10));
        code = second.try_wait().ok().flatten().map(|s| s.code());
    }
    // Reaped either way (killed first when it never exited).
    let _ = second.kill();
    let _ = second.wait();
    assert_eq!(code, Some(Some(0)), "{kind}: the restarted subscriber was not woken within 10 s");
}

#[test]
fn a_killed_socket_listener_does_not_stop_the_next_from_waking() {
    a_killed_listener_does_not_stop_the_next_from_waking::<Svc>("socket");
}

#[test]
fn a_killed_semaphore_listener_does_not_stop_the_next_from_waking() {
    a_killed_listener_does_not_stop_the_next_from_waking::<SemaphoreSvc>("semaphore");
}
