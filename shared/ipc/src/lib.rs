//! Zero-copy channels between quarry's processes over iceoryx2 shared memory: a publish-subscribe
//! service paired with an event service of the same name, so consumers block on an event (no busy
//! polling) and producers block when consumers fall behind (back-pressure, no loss, no unbounded
//! queue).
//!
//! # Layout
//! - [`Qos`]: queue depths and port counts, chosen per channel.
//! - [`Sender`] / [`Receiver`]: fixed-size messages (tuple plans, control).
//! - [`SliceSender`] / [`SliceReceiver`]: a `#[repr(C)]` header plus a byte payload (decoded
//!   batches, feature updates); the producer writes straight into the loaned shared memory.
//!
//! - [`StepReader`]: the trainers' in-order reader of decoded batches.
//!
//! Service names come from [`quarry_proto::service_name`], namespaced by the run id.

use std::fmt::Debug;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use quarry_proto::{control, control_service, Control};

/// The iceoryx2 service variant quarry uses between processes.
pub type Ipc = ipc::Service;

/// A process's iceoryx2 node ([`node`]), which must outlive its ports.
pub type IpcNode = Node<Ipc>;

/// A channel operation failed.
#[derive(Debug, thiserror::Error)]
#[error("{op} on service `{service}`: {detail}")]
pub struct IpcError {
    /// What was being done.
    pub op: &'static str,
    /// Full service name.
    pub service: String,
    /// iceoryx2's reason.
    pub detail: String,
}

fn err<'a>(op: &'static str, service: &'a str) -> impl Fn(&dyn Debug) -> IpcError + 'a {
    move |e| IpcError { op, service: service.to_string(), detail: format!("{e:?}") }
}

/// Queue depths and port counts of a channel; every process of a run must use the same.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Qos {
    /// Producers allowed.
    pub max_publishers: usize,
    /// Consumers allowed.
    pub max_subscribers: usize,
    /// Messages queued per consumer before producers block: the prefetch depth.
    pub depth: usize,
    /// Samples a consumer may hold at once.
    pub max_borrowed: usize,
    /// Lossy channel: a full queue drops its oldest message instead of blocking the producer
    /// (heartbeats, where only the newest matters and nobody may be listening).
    pub lossy: bool,
}

impl Default for Qos {
    fn default() -> Self {
        Self { max_publishers: 4, max_subscribers: 4, depth: 4, max_borrowed: 2, lossy: false }
    }
}

/// Channel settings of the plan services (miner → decoders); every process of a run uses these.
/// Plans are small, so the queue is deep: miners run well ahead of decoding.
pub fn plans_qos(decoders: usize) -> Qos {
    Qos { max_publishers: 1, max_subscribers: decoders.max(1), depth: 1024, max_borrowed: 2, lossy: false }
}

/// Channel settings of the batch services (decoder → trainer): `prefetch` decoded batches may
/// wait ahead of the trainer per decoder; that bounds the shared memory a run uses.
pub fn batches_qos(prefetch: usize) -> Qos {
    // A trainer may hold a few batches at once (a Python client's step objects live until the
    // garbage collector takes them, one is usually being copied to the device).
    Qos { max_publishers: 1, max_subscribers: 1, depth: prefetch.max(1), max_borrowed: 4, lossy: false }
}

/// Channel settings of the feature-update service (trainer and refreshers → feature cache): a
/// few updates in flight; producers wait rather than drop embeddings. Room for the trainer,
/// 16 refreshers, and restarted ones while the dead ones' ports are cleaned up.
pub fn features_qos() -> Qos {
    Qos { max_publishers: 40, max_subscribers: 1, depth: 8, max_borrowed: 2, lossy: false }
}

/// Channel settings of a refresh-request service (feature cache → one refresher): lossy, so
/// the cache never waits; it keeps at most two requests in flight per refresher and sends
/// again what went unanswered.
pub fn refresh_qos() -> Qos {
    Qos { max_publishers: 1, max_subscribers: 2, depth: 4, max_borrowed: 2, lossy: true }
}

/// Channel settings of the heartbeat service (every process → launcher): lossy, so a process
/// never waits on the launcher, and wide enough for restarted processes while the dead ones'
/// ports are being cleaned up.
pub fn control_qos() -> Qos {
    Qos { max_publishers: 64, max_subscribers: 2, depth: 256, max_borrowed: 2, lossy: true }
}

/// Creates this process's iceoryx2 node (one per process; the name shows in diagnostics) in
/// this user's quarry namespace ([`namespace`]).
pub fn node(name: &str) -> Result<Node<Ipc>, IpcError> {
    let config = namespace()?;
    let node = node_in(config, name)?;
    restrict_global_files(config);
    Ok(node)
}

