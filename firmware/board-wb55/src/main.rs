//! # hybridnav-board-wb55 — the hybridnav firmware on an STM32WB55RG
//!
//! Runs [`hybridnav_firmware::Controller`] at 100 Hz on embassy: three ToF
//! sensors in, two motors out, the Pi on a UART. Pins and peripherals: `board.rs`.
//!
//! ## Tasks
//!
//! | task | does | waits on |
//! |---|---|---|
//! | `main` → [`control_loop`] | every 10 ms: read the sensors (blocking I²C), `command` the motor duties and drive them, `finish` the step and queue its frames, hand the Pi's bytes to the controller, feed the watchdog | a 100 Hz [`Ticker`] |
//! | [`uart_rx`] | moves bytes from the DMA ring buffer into [`RX_PIPE`] | the UART (DMA half/full, idle line) |
//! | [`uart_tx`] | writes [`TX_PIPE`] to the UART by DMA | [`TX_PIPE`] |
//!
//! The motors come first: `Controller::command` goes from the readings to the
//! duties, the motors are written, and only then does the loop do link work —
//! `Commanded::finish` (encoding frames, triggers, telemetry), queueing the
//! frames, and decoding the Pi's bytes. The decisions are those of
//! `Controller::step` with the bytes handed over before it (docs/firmware-qemu.md).
//!
//! The control loop never waits on the UART: it takes at most
//! [`RX_BYTES_PER_STEP`] bytes per step from `RX_PIPE` (what 115 200 baud brings
//! in 10 ms) and puts each output frame into `TX_PIPE` only if the whole frame
//! fits, else drops the frame and counts it (a partial COBS frame would also
//! spoil the next one).
//!
//! ## Safety
//!
//! - Motors go to standby (STBY low) when the controller reports
//!   `events.safe_stop` (sensor faults beyond its hold time), when a step
//!   overruns its 10 ms slot (measured with `embassy_time::Instant` before the
//!   motors are written), and when a motor write fails.
//! - The IWDG (50 ms) is fed once per completed step, so a hung loop resets the
//!   chip; the GPIOs then float (STBY needs its pull-down: see `board.rs`).
//! - Panic: interrupts off, STBY driven low by re-taking its pin, then sleep
//!   until the watchdog resets the chip. The release profile aborts on panic
//!   (no unwinding).
//!
//! Counters the heartbeat cannot carry (it only knows the core's own) are in
//! [`COUNTERS`], for a debugger.
//!
//! ## Logging
//!
//! defmt over RTT (`defmt-rtt`): `make flash` (probe-rs) prints it. At boot the
//! firmware version, the policy and each sensor's init; then once a second the
//! board and link counters with the last readings and duties; errors (a failed
//! sensor read streak, a panic) at `error`. The level is chosen at build time
//! with `DEFMT_LOG` (default `info`, `.cargo/config.toml`). Logging costs the
//! loop nothing it waits on: RTT writes into a RAM ring the probe drains, and
//! drops what does not fit when no probe reads.
#![no_std]
#![no_main]

mod board;

use core::sync::atomic::{AtomicU32, Ordering::Relaxed};
use defmt_rtt as _;
use embassy_executor::Spawner;
use embassy_stm32::mode::Async;
use embassy_stm32::usart::{RingBufferedUartRx, UartTx};
use embassy_sync::blocking_mutex::raw::ThreadModeRawMutex;
use embassy_sync::pipe::Pipe;
use embassy_time::{Duration, Instant, Ticker, with_timeout};
use hybridnav_drivers::tof_array::ToFError;
use hybridnav_firmware::dqn::{DEFAULT_BLOB, Mlp};
use hybridnav_firmware::{Controller, ControllerConfig, PolicyKind, RX_BYTES_PER_STEP, Reading, Readings, SensorFault};

/// The control period.
pub const PERIOD: Duration = Duration::from_millis(10);

