//! The simulated controller's network side: RTDE (30004), dashboard (29999), script ports
//! (30001–30003) and the Robotiq gripper socket (63352), all bound to loopback unless another
//! address is given, shifted together by a port offset; plus the 500 Hz clock thread and the
//! fault-injection API.

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Write};
use std::net::{IpAddr, Ipv4Addr, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Duration;

use hdrhistogram::Histogram;

use crate::outputs::{OutField, apply_input};
use crate::state::{ScriptVerdict, SimState, Snapshot};
use rt_core::Joints;
use rt_core::rt_thread::{now_ns, sleep_until};
use ur_link::Ports;
use ur_link::rtde::codec::{
    ClientPackage, ControllerPackage, FrameReader, PROTOCOL_V2, Recipe, RtdeError, UrVersion,
};
use ur_link::rtde::fields;
use ur_link::rtde::types::Value;

/// Where and how the simulator runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimOptions {
    /// Address to bind (loopback unless given explicitly).
    pub bind: IpAddr,
    /// Added to every port.
    pub port_offset: u16,
    /// Starting joint positions.
    pub initial_q: Joints,
    /// Control period, s.
    pub period: f64,
    /// Controller version reported to `v` (5.15 gives ur_rtde its small recipes).
    pub version: UrVersion,
    /// SCHED_FIFO priority of the clock and RTDE threads, if permitted (0: normal scheduling).
    pub clock_fifo_priority: i32,
    /// CPU to pin the clock and RTDE threads to. A simulator sharing a machine with the servo
    /// belongs on the servo's CPU: a stall of that CPU then pauses both sides alike, as a real
    /// controller on its own box never sees its host's CPU stall its own clock.
    pub cpu: Option<usize>,
    /// Wake this long before each step and spin to it, µs (0: sleep to the deadline). On a
    /// virtual machine most of the wake-up tail is the path out of an idle vCPU; spinning the
    /// last stretch keeps the vCPU running through it, at that share of a CPU.
    pub spin_us: u32,
    /// A DLO world on the table: the arm starts (tool down) holding the DLO's end where the
    /// task's seeded start puts it, instead of at `initial_q`.
    pub world: Option<WorldSpec>,
}

/// A shared handle on a running simulator's state.
#[derive(Clone)]
pub struct SimHandle(Arc<Shared>);

impl SimHandle {
    /// Runs `f` on the simulation state (held locked meanwhile: keep `f` short, the 500 Hz
    /// clock waits for it).
    pub fn with_state<R>(&self, f: impl FnOnce(&mut SimState) -> R) -> R {
        f(&mut lock(&self.0.state))
    }
}

impl std::fmt::Debug for SimHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SimHandle")
    }
}

/// Which DLO world to place.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorldSpec {
    /// The task (its board and start).
    pub task: dlo_config::Task,
    /// The DLO.
    pub material: dlo_config::Material,
    /// The seed of its start.
    pub seed: u64,
    /// Fingertip centre in the flange frame, m.
    pub tool_offset: [f64; 3],
    /// The DLO's parameters varied by up to this share, drawn from `seed`
    /// ([`crate::dlo::DloParams::varied`]; 0: the material's own).
    pub vary: f64,
    /// The world's optional physics (a configuration's `[world]`).
    pub physics: dlo_config::WorldConfig,
}

impl Default for SimOptions {
    fn default() -> Self {
        Self {
            bind: IpAddr::V4(Ipv4Addr::LOCALHOST),
            port_offset: 0,
            initial_q: rt_core::robot::virtual_ur5e::VirtualUr5e::home(),
            period: 0.002,
            version: UrVersion {
                major: 5,
                minor: 15,
                bugfix: 0,
                build: 1,
            },
            clock_fifo_priority: 0,
            cpu: None,
            spin_us: 0,
            world: None,
        }
    }
}

