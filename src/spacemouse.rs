//! The 3Dconnexion SpaceMouse, the paper's collection device, through Linux input events.
//!
//! The kernel's HID driver presents a SpaceMouse as an event device (`/dev/input/eventN`): six
//! axes (translation x, y, z, rotation about x, y, z) as relative-axis events (`EV_REL`, codes
//! `REL_X` … `REL_RZ`; newer models as absolute axes, `EV_ABS`, `ABS_X` … `ABS_RZ`), each the
//! cap's current deflection within about ±350, and its buttons as key events (`BTN_0`,
//! `BTN_1`, …). A report ends with `SYN_REPORT`; `SYN_DROPPED` says the kernel's buffer
//! overflowed and the events up to the next report are to be thrown away.
//!
//! [`Decoder`] turns the byte stream of `struct input_event` records into one
//! [`SpaceMouseState`] per report, from a device or from a recorded stream alike, so a
//! recording drives exactly the code a device does. [`TeleopMapping`] turns a state into a TCP
//! twist (deadband, a smooth ramp, the speed limits, the device's axes onto the base frame).
//! `dlo-servo spacemouse` shows both for a device or a recording; `collect --source spacemouse`
//! replays recordings through them (`crate::teleop`).

/// Bytes of one `struct input_event` on a 64-bit Linux (`timeval`, type, code, value).
pub const EVENT_BYTES: usize = 24;

/// Event types and codes used (linux/input-event-codes.h).
pub mod codes {
    /// Synchronisation events.
    pub const EV_SYN: u16 = 0x00;
    /// Keys and buttons.
    pub const EV_KEY: u16 = 0x01;
    /// Relative axes.
    pub const EV_REL: u16 = 0x02;
    /// Absolute axes.
    pub const EV_ABS: u16 = 0x03;
    /// The end of a report.
    pub const SYN_REPORT: u16 = 0;
    /// The kernel dropped events: resynchronise at the next report.
    pub const SYN_DROPPED: u16 = 3;
    /// The first button (`BTN_0`); the SpaceMouse's buttons follow it.
    pub const BTN_0: u16 = 0x100;
}

/// The full-scale deflection the driver reports on each axis.
pub const FULL_SCALE: f64 = 350.0;

/// One report of the SpaceMouse.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SpaceMouseState {
    /// The event's time, s (the kernel's clock).
    pub t: f64,
    /// Deflection of each axis (x, y, z, rx, ry, rz), in −1 … 1 of full scale.
    pub axes: [f64; 6],
    /// Button bits: bit k is `BTN_0 + k` held.
    pub buttons: u32,
}

/// Decodes input events into reports.
#[derive(Debug, Clone, Default)]
pub struct Decoder {
    pending: Vec<u8>,
    state: SpaceMouseState,
    dropping: bool,
    /// Reports thrown away after the kernel dropped events.
    pub resyncs: u64,
}

impl Decoder {
    /// A decoder with every axis at rest and no button held.
    pub fn new() -> Self {
        Self::default()
    }

    /// Feeds bytes as they were read (any split); returns the reports they complete.
    pub fn feed(&mut self, bytes: &[u8]) -> Vec<SpaceMouseState> {
        use codes::*;
        self.pending.extend_from_slice(bytes);
        let whole = self.pending.len() / EVENT_BYTES * EVENT_BYTES;
        let mut out = Vec::new();
        for ev in self.pending[..whole].chunks_exact(EVENT_BYTES) {
            let sec = i64::from_le_bytes(ev[0..8].try_into().expect("8 bytes"));
            let usec = i64::from_le_bytes(ev[8..16].try_into().expect("8 bytes"));
            let kind = u16::from_le_bytes([ev[16], ev[17]]);
            let code = u16::from_le_bytes([ev[18], ev[19]]);
            let value = i32::from_le_bytes(ev[20..24].try_into().expect("4 bytes"));
            match (kind, code) {
                (EV_SYN, SYN_DROPPED) => self.dropping = true,
                (EV_SYN, SYN_REPORT) => {
                    if self.dropping {
                        // What arrived since the drop is incomplete: throw it away. The next
                        // report brings every axis that changes; a resting axis stays as last
                        // seen, as the driver reports only changes.
                        self.dropping = false;
                        self.resyncs += 1;
                        continue;
                    }
                    self.state.t = sec as f64 + usec as f64 * 1e-6;
                    out.push(self.state);
                }
                _ if self.dropping => {}
                (EV_REL | EV_ABS, 0..=5) => {
                    self.state.axes[code as usize] = (value as f64 / FULL_SCALE).clamp(-1.0, 1.0);
                }
                (EV_KEY, c) if (BTN_0..BTN_0 + 32).contains(&c) => {
                    let bit = 1u32 << (c - BTN_0);
                    if value != 0 {
                        self.state.buttons |= bit;
                    } else {
                        self.state.buttons &= !bit;
                    }
                }
                _ => {}
            }
        }
        self.pending.drain(..whole);
        out
    }
}

