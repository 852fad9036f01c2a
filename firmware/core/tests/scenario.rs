//! The deterministic scenario (`hybridnav_firmware::scenario`) on the host: every
//! check passes, and two runs give the same digest. The QEMU build runs the same
//! script; `firmware/scripts/qemu-test.sh` compares its digest with the one the
//! `scenario_digest` example prints.

use hybridnav_firmware::scenario::{self, NoProbe, Path, Probe};
use hybridnav_protocol::Situation;

#[test]
fn every_scenario_check_passes_on_the_host() {
    let r = scenario::run(&mut NoProbe);
    println!("{r:#?}");
    let failed: Vec<_> = r.checks().iter().filter(|(_, ok)| !ok).map(|(n, _)| *n).collect();
    assert!(failed.is_empty(), "failed checks: {failed:?}");
    println!(
        "digest actions=0x{:016x} frames=0x{:016x} steps={} frame_bytes={}",
        r.actions_digest, r.frames_digest, r.steps, r.frame_bytes
    );
}

#[test]
fn the_scenario_is_deterministic() {
    let a = scenario::run(&mut NoProbe);
    let b = scenario::run(&mut NoProbe);
    assert_eq!(a, b);
}

/// Counts the paths, as the QEMU probe does.
#[derive(Default)]
struct Counter {
    open: bool,
    motor_halves: u32,
    paths: [u32; scenario::N_PATHS],
}

impl Probe for Counter {
    fn start(&mut self) {
        assert!(!self.open, "start twice");
        self.open = true;
    }
    fn stop(&mut self) {
        assert!(self.open, "stop without start");
        self.open = false;
    }
    fn motor(&mut self) {
        assert!(!self.open);
        self.motor_halves += 1;
    }
    fn record(&mut self, path: Path) {
        assert!(!self.open);
        self.paths[path.index()] += 1;
    }
}

#[test]
fn every_path_is_measured() {
    let mut c = Counter::default();
    let r = scenario::run(&mut c);
    for p in Path::ALL {
        assert_eq!(Path::ALL[p.index()], p);
        if matches!(p, Path::Trigger(s) if !s.applies_to_dqn()) || p == Path::AgentDqn {
            continue;
        }
        assert!(c.paths[p.index()] > 0, "{} never measured", p.name());
    }
    assert!(c.paths[Path::AgentDqn.index()] > 0);
    let steps: u32 = Path::ALL.iter().filter(|p| p.is_step()).map(|p| c.paths[p.index()]).sum();
    assert_eq!(steps, r.steps);
    // Every step's sensor-to-motor half was measured on its own.
    assert_eq!(c.motor_halves, r.steps);
    assert!(c.paths[Path::Trigger(Situation::QTableEnhancement).index()] > 0);
}