/// Faults the simulator can inject.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SimFault {
    /// Delay every output package by this long.
    DelayOutputs(Duration),
    /// Drop the next `n` output packages of every connection.
    DropOutputs(u32),
    /// Stop (`true`) or restart the controller clock: no steps, no packages.
    FreezeClock(bool),
    /// Close every RTDE, dashboard and gripper connection.
    DropConnections,
    /// Raise a protective stop.
    ProtectiveStop,
    /// Press (`true`) or release the emergency stop.
    EmergencyStop(bool),
    /// Stop the program (as dashboard `stop`).
    StopProgram,
    /// Slow network: sleep this long before every package write.
    SlowNetwork(Duration),
    /// Clear delay, drop and slow-network faults.
    ClearNetwork,
    /// Set the speed slider (`target_speed_fraction`) to this fraction, as the operator does on
    /// the teach pendant.
    SpeedSlider(f64),
}

#[derive(Debug, Default, Clone, Copy)]
struct Net {
    delay: Duration,
    drop: u32,
    slow: Duration,
}

/// Steps of published snapshots kept for writers that wake late.
const HISTORY: usize = 64;

struct Shared {
    state: Mutex<SimState>,
    history: Mutex<std::collections::VecDeque<Snapshot>>,
    clock: Mutex<u64>,
    tick: Condvar,
    stop: AtomicBool,
    frozen: AtomicBool,
    epoch: AtomicU64,
    net: Mutex<Net>,
    owners: Mutex<HashMap<String, u64>>,
    next_conn: AtomicU64,
    period_error: Mutex<Histogram<u64>>,
    version: UrVersion,
    /// SCHED_FIFO priority for the clock and the RTDE connection threads (0: normal).
    fifo_priority: i32,
    /// CPU for the clock and the RTDE connection threads.
    cpu: Option<usize>,
    /// Spin before each step, µs ([`SimOptions::spin_us`]).
    spin_us: u32,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// A running simulated UR5e controller. Dropping it shuts it down.
pub struct SimController {
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
    ports: Ports,
    bind: IpAddr,
}

impl SimController {
    /// Binds every port and starts the clock. Fails when a port is taken.
    pub fn start(opts: SimOptions) -> std::io::Result<Self> {
        let ports = Ports::with_offset(opts.port_offset);
        let listen = |port: u16| -> std::io::Result<TcpListener> {
            let l = TcpListener::bind(SocketAddr::new(opts.bind, port))
                .map_err(|e| std::io::Error::new(e.kind(), format!("port {port}: {e}")))?;
            l.set_nonblocking(true)?;
            Ok(l)
        };
        let rtde = listen(ports.rtde)?;
        let dashboard = listen(ports.dashboard)?;
        let scripts = [
            listen(ports.primary)?,
            listen(ports.secondary)?,
            listen(ports.realtime)?,
        ];
        let gripper = listen(ports.gripper)?;
        let state = match opts.world {
            None => SimState::new(opts.initial_q, opts.period),
            Some(w) => {
                let start = crate::dlo::world::EpisodeStart::find(
                    w.task,
                    w.material,
                    w.seed,
                    w.tool_offset,
                    opts.initial_q,
                )
                .ok_or_else(|| {
                    std::io::Error::other(format!(
                        "the {} start is out of the UR5e's reach tool down",
                        w.task.name()
                    ))
                })?;
                let q = start.q;
                let mut s = SimState::new(q, opts.period);
                let mut params = crate::dlo::DloParams::of(w.material);
                if w.vary > 0.0 {
                    params = params.varied(w.vary, w.seed);
                }
                s.place_world_with(
                    w.task,
                    w.material,
                    params,
                    w.seed,
                    w.tool_offset,
                    &w.physics,
                );
                s
            }
        };
        let shared = Arc::new(Shared {
            state: Mutex::new(state),
            history: Mutex::new(std::collections::VecDeque::with_capacity(HISTORY)),
            clock: Mutex::new(0),
            tick: Condvar::new(),
            stop: AtomicBool::new(false),
            frozen: AtomicBool::new(false),
            epoch: AtomicU64::new(0),
            net: Mutex::new(Net::default()),
            owners: Mutex::new(HashMap::new()),
            next_conn: AtomicU64::new(1),
            period_error: Mutex::new(
                Histogram::new_with_bounds(1, 1_000_000_000, 3).expect("bounds"),
            ),
            version: opts.version,
            fifo_priority: opts.clock_fifo_priority,
            cpu: opts.cpu,
            spin_us: opts.spin_us,
        });
        let mut threads = Vec::new();
        let spawn = |name: &str, f: Box<dyn FnOnce() + Send>| {
            std::thread::Builder::new()
                .name(format!("sim-{name}"))
                .spawn(f)
                .expect("spawn simulator thread")
        };
        {
            let s = shared.clone();
            threads.push(spawn("clock", Box::new(move || clock_loop(&s))));
        }
        threads.push(accept_loop(&shared, rtde, "rtde", rtde_connection));
        threads.push(accept_loop(
            &shared,
            dashboard,
            "dashboard",
            dashboard_connection,
        ));
        for (l, name) in scripts
            .into_iter()
            .zip(["primary", "secondary", "realtime"])
        {
            threads.push(accept_loop(&shared, l, name, script_connection));
        }
        threads.push(accept_loop(&shared, gripper, "gripper", gripper_connection));
        Ok(Self {
            shared,
            threads,
            ports,
            bind: opts.bind,
        })
    }

