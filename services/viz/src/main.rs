//! # hybridnav-viz — the live view
//!
//! A process on the bus, like the four services, that serves what crosses it
//! over Foxglove's WebSocket protocol (the `foxglove` crate's server): the
//! MCU's hello, heartbeats, telemetry, triggers, outcomes and horizons and the
//! Pi's advice, decoded, on the topics and with the JSON Schemas of the
//! captures (`hybridnav-capture`: `/mcu/telemetry` as `hybridnav.Telemetry`,
//! …), so that a Foxglove layout made for a recording works live. Open
//! Foxglove → *Open connection* → `ws://HOST:8765`.
//!
//! From the simulator (`loadgen sim`/`demo`, which publish the robot on the
//! bus's `sim_pose` topic at 10 Hz) it also serves the robot's pose, `/tf`,
//! the three beams and the movers as Foxglove's well-known types, and with
//! `--map FILE` the map as a grid (again every 2 s, for viewers that join
//! late) — the captures' `/sim/*` topics.
//!
//! It only reads the bus: its subscribers have queues of their own (a slow
//! viewer loses samples here, counted, never in the services), and the server
//! runs on one tokio worker thread. Started by `hybridnav up --viz` (and
//! supervised like a service: heartbeats, restarts) or alone as
//! `hybridnav-viz`; `hybridnav viz` runs it from the supervisor's folder.
//!
//! Counters in its heartbeat: `forwarded` (messages taken from the bus and
//! served — encoded as JSON only for topics a viewer subscribed to), `bad`
//! (bus samples that did not convert back into a message), `clients`
//! (viewers connected now), `bus_lost`.

use anyhow::Context as _;
use clap::Parser;
use hybridnav_bus::{Bus, Stamp, Subscriber, topic};
use hybridnav_config::Config;
use hybridnav_protocol::Message;
use hybridnav_service::{Health, Shutdown, init_logging, load_config, state};
use iceoryx2::prelude::CallbackProgression;
use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;
use tracing::{error, info, warn};

/// Foxglove's default WebSocket port.
const DEFAULT_BIND: &str = "127.0.0.1:8765";

/// Command line.
#[derive(Parser, Debug)]
#[command(version, about = "hybridnav live view: the bus over Foxglove's WebSocket protocol")]
struct Cli {
    /// Configuration file (TOML).
    #[arg(long)]
    config: Option<std::path::PathBuf>,
    /// Address to serve on, HOST:PORT (0.0.0.0:8765 to let another machine connect).
    #[arg(long, default_value = DEFAULT_BIND)]
    bind: String,
    /// A map (YAML) to serve as `/sim/map`, e.g. the one a simulation drives on.
    #[arg(long)]
    map: Option<std::path::PathBuf>,
}

/// The server's channels by topic.
struct Channels {
    by_topic: HashMap<&'static str, Arc<foxglove::RawChannel>>,
    ctx: Arc<foxglove::Context>,
}

impl Channels {
    /// One channel per decoded topic, with the captures' schema.
    fn new(ctx: &Arc<foxglove::Context>) -> anyhow::Result<Channels> {
        let mut map = HashMap::new();
        for c in hybridnav_capture::decoded_channels()? {
            let ch = foxglove::ChannelBuilder::new(c.topic)
                .message_encoding("json")
                .schema(foxglove::Schema::new(c.schema_name, "jsonschema", c.schema))
                .context(ctx)
                .build_raw()
                .with_context(|| format!("cannot open the channel {}", c.topic))?;
            map.insert(c.topic, ch);
        }
        Ok(Channels { by_topic: map, ctx: ctx.clone() })
    }

    /// Serves a Foxglove well-known message (its channel opened on first use).
    fn serve_encoded(&mut self, e: &hybridnav_capture::foxglove::Encoded, t_ns: u64) -> anyhow::Result<()> {
        let ch = match self.by_topic.get(e.topic) {
            Some(ch) => ch,
            None => {
                let ch = foxglove::ChannelBuilder::new(e.topic)
                    .message_encoding("json")
                    .schema(foxglove::Schema::new(e.schema_name, "jsonschema", (e.schema)()))
                    .context(&self.ctx)
                    .build_raw()
                    .with_context(|| format!("cannot open the channel {}", e.topic))?;
                self.by_topic.entry(e.topic).or_insert(ch)
            }
        };
        if ch.has_sinks() {
            ch.log_with_meta(&e.json, foxglove::PartialMetadata { log_time: Some(t_ns) });
        }
        Ok(())
    }

