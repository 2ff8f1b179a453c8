//! The lock-free single-producer/single-consumer rings between the servo and everything else
//! (the `ringbuf` crate; each ring is allocated once, here, and never grows).
//!
//! | ring | producer → consumer | when full |
//! |---|---|---|
//! | chunks | worker → servo | [`ChunkSender::send`] refuses the new chunk and hands it back (counted); the servo drains the ring every tick and keeps only the newest valid chunk, so a full ring means the servo is not ticking |
//! | requests | controller → servo | refused and handed back |
//! | status | servo → worker | not a ring but a triple buffer (`triple_buffer`): the servo overwrites, the worker reads the newest. A worker busy for 300 ms with an inference must see the robot *now*, not the first 64 statuses after it started |
//! | telemetry, events | servo → logger | dropped and counted; the servo never waits |

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use ringbuf::traits::{Observer, Producer, Split};
use ringbuf::{HeapCons, HeapProd, HeapRb};

use crate::chunk::Chunk;
use crate::telemetry::{ServoEvent, ServoStatus, TickTelemetry};

/// Requests to the servo from the controlling side.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ServoRequest {
    /// Arm (or re-arm after a fault) from the measured pose.
    Arm,
    /// Stop commanding the robot.
    Disarm,
    /// Controlled stop: drop the queued motion and brake to a hold within the limits. Neither a
    /// starvation nor a fault; the hold lasts until the next chunk or request.
    Stop,
}

/// Ring capacities.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RingSizes {
    /// Chunks.
    pub chunks: usize,
    /// Telemetry samples (one per tick).
    pub telemetry: usize,
    /// Events.
    pub events: usize,
}

impl RingSizes {
    /// Sizes for a chunk ring of `chunks`: 8 s of telemetry at 500 Hz, 1024 events.
    pub fn with_chunks(chunks: usize) -> Self {
        Self {
            chunks: chunks.max(1),
            telemetry: 4096,
            events: 1024,
        }
    }
}

/// Drops counted on the servo side, readable from anywhere.
#[derive(Debug, Default)]
pub struct DropCounters {
    /// Telemetry samples dropped because the logger lagged.
    pub telemetry: AtomicU64,
    /// Events dropped because the logger lagged.
    pub events: AtomicU64,
    /// Chunks refused because the chunk ring was full.
    pub chunks_refused: AtomicU64,
}

/// The servo's ends.
pub struct ServoRings {
    /// Incoming chunks.
    pub chunks: HeapCons<Chunk>,
    /// Incoming requests.
    pub requests: HeapCons<ServoRequest>,
    pub(crate) status: triple_buffer::Input<ServoStatus>,
    pub(crate) telemetry: HeapProd<TickTelemetry>,
    pub(crate) events: HeapProd<ServoEvent>,
    /// Shared drop counters.
    pub drops: Arc<DropCounters>,
}

impl ServoRings {
    /// Publishes a status, replacing the one before (wait-free, no allocation).
    #[inline]
    pub fn publish_status(&mut self, s: ServoStatus) {
        self.status.write(s);
    }

    /// Publishes telemetry; drops it (counted) when the logger lags.
    #[inline]
    pub fn publish_telemetry(&mut self, t: TickTelemetry) {
        if self.telemetry.try_push(t).is_err() {
            self.drops.telemetry.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Publishes an event; drops it (counted) when the logger lags.
    #[inline]
    pub fn publish_event(&mut self, e: ServoEvent) {
        if self.events.try_push(e).is_err() {
            self.drops.events.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// The chunk ring was full; the chunk is handed back.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("chunk ring full (capacity {capacity}): chunk {} not queued; the servo is not draining it", .chunk.seq)]
pub struct ChunkRingFull {
    /// The refused chunk.
    pub chunk: Chunk,
    /// Ring capacity.
    pub capacity: usize,
}

/// The worker's end of the chunk ring.
pub struct ChunkSender {
    inner: HeapProd<Chunk>,
    drops: Arc<DropCounters>,
}

impl ChunkSender {
    /// Queues a chunk without blocking; when the ring is full the chunk is refused, handed back
    /// and counted, and the chunks already queued stay.
    // The chunk comes back by value on purpose: no heap on either path, and the caller may retry.
    #[allow(clippy::result_large_err)]
    pub fn send(&mut self, chunk: Chunk) -> Result<(), ChunkRingFull> {
        self.inner.try_push(chunk).map_err(|chunk| {
            self.drops.chunks_refused.fetch_add(1, Ordering::Relaxed);
            ChunkRingFull {
                chunk,
                capacity: self.inner.capacity().get(),
            }
        })
    }

    /// Chunks waiting in the ring.
    pub fn queued(&self) -> usize {
        self.inner.occupied_len()
    }
}

/// The worker's ends.
pub struct WorkerRings {
    /// Outgoing chunks.
    pub chunks: ChunkSender,
    /// The servo's newest status.
    pub status: triple_buffer::Output<ServoStatus>,
}

impl WorkerRings {
    /// The newest status, if the servo published one since the last call.
    pub fn latest_status(&mut self) -> Option<ServoStatus> {
        self.status.update().then(|| *self.status.output_buffer())
    }
}

/// The logger's ends.
pub struct LoggerRings {
    /// Per-tick telemetry.
    pub telemetry: HeapCons<TickTelemetry>,
    /// Events.
    pub events: HeapCons<ServoEvent>,
    /// Shared drop counters.
    pub drops: Arc<DropCounters>,
}

/// The controller's end of the request ring.
pub struct RequestSender {
    inner: HeapProd<ServoRequest>,
}

impl RequestSender {
    /// Queues a request; hands it back when the ring is full.
    pub fn send(&mut self, r: ServoRequest) -> Result<(), ServoRequest> {
        self.inner.try_push(r)
    }
}

/// All rings, split into their ends.
pub struct Rings {
    /// Servo ends.
    pub servo: ServoRings,
    /// Worker ends.
    pub worker: WorkerRings,
    /// Logger ends.
    pub logger: LoggerRings,
    /// Controller end.
    pub requests: RequestSender,
}

impl Rings {
    /// Allocates every ring.
    pub fn new(sizes: RingSizes) -> Self {
        let drops = Arc::new(DropCounters::default());
        let (chunk_tx, chunk_rx) = HeapRb::<Chunk>::new(sizes.chunks.max(1)).split();
        let (req_tx, req_rx) = HeapRb::<ServoRequest>::new(16).split();
        let (status_tx, status_rx) = triple_buffer::triple_buffer(&ServoStatus::default());
        let (tel_tx, tel_rx) = HeapRb::<TickTelemetry>::new(sizes.telemetry.max(1)).split();
        let (ev_tx, ev_rx) = HeapRb::<ServoEvent>::new(sizes.events.max(1)).split();
        Self {
            servo: ServoRings {
                chunks: chunk_rx,
                requests: req_rx,
                status: status_tx,
                telemetry: tel_tx,
                events: ev_tx,
                drops: drops.clone(),
            },
            worker: WorkerRings {
                chunks: ChunkSender {
                    inner: chunk_tx,
                    drops: drops.clone(),
                },
                status: status_rx,
            },
            logger: LoggerRings {
                telemetry: tel_rx,
                events: ev_rx,
                drops,
            },
            requests: RequestSender { inner: req_tx },
        }
    }
}
