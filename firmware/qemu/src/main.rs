//! # hybridnav-qemu — the firmware core as a test under QEMU's mps2-an386 (Cortex-M4F)
//!
//! Runs [`hybridnav_firmware::scenario::run`], the deterministic script that the host
//! runs too, on the Cortex-M4 (thumbv7em-none-eabihf, hard-float), and prints over
//! semihosting:
//!
//! 1. the calibration of the instruction counter (known straight-line code and loops
//!    must count exactly);
//! 2. every scenario check (`check ok NAME` / `check FAILED NAME`);
//! 3. the `digest` line, which `firmware/scripts/qemu-test.sh` compares with the
//!    host's (`cargo run -p hybridnav-firmware --example scenario_digest`);
//! 4. min / median / max instructions per path of a step (`Controller::command` +
//!    `Commanded::finish`), of `receive` and of `end_episode`; per step path also
//!    the worst sensor-to-motor half (`command`) alone;
//! 5. the worst sensor-to-motor path against [`MOTOR_LIMIT`] of the 2 ms budget,
//!    and the worst 10 ms tick (the `receive` of that 10 ms's UART bytes plus the
//!    whole step) against [`TICK_LIMIT`] of the 10 ms period, both as MCU-time
//!    estimates at 64 MHz with [`CPI_BOUND`] cycles per instruction;
//! 6. last, `worst_step_budget_fraction=F`: the worst sensor-to-motor path over
//!    the 2 ms budget (what tooling reads).
//!
//! It exits through semihosting with EXIT_SUCCESS only when the counter is exact,
//! every check passed and both limits hold (QEMU's exit code 0).
//!
//! ## Counting instructions
//!
//! With `-icount shift=0` QEMU advances virtual time by exactly 1 ns per executed
//! instruction. SysTick, free-running from the core clock (reload 0xFF_FFFF), is
//! clocked at mps2's 25 MHz system clock, so it ticks once per
//! [`INSNS_PER_TICK`] = 40 instructions: a plain read is only 40-instruction
//! accurate. [`edge_probe!`] makes it exact: it spins (4 instructions per
//! iteration, counted) until the counter changes, so it knows the tick edge to
//! within 4 instructions, then reads the counter three more times, one instruction
//! apart, around the next edge 40 instructions later, which pins the phase to the
//! instruction. The calibration below checks the result against code of known
//! length; see docs/firmware-qemu.md.
#![no_std]
#![no_main]

use core::arch::asm;
use core::fmt::Write as _;
use cortex_m::peripheral::syst::SystClkSource;
use cortex_m_rt::entry;
use cortex_m_semihosting::{debug, hio};
use hybridnav_firmware::scenario::{self, N_PATHS, Path, Probe};

/// The core clock of the STM32WB55 the estimate is for.
pub const MCU_HZ: u64 = 64_000_000;
/// Conservative cycles per instruction of the firmware on the STM32WB55's
/// Cortex-M4 at 64 MHz (docs/firmware-qemu.md): 3 wait states of flash behind a
/// prefetch buffer and the ART cache, VDIV.F32/VSQRT.F32 = 14 cycles, LDR/STR = 2,
/// taken branches 1 + pipeline refill (2–4), multi-cycle LDM/STM/PUSH/POP.
pub const CPI_BOUND: u64 = 3;
/// The sensor-to-motor budget of one step, µs (DESIGN.md §5).
pub const BUDGET_US: u64 = 2_000;
/// The share of [`BUDGET_US`] the sensor-to-motor path should stay within
/// (issue 11's target); the report names every path over it.
pub const MOTOR_TARGET: f64 = 0.05;
/// The share of [`BUDGET_US`] the worst sensor-to-motor path may use before
/// the run fails: the target itself, met since 2026-12-17 (0.049, a DQN
/// inference; docs/firmware-qemu.md).
pub const MOTOR_LIMIT: f64 = MOTOR_TARGET;
/// The control period, µs.
pub const PERIOD_US: u64 = 10_000;
/// The share of [`PERIOD_US`] the worst whole tick may use.
pub const TICK_LIMIT: f64 = 0.30;
/// Virtual ns per SysTick tick: QEMU's mps2 system clock is 25 MHz.
pub const INSNS_PER_TICK: u32 = 40;

