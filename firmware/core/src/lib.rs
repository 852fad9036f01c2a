//! # hybridnav-firmware — the MCU's real-time brain, hardware-independent
//!
//! This crate owns the 100 Hz control loop of the robot: three time-of-flight
//! distances → a discrete state → tabular Q-learning (or a DQN trained off-board) →
//! motor duties, plus the decision function that asks the Raspberry Pi for help
//! and the safety shield through which the Pi's advice is applied. It is
//! `#![no_std]`, has no allocator, and never blocks: the same code runs on the
//! STM32WB55 board, under QEMU, and inside the simulator as a virtual MCU.
//!
//! Entry point: [`Controller::step`] (or its two halves, [`Controller::command`]
//! for the motors and [`Commanded::finish`] for the rest). Module map:
//!
//! | module | owns |
//! |---|---|
//! | [`config`] | every threshold and its default, with reasons |
//! | [`discretise`] | distances + goal bearing → state id (135 states) |
//! | [`qlearning`] | the Q-table, ε-greedy, the Bellman update, the flash format |
//! | [`dqn`] | MLP inference from a checked weight blob |
//! | [`reward`] | the reward function |
//! | [`decision`] | the seven trigger situations, cooldowns, deadlock detection |
//! | [`advice`] | validation, the shield, outcome measurement |
//! | [`horizon`] | what happened in the seconds after a trigger, and the advice labels |
//! | [`controller`] | the loop, telemetry and the link budget |
//! | [`scenario`] | the deterministic test script shared by the host and QEMU |
//!
//! Hardware drivers (ToF sensors, multiplexer, motor driver) live in the
//! `hybridnav-drivers` crate; the board and QEMU binaries in `firmware/`.
#![cfg_attr(not(test), no_std)]
#![deny(missing_docs)]

pub mod advice;
pub mod config;
pub mod controller;
pub mod decision;
pub mod discretise;
pub mod dqn;
pub mod horizon;
pub mod qlearning;
pub mod reward;
/// A deterministic synthetic sensor/UART script that the host and the QEMU build run
/// alike: every path of the loop, with a digest to compare targets.
pub mod scenario;

pub use config::ControllerConfig;
pub use controller::{
    Commanded, Controller, EpisodeEnd, GoalFix, MotorCommand, PolicyKind, RX_BYTES_PER_STEP, Reading, Readings,
    SensorFault, StepEvents, StepOutput,
};
pub use discretise::{N_STATES, State};
pub use dqn::Mlp;
pub use qlearning::QTable;