/// Pi → controller bytes (≈ 44 ms of line time).
pub static RX_PIPE: Pipe<ThreadModeRawMutex, 512> = Pipe::new();

/// Controller → Pi bytes (≈ 89 ms of line time; the core's link budget keeps its
/// average output under the line rate).
pub static TX_PIPE: Pipe<ThreadModeRawMutex, 1024> = Pipe::new();

/// Board-level counters since boot.
pub struct Counters {
    /// Control steps run.
    pub steps: AtomicU32,
    /// Steps that missed their 10 ms slot (motors put in standby for them).
    pub overruns: AtomicU32,
    /// Steps in safe stop (sensor faults, as reported by the controller).
    pub safe_stops: AtomicU32,
    /// Output frames dropped because `TX_PIPE` was full.
    pub tx_frames_dropped: AtomicU32,
    /// UART transmit errors.
    pub tx_errors: AtomicU32,
    /// Received bytes dropped because `RX_PIPE` was full.
    pub rx_bytes_dropped: AtomicU32,
    /// UART receive errors (overrun, framing, noise, parity).
    pub rx_errors: AtomicU32,
    /// Failed motor writes.
    pub motor_errors: AtomicU32,
    /// Longest step, sensors to the Pi's bytes decoded, in µs.
    pub max_step_us: AtomicU32,
    /// Longest sensor-read-start to motor-written time, in µs (budget 2 000).
    pub max_sensor_to_motor_us: AtomicU32,
    /// Sensors whose init failed (bit i = sensor i).
    pub sensor_init_failed: AtomicU32,
}

/// The board counters.
pub static COUNTERS: Counters = Counters {
    steps: AtomicU32::new(0),
    overruns: AtomicU32::new(0),
    safe_stops: AtomicU32::new(0),
    tx_frames_dropped: AtomicU32::new(0),
    tx_errors: AtomicU32::new(0),
    rx_bytes_dropped: AtomicU32::new(0),
    rx_errors: AtomicU32::new(0),
    motor_errors: AtomicU32::new(0),
    max_step_us: AtomicU32::new(0),
    max_sensor_to_motor_us: AtomicU32::new(0),
    sensor_init_failed: AtomicU32::new(0),
};

fn bump(c: &AtomicU32) {
    c.fetch_add(1, Relaxed);
}

fn us(d: Duration) -> u32 {
    d.as_micros().min(u64::from(u32::MAX)) as u32
}

defmt::timestamp!("{=u64:us}", embassy_time::Instant::now().as_micros());

#[panic_handler]
fn panic(info: &core::panic::PanicInfo) -> ! {
    // Motors off first; only then say why.
    cortex_m::interrupt::disable();
    board::stby_low_after_panic();
    // The location only: formatting the message would link core::fmt's float
    // formatting (~40 KB of flash) into a binary that otherwise has none.
    match info.location() {
        Some(l) => defmt::error!("panic at {=str}:{=u32}, motors off", l.file(), l.line()),
        None => defmt::error!("panic, motors off"),
    }
    board::halt()
}

/// Once a second: the board's counters, the core's, the last readings and duties.
fn log_status(ctl: &Controller, tof: &[Reading; 3], duty: (f32, f32)) {
    let c = &COUNTERS;
    let k = ctl.counters();
    let mm = |r: &Reading| r.unwrap_or(0);
    defmt::info!(
        "steps={=u32} overruns={=u32} safe_stops={=u32} tx_dropped={=u32} rx_dropped={=u32} max_step={=u32}us max_sensor_to_motor={=u32}us",
        c.steps.load(Relaxed),
        c.overruns.load(Relaxed),
        c.safe_stops.load(Relaxed),
        c.tx_frames_dropped.load(Relaxed),
        c.rx_bytes_dropped.load(Relaxed),
        c.max_step_us.load(Relaxed),
        c.max_sensor_to_motor_us.load(Relaxed)
    );
    defmt::info!(
        "tof mm front={=u16} left={=u16} right={=u16} (faults {=u32}) duty left={=f32} right={=f32}; link rx_frames={=u32} rx_errors={=u32} advice applied={=u32} refused={=u32} ignored={=u32}",
        mm(&tof[0]),
        mm(&tof[1]),
        mm(&tof[2]),
        k.sensor_faults,
        duty.0,
        duty.1,
        k.rx_frames,
        k.rx_errors,
        k.advice_applied,
        k.advice_refused,
        k.advice_ignored
    );
}