/// How the SpaceMouse's deflection becomes a TCP twist.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TeleopMapping {
    /// Deflection below this share of full scale is rest (the cap never centres exactly).
    pub deadband: f64,
    /// TCP speed at full deflection, m/s.
    pub max_speed: f64,
    /// TCP angular rate at full deflection, rad/s.
    pub max_rate: f64,
    /// Base-frame axis (0 x, 1 y, 2 z) and sign of each device axis, translation then
    /// rotation: the device's frame as the operator faces the robot.
    pub axes: [(usize, f64); 6],
}

impl Default for TeleopMapping {
    /// The operator facing the robot across the table (the base's −x towards them): pushing
    /// the cap away moves the TCP away, right moves it right, lifting lifts it.
    fn default() -> Self {
        Self {
            deadband: 0.08,
            max_speed: 0.10,
            max_rate: 0.6,
            axes: [
                (1, -1.0),
                (0, 1.0),
                (2, -1.0),
                (1, -1.0),
                (0, 1.0),
                (2, -1.0),
            ],
        }
    }
}

impl TeleopMapping {
    /// The TCP's linear velocity (m/s) and angular velocity (rad/s) in the base frame for
    /// `state`: zero inside the deadband, then rising from zero (no jump at its edge) to the
    /// limits at full deflection.
    pub fn twist(&self, state: &SpaceMouseState) -> ([f64; 3], [f64; 3]) {
        let mut v = [0.0; 3];
        let mut w = [0.0; 3];
        for (i, &a) in state.axes.iter().enumerate() {
            let m = a.abs();
            if m <= self.deadband {
                continue;
            }
            let shaped = ((m - self.deadband) / (1.0 - self.deadband)).min(1.0) * a.signum();
            let (axis, sign) = self.axes[i];
            if i < 3 {
                v[axis] += sign * shaped * self.max_speed;
            } else {
                w[axis] += sign * shaped * self.max_rate;
            }
        }
        (v, w)
    }
}

/// One `struct input_event` as the kernel writes it (for recorded streams and tests).
#[cfg(test)]
pub(crate) fn encode_event(t: f64, kind: u16, code: u16, value: i32) -> [u8; EVENT_BYTES] {
    let mut b = [0u8; EVENT_BYTES];
    let sec = t.floor();
    b[0..8].copy_from_slice(&(sec as i64).to_le_bytes());
    b[8..16].copy_from_slice(&(((t - sec) * 1e6).round() as i64).to_le_bytes());
    b[16..18].copy_from_slice(&kind.to_le_bytes());
    b[18..20].copy_from_slice(&code.to_le_bytes());
    b[20..24].copy_from_slice(&value.to_le_bytes());
    b
}

#[cfg(test)]
mod tests {
    use super::codes::*;
    use super::*;

    fn stream(events: &[(f64, u16, u16, i32)]) -> Vec<u8> {
        events
            .iter()
            .flat_map(|&(t, k, c, v)| encode_event(t, k, c, v))
            .collect()
    }

    #[test]
    fn reports_carry_every_axis_and_button_however_the_bytes_are_split() {
        let bytes = stream(&[
            (1.5, EV_REL, 0, 175),
            (1.5, EV_REL, 2, -350),
            (1.5, EV_REL, 5, 900), // beyond full scale: clamped
            (1.5, EV_KEY, BTN_0 + 1, 1),
            (1.5, EV_SYN, SYN_REPORT, 0),
            (1.6, EV_ABS, 0, 0),
            (1.6, EV_KEY, BTN_0 + 1, 0),
            (1.6, EV_SYN, SYN_REPORT, 0),
        ]);
        for split in [1, 7, 24, 25, bytes.len()] {
            let mut d = Decoder::new();
            let mut reports = Vec::new();
            for part in bytes.chunks(split) {
                reports.extend(d.feed(part));
            }
            assert_eq!(reports.len(), 2, "split {split}");
            assert_eq!(reports[0].axes, [0.5, 0.0, -1.0, 0.0, 0.0, 1.0]);
            assert_eq!(reports[0].buttons, 0b10);
            assert!((reports[0].t - 1.5).abs() < 1e-9);
            assert_eq!(reports[1].axes[0], 0.0);
            assert_eq!(
                reports[1].axes[2], -1.0,
                "an unreported axis keeps its value"
            );
            assert_eq!(reports[1].buttons, 0);
        }
    }

    #[test]
    fn events_after_a_drop_are_thrown_away_until_the_next_report() {
        let mut d = Decoder::new();
        let r = d.feed(&stream(&[
            (0.0, EV_REL, 1, 100),
            (0.0, EV_SYN, SYN_DROPPED, 0),
            (0.0, EV_REL, 1, 300),
            (0.0, EV_SYN, SYN_REPORT, 0),
            (0.1, EV_REL, 3, 35),
            (0.1, EV_SYN, SYN_REPORT, 0),
        ]));
        assert_eq!(d.resyncs, 1);
        assert_eq!(r.len(), 1);
        assert!((r[0].axes[1] - 100.0 / FULL_SCALE).abs() < 1e-12);
        assert!((r[0].axes[3] - 0.1).abs() < 1e-12);
    }

