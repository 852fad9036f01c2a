//! An iceoryx2 service type whose events wake a listener through a POSIX
//! semaphore in shared memory instead of a Unix datagram socket (issue 11 §2).
//!
//! iceoryx2's `ipc_threadsafe::Service` ([`Svc`](crate::Svc)) notifies a
//! listener by writing to its Unix datagram socket
//! (`iceoryx2_cal::event::UnixDatagramShmCountingBitSet`): a system call on
//! each side and a socket buffer in between. iceoryx2-cal also has
//! `SemaphoreShmCountingBitSet`: the event's bit set and a process-shared
//! semaphore in one shared-memory segment, so a notification is an atomic
//! store and a `sem_post` (a futex wake only when someone sleeps), a wait a
//! `sem_timedwait`. [`SemaphoreSvc`] is `ipc_threadsafe::Service` with that one
//! associated type changed — everything else (storage, connections, shared
//! memory, monitoring) is the same, so the hop differs only in the wake-up.
//!
//! What it cannot do: a semaphore is not a file descriptor, so its listener
//! implements no `SynchronousMultiplexing` — it cannot be attached to a
//! `WaitSet` (`attach_notification` does not compile for it) nor polled by tokio
//! (`AsyncFd`). Every service waits on several listeners at once (a WaitSet, or
//! serial-ingress's tokio loop), so the services stay on [`Svc`]; this type
//! serves the `bus_hop` benchmark, which measures what the wake-up alone
//! costs (docs/benchmarks.md).

use core::fmt::Debug;
use iceoryx2::service::internal::ServiceInternal;
use iceoryx2_bb_elementary_traits::testing::abandonable::Abandonable;
use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;
use iceoryx2_cal::shm_allocator::bump_allocator::BumpAllocator;
use iceoryx2_cal::shm_allocator::pool_allocator::PoolAllocator;
use iceoryx2_cal::*;

/// `ipc_threadsafe::Service` with a shared-memory semaphore as the event
/// (see the module docs).
#[derive(Debug, Clone)]
pub struct SemaphoreSvc {}

impl iceoryx2::service::Service for SemaphoreSvc {
    type StaticStorage = static_storage::recommended::Ipc;
    type ConfigSerializer = serialize::recommended::Recommended;
    type PersistentDynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> =
        dynamic_storage::recommended::PersistentIpc<T>;
    type Bag = bag::recommended::Recommended;
    type DynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> = dynamic_storage::recommended::Ipc<T>;
    type ServiceNameHasher = hash::recommended::Recommended;
    type SharedMemory = shared_memory::recommended::Ipc<PoolAllocator>;
    type ResizableSharedMemory = resizable_shared_memory::recommended::Ipc<PoolAllocator>;
    type Connection = zero_copy_connection::recommended::Ipc;
    /// The one change from `ipc_threadsafe::Service` (`event::recommended::Ipc`).
    type Event = event::SemaphoreShmCountingBitSet;
    type Monitoring = monitoring::recommended::Ipc;
    type Reactor = reactor::recommended::Ipc;
    type ArcThreadSafetyPolicy<T: Send + Debug + Abandonable> = arc_sync_policy::mutex_protected::MutexProtected<T>;
    type BlackboardMgmt<KeyType: Send + Sync + Debug + ZeroCopySend + 'static> =
        dynamic_storage::recommended::Ipc<KeyType>;
    type BlackboardPayload = shared_memory::recommended::Ipc<BumpAllocator>;
    type UniqueId = iceoryx2::unique_id_generator::unique_system_id::UniqueSystemId;
}

impl ServiceInternal<SemaphoreSvc> for SemaphoreSvc {}