/// Most measurements kept (steps, receives, episode ends).
const MAX_SAMPLES: usize = 12_288;

/// Writes formatted text to the host's stdout (semihosting).
struct Out(Option<hio::HostStream>);

impl core::fmt::Write for Out {
    fn write_str(&mut self, s: &str) -> core::fmt::Result {
        match &mut self.0 {
            Some(h) => h.write_all(s.as_bytes()).map_err(|_| core::fmt::Error),
            None => Err(core::fmt::Error),
        }
    }
}

/// One exact reading of the instruction clock: the counter value seen right
/// after a tick edge, the spin iterations it took to see it, and three reads one
/// instruction apart around the next edge (see [`edge_probe!`]).
#[repr(C)]
#[derive(Clone, Copy, Default)]
struct Edge {
    value: u32,
    spins: u32,
    fine: [u32; 3],
}

impl Edge {
    /// Where the spin read that saw the edge was: 0..=3 instructions after it.
    /// The fine reads are 37, 38, 39 instructions after that read; the next edge,
    /// 40 after the last, is seen by all but `3 − phase` of them.
    fn phase(&self) -> u32 {
        3 - self.fine.iter().filter(|f| **f == self.value).count() as u32
    }
}

/// Written by the probe at the start of a measured section.
static mut START_EDGE: Edge = Edge { value: 0, spins: 0, fine: [0; 3] };
/// Written by the probe at its end.
static mut STOP_EDGE: Edge = Edge { value: 0, spins: 0, fine: [0; 3] };

/// Waits for the next SysTick edge and records it, exact to the instruction, into
/// the static `$edge`. The asm takes no operands and saves every register it
/// uses, so the compiler needs no glue around it: the instructions between two
/// probes are the measured code plus a constant (the probes' own), which
/// [`Counter::calibrate`] measures and removes.
macro_rules! edge_probe {
    ($edge:ident) => {
        // SAFETY: reads SysTick's CVR and writes the static `$edge`; every register
        // it touches is saved and restored on the stack.
        unsafe {
            asm!(
                "push {{r0-r5, r12}}",
                "movw r0, :lower16:{edge}",
                "movt r0, :upper16:{edge}",
                // SysTick's current value register, 0xE000E018.
                "movw r1, #0xE018",
                "movt r1, #0xE000",
                "ldr r2, [r1]",
                "movs r4, #0",
                // Spin: 4 instructions per iteration; the read that sees the change
                // is 0..=3 instructions after the edge.
                "2:",
                "ldr r3, [r1]",
                "adds r4, #1",
                "cmp r3, r2",
                "beq 2b",
                ".rept 33",
                "nop",
                ".endr",
                // 37, 38 and 39 instructions after the read that saw the edge.
                "ldr r2, [r1]",
                "ldr r5, [r1]",
                "ldr r12, [r1]",
                "str r3, [r0]",
                "str r4, [r0, #4]",
                "str r2, [r0, #8]",
                "str r5, [r0, #12]",
                "str r12, [r0, #16]",
                "pop {{r0-r5, r12}}",
                edge = sym $edge,
            );
        }
    };
}

/// Instructions between the two recorded edges, plus the probes' constant.
fn raw_between(a: Edge, b: Edge) -> i64 {
    // SysTick counts down, 24 bits: the mask handles one wrap (sections are far
    // shorter than 2^24 ticks = 671 M instructions).
    let ticks = a.value.wrapping_sub(b.value) & 0x00FF_FFFF;
    i64::from(ticks) * i64::from(INSNS_PER_TICK) + i64::from(b.phase()) - i64::from(a.phase()) - 4 * i64::from(b.spins)
}

/// Instruction counts of [`scenario::run`]'s measured calls.
struct Counter {
    last: u32,
    overhead: i64,
    samples: [u64; MAX_SAMPLES],
    n: usize,
    dropped: u32,
    pending_rx: Option<(u32, Path)>,
    pending_motor: u32,
    /// Worst sensor-to-motor half per step path.
    motor_max: [u32; N_PATHS],
    ticks: u32,
    worst_tick: (u32, u32, Option<Path>, Path),
}