    /// The ports in use.
    pub fn ports(&self) -> Ports {
        self.ports
    }

    /// Address of a port on the bound interface.
    pub fn addr(&self, port: u16) -> SocketAddr {
        SocketAddr::new(self.bind, port)
    }

    /// Injects a fault.
    pub fn inject(&self, fault: SimFault) {
        match fault {
            SimFault::DelayOutputs(d) => lock(&self.shared.net).delay = d,
            SimFault::DropOutputs(n) => lock(&self.shared.net).drop = n,
            SimFault::SlowNetwork(d) => lock(&self.shared.net).slow = d,
            SimFault::ClearNetwork => *lock(&self.shared.net) = Net::default(),
            SimFault::FreezeClock(f) => self.shared.frozen.store(f, Ordering::SeqCst),
            SimFault::DropConnections => {
                self.shared.epoch.fetch_add(1, Ordering::SeqCst);
            }
            SimFault::ProtectiveStop => lock(&self.shared.state).protective_stop("injected"),
            SimFault::EmergencyStop(p) => lock(&self.shared.state).emergency_stop(p),
            SimFault::StopProgram => lock(&self.shared.state).stop_program("injected stop"),
            SimFault::SpeedSlider(f) => lock(&self.shared.state).set_speed_slider(f),
        }
    }

    /// Runs `f` on the simulation state (for tests and tools).
    pub fn with_state<R>(&self, f: impl FnOnce(&mut SimState) -> R) -> R {
        f(&mut lock(&self.shared.state))
    }

    /// A handle on the simulation state that other threads keep (the rendered cameras read the
    /// DLO world through it).
    pub fn handle(&self) -> SimHandle {
        SimHandle(self.shared.clone())
    }

    /// The clock's period error so far (|period − nominal|, ns).
    pub fn period_error(&self) -> Histogram<u64> {
        lock(&self.shared.period_error).clone()
    }

    /// Stops every thread and closes every socket.
    pub fn shutdown(mut self) {
        self.stop_threads();
    }