/// Maps a driver result to the core's reading.
fn reading(r: Result<u16, ToFError>) -> Reading {
    match r {
        Ok(mm) => Ok(mm),
        Err(ToFError::Timeout) => Err(SensorFault::Timeout),
        Err(_) => Err(SensorFault::Bus),
    }
}

/// Queues whole frames (each ends with 0x00) for the TX task; drops and counts
/// the ones that do not fit.
fn queue_frames(frames: &[u8]) {
    for frame in frames.split_inclusive(|&b| b == 0) {
        // Single producer: free capacity can only grow between check and write.
        if TX_PIPE.free_capacity() >= frame.len() {
            let _ = TX_PIPE.try_write(frame);
        } else {
            bump(&COUNTERS.tx_frames_dropped);
        }
    }
}

/// Pi → `RX_PIPE`.
#[embassy_executor::task]
async fn uart_rx(mut rx: RingBufferedUartRx<'static>) {
    let mut buf = [0u8; 64];
    loop {
        match rx.read(&mut buf).await {
            Ok(n) => {
                let written = RX_PIPE.try_write(&buf[..n]).unwrap_or(0);
                if written < n {
                    COUNTERS.rx_bytes_dropped.fetch_add((n - written) as u32, Relaxed);
                }
            }
            // Reception stopped; the next `read` restarts it.
            Err(_) => bump(&COUNTERS.rx_errors),
        }
    }
}

/// `TX_PIPE` → Pi.
#[embassy_executor::task]
async fn uart_tx(mut tx: UartTx<'static, Async>) {
    let mut buf = [0u8; 128];
    loop {
        let n = TX_PIPE.read(&mut buf).await;
        if tx.write(&buf[..n]).await.is_err() {
            bump(&COUNTERS.tx_errors);
        }
    }
}

/// A 64-bit seed: the hardware RNG mixed with the chip's unique id, or the id
/// alone if the RNG does not answer within 5 ms.
async fn seed(rng: &mut embassy_stm32::rng::Rng<'static, embassy_stm32::peripherals::RNG>) -> u64 {
    // FNV-1a over the 96-bit unique id.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in embassy_stm32::uid::uid() {
        h = (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3);
    }
    let mut r = [0u8; 8];
    match with_timeout(Duration::from_millis(5), rng.async_fill_bytes(&mut r)).await {
        Ok(Ok(())) => h ^ u64::from_le_bytes(r),
        _ => h,
    }
}