/// iceoryx2 creates its per-namespace global management file in /dev/shm readable and
/// writable by everyone (a namespace shared by users). A quarry namespace belongs to one
/// user, so its owner alone may touch it.
fn restrict_global_files(config: &Config) {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let prefix = config.global.prefix.to_string();
    let Ok(dir) = std::fs::read_dir("/dev/shm") else { return };
    // SAFETY: getuid cannot fail and has no preconditions.
    let uid = unsafe { libc::getuid() };
    for e in dir.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with(&prefix) && name.ends_with("global_mgmt") {
            if let Ok(m) = e.metadata() {
                if m.uid() == uid && m.mode() & 0o077 != 0 {
                    let _ = std::fs::set_permissions(e.path(), std::fs::Permissions::from_mode(0o600));
                }
            }
        }
    }
}

/// Creates a node in the iceoryx2 namespace `config` (tests use it to try another user's).
pub fn node_in(config: &Config, name: &str) -> Result<Node<Ipc>, IpcError> {
    let n: NodeName = name.try_into().map_err(|e| err("name node", name)(&e))?;
    NodeBuilder::new().config(config).name(&n).create::<Ipc>().map_err(|e| err("create node", name)(&e))
}

/// The private directory of user `uid`'s quarry state outside shared memory:
/// `<temp dir>/quarry-<uid>` (mode 0700); iceoryx2's root path is its `iceoryx2/` below.
pub fn user_dir(uid: u32) -> PathBuf {
    std::env::temp_dir().join(format!("quarry-{uid}"))
}

/// The iceoryx2 configuration of user `uid`'s quarry runs: root path `<user_dir>/iceoryx2/`
/// and file prefix `iox2_q<uid>_`. Built in code: no iceoryx2 config file (from the current
/// directory, the user's or the host's) is ever read.
pub fn namespace_of(uid: u32) -> Result<Config, IpcError> {
    let mut cfg = Config::default();
    let root = format!("{}/iceoryx2/", user_dir(uid).display());
    let path = iceoryx2::prelude::Path::new(root.as_bytes()).map_err(|e| err("set iceoryx2 root path", &root)(&e))?;
    cfg.global.set_root_path(&path);
    let prefix = format!("iox2_q{uid}_");
    cfg.global.prefix = FileName::new(prefix.as_bytes()).map_err(|e| err("set iceoryx2 prefix", &prefix)(&e))?;
    Ok(cfg)
}

/// This user's iceoryx2 namespace ([`namespace_of`] the real uid), with its directory created
/// owner-only on first use and checked every start: a directory that is a symlink, belongs to
/// someone else, or is open to group or others is refused (another user could otherwise
/// pre-create it and watch or block this user's runs).
pub fn namespace() -> Result<&'static Config, IpcError> {
    static NS: std::sync::OnceLock<Result<Config, IpcError>> = std::sync::OnceLock::new();
    NS.get_or_init(|| {
        // SAFETY: getuid cannot fail and has no preconditions.
        let uid = unsafe { libc::getuid() };
        let dir = user_dir(uid);
        check_private_dir(&dir, uid).map_err(|detail| IpcError {
            op: "prepare the iceoryx2 namespace",
            service: dir.display().to_string(),
            detail,
        })?;
        namespace_of(uid)
    })
    .as_ref()
    .map_err(|e| IpcError { op: e.op, service: e.service.clone(), detail: e.detail.clone() })
}

/// Creates `dir` (mode 0700) if missing, then insists it is a real directory owned by `uid`
/// with no group or other access.
fn check_private_dir(dir: &Path, uid: u32) -> Result<(), String> {
    use std::os::unix::fs::{DirBuilderExt, MetadataExt};
    match std::fs::DirBuilder::new().mode(0o700).create(dir) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(format!("cannot create it: {e}")),
    }
    let m = std::fs::symlink_metadata(dir).map_err(|e| format!("cannot inspect it: {e}"))?;
    if m.file_type().is_symlink() || !m.is_dir() {
        return Err("it is a symlink or not a directory; remove it (quarry creates it itself)".into());
    }
    if m.uid() != uid {
        return Err(format!("it belongs to uid {}, not to this user ({uid}); remove it", m.uid()));
    }
    if m.mode() & 0o077 != 0 {
        return Err(format!("its mode is {:o}, open to other users; `chmod 700` it or remove it", m.mode() & 0o777));
    }
    Ok(())
}

fn service_name(name: &str) -> Result<ServiceName, IpcError> {
    name.try_into().map_err(|e| err("name service", name)(&e))
}

fn events(node: &Node<Ipc>, name: &str, qos: &Qos) -> Result<EventFactory<Ipc>, IpcError> {
    node.service_builder(&service_name(name)?)
        .event()
        .max_notifiers(qos.max_publishers + 1)
        .max_listeners(qos.max_subscribers + 1)
        .open_or_create()
        .map_err(|e| err("open event service", name)(&e))
}

/// The publish-subscribe service of fixed-size messages: no history, no overwriting (producers
/// wait instead), queues of `qos.depth`.
fn fixed_service<T: Debug + ZeroCopySend + Copy + 'static>(
    node: &Node<Ipc>,
    name: &str,
    qos: &Qos,
) -> Result<PubSubFactory<Ipc, T, ()>, IpcError> {
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<T>()
        .max_publishers(qos.max_publishers)
        .max_subscribers(qos.max_subscribers)
        .subscriber_max_buffer_size(qos.depth)
        .subscriber_max_borrowed_samples(qos.max_borrowed)
        .history_size(0)
        .enable_safe_overflow(qos.lossy)
        .open_or_create()
        .map_err(|e| err("open publish-subscribe service", name)(&e))
}

