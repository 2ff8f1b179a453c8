//! Our URScript servo program (`servo_program.script`, embedded) and its parameters.
//!
//! The host writes a sequence counter and six joint targets into RTDE input registers every
//! cycle; the program applies each new target with `servoj`, dead-reckons for at most
//! `max_missed` steps when the counter stops changing, then `stopj` and halts. The simulated
//! controller recognises this program by its first line and runs the same logic natively.

/// The program text, with `{{…}}` placeholders.
pub const TEMPLATE: &str = include_str!("servo_program.script");

/// First line of the program, how a controller (or our simulator) recognises it.
pub const HEADER: &str = "def dlo_servo():";

/// Input int register: sequence counter.
pub const IN_SEQ: usize = 24;
/// Input int register: mode (1 servo, 2 stop).
pub const IN_MODE: usize = 25;
/// First input double register of the six joint targets.
pub const IN_Q: usize = 24;
/// First input double register of the six commanded joint velocities (for dead-reckoning).
pub const IN_QD: usize = 30;
/// Output int register: echo of the last applied sequence number.
pub const OUT_ECHO: usize = 24;
/// Output int register: program state (1 running, 0 stopped).
pub const OUT_STATE: usize = 25;

/// Program-state value: running.
pub const STATE_RUNNING: i32 = 1;
/// Program-state value: stopped.
pub const STATE_STOPPED: i32 = 0;

/// Mode value: stream targets.
pub const MODE_SERVO: i32 = 1;
/// Mode value: stop (`stopj`) and halt.
pub const MODE_STOP: i32 = 2;

/// Parameters injected into the program.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServoProgramParams {
    /// `servoj` lookahead time, s (0.03–0.2).
    pub lookahead: f64,
    /// `servoj` gain (100–2000).
    pub gain: f64,
    /// Steps of dead-reckoning before stopping.
    pub max_missed: u32,
    /// `stopj` deceleration, rad/s².
    pub stop_acceleration: f64,
    /// `rtde_set_watchdog` minimum frequency, Hz.
    pub watchdog_hz: f64,
}

impl Default for ServoProgramParams {
    /// Lookahead 0.05 s, gain 500, 10 missed steps (20 ms, URCL's default receive timeout),
    /// `stopj(4)` as URCL, watchdog at 25 Hz (a 40 ms silence stops the program).
    fn default() -> Self {
        Self {
            lookahead: 0.05,
            gain: 500.0,
            max_missed: 10,
            stop_acceleration: 4.0,
            watchdog_hz: 25.0,
        }
    }
}

impl ServoProgramParams {
    /// The program text with these parameters.
    pub fn render(&self) -> String {
        TEMPLATE
            .replace("{{LOOKAHEAD}}", &format!("{}", self.lookahead))
            .replace("{{GAIN}}", &format!("{}", self.gain))
            .replace("{{MAX_MISSED}}", &format!("{}", self.max_missed))
            .replace(
                "{{STOP_ACCELERATION}}",
                &format!("{}", self.stop_acceleration),
            )
            .replace("{{WATCHDOG_HZ}}", &format!("{}", self.watchdog_hz))
    }

    /// Reads the parameters back from a rendered program (what the simulator does); `None` when
    /// the text is not our program.
    pub fn parse(text: &str) -> Option<Self> {
        if text.lines().next()?.trim() != HEADER {
            return None;
        }
        let value = |key: &str| -> Option<f64> {
            text.lines().find_map(|l| {
                l.trim()
                    .strip_prefix(key)?
                    .trim()
                    .strip_prefix('=')?
                    .trim()
                    .parse()
                    .ok()
            })
        };
        let watchdog = text.lines().find_map(|l| {
            let rest = l
                .trim()
                .strip_prefix("rtde_set_watchdog(\"input_int_register_24\",")?;
            rest.split(',').next()?.trim().parse().ok()
        })?;
        Some(Self {
            lookahead: value("lookahead")?,
            gain: value("gain")?,
            max_missed: value("max_missed")? as u32,
            stop_acceleration: value("stop_acceleration")?,
            watchdog_hz: watchdog,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_without_placeholders_and_parses_back() {
        let p = ServoProgramParams {
            lookahead: 0.08,
            gain: 700.0,
            max_missed: 7,
            stop_acceleration: 3.5,
            watchdog_hz: 30.0,
        };
        let text = p.render();
        assert!(!text.contains("{{"), "{text}");
        assert!(text.starts_with(HEADER));
        assert!(text.trim_end().ends_with("end"));
        assert_eq!(ServoProgramParams::parse(&text), Some(p));
        assert_eq!(
            ServoProgramParams::parse("def other():\n  halt\nend\n"),
            None
        );
    }
}