/// The 100 Hz loop. Never returns. It borrows the controller (≈ 14 KiB, the
/// DQN's weights included): an `async fn` that took it by value would hold it
/// twice in its state (the argument, and the body's binding).
async fn control_loop(
    ctl: &mut Controller,
    mut tof: board::Sensors,
    mut motors: board::Motors,
    mut watchdog: embassy_stm32::wdg::IndependentWatchdog<'static, embassy_stm32::peripherals::IWDG>,
) -> ! {
    let mut rx = [0u8; RX_BYTES_PER_STEP];
    let mut ticker = Ticker::every(PERIOD);
    // End of the current step's slot; the ticker fires at each slot's start.
    let mut slot_end = Instant::now() + PERIOD;
    loop {
        let t0 = Instant::now();
        bump(&COUNTERS.steps);
        let readings = Readings { tof: tof.read_all().map(reading), goal: None };
        let commanded = ctl.command(&readings, t0.as_micros());
        let overrun = Instant::now() > slot_end;
        let safe_stop = commanded.events().safe_stop;
        let duty = (commanded.motor.left, commanded.motor.right);
        let motor = if safe_stop || overrun {
            if safe_stop {
                bump(&COUNTERS.safe_stops);
            }
            motors.standby()
        } else {
            motors.drive(duty.0, duty.1)
        };
        if motor.is_err() {
            bump(&COUNTERS.motor_errors);
            let _ = motors.standby();
        }
        COUNTERS.max_sensor_to_motor_us.fetch_max(us(t0.elapsed()), Relaxed);
        // Link work, after the motors.
        queue_frames(commanded.finish().frames);
        if let Ok(n) = RX_PIPE.try_read(&mut rx) {
            ctl.receive(&rx[..n]);
        }
        COUNTERS.max_step_us.fetch_max(us(t0.elapsed()), Relaxed);
        if COUNTERS.steps.load(Relaxed).is_multiple_of(100) {
            log_status(ctl, &readings.tof, duty);
        }
        watchdog.pet();
        if overrun {
            // A fresh slot instead of a burst of catch-up steps; still wait for it,
            // so the UART tasks run even if every step overruns.
            bump(&COUNTERS.overruns);
            ticker.reset();
            slot_end = Instant::now() + PERIOD; // the ticker's next tick
        }
        ticker.next().await;
        slot_end += PERIOD;
    }
}

#[embassy_executor::main]
async fn main(spawner: Spawner) {
    let p = embassy_stm32::init(board::config());
    let mut b = board::take(p);
    let _ = b.motors.standby();

    // Sensors: blocking, before the watchdog starts (calibration takes tens of ms).
    let v = hybridnav_protocol::FIRMWARE_VERSION;
    defmt::info!("hybridnav board-wb55, firmware {=u8}.{=u8}.{=u8}: motors in standby", v.major, v.minor, v.patch);
    let init = b.tof.init(&mut embassy_time::Delay);
    for (i, r) in init.iter().enumerate() {
        if r.is_err() {
            COUNTERS.sensor_init_failed.fetch_or(1 << i, Relaxed);
            defmt::error!("tof[{=usize}] ({=str}): init failed", i, ["front", "left", "right"][i]);
        } else {
            defmt::info!("tof[{=usize}] ({=str}): ready", i, ["front", "left", "right"][i]);
        }
    }

    // The seed first: a network (8 KiB of weights in RAM) held across an
    // `.await` would be stored in the task's state as well as in the controller.
    let seed = seed(&mut b.rng).await;
    // In a block: a local `policy` would keep its 8 KiB in the task's state
    // for the whole loop, moved-from or not.
    let mut ctl = {
        let policy = match Mlp::from_blob(DEFAULT_BLOB) {
            Ok(mlp) if b.use_dqn => PolicyKind::Dqn(mlp),
            _ => PolicyKind::QLearning,
        };
        match &policy {
            PolicyKind::Dqn(m) => {
                defmt::info!("policy: DQN {=str} (trained: {=bool}), SW1 held at reset", m.name(), m.trained())
            }
            PolicyKind::QLearning => {
                defmt::info!("policy: Q-learning from an empty table, epsilon {=f32}", board::EPSILON)
            }
        }
        Controller::new(ControllerConfig::default(), policy, seed)
    };
    ctl.set_epsilon(board::EPSILON);

    // A task that cannot be spawned leaves the loop without its link to the Pi;
    // the robot still drives safely on its own policy.
    if let Ok(t) = uart_rx(b.uart_rx) {
        spawner.spawn(t);
    }
    if let Ok(t) = uart_tx(b.uart_tx) {
        spawner.spawn(t);
    }

    b.watchdog.unleash();
    control_loop(&mut ctl, b.tof, b.motors, b.watchdog).await
}