    fn stop_threads(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        self.shared.tick.notify_all();
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for SimController {
    fn drop(&mut self) {
        self.stop_threads();
    }
}

fn clock_loop(s: &Shared) {
    // Held (when granted) until the clock stops: keeps the CPUs out of deep idle states.
    let _dma_latency = raise_priority(s);
    let period_ns = (lock(&s.state).period * 1e9).round() as u64;
    let spin_ns = (s.spin_us as u64 * 1000).min(period_ns / 2);
    let mut next = now_ns();
    let mut last: Option<u64> = None;
    while !s.stop.load(Ordering::Relaxed) {
        next += period_ns;
        sleep_until(next - spin_ns);
        let mut now = now_ns();
        while now < next {
            std::hint::spin_loop();
            now = now_ns();
        }
        if let Some(prev) = last {
            let err = (now - prev).abs_diff(period_ns).max(1);
            let _ = lock(&s.period_error).record(err.min(1_000_000_000));
        }
        last = Some(now);
        if now > next + period_ns {
            // This host stalled the clock. A controller never runs its steps in a burst (its
            // clients could not answer in time), so re-phase: the skipped steps are simply gone.
            next = now;
        }
        if s.frozen.load(Ordering::Relaxed) {
            continue;
        }
        let snap = {
            let mut st = lock(&s.state);
            st.advance();
            st.snapshot()
        };
        {
            let mut h = lock(&s.history);
            if h.len() == HISTORY {
                h.pop_front();
            }
            h.push_back(snap);
        }
        *lock(&s.clock) = snap.step;
        s.tick.notify_all();
    }
}

type Handler = fn(Arc<Shared>, TcpStream);

fn accept_loop(
    shared: &Arc<Shared>,
    listener: TcpListener,
    name: &str,
    handler: Handler,
) -> JoinHandle<()> {
    let s = shared.clone();
    std::thread::Builder::new()
        .name(format!("sim-{name}-accept"))
        .spawn(move || {
            let mut conns = Vec::new();
            while !s.stop.load(Ordering::Relaxed) {
                match listener.accept() {
                    Ok((stream, _)) => {
                        let _ = stream.set_nonblocking(false);
                        let _ = stream.set_nodelay(true);
                        let _ = stream.set_read_timeout(Some(Duration::from_millis(50)));
                        let s2 = s.clone();
                        conns.push(std::thread::spawn(move || handler(s2, stream)));
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                        std::thread::sleep(Duration::from_millis(10))
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(10)),
                }
                conns.retain(|c: &JoinHandle<()>| !c.is_finished());
            }
            for c in conns {
                let _ = c.join();
            }
        })
        .expect("spawn accept thread")
}

/// Whether a connection opened at `epoch` must close (shutdown or injected drop).
fn must_close(s: &Shared, epoch: u64) -> bool {
    s.stop.load(Ordering::Relaxed) || s.epoch.load(Ordering::Relaxed) != epoch
}

/// Per-connection RTDE output stream.
struct Stream {
    recipe: Option<(Recipe, Vec<OutField>, f64)>,
    started: bool,
}

/// Gives the calling thread the simulator's real-time priority and CPU, when configured (a
/// refusal leaves the thread as it was).
fn raise_priority(s: &Shared) -> Option<std::fs::File> {
    let settings = rt_core::rt_thread::RtSettings {
        period_ns: 0,
        fifo_priority: s.fifo_priority,
        cpu: s.cpu,
        lock_memory: false,
        hold_dma_latency: s.fifo_priority > 0,
        clocking: rt_core::rt_thread::Clocking::Deadline,
    };
    rt_core::rt_thread::prepare_current_thread(&settings).1
}

fn rtde_connection(s: Arc<Shared>, stream: TcpStream) {
    let _rt = raise_priority(&s);
    let conn = s.next_conn.fetch_add(1, Ordering::Relaxed);
    let epoch = s.epoch.load(Ordering::Relaxed);
    let writer = Arc::new(Mutex::new(match stream.try_clone() {
        Ok(w) => w,
        Err(_) => return,
    }));
    let out = Arc::new(Mutex::new(Stream {
        recipe: None,
        started: false,
    }));
    let alive = Arc::new(AtomicBool::new(true));
    let version = Arc::new(AtomicU64::new(PROTOCOL_V2 as u64));
    let streamer = {
        let (s, writer, out, alive, version) = (
            s.clone(),
            writer.clone(),
            out.clone(),
            alive.clone(),
            version.clone(),
        );
        std::thread::spawn(move || stream_outputs(&s, &writer, &out, &alive, &version, epoch))
    };
    let mut reader = FrameReader::new();
    let mut src = stream;
    let mut inputs: Vec<Recipe> = Vec::new();
    let mut in_values: Vec<Value> = Vec::new();
    let mut reply = Vec::with_capacity(4096);
    while alive.load(Ordering::Relaxed) && !must_close(&s, epoch) {
        let v = version.load(Ordering::Relaxed) as u16;
        let (t, payload) = match reader.read_package(&mut src) {
            Ok(p) => p,
            Err(RtdeError::Timeout) => continue,
            Err(e) => {
                if e != RtdeError::Closed {
                    lock(&s.state)
                        .log
                        .push(format!("rtde connection {conn}: closing: {e}"));
                }
                break;
            }
        };
        let pkg = match ClientPackage::decode(t, payload, v) {
            Ok(p) => p,
            Err(e) => {
                lock(&s.state)
                    .log
                    .push(format!("rtde connection {conn}: {e}"));
                continue;
            }
        };
        reply.clear();
        let answer = match pkg {
            ClientPackage::RequestProtocolVersion(req) => {
                let ok = req == 1 || req == 2;
                if ok {
                    version.store(req as u64, Ordering::Relaxed);
                }
                Some(ControllerPackage::ProtocolVersionAccepted(ok))
            }
            ClientPackage::GetUrcontrolVersion => {
                Some(ControllerPackage::UrcontrolVersion(s.version))
            }
            ClientPackage::Text(m) => {
                lock(&s.state)
                    .log
                    .push(format!("rtde client {conn}: {}", m.message));
                None
            }
            ClientPackage::SetupOutputs { frequency, names } => {
                let freq = frequency.unwrap_or(500.0);
                let resolved: Vec<Option<(OutField, ur_link::rtde::types::RtdeType)>> =
                    names.iter().map(|n| OutField::resolve(n)).collect();
                let valid_freq = freq.is_finite() && (1.0..=500.0).contains(&freq);
                let types: Vec<String> = resolved
                    .iter()
                    .map(|r| match r {
                        Some((_, t)) if valid_freq => t.name().to_string(),
                        _ => "NOT_FOUND".to_string(),
                    })
                    .collect();
                let mut o = lock(&out);
                let all = valid_freq && resolved.iter().all(Option::is_some);
                if !all {
                    let bad: Vec<&str> = names
                        .iter()
                        .zip(&resolved)
                        .filter(|(_, r)| r.is_none())
                        .map(|(n, _)| n.as_str())
                        .collect();
                    lock(&s.state).log.push(format!(
                        "rtde connection {conn}: output recipe refused at {freq} Hz: NOT_FOUND {}",
                        bad.join(", ")
                    ));
                }
                let id = if all {
                    let fields: Vec<OutField> =
                        resolved.iter().map(|r| r.expect("checked").0).collect();
                    let tys = resolved.iter().map(|r| r.expect("checked").1).collect();
                    o.recipe = Some((Recipe::new(1, names.clone(), tys), fields, freq));
                    1
                } else {
                    0
                };
                Some(ControllerPackage::SetupOutputsReply {
                    recipe_id: Some(id),
                    types,
                })
            }
            ClientPackage::SetupInputs { names } => {
                let mut owners = lock(&s.owners);
                let types: Vec<String> = names
                    .iter()
                    .map(|n| match fields::input_type(n) {
                        None => "NOT_FOUND".to_string(),
                        Some(_) if owners.get(n).is_some_and(|&c| c != conn) => {
                            "IN_USE".to_string()
                        }
                        Some(t) => t.name().to_string(),
                    })
                    .collect();
                let ok = types.iter().all(|t| t != "NOT_FOUND" && t != "IN_USE");
                if !ok {
                    let bad: Vec<String> = names
                        .iter()
                        .zip(&types)
                        .filter(|(_, t)| *t == "NOT_FOUND" || *t == "IN_USE")
                        .map(|(n, t)| format!("{n} {t}"))
                        .collect();
                    lock(&s.state).log.push(format!(
                        "rtde connection {conn}: input recipe refused: {}",
                        bad.join(", ")
                    ));
                }
                let id = if ok {
                    for n in &names {
                        owners.insert(n.clone(), conn);
                    }
                    let id = (inputs.len() + 1).min(255) as u8;
                    let tys = names
                        .iter()
                        .map(|n| fields::input_type(n).expect("checked"))
                        .collect();
                    inputs.push(Recipe::new(id, names.clone(), tys));
                    in_values.resize(in_values.len().max(names.len()), Value::Bool(false));
                    id
                } else {
                    0
                };
                Some(ControllerPackage::SetupInputsReply {
                    recipe_id: Some(id),
                    types,
                })
            }
            ClientPackage::Start => {
                lock(&out).started = true;
                Some(ControllerPackage::StartAccepted(true))
            }
            ClientPackage::Pause => {
                lock(&out).started = false;
                Some(ControllerPackage::PauseAccepted(true))
            }
            ClientPackage::Data { recipe_id, payload } => {
                let id = recipe_id.unwrap_or(1);
                match inputs.get((id as usize).wrapping_sub(1)) {
                    Some(r) => match r.decode_values(&payload, &mut in_values) {
                        Ok(()) => {
                            let mut st = lock(&s.state);
                            for (name, v) in r.names.iter().zip(&in_values) {
                                apply_input(&mut st, name, v);
                            }
                        }
                        Err(e) => lock(&s.state)
                            .log
                            .push(format!("rtde connection {conn}: input recipe {id}: {e}")),
                    },
                    None => lock(&s.state).log.push(format!(
                        "rtde connection {conn}: {}",
                        RtdeError::UnknownRecipe(id)
                    )),
                }
                None
            }
        };
        if let Some(a) = answer
            && (a.encode(v, &mut reply).is_err() || lock(&writer).write_all(&reply).is_err())
        {
            break;
        }
    }
    alive.store(false, Ordering::Relaxed);
    let _ = lock(&writer).shutdown(std::net::Shutdown::Both);
    let _ = streamer.join();
    lock(&s.owners).retain(|_, c| *c != conn);
}

fn stream_outputs(
    s: &Shared,
    writer: &Mutex<TcpStream>,
    out: &Mutex<Stream>,
    alive: &AtomicBool,
    version: &AtomicU64,
    epoch: u64,
) {
    let _rt = raise_priority(s);
    let mut last_step = *lock(&s.clock);
    let mut values: Vec<Value> = Vec::new();
    let mut pkg = vec![0u8; ur_link::rtde::codec::MAX_PACKAGE];
    let mut batch: Vec<u8> = Vec::with_capacity(1 << 16);
    let mut due: Vec<Snapshot> = Vec::with_capacity(HISTORY);
    let mut sent_slot = u64::MAX;
    let period = lock(&s.state).period;
    while alive.load(Ordering::Relaxed) && !must_close(s, epoch) {
        {
            let g = lock(&s.clock);
            let _ = s
                .tick
                .wait_timeout_while(g, Duration::from_millis(50), |st| *st == last_step)
                .unwrap_or_else(|p| p.into_inner());
        }
        // Every step since the last wake-up gets its package, in order, even when this thread
        // woke late: a controller sends each cycle's data; it never skips one.
        due.clear();
        due.extend(
            lock(&s.history)
                .iter()
                .filter(|snap| snap.step > last_step)
                .copied(),
        );
        let Some(newest) = due.last() else { continue };
        last_step = newest.step;
        batch.clear();
        {
            let o = lock(out);
            let Some((recipe, fields, freq)) = o.recipe.as_ref().filter(|_| o.started) else {
                continue;
            };
            for snap in &due {
                // Decimate to the requested frequency: one package per 1/freq of controller time.
                let slot = (snap.step as f64 * freq * period).floor() as u64;
                if slot == sent_slot {
                    continue;
                }
                sent_slot = slot;
                {
                    let mut n = lock(&s.net);
                    if n.drop > 0 {
                        n.drop -= 1;
                        continue;
                    }
                }
                values.clear();
                values.extend(fields.iter().map(|f| f.value(snap)));
                if let Ok(len) =
                    recipe.encode(version.load(Ordering::Relaxed) as u16, &values, &mut pkg)
                {
                    batch.extend_from_slice(&pkg[..len]);
                }
            }
        }
        if batch.is_empty() {
            continue;
        }
        let net = *lock(&s.net);
        let pause = net.delay + net.slow;
        if !pause.is_zero() {
            std::thread::sleep(pause);
        }
        if lock(writer).write_all(&batch).is_err() {
            alive.store(false, Ordering::Relaxed);
        }
    }
}

/// What a line handler wants done with a line.
enum LineAction {
    /// Write this reply line.
    Reply(String),
    /// Nothing to answer.
    Silent,
    /// Close the connection.
    Close,
}

/// Runs a line protocol on a connection: optional greeting, then each line through `handle`.
fn line_connection(
    s: &Shared,
    stream: TcpStream,
    greeting: Option<&str>,
    mut handle: impl FnMut(&Shared, &str) -> LineAction,
) {
    let epoch = s.epoch.load(Ordering::Relaxed);
    let mut w = match stream.try_clone() {
        Ok(w) => w,
        Err(_) => return,
    };
    if let Some(g) = greeting
        && w.write_all(g.as_bytes()).is_err()
    {
        return;
    }
    let mut r = BufReader::new(stream);
    let mut line = String::new();
    while !must_close(s, epoch) {
        match r.read_line(&mut line) {
            Ok(0) => break,
            Ok(_) => {
                let action = handle(s, line.trim_end_matches(['\r', '\n']));
                line.clear();
                match action {
                    LineAction::Reply(reply) => {
                        if w.write_all(format!("{reply}\n").as_bytes()).is_err() {
                            break;
                        }
                    }
                    LineAction::Silent => {}
                    LineAction::Close => break,
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(_) => break,
        }
    }
    let _ = w.shutdown(std::net::Shutdown::Both);
}

fn dashboard_connection(s: Arc<Shared>, stream: TcpStream) {
    line_connection(
        &s,
        stream,
        Some("Connected: Universal Robots Dashboard Server\n"),
        |s, cmd| match lock(&s.state).dashboard_command(cmd) {
            Some(reply) => LineAction::Reply(reply),
            None => LineAction::Close,
        },
    );
}

fn gripper_connection(s: Arc<Shared>, stream: TcpStream) {
    line_connection(&s, stream, None, |s, cmd| {
        LineAction::Reply(lock(&s.state).gripper_command(cmd))
    });
}

/// Script ports: a program is a `def …():` line through the matching `end` at column 0; several
/// may come on one connection (ur_rtde keeps its socket open), or one per connection.
fn script_connection(s: Arc<Shared>, stream: TcpStream) {
    // A rejected program gets the controller's error text back on the socket.
    let upload = |s: &Shared, script: &str| -> LineAction {
        if script.trim().is_empty() {
            return LineAction::Silent;
        }
        match lock(&s.state).upload_script(script) {
            ScriptVerdict::Rejected(msg) => {
                lock(&s.state).log.push(msg.clone());
                LineAction::Reply(msg)
            }
            _ => LineAction::Silent,
        }
    };
    let mut script = String::new();
    line_connection(&s, stream, None, |s, line| {
        script.push_str(line);
        script.push('\n');
        if line.trim_end() == "end" {
            let action = upload(s, &script);
            script.clear();
            action
        } else {
            LineAction::Silent
        }
    });
    // A program without its closing `end` before EOF is still offered to the controller.
    let _ = upload(&s, &script);
}