/// The same for a header plus byte-slice payload (iceoryx2 builds slice services separately).
fn slice_service<H: Debug + ZeroCopySend + Default + 'static>(
    node: &Node<Ipc>,
    name: &str,
    qos: &Qos,
) -> Result<PubSubFactory<Ipc, [u8], H>, IpcError> {
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<[u8]>()
        .user_header::<H>()
        .max_publishers(qos.max_publishers)
        .max_subscribers(qos.max_subscribers)
        .subscriber_max_buffer_size(qos.depth)
        .subscriber_max_borrowed_samples(qos.max_borrowed)
        .history_size(0)
        .enable_safe_overflow(false)
        .open_or_create()
        .map_err(|e| err("open publish-subscribe service", name)(&e))
}

/// Producer side of a channel carrying payload `P` (a message type, or `[u8]`) with header `H`.
pub struct Sender<P: Debug + IceoryxSend + ?Sized + 'static, H: Debug + ZeroCopySend + 'static = ()> {
    name: String,
    service: PubSubFactory<Ipc, P, H>,
    publisher: Publisher<Ipc, P, H>,
    notifier: Notifier<Ipc>,
    _events: EventFactory<Ipc>,
    /// Whether a message has reached fewer consumers than are registered (warned once).
    missed: std::cell::Cell<bool>,
}

/// Producer of a `#[repr(C)]` header plus a byte payload (decoded batches, feature updates).
pub type SliceSender<H> = Sender<[u8], H>;

impl<P: Debug + IceoryxSend + ?Sized + 'static, H: Debug + ZeroCopySend + 'static> Sender<P, H> {
    fn with_publisher(
        node: &Node<Ipc>,
        name: &str,
        qos: &Qos,
        service: PubSubFactory<Ipc, P, H>,
        publisher: Publisher<Ipc, P, H>,
    ) -> Result<Self, IpcError> {
        let ev = events(node, name, qos)?;
        let notifier = ev.notifier_builder().create().map_err(|e| err("create notifier", name)(&e))?;
        Ok(Self { name: name.to_string(), service, publisher, notifier, _events: ev, missed: Default::default() })
    }

    fn subscribers(&self) -> usize {
        self.service.dynamic_config().number_of_subscribers()
    }

    /// Consumers currently registered on the channel.
    pub fn consumers(&self) -> usize {
        self.subscribers()
    }

    /// Waits until `n` consumers are connected (a producer must not run ahead of them: messages
    /// sent before a consumer connects are not delivered to it).
    pub fn wait_for_subscribers(&self, n: usize, timeout: Duration) -> Result<(), IpcError> {
        wait_for(n, timeout, || self.subscribers(), &self.name)?;
        self.publisher.update_connections().map_err(|e| err("connect publisher", &self.name)(&e))
    }

    /// Waits until every consumer has gone (or `stop`): call after the last message.
    pub fn linger(&self, stop: &std::sync::atomic::AtomicBool) {
        linger(|| self.subscribers(), stop)
    }