    /// Serves `m` at `t_ns` (encoded only when a viewer subscribed to its
    /// topic); whether it converted.
    fn serve(&self, m: &Message, t_ns: u64) -> bool {
        let Some(ch) = self.by_topic.get(hybridnav_capture::decoded_topic(m)) else { return false };
        if !ch.has_sinks() {
            return true;
        }
        let Ok((_, json)) = hybridnav_capture::decoded_message(m) else { return false };
        ch.log_with_meta(&json, foxglove::PartialMetadata { log_time: Some(t_ns) });
        true
    }
}

/// The bus side: a subscriber per MCU/Pi topic.
struct Taps {
    telemetry: Subscriber<topic::Telemetry>,
    triggers: Subscriber<topic::Trigger>,
    outcomes: Subscriber<topic::Outcome>,
    horizons: Subscriber<topic::Horizon>,
    mcu: Subscriber<topic::Mcu>,
    advice: Subscriber<topic::Advice>,
    sim: Subscriber<topic::SimPose>,
}

/// What was served.
#[derive(Default)]
struct Totals {
    forwarded: u64,
    bad: u64,
}

impl Totals {
    fn count(&mut self, served: bool) {
        if served {
            self.forwarded += 1;
        } else {
            self.bad += 1;
        }
    }
}

impl Taps {
    fn open(bus: &Bus) -> anyhow::Result<Taps> {
        Ok(Taps {
            telemetry: bus.subscriber()?,
            triggers: bus.subscriber()?,
            outcomes: bus.subscriber()?,
            horizons: bus.subscriber()?,
            mcu: bus.subscriber()?,
            advice: bus.subscriber()?,
            sim: bus.subscriber()?,
        })
    }

    /// Serves everything waiting on the bus; whether a receive failed.
    fn drain(&self, ch: &mut Channels, totals: &mut Totals) -> bool {
        let mut poses = Vec::new();
        let mut failed = self.sim.drain(|_, p| poses.push(*p)).is_err();
        for p in &poses {
            let view = hybridnav_capture::foxglove::robot_view(
                p.t_ns,
                (p.pose[0], p.pose[1], p.pose[2]),
                p.ranges_m(),
                f64::from(p.side_rad),
                &p.movers(),
            );
            let served =
                view.map_err(anyhow::Error::from).and_then(|v| v.iter().try_for_each(|e| ch.serve_encoded(e, p.t_ns)));
            totals.count(served.is_ok());
        }
        let ch = &*ch;
        let mut served = |r: Option<Message>, s: &Stamp| totals.count(r.is_some_and(|m| ch.serve(&m, s.publish_ns)));
        failed |= self.mcu.drain(|s, p| served(Message::try_from(p).ok(), s)).is_err();
        failed |= self
            .telemetry
            .drain(|s, p| served(hybridnav_protocol::Telemetry::try_from(p).ok().map(Message::Telemetry), s))
            .is_err();
        failed |= self
            .triggers
            .drain(|s, p| served(hybridnav_protocol::Trigger::try_from(p).ok().map(Message::Trigger), s))
            .is_err();
        failed |= self.advice.drain(|s, p| served(p.to_protocol().ok().map(Message::Advice), s)).is_err();
        failed |= self.outcomes.drain(|s, p| served(Some(Message::Outcome(p.into())), s)).is_err();
        failed |= self
            .horizons
            .drain(|s, p| served(hybridnav_protocol::Horizon::try_from(p).ok().map(Message::Horizon), s))
            .is_err();
        failed
    }