impl Counter {
    fn new() -> Self {
        Self {
            last: 0,
            overhead: 0,
            samples: [0; MAX_SAMPLES],
            n: 0,
            dropped: 0,
            pending_rx: None,
            pending_motor: 0,
            motor_max: [0; N_PATHS],
            ticks: 0,
            worst_tick: (0, 0, None, Path::Plain),
        }
    }

    /// Measures an empty section through `start`/`stop`: the probes' own cost.
    fn calibrate(&mut self) {
        self.overhead = 0;
        let mut seen = i64::MAX;
        for _ in 0..8 {
            self.start();
            self.stop();
            seen = seen.min(i64::from(self.last));
        }
        self.overhead = seen;
    }

    /// Instructions of `f` (which should inline: asm or a call).
    #[inline(always)]
    fn measure(&mut self, f: impl FnOnce()) -> u32 {
        self.start();
        f();
        self.stop();
        self.last
    }
}

impl Probe for Counter {
    #[inline(always)]
    fn start(&mut self) {
        edge_probe!(START_EDGE);
    }

    #[inline(always)]
    fn stop(&mut self) {
        edge_probe!(STOP_EDGE);
        // SAFETY: single-threaded, no interrupts use them; plain copies.
        let (a, b) = unsafe {
            (core::ptr::read_volatile(&raw const START_EDGE), core::ptr::read_volatile(&raw const STOP_EDGE))
        };
        self.last = (raw_between(a, b) - self.overhead).clamp(0, i64::from(u32::MAX)) as u32;
    }

    fn motor(&mut self) {
        self.pending_motor = self.last;
    }

    fn record(&mut self, path: Path) {
        // A step is its two halves: the motor half measured before, this one.
        let n = if !path.is_step() {
            self.last
        } else {
            let motor = core::mem::take(&mut self.pending_motor);
            let m = &mut self.motor_max[path.index()];
            *m = (*m).max(motor);
            motor + self.last
        };
        if self.n < MAX_SAMPLES {
            self.samples[self.n] = ((path.index() as u64) << 32) | u64::from(n);
            self.n += 1;
        } else {
            self.dropped += 1;
        }
        if path.is_receive() {
            self.pending_rx = Some((n, path));
            return;
        }
        // A 10 ms tick is the bytes received since the last step plus the step
        // (on the board: the step, then the bytes that came in during it).
        let (rx, rx_path) = match self.pending_rx.take() {
            Some((c, p)) => (c, Some(p)),
            None => (0, None),
        };
        let total = rx + n;
        if total > self.worst_tick.1 {
            self.worst_tick = (self.ticks, total, rx_path, path);
        }
        self.ticks += 1;
    }
}

/// `N` nops, as straight-line code.
#[inline(always)]
fn nops<const N: usize>() {
    // SAFETY: nops.
    unsafe { asm!(".rept {n}", "nop", ".endr", n = const N, options(nomem, nostack, preserves_flags)) }
}

/// A loop of `N` iterations of `subs` + `bne` after one `movw`: 2N + 1 instructions.
#[inline(always)]
fn counted_loop<const N: u16>() {
    // SAFETY: register arithmetic only.
    unsafe {
        asm!(
            "movw {r}, #{n}",
            "2:",
            "subs {r}, {r}, #1",
            "bne 2b",
            n = const N,
            r = out(reg) _,
            options(nomem, nostack),
        )
    }
}

/// Checks the counter against code of known length; prints each case.
fn calibration(out: &mut Out, c: &mut Counter) -> bool {
    let mut ok = true;
    let _ =
        writeln!(out, "calibration: SysTick from the core clock, reload 0xFFFFFF, {INSNS_PER_TICK} instructions/tick");
    let _ = writeln!(out, "calibration: probe overhead {} instructions (subtracted)", c.overhead);
    let cases: [(&str, u32, u32); 13] = [
        ("nop x0", c.measure(nops::<0>), 0),
        ("nop x1", c.measure(nops::<1>), 1),
        ("nop x2", c.measure(nops::<2>), 2),
        ("nop x3", c.measure(nops::<3>), 3),
        ("nop x5", c.measure(nops::<5>), 5),
        ("nop x39", c.measure(nops::<39>), 39),
        ("nop x40", c.measure(nops::<40>), 40),
        ("nop x41", c.measure(nops::<41>), 41),
        ("nop x97", c.measure(nops::<97>), 97),
        ("loop x1", c.measure(counted_loop::<1>), 3),
        ("loop x7", c.measure(counted_loop::<7>), 15),
        ("loop x1000", c.measure(counted_loop::<1000>), 2001),
        ("loop x65535", c.measure(counted_loop::<65535>), 131_071),
    ];
    for (name, got, want) in cases {
        let verdict = if got == want { "exact" } else { "WRONG" };
        ok &= got == want;
        let _ = writeln!(out, "calibration: {name:<12} expected {want:>7} measured {got:>7} {verdict}");
    }
    ok
}

