//! # hybridnav-bus — the Pi services' shared-memory bus
//!
//! Owns how the four services (and the supervisor, loadgen and tests) talk:
//! iceoryx2 publish–subscribe services under one namespace, the zero-copy
//! [payload types](payload), the event services that wake subscribers, and the
//! accounting of anything that does not arrive.
//!
//! ## Topics
//!
//! Every topic is a publish–subscribe service `<namespace>/<topic>` plus an event
//! service of the same name whose notification wakes subscribers (a WaitSet or a
//! tokio `AsyncFd` waits on the Listener's socket: no busy polling).
//!
//! | topic | payload | publisher | subscribers | buffer | history |
//! |---|---|---|---|---|---|
//! | `telemetry` | [`BusTelemetry`] | serial-ingress | feedback-evaluator, loadgen | 1024 | 0 |
//! | `trigger` | [`BusTrigger`] | serial-ingress | prompt-builder, feedback-evaluator, loadgen | 256 | 0 |
//! | `outcome` | [`BusOutcome`] | serial-ingress | feedback-evaluator, loadgen | 256 | 0 |
//! | `horizon` | [`BusHorizon`] | serial-ingress | feedback-evaluator, loadgen | 256 | 0 |
//! | `mcu` | [`BusMcuStatus`] | serial-ingress | prompt-builder, status | 64 | 1 |
//! | `prompt` | [`PromptHeader`] + prompt ‖ prefill ‖ grammar, ≤ [`MAX_PROMPT_BYTES`] | prompt-builder | llm-worker | 256 | 0 |
//! | `advice` | [`BusAdvice`] | llm-worker | serial-ingress, feedback-evaluator, loadgen | 256 | 0 |
//! | `correction` | [`BusCorrection`] | feedback-evaluator | prompt-builder | 64 | 0 |
//! | `heartbeat` | [`BusHeartbeat`] | every service | `hybridnav status`, supervisor | 64 | 8 |
//! | `dependence` | [`BusDependence`] | feedback-evaluator | status, loadgen | 16 | 1 |
//!
//! ## When a subscriber is slow
//!
//! Safe overflow is off and publishers use iceoryx2's `DiscardData`
//! backpressure: a publisher never blocks on a full subscriber queue (a stalled
//! subscriber cannot stall the robot's data path); the sample is not delivered
//! to that subscriber. Nothing is dropped silently: the publisher counts
//! undelivered samples ([`Publisher::undelivered`]) and every sample carries a
//! per-publisher sequence number in its [`Stamp`], so the subscriber counts the
//! gap ([`Subscriber::lost`]); both are logged and reported in heartbeats.
//!
//! ## Files, users, signals
//!
//! iceoryx2 keeps its shared memory in `/dev/shm` (prefix `iox2_` by default) and
//! its management files under `/tmp/iceoryx2` (mode 0600/0750): all services run
//! as one user. `bus.iceoryx2_config` may name an iceoryx2 config file
//! (`deploy/iceoryx2.toml` moves the files under `/run/hybridnav`). Nodes are
//! created with iceoryx2's signal handling disabled; each service handles
//! SIGINT/SIGTERM itself.

pub mod payload;

pub use iceoryx2::prelude::CallbackProgression;
pub use payload::*;

use hybridnav_config::BusConfig;
use iceoryx2::port::listener::Listener as IoxListener;
use iceoryx2::port::notifier::Notifier as IoxNotifier;
use iceoryx2::port::publisher::Publisher as IoxPublisher;
use iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use iceoryx2::prelude::*;
use std::cell::RefCell;
use std::collections::HashMap;
use std::fmt::Debug;
use std::time::Duration;

/// The iceoryx2 service variant used everywhere (ports are `Send`).
pub type Svc = ipc_threadsafe::Service;

pub mod semaphore;
pub use semaphore::SemaphoreSvc;

/// What [`Bus`], [`Publisher`] and [`Subscriber`] may run on: [`Svc`] (the
/// services), or another iceoryx2 service type such as [`SemaphoreSvc`]
/// (benchmarks). WaitSets and file descriptors exist for [`Svc`] only.
pub use iceoryx2::service::Service as BusService;

/// Why the bus failed.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// A name was refused by iceoryx2.
    #[error("invalid bus name {name:?}: {reason}")]
    Name {
        /// The name.
        name: String,
        /// Why.
        reason: String,
    },
    /// The iceoryx2 config file could not be loaded.
    #[error("iceoryx2 config {path}: {reason}")]
    Config {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
    /// iceoryx2 refused an operation.
    #[error("{what}: {reason}")]
    Iceoryx {
        /// What was attempted.
        what: String,
        /// iceoryx2's error.
        reason: String,
    },
    /// A prompt request larger than [`MAX_PROMPT_BYTES`].
    #[error("prompt request of {0} bytes exceeds {MAX_PROMPT_BYTES}")]
    TooLarge(usize),
}