    #[test]
    fn the_twist_rests_in_the_deadband_rises_continuously_and_stays_within_the_limits() {
        let m = TeleopMapping::default();
        let at = |a: f64| {
            let s = SpaceMouseState {
                axes: [a, 0.0, 0.0, 0.0, 0.0, a],
                ..Default::default()
            };
            m.twist(&s)
        };
        assert_eq!(at(0.05), ([0.0; 3], [0.0; 3]));
        let (v, w) = at(m.deadband + 1e-9);
        assert!(
            v.iter().chain(&w).all(|x| x.abs() < 1e-6),
            "no jump at the deadband's edge"
        );
        let (v, w) = at(1.0);
        assert!((v[1] + m.max_speed).abs() < 1e-12, "{v:?}");
        assert!((w[2] + m.max_rate).abs() < 1e-12, "{w:?}");
        // Every deflection, even all axes at once, stays within the per-axis limits.
        for a in [-1.0, -0.5, 0.3, 1.0] {
            let s = SpaceMouseState {
                axes: [a; 6],
                ..Default::default()
            };
            let (v, w) = m.twist(&s);
            assert!(v.iter().all(|x| x.abs() <= m.max_speed + 1e-12));
            assert!(w.iter().all(|x| x.abs() <= m.max_rate + 1e-12));
        }
    }
}

/// Arguments of `dlo-servo spacemouse`.
#[derive(Debug, clap::Args)]
pub struct SpaceMouseArgs {
    /// The event device (`/dev/input/by-id/usb-3Dconnexion_*-event-mouse`, or `/dev/input/eventN`).
    #[arg(long, conflicts_with = "replay", required_unless_present = "replay")]
    device: Option<std::path::PathBuf>,
    /// A recorded event stream instead of the device (what `--record` wrote).
    #[arg(long)]
    replay: Option<std::path::PathBuf>,
    /// Also write the raw event stream to this file, for replaying.
    #[arg(long)]
    record: Option<std::path::PathBuf>,
}

/// `dlo-servo spacemouse`: prints what the device reports and the TCP twist it would command
/// (at most ten lines a second), to check the device and the mapping before teleoperating; ends
/// at the stream's end, or when the device goes away (unplugged), saying so.
pub fn run(args: SpaceMouseArgs) -> std::process::ExitCode {
    use std::io::{Read, Write};
    let path = args
        .device
        .as_ref()
        .or(args.replay.as_ref())
        .expect("clap requires one");
    let mut input = match std::fs::File::open(path) {
        Ok(f) => f,
        Err(e) => {
            eprintln!(
                "spacemouse: cannot open {}: {e} (a device needs read access: add the user to \
                 the `input` group, or a udev rule for 3Dconnexion's vendor id 256f/046d)",
                path.display()
            );
            return std::process::ExitCode::from(2);
        }
    };
    let mut record = match &args.record {
        Some(p) => match std::fs::File::create(p) {
            Ok(f) => Some(f),
            Err(e) => {
                eprintln!("spacemouse: cannot create {}: {e}", p.display());
                return std::process::ExitCode::from(2);
            }
        },
        None => None,
    };
    let mapping = TeleopMapping::default();
    let mut decoder = Decoder::new();
    let mut buf = [0u8; 64 * EVENT_BYTES];
    let mut last_print = f64::NEG_INFINITY;
    let mut reports = 0u64;
    loop {
        let n = match input.read(&mut buf) {
            Ok(0) => {
                println!("end of the stream: {reports} reports");
                return std::process::ExitCode::SUCCESS;
            }
            Ok(n) => n,
            Err(e) => {
                // ENODEV: the device was unplugged. Teleoperation stops the arm on this.
                eprintln!("spacemouse: the device went away after {reports} reports: {e}");
                return std::process::ExitCode::from(1);
            }
        };
        if let Some(f) = record.as_mut()
            && let Err(e) = f.write_all(&buf[..n])
        {
            eprintln!("spacemouse: cannot write the recording: {e}");
            return std::process::ExitCode::from(1);
        }
        for s in decoder.feed(&buf[..n]) {
            reports += 1;
            if s.t - last_print >= 0.1 {
                last_print = s.t;
                let (v, w) = mapping.twist(&s);
                println!(
                    "t {:.2} axes [{}] buttons {:#04b} -> v [{:+.3} {:+.3} {:+.3}] m/s, w [{:+.2} {:+.2} {:+.2}] rad/s",
                    s.t,
                    s.axes
                        .iter()
                        .map(|a| format!("{a:+.2}"))
                        .collect::<Vec<_>>()
                        .join(" "),
                    s.buttons,
                    v[0],
                    v[1],
                    v[2],
                    w[0],
                    w[1],
                    w[2]
                );
            }
        }
    }
}