    fn lost(&self) -> u64 {
        self.telemetry.lost()
            + self.triggers.lost()
            + self.outcomes.lost()
            + self.horizons.lost()
            + self.mcu.lost()
            + self.advice.lost()
            + self.sim.lost()
    }
}

/// The map to serve, as `/sim/map`.
fn load_map(path: &std::path::Path) -> anyhow::Result<hybridnav_capture::foxglove::Encoded> {
    let grid =
        hybridnav_sim::OccupancyGrid::load(path).with_context(|| format!("cannot load map {}", path.display()))?;
    let o = grid.origin();
    let (w, cells) = (grid.width() as u32, grid.occupancy_bytes());
    Ok(hybridnav_capture::foxglove::map_view(hybridnav_capture::now_ns(), (o.x, o.y), grid.resolution(), w, &cells)?)
}

fn run(cfg: Config, bind: &str, map: Option<&std::path::Path>) -> anyhow::Result<()> {
    let shutdown = Shutdown::install()?;
    let (host, port) = bind.rsplit_once(':').context("--bind must be HOST:PORT")?;
    let port: u16 = port.parse().with_context(|| format!("--bind {bind}: not a port"))?;
    let bus = Bus::open("hybridnav-viz", &cfg.bus).context("cannot join the bus")?;
    let taps = Taps::open(&bus)?;
    let mut health = Health::new(&bus, "hybridnav-viz", Duration::from_millis(cfg.bus.heartbeat_ms))?;
    // One worker thread: the viewer must not take the cores the model answers on.
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .context("cannot start the server's runtime")?;
    let ctx = foxglove::Context::new();
    let mut channels = Channels::new(&ctx)?;
    let map = map.map(load_map).transpose()?;
    let mut map_every = hybridnav_service::Every::new(Duration::from_secs(2));
    let server = foxglove::WebSocketServer::new()
        .name("hybridnav")
        .bind(host, port)
        .context(&ctx)
        .tokio_runtime(rt.handle())
        .start_blocking()
        .with_context(|| format!("cannot serve on {bind}"))?;
    info!(bind = %bind, port = server.port(), namespace = %cfg.bus.namespace, "hybridnav-viz serving");
    let ws = bus.waitset()?;
    let attach = |l| ws.attach_notification(l).map_err(|e| anyhow::anyhow!("waitset: {e:?}"));
    let _g = [
        attach(taps.telemetry.listener())?,
        attach(taps.triggers.listener())?,
        attach(taps.outcomes.listener())?,
        attach(taps.horizons.listener())?,
        attach(taps.mcu.listener())?,
        attach(taps.advice.listener())?,
        attach(taps.sim.listener())?,
    ];
    let mut totals = Totals::default();
    let counters = |t: &Totals, server: &foxglove::WebSocketServerHandle, lost: u64| {
        [("forwarded", t.forwarded), ("bad", t.bad), ("clients", server.client_count() as u64), ("bus_lost", lost)]
    };
    while !shutdown.requested() {
        let timeout = health.until_due().clamp(Duration::from_millis(1), Duration::from_millis(250));
        if let Err(e) = ws.wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, timeout) {
            warn!(error = ?e, "waitset");
        }
        if taps.drain(&mut channels, &mut totals) {
            warn!("bus receive failed");
        }
        if let Some(m) = map.as_ref().filter(|_| map_every.ready()) {
            channels.serve_encoded(m, hybridnav_capture::now_ns())?;
        }
        if health.due() {
            health.beat(state::OK, &counters(&totals, &server, taps.lost()));
        }
    }
    info!("hybridnav-viz stopping");
    health.beat(state::STOPPING, &counters(&totals, &server, taps.lost()));
    drop(server.stop());
    Ok(())
}

fn main() -> anyhow::Result<()> {
    hybridnav_service::private_files();
    let cli = Cli::parse();
    let (cfg, source) = load_config(cli.config.as_deref())?;
    init_logging(&cfg.log, "hybridnav-viz");
    info!(config = %source, "configuration");
    let r = run(cfg, &cli.bind, cli.map.as_deref());
    if let Err(e) = &r {
        error!(error = format!("{e:#}"), "hybridnav-viz failed");
    }
    r
}