    fn notify(&self) -> Result<(), IpcError> {
        self.notifier.notify().map(|_| ()).map_err(|e| err("notify", &self.name)(&e))
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Sender<T> {
    /// Opens (or creates) the channel `name` of fixed-size messages as a producer.
    pub fn open(node: &Node<Ipc>, name: &str, qos: Qos) -> Result<Self, IpcError> {
        let service = fixed_service::<T>(node, name, &qos)?;
        let publisher = service
            .publisher_builder()
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(while_blocked)
            .create()
            .map_err(|e| err("create publisher", name)(&e))?;
        Self::with_publisher(node, name, &qos, service, publisher)
    }

    /// Sends one message on a lossy channel ([`Qos::lossy`]) without ever waiting: returns the
    /// consumers reached (0 when nobody listens).
    pub fn publish(&self, msg: T) -> Result<usize, IpcError> {
        let n = self.publisher.send_copy(msg).map_err(|e| err("send", &self.name)(&e))?;
        if n > 0 {
            self.notify()?;
        }
        Ok(n)
    }

    /// Sends one message, blocking while a consumer's queue is full; returns consumers reached.
    ///
    /// A consumer only receives once it has connected to this producer (it does so while
    /// waiting in [`Receiver::recv_timeout`]); a message that reached nobody is sent again.
    /// Returns 0 when no consumer is left (downstream has finished).
    pub fn send(&self, msg: T) -> Result<usize, IpcError> {
        retry_until_delivered(
            &self.name,
            || self.subscribers(),
            || {
                let n = self.publisher.send_copy(msg).map_err(|e| err("send", &self.name)(&e))?;
                self.notify()?;
                if n > 0 && n < self.subscribers() && !self.missed.replace(true) {
                    tracing::warn!(
                        service = %self.name,
                        delivered = n,
                        consumers = self.subscribers(),
                        "a consumer did not take a message (gone, or not connected while its queue was full); said once"
                    );
                }
                Ok(n)
            },
        )
    }
}

impl<H: Debug + ZeroCopySend + Default + 'static> Sender<[u8], H> {
    /// Opens (or creates) the channel `name` as a producer of payloads up to `max_len` bytes.
    pub fn open_slice(node: &Node<Ipc>, name: &str, qos: Qos, max_len: usize) -> Result<Self, IpcError> {
        let service = slice_service::<H>(node, name, &qos)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(max_len)
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(2)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(while_blocked)
            .create()
            .map_err(|e| err("create publisher", name)(&e))?;
        Self::with_publisher(node, name, &qos, service, publisher)
    }

    /// Loans `len` bytes of shared memory, lets `fill` write the header and every payload byte
    /// in place (the only write of those bytes), then sends. Blocks while consumers are full.
    /// Until a consumer has connected, `fill` may run again for a fresh loan; returns 0 when no
    /// consumer is left.
    pub fn send_with(&self, len: usize, mut fill: impl FnMut(&mut H, &mut [u8])) -> Result<usize, IpcError> {
        retry_until_delivered(&self.name, || self.subscribers(), || self.send_once(len, &mut fill))
    }

    fn send_once(&self, len: usize, fill: &mut impl FnMut(&mut H, &mut [u8])) -> Result<usize, IpcError> {
        let mut sample = self.publisher.loan_slice_uninit(len).map_err(|e| err("loan", &self.name)(&e))?;
        // Zero-initialise once so `fill` gets a plain `&mut [u8]`: a memset of the loaned chunk
        // (no copy of pixel data) that keeps the API free of MaybeUninit.
        let payload = sample.payload_mut();
        // SAFETY: `payload` is `len` writable bytes of the loaned chunk; writing zeros
        // initialises all of them, so viewing them as `&mut [u8]` afterwards is sound.
        let bytes = unsafe {
            std::ptr::write_bytes(payload.as_mut_ptr(), 0, payload.len());
            std::slice::from_raw_parts_mut(payload.as_mut_ptr() as *mut u8, payload.len())
        };
        let mut header = H::default();
        fill(&mut header, bytes);
        *sample.user_header_mut() = header;
        // SAFETY: every byte was initialised above.
        let sample = unsafe { sample.assume_init() };
        let n = sample.send().map_err(|e| err("send", &self.name)(&e))?;
        self.notify()?;
        Ok(n)
    }
}

/// Called by iceoryx2 again and again while a send waits for room in a consumer's full queue
/// (back-pressure): keeps this thread's heartbeat going, so a producer held back by a slow but
/// live consumer is never taken for a hung one, and gives up the wait on Ctrl-C or SIGTERM.
fn while_blocked(_: &iceoryx2::port::BackpressureInfo) -> iceoryx2::port::BackpressureAction {
    keepalive();
    if STOP.load(std::sync::atomic::Ordering::Relaxed) {
        iceoryx2::port::BackpressureAction::DiscardData
    } else {
        iceoryx2::port::BackpressureAction::Retry
    }
}

/// How often a producer still waiting for a consumer says so in its log.
const WAITING_NOTE: Duration = Duration::from_secs(30);

/// Sends until some consumer took the message. A slow consumer holds its producer back for as
/// long as it lives (never an error); returns 0 without sending once no consumer is registered
/// any more (the downstream processes have finished, or died and were cleaned up) or on stop.
fn retry_until_delivered(
    name: &str,
    subscribers: impl Fn() -> usize,
    mut send: impl FnMut() -> Result<usize, IpcError>,
) -> Result<usize, IpcError> {
    let (started, mut noted) = (Instant::now(), Instant::now());
    let mut pause = Duration::from_micros(200);
    loop {
        if subscribers() == 0 || STOP.load(std::sync::atomic::Ordering::Relaxed) {
            return Ok(0);
        }
        let n = send()?;
        if n > 0 {
            return Ok(n);
        }
        // A consumer that has not connected yet (it connects on its next receive).
        keepalive();
        if noted.elapsed() >= WAITING_NOTE {
            tracing::warn!(
                service = name,
                waited_s = started.elapsed().as_secs(),
                "no consumer has taken the message yet; still waiting"
            );
            noted = Instant::now();
        }
        std::thread::sleep(pause);
        pause = (pause * 2).min(Duration::from_millis(20));
    }
}

fn wait_for(n: usize, timeout: Duration, count: impl Fn() -> usize, name: &str) -> Result<(), IpcError> {
    let t = Instant::now();
    while count() < n {
        if t.elapsed() > timeout {
            return Err(IpcError {
                op: "wait for peers",
                service: name.to_string(),
                detail: format!("{} of {n} peers connected after {timeout:?}: is the peer process running?", count()),
            });
        }
        keepalive();
        std::thread::sleep(Duration::from_millis(2));
    }
    Ok(())
}

/// Consumer side of a channel carrying payload `P` with header `H`.
pub struct Receiver<P: Debug + IceoryxSend + ?Sized + 'static, H: Debug + ZeroCopySend + 'static = ()> {
    name: String,
    service: PubSubFactory<Ipc, P, H>,
    subscriber: Subscriber<Ipc, P, H>,
    listener: Listener<Ipc>,
    _events: EventFactory<Ipc>,
}

/// Consumer of header + byte payload messages.
pub type SliceReceiver<H> = Receiver<[u8], H>;

impl<P: Debug + IceoryxSend + ?Sized + 'static, H: Debug + ZeroCopySend + 'static> Receiver<P, H> {
    fn with_service(
        node: &Node<Ipc>,
        name: &str,
        qos: &Qos,
        service: PubSubFactory<Ipc, P, H>,
    ) -> Result<Self, IpcError> {
        let subscriber = service
            .subscriber_builder()
            .buffer_size(qos.depth)
            .create()
            .map_err(|e| err("create subscriber", name)(&e))?;
        let ev = events(node, name, qos)?;
        let listener = ev.listener_builder().create().map_err(|e| err("create listener", name)(&e))?;
        Ok(Self { name: name.to_string(), service, subscriber, listener, _events: ev })
    }