/// Instruction counts of a few building blocks of the step, for diagnosis.
fn micro(out: &mut Out, c: &mut Counter) {
    use core::hint::black_box;
    use hybridnav_firmware::dqn::{DEFAULT_BLOB, dqn_inputs};
    use hybridnav_protocol::{Action, MAX_WIRE_LEN, Message, Telemetry, encode};
    let b = black_box(0.3f32);
    let n = c.measure(|| {
        black_box(libm::sinf(black_box(b)));
    });
    let _ = writeln!(out, "micro: libm::sinf                       {n:>6} instructions");
    let n = c.measure(|| {
        black_box(dqn_inputs(9, black_box([400, 300, 350]), None, 2000, black_box(Some(b)), Action::Left));
    });
    let _ = writeln!(out, "micro: dqn_inputs (sinf + cosf)         {n:>6} instructions");
    let n = c.measure(|| {
        black_box(dqn_inputs(9, black_box([400, 300, 350]), None, 2000, black_box(None), Action::Left));
    });
    let _ = writeln!(out, "micro: dqn_inputs (no bearing)          {n:>6} instructions");
    for (label, blob) in
        [("trained 9-16-16-4 (shipped)", DEFAULT_BLOB), ("hand-set 9-8-4", hybridnav_firmware::dqn::REACTIVE_BLOB)]
    {
        if let Ok(mlp) = hybridnav_firmware::Mlp::from_blob(blob) {
            let x = black_box(dqn_inputs(
                mlp.widths()[0],
                [400, 300, 350],
                Some([420, 310, 350]),
                2000,
                Some(0.3),
                Action::Left,
            ));
            let mut scratch = hybridnav_firmware::dqn::Scratch::default();
            let n = c.measure(|| {
                black_box(black_box(&mlp).forward_in(&x, black_box(&mut scratch)));
            });
            let _ = writeln!(out, "micro: Mlp::forward_in {label:<28} {n:>6} instructions ({} weights)", mlp.params());
        }
    }
    let t = black_box(Message::Telemetry(Telemetry {
        seq: 1234,
        t_us: 12_345_678,
        distances_mm: [400, 300, 350],
        state: 13,
        action: Action::Left,
        reward: -0.05,
        q: [0.1, -0.2, 0.3, 0.0],
        epsilon: 0.5,
        alpha: 0.1,
        speed: 1.0,
        episode: 3,
        step: 456,
        flags: 0,
    }));
    let mut buf = [0u8; MAX_WIRE_LEN];
    let mut len = 0;
    let n = c.measure(|| {
        len = encode(black_box(&t), black_box(&mut buf)).unwrap_or(0);
    });
    let _ = writeln!(out, "micro: encode(Telemetry), {len} bytes      {n:>6} instructions");
}

#[entry]
fn main() -> ! {
    let mut out = Out(hio::hstdout().ok());
    start_systick();
    let _ = writeln!(
        out,
        "hybridnav-qemu: firmware core on mps2-an386 (Cortex-M4F), instructions via SysTick under -icount shift=0"
    );
    let mut c = Counter::new();
    c.calibrate();
    let exact = calibration(&mut out, &mut c);
    c.n = 0;

    micro(&mut out, &mut c);

    let r = scenario::run(&mut c);
    let checks_passed = report_scenario(&mut out, &r);
    if c.dropped > 0 {
        let _ = writeln!(out, "warning: {} samples not kept for medians", c.dropped);
    }
    let worst_per_path = report_paths(&mut out, &mut c);
    let (budgets_hold, fraction) = judge_budgets(&mut out, &c, &worst_per_path, exact);
    let passed = exact && checks_passed && budgets_hold;
    let _ = writeln!(out, "result: {}", if passed { "PASS" } else { "FAIL" });
    let _ = writeln!(out, "worst_step_budget_fraction={fraction:.4}");
    debug::exit(if passed { debug::EXIT_SUCCESS } else { debug::EXIT_FAILURE });
    #[allow(clippy::empty_loop)]
    loop {}
}