fn ice(what: impl Into<String>) -> impl FnOnce(&dyn Debug) -> BusError {
    let what = what.into();
    move |e| BusError::Iceoryx { what, reason: format!("{e:?}") }
}

/// A topic: its name under the namespace, payload type and queue settings.
pub trait Topic {
    /// The payload.
    type Payload: Debug + ZeroCopySend + Copy + 'static;
    /// Name under the namespace.
    const NAME: &'static str;
    /// Subscriber queue depth.
    const BUFFER: usize;
    /// Samples a late subscriber receives from the past.
    const HISTORY: usize;
}

macro_rules! topics {
    ($($(#[$doc:meta])* $ty:ident => $payload:ty, $name:literal, $buffer:literal, $history:literal;)*) => {
        $(
            $(#[$doc])*
            pub struct $ty;
            impl Topic for $ty {
                type Payload = $payload;
                const NAME: &'static str = $name;
                const BUFFER: usize = $buffer;
                const HISTORY: usize = $history;
            }
        )*
    };
}

/// Topic markers.
pub mod topic {
    use super::*;
    topics! {
        /// MCU telemetry.
        Telemetry => BusTelemetry, "telemetry", 1024, 0;
        /// MCU triggers.
        Trigger => BusTrigger, "trigger", 256, 0;
        /// MCU outcomes.
        Outcome => BusOutcome, "outcome", 256, 0;
        /// MCU horizons (what followed each trigger).
        Horizon => BusHorizon, "horizon", 256, 0;
        /// MCU Hello / Heartbeat.
        Mcu => BusMcuStatus, "mcu", 64, 1;
        /// Advice for the MCU.
        Advice => BusAdvice, "advice", 256, 0;
        /// Correction requests.
        Correction => BusCorrection, "correction", 64, 0;
        /// Service heartbeats.
        Heartbeat => BusHeartbeat, "heartbeat", 64, 8;
        /// LLM dependence.
        Dependence => BusDependence, "dependence", 16, 1;
        /// The simulated robot's pose, readings and movers (the live view).
        SimPose => BusSimPose, "sim_pose", 64, 1;
    }
}

/// Name of the prompt-request topic (a byte-slice topic, see [`PromptPublisher`]).
pub const PROMPT_TOPIC: &str = "prompt";
const PROMPT_BUFFER: usize = 256;
const MAX_PUBLISHERS: usize = 8;
const MAX_SUBSCRIBERS: usize = 16;
const MAX_NODES: usize = 32;

/// Nanoseconds since the Unix epoch.
pub fn now_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

/// A process's connection to the bus: one iceoryx2 node.
pub struct Bus<S: BusService = Svc> {
    node: Node<S>,
    namespace: String,
}

impl<S: BusService> Bus<S> {
    /// Creates the node `name` (e.g. `serial-ingress`) on the bus of `cfg`.
    pub fn open(name: &str, cfg: &BusConfig) -> Result<Bus<S>, BusError> {
        let node_name =
            NodeName::new(name).map_err(|e| BusError::Name { name: name.into(), reason: format!("{e:?}") })?;
        iceoryx2::prelude::set_log_level_from_env_or(LogLevel::Warn);
        // An explicit config (never iceoryx2's search of ./config, $HOME and /etc):
        // what runs is what `bus.iceoryx2_config` says.
        let config = if cfg.iceoryx2_config.is_empty() {
            iceoryx2::config::Config::default()
        } else {
            let path = FilePath::new(cfg.iceoryx2_config.as_bytes())
                .map_err(|e| BusError::Config { path: cfg.iceoryx2_config.clone(), reason: format!("{e:?}") })?;
            iceoryx2::config::Config::from_file(&path)
                .map_err(|e| BusError::Config { path: cfg.iceoryx2_config.clone(), reason: format!("{e:?}") })?
        };
        let builder =
            NodeBuilder::new().name(&node_name).signal_handling_mode(SignalHandlingMode::Disabled).config(&config);
        let node = builder.create::<S>().map_err(|e| ice(format!("create node {name}"))(&e))?;
        Ok(Bus { node, namespace: cfg.namespace.clone() })
    }

    /// The namespace.
    pub fn namespace(&self) -> &str {
        &self.namespace
    }

    fn service_name(&self, topic: &str) -> Result<ServiceName, BusError> {
        let full = format!("{}/{topic}", self.namespace);
        ServiceName::new(&full).map_err(|e| BusError::Name { name: full, reason: format!("{e:?}") })
    }

    fn event(&self, topic: &str) -> Result<iceoryx2::service::port_factory::event::PortFactory<S>, BusError> {
        let name = self.service_name(topic)?;
        self.node
            .service_builder(&name)
            .event()
            .max_notifiers(MAX_PUBLISHERS)
            .max_listeners(MAX_SUBSCRIBERS)
            .max_nodes(MAX_NODES)
            .open_or_create()
            .map_err(|e| ice(format!("event service {topic}"))(&e))
    }

    fn pubsub<T: Topic>(&self) -> Result<PubSubFactory<T::Payload, Stamp, S>, BusError> {
        let name = self.service_name(T::NAME)?;
        self.node
            .service_builder(&name)
            .publish_subscribe::<T::Payload>()
            .user_header::<Stamp>()
            .enable_safe_overflow(false)
            .subscriber_max_buffer_size(T::BUFFER)
            .history_size(T::HISTORY)
            .subscriber_max_borrowed_samples(4)
            .max_publishers(MAX_PUBLISHERS)
            .max_subscribers(MAX_SUBSCRIBERS)
            .max_nodes(MAX_NODES)
            .open_or_create()
            .map_err(|e| ice(format!("service {}", T::NAME))(&e))
    }

    /// A publisher on topic `T`.
    pub fn publisher<T: Topic>(&self) -> Result<Publisher<T, S>, BusError> {
        let factory = self.pubsub::<T>()?;
        let port = factory
            .publisher_builder()
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .max_loaned_samples(4)
            .create()
            .map_err(|e| ice(format!("publisher {}", T::NAME))(&e))?;
        let notifier =
            self.event(T::NAME)?.notifier_builder().create().map_err(|e| ice(format!("notifier {}", T::NAME))(&e))?;
        Ok(Publisher { port, notifier, factory, seq: 0, undelivered: 0 })
    }

    /// A subscriber on topic `T`.
    pub fn subscriber<T: Topic>(&self) -> Result<Subscriber<T, S>, BusError> {
        let factory = self.pubsub::<T>()?;
        let port = factory.subscriber_builder().create().map_err(|e| ice(format!("subscriber {}", T::NAME))(&e))?;
        let listener =
            self.event(T::NAME)?.listener_builder().create().map_err(|e| ice(format!("listener {}", T::NAME))(&e))?;
        Ok(Subscriber { port, listener, gaps: RefCell::default() })
    }
}

impl Bus<Svc> {
    fn prompt_service(&self) -> Result<PubSubFactory<[u8], PromptHeader>, BusError> {
        let name = self.service_name(PROMPT_TOPIC)?;
        self.node
            .service_builder(&name)
            .publish_subscribe::<[u8]>()
            .user_header::<PromptHeader>()
            .enable_safe_overflow(false)
            .subscriber_max_buffer_size(PROMPT_BUFFER)
            .history_size(0)
            .subscriber_max_borrowed_samples(4)
            .max_publishers(MAX_PUBLISHERS)
            .max_subscribers(MAX_SUBSCRIBERS)
            .max_nodes(MAX_NODES)
            .open_or_create()
            .map_err(|e| ice("service prompt")(&e))
    }

    /// The prompt-request publisher.
    pub fn prompt_publisher(&self) -> Result<PromptPublisher, BusError> {
        let factory = self.prompt_service()?;
        let port = factory
            .publisher_builder()
            .initial_max_slice_len(MAX_PROMPT_BYTES)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .max_loaned_samples(4)
            .create()
            .map_err(|e| ice("publisher prompt")(&e))?;
        let notifier = self.event(PROMPT_TOPIC)?.notifier_builder().create().map_err(|e| ice("notifier prompt")(&e))?;
        Ok(PromptPublisher { port, notifier, factory, seq: 0, undelivered: 0 })
    }

    /// The prompt-request subscriber.
    pub fn prompt_subscriber(&self) -> Result<PromptSubscriber, BusError> {
        let port = self.prompt_service()?.subscriber_builder().create().map_err(|e| ice("subscriber prompt")(&e))?;
        let listener = self.event(PROMPT_TOPIC)?.listener_builder().create().map_err(|e| ice("listener prompt")(&e))?;
        Ok(PromptSubscriber { port, listener, gaps: RefCell::default() })
    }

    /// A WaitSet for this process (signal handling disabled: the caller handles
    /// SIGINT/SIGTERM).
    pub fn waitset(&self) -> Result<WaitSet<Svc>, BusError> {
        WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Svc>()
            .map_err(|e| ice("waitset")(&e))
    }
}

/// Counts sequence gaps per publisher.
#[derive(Default)]
struct GapCounter {
    next: HashMap<u128, u64>,
    lost: u64,
}

impl GapCounter {
    fn see(&mut self, publisher: u128, seq: u64) {
        if let Some(expected) = self.next.get(&publisher)
            && seq > *expected
        {
            self.lost += seq - expected;
        }
        self.next.insert(publisher, seq + 1);
    }
}

/// Publishes samples of topic `T` and wakes its subscribers.
pub struct Publisher<T: Topic, S: BusService = Svc> {
    port: IoxPublisher<S, T::Payload, Stamp>,
    notifier: IoxNotifier<S>,
    factory: PubSubFactory<T::Payload, Stamp, S>,
    seq: u64,
    undelivered: u64,
}

type PubSubFactory<P, H, S = Svc> = iceoryx2::service::port_factory::publish_subscribe::PortFactory<S, P, H>;

/// Subscribers that a send reaching `delivered` of `subscribers` missed: a
/// subscriber whose queue is full is skipped by `DiscardData` backpressure and
/// not counted in `send`'s result.
fn missed(subscribers: usize, delivered: usize) -> u64 {
    subscribers.saturating_sub(delivered) as u64
}

impl<T: Topic, S: BusService> Publisher<T, S> {
    /// Publishes `payload`; `origin_ns` is the receive time of the serial frame it
    /// stems from (0: none). Returns the number of subscribers it reached.
    pub fn publish(&mut self, payload: &T::Payload, origin_ns: u64) -> Result<usize, BusError> {
        let mut sample = self.port.loan_uninit().map_err(|e| ice(format!("loan {}", T::NAME))(&e))?;
        *sample.user_header_mut() = Stamp { seq: self.seq, publish_ns: now_ns(), origin_ns };
        self.seq += 1;
        let n = sample.write_payload(*payload).send().map_err(|e| ice(format!("send {}", T::NAME))(&e))?;
        self.undelivered += missed(self.factory.dynamic_config().number_of_subscribers(), n);
        self.notifier.notify().map_err(|e| ice(format!("notify {}", T::NAME))(&e))?;
        Ok(n)
    }

    /// Deliveries missed because a subscriber's queue was full (one per
    /// subscriber and sample).
    pub fn undelivered(&self) -> u64 {
        self.undelivered
    }

    /// Samples published.
    pub fn published(&self) -> u64 {
        self.seq
    }
}

/// Receives samples of topic `T`.
pub struct Subscriber<T: Topic, S: BusService = Svc> {
    port: IoxSubscriber<S, T::Payload, Stamp>,
    listener: IoxListener<S>,
    gaps: RefCell<GapCounter>,
}

impl<T: Topic, S: BusService> Subscriber<T, S> {
    /// Consumes pending wake-ups and hands every queued sample to `f`; returns
    /// how many there were. Call it whenever the listener fires.
    /// Takes `&self` so the listener can stay attached to a WaitSet meanwhile.
    pub fn drain(&self, mut f: impl FnMut(&Stamp, &T::Payload)) -> Result<usize, BusError> {
        self.listener.try_wait(|_| {}).map_err(|e| ice(format!("wait {}", T::NAME))(&e))?;
        let mut n = 0;
        while let Some(s) = self.port.receive().map_err(|e| ice(format!("receive {}", T::NAME))(&e))? {
            let stamp = *s.user_header();
            self.gaps.borrow_mut().see(s.origin().value(), stamp.seq);
            f(&stamp, s.payload());
            n += 1;
        }
        Ok(n)
    }

    /// Blocks until samples arrive or `timeout` passes; then drains them.
    pub fn wait_and_drain(&self, timeout: Duration, f: impl FnMut(&Stamp, &T::Payload)) -> Result<usize, BusError> {
        if !self.port.has_samples().unwrap_or(false) {
            self.listener.timed_wait(|_| {}, timeout).map_err(|e| ice(format!("wait {}", T::NAME))(&e))?;
        }
        self.drain(f)
    }

    /// Samples that never arrived (sequence gaps), since creation.
    pub fn lost(&self) -> u64 {
        self.gaps.borrow().lost
    }
}

impl<T: Topic> Subscriber<T, Svc> {
    /// The listener, to attach to a WaitSet.
    pub fn listener(&self) -> &IoxListener<Svc> {
        &self.listener
    }

    /// The listener's file descriptor, for `tokio::io::unix::AsyncFd`; valid as
    /// long as this subscriber lives.
    pub fn raw_fd(&self) -> i32 {
        // SAFETY: the fd is only read (polled) by the caller while `self` keeps
        // the listener, and therefore the fd, alive.
        unsafe { self.listener.file_descriptor().native_handle() }
    }
}

/// A prompt request as received.
#[derive(Debug, Clone)]
pub struct PromptRequest {
    /// The header.
    pub header: PromptHeader,
    /// The prompt text.
    pub prompt: String,
    /// The answer's fixed opening, given to the model.
    pub prefill: String,
    /// The grammar of the rest of the answer.
    pub grammar: String,
}

impl PromptRequest {
    /// The fixed prefix of the prompt.
    pub fn prefix(&self) -> &str {
        let n = (self.header.prefix_len as usize).min(self.prompt.len());
        if self.prompt.is_char_boundary(n) { &self.prompt[..n] } else { "" }
    }

    /// The variable tail of the prompt.
    pub fn tail(&self) -> &str {
        &self.prompt[self.prefix().len()..]
    }
}

/// Publishes prompt requests.
pub struct PromptPublisher {
    port: IoxPublisher<Svc, [u8], PromptHeader>,
    notifier: IoxNotifier<Svc>,
    factory: PubSubFactory<[u8], PromptHeader>,
    seq: u64,
    undelivered: u64,
}

impl PromptPublisher {
    /// Publishes a request; `header`'s stamp and lengths are filled in here.
    pub fn publish(
        &mut self,
        mut header: PromptHeader,
        prefix_len: usize,
        prompt: &str,
        prefill: &str,
        grammar: &str,
        origin_ns: u64,
    ) -> Result<usize, BusError> {
        let len = prompt.len() + prefill.len() + grammar.len();
        if len > MAX_PROMPT_BYTES {
            return Err(BusError::TooLarge(len));
        }
        header.stamp = Stamp { seq: self.seq, publish_ns: now_ns(), origin_ns };
        header.prefix_len = prefix_len.min(prompt.len()) as u32;
        header.prompt_len = prompt.len() as u32;
        header.prefill_len = prefill.len() as u32;
        header.grammar_len = grammar.len() as u32;
        self.seq += 1;
        let mut sample = self.port.loan_slice_uninit(len).map_err(|e| ice("loan prompt")(&e))?;
        *sample.user_header_mut() = header;
        let bytes = prompt.as_bytes().iter().chain(prefill.as_bytes()).chain(grammar.as_bytes()).copied();
        let mut it = bytes;
        let n = sample.write_from_fn(|_| it.next().unwrap_or(0)).send().map_err(|e| ice("send prompt")(&e))?;
        self.undelivered += missed(self.factory.dynamic_config().number_of_subscribers(), n);
        self.notifier.notify().map_err(|e| ice("notify prompt")(&e))?;
        Ok(n)
    }

    /// Deliveries missed because a subscriber's queue was full.
    pub fn undelivered(&self) -> u64 {
        self.undelivered
    }
}

/// Receives prompt requests.
pub struct PromptSubscriber {
    port: IoxSubscriber<Svc, [u8], PromptHeader>,
    listener: IoxListener<Svc>,
    gaps: RefCell<GapCounter>,
}

impl PromptSubscriber {
    /// Consumes wake-ups and returns every queued request (malformed text is
    /// replaced lossily, never dropped).
    pub fn drain(&self) -> Result<Vec<PromptRequest>, BusError> {
        self.listener.try_wait(|_| {}).map_err(|e| ice("wait prompt")(&e))?;
        let mut out = Vec::new();
        while let Some(s) = self.port.receive().map_err(|e| ice("receive prompt")(&e))? {
            let h = *s.user_header();
            self.gaps.borrow_mut().see(s.origin().value(), h.stamp.seq);
            let bytes = s.payload();
            let p = (h.prompt_len as usize).min(bytes.len());
            let f = (h.prefill_len as usize).min(bytes.len() - p);
            let g = (h.grammar_len as usize).min(bytes.len() - p - f);
            let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
            out.push(PromptRequest {
                header: h,
                prompt: text(&bytes[..p]),
                prefill: text(&bytes[p..p + f]),
                grammar: text(&bytes[p + f..p + f + g]),
            });
        }
        Ok(out)
    }

    /// Requests that never arrived (sequence gaps).
    pub fn lost(&self) -> u64 {
        self.gaps.borrow().lost
    }

    /// The listener, to attach to a WaitSet.
    pub fn listener(&self) -> &IoxListener<Svc> {
        &self.listener
    }
}

#[cfg(test)]
mod tests;