    /// Producers currently connected.
    pub fn publishers(&self) -> usize {
        self.service.dynamic_config().number_of_publishers()
    }

    /// Runs `attempt` (which tries to receive) until it yields, waiting up to `timeout` on the
    /// channel's event in between (no busy polling); connects to new producers before each try.
    fn wait_with<R>(
        &self,
        timeout: Duration,
        mut attempt: impl FnMut(&Subscriber<Ipc, P, H>) -> Result<Option<R>, IpcError>,
    ) -> Result<Option<R>, IpcError> {
        wait_loop(&self.name, &self.listener, timeout, || {
            self.subscriber.update_connections().map_err(|e| err("connect subscriber", &self.name)(&e))?;
            attempt(&self.subscriber)
        })
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Receiver<T> {
    /// Opens (or creates) the channel `name` of fixed-size messages as a consumer.
    pub fn open(node: &Node<Ipc>, name: &str, qos: Qos) -> Result<Self, IpcError> {
        let service = fixed_service::<T>(node, name, &qos)?;
        Self::with_service(node, name, &qos, service)
    }

    /// Opens the channel `name` as a consumer once a producer is registered on it (waiting up
    /// to `timeout`), so that the consumer is connected to that producer from its first message.
    ///
    /// A consumer that exists before its producer connects to it only when it next receives;
    /// until then the producer fills the consumer's queue, and once it is full iceoryx2 drops
    /// the producer's messages for that consumer while counting them delivered to the others.
    /// A consumer that blocks elsewhere first (a decoder waits for its trainer while the miners
    /// already mine) would lose messages in the middle of a channel that must lose none.
    pub fn open_after_producer(node: &Node<Ipc>, name: &str, qos: Qos, timeout: Duration) -> Result<Self, IpcError> {
        let service = fixed_service::<T>(node, name, &qos)?;
        wait_for(1, timeout, || service.dynamic_config().number_of_publishers(), name)?;
        Self::with_service(node, name, &qos, service)
    }

    /// The next message, waiting up to `timeout`.
    pub fn recv_timeout(&self, timeout: Duration) -> Result<Option<T>, IpcError> {
        self.wait_with(timeout, |sub| Ok(sub.receive().map_err(|e| err("receive", &self.name)(&e))?.map(|s| *s)))
    }
}

impl<H: Debug + ZeroCopySend + Default + 'static> Receiver<[u8], H> {
    /// Opens (or creates) the channel `name` of header + bytes messages as a consumer.
    pub fn open_slice(node: &Node<Ipc>, name: &str, qos: Qos) -> Result<Self, IpcError> {
        let service = slice_service::<H>(node, name, &qos)?;
        Self::with_service(node, name, &qos, service)
    }

    /// Hands the next message to `use_it` in place (header and payload borrowed from shared
    /// memory, released when it returns), waiting up to `timeout`. Returns whether one arrived.
    pub fn recv_with<R>(&self, timeout: Duration, use_it: impl FnOnce(&H, &[u8]) -> R) -> Result<Option<R>, IpcError> {
        Ok(self.recv_held(timeout)?.map(|s| use_it(s.user_header(), s.payload())))
    }

    /// The next message, waiting up to `timeout`, still in shared memory: it stays borrowed
    /// (the producer cannot reuse it) until the returned sample is dropped. A consumer holds at
    /// most [`Qos::max_borrowed`] at once; one more is a clear error, not a wait.
    pub fn recv_held(&self, timeout: Duration) -> Result<Option<HeldSample<H>>, IpcError> {
        self.wait_with(timeout, |sub| {
            sub.receive().map_err(|e| {
                let detail = format!("{e:?}");
                let hint = if detail.contains("Borrowed") {
                    ": too many messages of this channel are held at once; drop (or release) earlier ones first"
                } else {
                    ""
                };
                IpcError { op: "receive", service: self.name.clone(), detail: format!("{detail}{hint}") }
            })
        })
    }
}

/// A received header + bytes message still in shared memory (see [`Receiver::recv_held`]).
pub type HeldSample<H> = iceoryx2::sample::Sample<Ipc, [u8], H>;

/// Calls `attempt` (connect + try to receive) until it yields a message or `timeout` passes,
/// sleeping on the channel's event in between (woken every 50 ms at most, to notice new producers).
fn wait_loop<R>(
    name: &str,
    listener: &Listener<Ipc>,
    timeout: Duration,
    mut attempt: impl FnMut() -> Result<Option<R>, IpcError>,
) -> Result<Option<R>, IpcError> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(r) = attempt()? {
            return Ok(Some(r));
        }
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Ok(None);
        }
        keepalive();
        match wait_slice(listener, left) {
            Ok(_) => {}
            // A signal cut the wait short. Where quarry's handlers are installed only SIGINT and
            // SIGTERM raise the stop flag: any other signal (SIGCONT after Ctrl-Z and `fg`, a
            // debugger attaching) is no request to stop, and the wait goes on. A host without
            // them (the Python client) learns of its own signal from the flag raised here.
            Err(ListenerWaitError::InterruptSignal) => {
                if !HANDLERS.load(std::sync::atomic::Ordering::SeqCst) {
                    STOP.store(true, std::sync::atomic::Ordering::SeqCst);
                }
                if STOP.load(std::sync::atomic::Ordering::SeqCst) {
                    return Ok(None);
                }
            }
            Err(e) => return Err(err("wait", name)(&e)),
        }
    }
}