/// Starts SysTick free-running from the core clock over its full 24-bit range.
fn start_systick() {
    let mut p = cortex_m::Peripherals::take().expect("peripherals taken once");
    p.SYST.set_clock_source(SystClkSource::Core);
    p.SYST.set_reload(0x00FF_FFFF);
    p.SYST.clear_current();
    p.SYST.enable_counter();
}

/// Prints every scenario check, each phase's triggers (with the segments they
/// fired in) and counters, and the digest line; true when every check passed.
fn report_scenario(out: &mut Out, r: &scenario::Report) -> bool {
    let mut passed = true;
    for (name, ok) in r.checks() {
        passed &= ok;
        let _ = writeln!(out, "check {} {name}", if ok { "ok" } else { "FAILED" });
    }
    for (phase, pr, segs) in [
        ("q", &r.q, scenario::Q_SEGMENTS),
        ("dqn", &r.dqn, scenario::DQN_SEGMENTS),
        ("dqn-handset", &r.dqn_handset, scenario::DQN_SEGMENTS),
    ] {
        for s in hybridnav_protocol::Situation::ALL {
            if pr.triggers[s.index()] == 0 {
                continue;
            }
            let _ = write!(out, "triggers {phase}:{:<28} {:>3} in", s.name(), pr.triggers[s.index()]);
            for (i, seg) in segs.iter().enumerate() {
                if pr.trigger_segments[s.index()] & (1 << i) != 0 {
                    let _ = write!(out, " {}", seg.name);
                }
            }
            let _ = writeln!(out);
        }
        let k = &pr.counters;
        let _ = writeln!(
            out,
            "counters {phase}: rx_frames={} rx_errors={} advice_applied={} advice_refused={} advice_ignored={} sensor_faults={} safe_stop_steps={} telemetry_skipped={}",
            k.rx_frames,
            k.rx_errors,
            k.advice_applied,
            k.advice_refused,
            k.advice_ignored,
            k.sensor_faults,
            k.safe_stop_steps,
            k.telemetry_skipped
        );
    }
    let _ = writeln!(
        out,
        "digest actions=0x{:016x} frames=0x{:016x} steps={} frame_bytes={}",
        r.actions_digest, r.frames_digest, r.steps, r.frame_bytes
    );
    passed
}

/// Prints min / median / max instructions per path (and, for a step path, its
/// worst sensor-to-motor half); returns each path's maximum.
fn report_paths(out: &mut Out, c: &mut Counter) -> [u32; N_PATHS] {
    // Sorting the packed (path, count) samples groups them by path, each group
    // in ascending count order.
    let n = c.n;
    c.samples[..n].sort_unstable();
    let _ = writeln!(out, "instructions per call (exact; CPI bound {CPI_BOUND}, {} MHz):", MCU_HZ / 1_000_000);
    let _ = writeln!(
        out,
        "  {:<28} {:>6} {:>7} {:>7} {:>7} {:>9} {:>9} {:>9}",
        "path", "calls", "min", "median", "max", "max_us", "to_motor", "motor_us"
    );
    let mut at = 0;
    let mut worst_per_path = [0u32; N_PATHS];
    for path in Path::ALL {
        let idx = path.index() as u64;
        let start = at;
        while at < n && c.samples[at] >> 32 == idx {
            at += 1;
        }
        let group = &c.samples[start..at];
        if group.is_empty() {
            continue;
        }
        let v = |i: usize| (group[i] & 0xFFFF_FFFF) as u32;
        let (min, med, max) = (v(0), v(group.len() / 2), v(group.len() - 1));
        worst_per_path[path.index()] = max;
        let _ = write!(
            out,
            "  {:<28} {:>6} {:>7} {:>7} {:>7} {:>9.1}",
            path.name(),
            group.len(),
            min,
            med,
            max,
            estimate_us(max)
        );
        let m = c.motor_max[path.index()];
        if path.is_step() {
            let _ = writeln!(out, " {:>9} {:>9.1}", m, estimate_us(m));
        } else {
            let _ = writeln!(out);
        }
    }
    worst_per_path
}

