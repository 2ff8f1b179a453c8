//! The Robotiq gripper during a run: the servo's rate-limited gripper command goes to the
//! gripper's socket (port 63352 on the controller) at 25 Hz, and the gripper's own position comes
//! back for the worker's observations (RoboManipBaselines observes the gripper's position
//! register, not the command). The socket's replies block, so the link has a thread of its own
//! at normal priority; the servo never waits for it.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};
use std::thread::JoinHandle;
use std::time::Duration;

use ur_link::gripper::GripperClient;

/// How often the command is sent and the position read.
const PERIOD: Duration = crate::priorities::GRIPPER_LINK;
/// Speed and force of every move (0–255): half speed, a light grip for cables.
const SPEED: u8 = 128;
const FORCE: u8 = 50;

/// What the link did, for the run summary.
#[derive(Debug, Default)]
pub struct GripperStats {
    /// Position commands sent.
    pub commands: AtomicU64,
    /// Why the link stopped, if it did.
    pub error: OnceLock<String>,
}

/// A running link to the gripper.
pub struct GripperLink {
    command: Arc<AtomicU32>,
    measured: Arc<AtomicU32>,
    stats: Arc<GripperStats>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl GripperLink {
    /// Connects to the gripper at `addr`, activates it and starts the link.
    pub fn start(addr: SocketAddr) -> Result<Self, String> {
        let what = |e: String| format!("gripper at {addr}: {e}");
        let mut client = GripperClient::connect(addr, Duration::from_secs(2)).map_err(|e| {
            what(format!(
                "{e} (is the Robotiq gripper's socket server, its URCap, running on the controller?)"
            ))
        })?;
        client
            .activate(Duration::from_secs(5))
            .map_err(|e| what(e.to_string()))?;
        let nan = f32::NAN.to_bits();
        let (command, measured) = (Arc::new(AtomicU32::new(nan)), Arc::new(AtomicU32::new(nan)));
        let stats = Arc::new(GripperStats::default());
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (command, measured, stats, stop) = (
                command.clone(),
                measured.clone(),
                stats.clone(),
                stop.clone(),
            );
            std::thread::Builder::new()
                .name("gripper".into())
                .spawn(move || serve(client, &command, &measured, &stats, &stop))
                .map_err(|e| what(format!("cannot start its thread: {e}")))?
        };
        Ok(Self {
            command,
            measured,
            stats,
            stop,
            thread: Some(thread),
        })
    }

    /// The newest servo command, fraction of stroke (0 open, 1 closed).
    pub fn set_command(&self, fraction: f64) {
        self.command
            .store((fraction as f32).to_bits(), Ordering::Relaxed);
    }

    /// The gripper's measured position as a fraction of stroke (NaN until first read), for the
    /// worker.
    pub fn measured(&self) -> Arc<AtomicU32> {
        self.measured.clone()
    }

    /// What the link did.
    pub fn stats(&self) -> &GripperStats {
        &self.stats
    }

    /// The last measured position, if any.
    pub fn position(&self) -> Option<f64> {
        let p = f32::from_bits(self.measured.load(Ordering::Relaxed));
        p.is_finite().then_some(p as f64)
    }

    /// The first measured position, waiting up to `timeout` for the link's first read.
    pub fn first_position(&self, timeout: std::time::Duration) -> Option<f64> {
        let until = std::time::Instant::now() + timeout;
        loop {
            if let Some(p) = self.position() {
                return Some(p);
            }
            if std::time::Instant::now() >= until {
                return None;
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
    }
}

impl Drop for GripperLink {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The link's loop: send the command when it moved by a count, read the position.
fn serve(
    mut client: GripperClient,
    command: &AtomicU32,
    measured: &AtomicU32,
    stats: &GripperStats,
    stop: &AtomicBool,
) {
    let mut sent: Option<u8> = None;
    while !stop.load(Ordering::Relaxed) {
        let c = f32::from_bits(command.load(Ordering::Relaxed));
        let result = (|| {
            if c.is_finite() {
                let pos = (c.clamp(0.0, 1.0) * 255.0).round() as u8;
                if sent != Some(pos) {
                    client.go_to(pos, SPEED, FORCE)?;
                    sent = Some(pos);
                    stats.commands.fetch_add(1, Ordering::Relaxed);
                }
            }
            let p = client.position()?;
            measured.store((p as f32 / 255.0).to_bits(), Ordering::Relaxed);
            Ok::<(), ur_link::gripper::GripperError>(())
        })();
        if let Err(e) = result {
            tracing::error!("gripper link stopped: {e}");
            let _ = stats.error.set(e.to_string());
            return;
        }
        std::thread::sleep(PERIOD);
    }
}