/// Sleeps on `listener`'s event for `left`, at least [`MIN_WAIT`] and at most 50 ms.
///
/// iceoryx2 hands the time to the socket's `SO_RCVTIMEO` in whole microseconds, and a timeout of
/// zero there means none: a wait of under a microsecond (a deadline a few hundred nanoseconds
/// away) would block until the next event, and a feature cache whose next update waits on its
/// own next request froze that way mid-run until the launcher killed it.
fn wait_slice(listener: &Listener<Ipc>, left: Duration) -> Result<(), ListenerWaitError> {
    listener.timed_wait(|_| {}, left.clamp(MIN_WAIT, Duration::from_millis(50))).map(|_| ())
}

/// The shortest wait handed to iceoryx2 (see [`wait_slice`]).
const MIN_WAIT: Duration = Duration::from_millis(1);

/// Blocks until no consumer is connected any more or `stop` is raised. A producer calls this
/// after its last message: samples live in the producer's shared memory, so a producer that
/// exits early takes its undelivered messages with it.
fn linger(count: impl Fn() -> usize, stop: &std::sync::atomic::AtomicBool) {
    while count() > 0 && !stop.load(std::sync::atomic::Ordering::Relaxed) {
        keepalive();
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Silences iceoryx2's own console logging below errors (it warns about a missing config file
/// on every start otherwise).
pub fn quiet_logs() {
    set_log_level(LogLevel::Error);
}

/// How often [`Heartbeat::maybe`] actually sends.
pub const HEARTBEAT_PERIOD: Duration = Duration::from_millis(200);

/// A process's heartbeat to the launcher: progress counters on the run's lossy control
/// service, at most every [`HEARTBEAT_PERIOD`], never blocking. While the thread that opened it
/// waits inside a channel (an empty queue, or a full one: back-pressure), the last heartbeat is
/// resent, so the launcher tells a waiting process from a hung one (which sends nothing).
pub struct Heartbeat {
    process: u32,
    worker: usize,
    /// Resends the last heartbeat from its own thread ([`Heartbeat::open_pulsed`]).
    pulse: Option<Pulse>,
}

/// The heartbeat sender of the service loop on this thread and the last message it sent.
struct Beating {
    tx: Sender<Control>,
    last: Control,
    /// Last send of any kind (keepalives included).
    sent: Instant,
    /// Last heartbeat with fresh figures: keepalives must not starve those.
    filled: Instant,
}

impl Beating {
    fn send(&mut self, c: Control) {
        // A lost heartbeat only delays a progress figure: never fail a process over it.
        if let Err(e) = self.tx.publish(c) {
            eprintln!("warning: heartbeat: {e}");
        }
        (self.last, self.sent) = (c, Instant::now());
    }
}

thread_local! {
    static BEATING: std::cell::RefCell<Option<Beating>> = const { std::cell::RefCell::new(None) };
}

/// Resends this thread's last heartbeat (with a fresh clock) when the period has passed; the
/// channel waits call it. Does nothing on a thread without a [`Heartbeat`].
pub fn keepalive() {
    BEATING.with(|b| {
        if let Ok(mut b) = b.try_borrow_mut() {
            if let Some(b) = b.as_mut().filter(|b| b.sent.elapsed() >= HEARTBEAT_PERIOD) {
                let mut c = b.last;
                c.time_us = Control::heartbeat(c.process, c.worker as usize).time_us;
                b.send(c);
            }
        }
    });
}

/// Runs `work` on a helper thread while this thread keeps its heartbeat going: long work (a
/// mining chunk at a large cache, a training step of a large network on a CPU, an fsync on a
/// busy disk) must not look hung to the launcher, which kills what sends nothing for `hang_s`.
pub fn while_beating<T: Send>(work: impl FnOnce() -> T + Send) -> T {
    std::thread::scope(|s| {
        let h = s.spawn(work);
        while !h.is_finished() {
            keepalive();
            std::thread::sleep(Duration::from_millis(10));
        }
        h.join().unwrap_or_else(|p| std::panic::resume_unwind(p))
    })
}

/// A thread that resends a process's last heartbeat every [`HEARTBEAT_PERIOD`], for a process
/// whose work runs outside quarry's code (a Python rank in its own training step): the
/// launcher then tells a stopped or dead process from a busy one. Stops when dropped.
struct Pulse {
    last: std::sync::Arc<std::sync::Mutex<Option<Control>>>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Pulse {
    /// Starts the thread on run `run_id`'s control service; it sends once [`Pulse::set`] has
    /// given it a heartbeat.
    fn start(run_id: &str) -> Result<Self, IpcError> {
        let last = std::sync::Arc::new(std::sync::Mutex::new(None::<Control>));
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (l, st, run) = (last.clone(), stop.clone(), run_id.to_string());
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let thread = std::thread::Builder::new()
            .name("quarry-pulse".into())
            .spawn(move || {
                // Its own node and port: iceoryx2 ports stay on the thread that opened them.
                let opened = node("pulse").and_then(|n| {
                    let tx = Sender::<Control>::open(&n, &control_service(&run), control_qos())?;
                    Ok((n, tx))
                });
                let (_node, tx) = match opened {
                    Ok(x) => {
                        let _ = ready_tx.send(Ok(()));
                        x
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                while !st.load(std::sync::atomic::Ordering::Relaxed) {
                    let c = *l.lock().unwrap_or_else(|p| p.into_inner());
                    if let Some(mut c) = c {
                        c.time_us = Control::heartbeat(c.process, c.worker as usize).time_us;
                        let _ = tx.publish(c);
                    }
                    std::thread::sleep(HEARTBEAT_PERIOD);
                }
            })
            .map_err(|e| IpcError {
                op: "start the heartbeat thread",
                service: run_id.into(),
                detail: e.to_string(),
            })?;
        ready_rx.recv().map_err(|e| IpcError {
            op: "start the heartbeat thread",
            service: run_id.into(),
            detail: e.to_string(),
        })??;
        Ok(Self { last, stop, thread: Some(thread) })
    }

    /// The heartbeat to resend from now on (a [`control::HEARTBEAT`]).
    fn set(&self, mut c: Control) {
        c.kind = control::HEARTBEAT;
        *self.last.lock().unwrap_or_else(|p| p.into_inner()) = Some(c);
    }
}

impl Drop for Pulse {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Asks the launcher, from this thread's heartbeat (its process, worker and last position),
/// to restart the data plane so that `step` is sent again ([`control::RESYNC`]); a thread
/// without a [`Heartbeat`] cannot ask, and says so in its log.
pub fn request_resync(step: u64) {
    let sent = BEATING.with(|b| {
        let Ok(mut b) = b.try_borrow_mut() else { return false };
        let Some(b) = b.as_mut() else { return false };
        let mut c = b.last;
        c.kind = control::RESYNC;
        c.step = step;
        c.time_us = Control::heartbeat(c.process, c.worker as usize).time_us;
        b.send(c);
        // Back to an ordinary heartbeat for the keepalives that follow.
        b.last.kind = control::HEARTBEAT;
        true
    });
    if !sent {
        tracing::warn!(step, "no heartbeat on this thread: cannot ask the launcher to re-send step {step}");
    }
}

impl Heartbeat {
    /// Opens the control service of run `run_id` for process kind `process` ([`quarry_proto::process`]).
    pub fn open(node: &Node<Ipc>, run_id: &str, process: u32, worker: usize) -> Result<Self, IpcError> {
        let tx = Sender::open(node, &control_service(run_id), control_qos())?;
        let last = Control::heartbeat(process, worker);
        let sent = Instant::now() - HEARTBEAT_PERIOD;
        BEATING.with(|b| *b.borrow_mut() = Some(Beating { tx, last, sent, filled: sent }));
        Ok(Self { process, worker, pulse: None })
    }

    /// The same, with a [`Pulse`] resending its last heartbeat: for a process whose long work
    /// runs where quarry cannot beat (a training step inside libtorch or Python, a checkpoint's
    /// fsync). A stopped or dead process still goes silent.
    pub fn open_pulsed(node: &Node<Ipc>, run_id: &str, process: u32, worker: usize) -> Result<Self, IpcError> {
        let mut hb = Self::open(node, run_id, process, worker)?;
        let pulse = Pulse::start(run_id)?;
        pulse.set(Control::heartbeat(process, worker));
        hb.pulse = Some(pulse);
        Ok(hb)
    }

    /// Sends a heartbeat filled by `fill` when the period has passed since the last one.
    pub fn maybe(&mut self, fill: impl FnOnce(&mut Control)) {
        let due = BEATING.with(|b| b.borrow().as_ref().is_some_and(|b| b.filled.elapsed() >= HEARTBEAT_PERIOD));
        if due {
            self.now(control::HEARTBEAT, fill);
        }
    }

    /// Sends the last heartbeat again now, changed by `fill`: news of one field between two
    /// ordinary heartbeats, every other figure as it was.
    pub fn amend(&mut self, fill: impl FnOnce(&mut Control)) {
        let fresh = Control::heartbeat(self.process, self.worker);
        let last = BEATING.with(|b| b.borrow().as_ref().map(|b| b.last));
        let mut c = last.unwrap_or(fresh);
        (c.kind, c.time_us) = (control::HEARTBEAT, fresh.time_us);
        self.now(control::HEARTBEAT, |m| {
            *m = c;
            fill(m);
        });
    }

    /// Sends a message of `kind` now (e.g. [`control::DONE`] at the end).
    pub fn now(&mut self, kind: u32, fill: impl FnOnce(&mut Control)) {
        let mut c = Control::heartbeat(self.process, self.worker);
        c.kind = kind;
        fill(&mut c);
        BEATING.with(|b| {
            if let Some(b) = b.borrow_mut().as_mut() {
                b.send(c);
                b.filled = Instant::now();
            }
        });
        if let Some(p) = &self.pulse {
            p.set(c);
        }
    }
}

impl Drop for Heartbeat {
    fn drop(&mut self) {
        BEATING.with(|b| b.borrow_mut().take());
    }
}

/// Removes the shared-memory resources of every dead iceoryx2 node of this user (processes
/// killed without cleaning up); returns (cleaned, failed). Safe to call any time: live nodes
/// are left alone (liveness is a file lock held by the owning process).
pub fn cleanup_dead_nodes() -> (usize, usize) {
    let (mut cleaned, mut failed) = (0, 0);
    let Ok(config) = namespace() else { return (0, 1) };
    let listed = Node::<Ipc>::list(config, |state| {
        if let NodeState::<Ipc>::Dead(view) = state {
            match view.try_remove_stale_resources() {
                Ok(()) => cleaned += 1,
                Err(_) => failed += 1,
            }
        }
        CallbackProgression::Continue
    });
    if listed.is_err() {
        failed += 1;
    }
    (cleaned, failed)
}

/// The private directory of run `run_id` in shared memory (`/dev/shm/quarry-<uid>-<run>`, mode
/// 0700: only the user who launched the run can enter it). Holds the feature snapshots and the
/// launcher's pid file.
pub fn run_dir(run_id: &str) -> PathBuf {
    // SAFETY: getuid cannot fail and has no preconditions.
    let uid = unsafe { libc::getuid() };
    let base = match std::env::var_os(SHM_DIR_VAR) {
        Some(d) => PathBuf::from(d),
        None if Path::new("/dev/shm").is_dir() => PathBuf::from("/dev/shm"),
        None => std::env::temp_dir(),
    };
    base.join(format!("quarry-{uid}-{run_id}"))
}

/// Environment variable naming another tmpfs for the runs' private directories (default
/// `/dev/shm`); every process of a run inherits it from the launcher.
pub const SHM_DIR_VAR: &str = "QUARRY_SHM_DIR";

/// Exit status of a process whose failure a restart would only repeat (a full disk, unusable
/// settings): the launcher ends the run with its error instead of restarting it.
pub const EXIT_FATAL: u8 = 3;

/// Exit status of a python rank that found another host of its run lost (no sign of life
/// through the rendezvous store): the launcher ends this host's run saying so.
pub const EXIT_HOST_LOST: u8 = 4;

/// Creates [`run_dir`] (owner-only) if needed and returns it, after checking it as the
/// iceoryx2 root is checked: a real directory (not a symlink), owned by this user, mode 0700.
/// The launcher deletes what is inside it, so a directory planted by someone else (or a
/// symlink to another directory) must never be taken for the run's.
pub fn create_run_dir(run_id: &str) -> std::io::Result<PathBuf> {
    let dir = run_dir(run_id);
    if let Some(base) = dir.parent() {
        std::fs::create_dir_all(base)?;
    }
    // SAFETY: getuid cannot fail and has no preconditions.
    let uid = unsafe { libc::getuid() };
    check_private_dir(&dir, uid)
        .map_err(|detail| std::io::Error::other(format!("the run directory {}: {detail}", dir.display())))?;
    Ok(dir)
}

mod features;
mod steps;
pub use features::publish_rows;
pub use steps::{HeldBatch, Routing, StepError, StepInput, StepReader, TrainedRows};

#[cfg(test)]
mod tests;

static STOP: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Whether [`stop_flag`] installed the SIGINT/SIGTERM handlers: then only they raise [`STOP`].
static HANDLERS: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, std::sync::atomic::Ordering::SeqCst);
}

/// Installs SIGINT/SIGTERM handlers that raise a flag, and returns it: service loops poll it
/// between messages and exit cleanly, dropping their ports (which removes their shared memory).
pub fn stop_flag() -> &'static std::sync::atomic::AtomicBool {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
    HANDLERS.store(true, std::sync::atomic::Ordering::SeqCst);
    &STOP
}