/// Prints the worst step, the worst tick against [`TICK_LIMIT`] and the worst
/// sensor-to-motor path against [`MOTOR_LIMIT`] (naming every path over
/// [`MOTOR_TARGET`]) and a FAIL line for each broken condition; returns
/// whether both limits hold and the worst sensor-to-motor path's share of the
/// budget.
fn judge_budgets(out: &mut Out, c: &Counter, worst_per_path: &[u32; N_PATHS], exact: bool) -> (bool, f64) {
    if let Some(p) = Path::ALL.iter().filter(|p| p.is_step()).max_by_key(|p| worst_per_path[p.index()]) {
        let w = worst_per_path[p.index()];
        let _ = writeln!(out, "worst step alone: {w} instructions, {} ({:.1} us)", p.name(), estimate_us(w));
    }
    let (tick, worst, rx_path, step_path) = c.worst_tick;
    let _ = writeln!(
        out,
        "worst tick: #{tick} {} instructions = {} + {} ({:.1} us at {CPI_BOUND} cycles/instruction, 64 MHz)",
        worst,
        step_path.name(),
        rx_path.map(Path::name).unwrap_or("no receive"),
        estimate_us(worst)
    );
    let tick_fraction = estimate_us(worst) / PERIOD_US as f64;
    let _ = writeln!(out, "worst tick share of the {PERIOD_US} us period: {tick_fraction:.4} (limit {TICK_LIMIT})");
    let Some(motor_path) = Path::ALL.iter().copied().max_by_key(|p| c.motor_max[p.index()]) else {
        unreachable_exit(out)
    };
    let motor_worst = c.motor_max[motor_path.index()];
    let fraction = estimate_us(motor_worst) / BUDGET_US as f64;
    let _ = writeln!(
        out,
        "worst sensor-to-motor path: {motor_worst} instructions, {} ({:.1} us) = {fraction:.4} of the {BUDGET_US} us budget (limit {MOTOR_LIMIT})",
        motor_path.name(),
        estimate_us(motor_worst)
    );
    let over: u32 = Path::ALL
        .iter()
        .filter(|p| estimate_us(c.motor_max[p.index()]) / BUDGET_US as f64 > MOTOR_TARGET)
        .map(|p| {
            let _ = writeln!(out, "over the {MOTOR_TARGET} target: {}", p.name());
            1
        })
        .sum();
    let _ = writeln!(out, "sensor-to-motor paths over the {MOTOR_TARGET} target: {over}");
    if !exact {
        let _ = writeln!(out, "FAIL: the instruction counter is not exact (was QEMU started with -icount shift=0?)");
    }
    if fraction > MOTOR_LIMIT {
        let _ =
            writeln!(out, "FAIL: the worst sensor-to-motor path exceeds {MOTOR_LIMIT} of the {BUDGET_US} us budget");
    }
    if tick_fraction > TICK_LIMIT {
        let _ = writeln!(out, "FAIL: the worst tick exceeds {TICK_LIMIT} of the {PERIOD_US} us period");
    }
    (fraction <= MOTOR_LIMIT && tick_fraction <= TICK_LIMIT, fraction)
}

/// Ends the run as failed (a path list without paths cannot happen).
fn unreachable_exit(out: &mut Out) -> ! {
    let _ = writeln!(out, "result: FAIL");
    debug::exit(debug::EXIT_FAILURE);
    #[allow(clippy::empty_loop)]
    loop {}
}

/// MCU time of `instructions` at [`MCU_HZ`] with [`CPI_BOUND`], µs.
fn estimate_us(instructions: u32) -> f64 {
    instructions as f64 * CPI_BOUND as f64 * 1e6 / MCU_HZ as f64
}

#[panic_handler]
fn panic(info: &core::panic::PanicInfo) -> ! {
    let mut out = Out(hio::hstdout().ok());
    let _ = writeln!(out, "PANIC: {info}");
    let _ = writeln!(out, "result: FAIL");
    debug::exit(debug::EXIT_FAILURE);
    #[allow(clippy::empty_loop)]
    loop {}
}
