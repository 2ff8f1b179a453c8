//! Client of UR's dashboard server (port 29999): a line protocol, one reply line per command.

use std::io::{BufRead, BufReader, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

/// Why a dashboard exchange failed.
#[derive(Debug, thiserror::Error)]
pub enum DashboardError {
    /// Connecting or talking failed.
    #[error("dashboard at {addr}: {source}")]
    Io {
        /// Server address.
        addr: SocketAddr,
        /// Cause.
        source: std::io::Error,
    },
    /// The server answered, but not what the command needs.
    #[error("dashboard `{command}` answered {reply:?}")]
    Refused {
        /// Command sent.
        command: String,
        /// Reply line.
        reply: String,
    },
}

/// A dashboard connection.
pub struct DashboardClient {
    addr: SocketAddr,
    writer: TcpStream,
    reader: BufReader<TcpStream>,
}

impl DashboardClient {
    /// Connects and reads the welcome line.
    pub fn connect(addr: SocketAddr, timeout: Duration) -> Result<Self, DashboardError> {
        let io = |source| DashboardError::Io { addr, source };
        let s = TcpStream::connect_timeout(&addr, timeout).map_err(io)?;
        s.set_read_timeout(Some(timeout)).map_err(io)?;
        s.set_nodelay(true).map_err(io)?;
        let mut reader = BufReader::new(s.try_clone().map_err(io)?);
        let mut welcome = String::new();
        reader.read_line(&mut welcome).map_err(io)?;
        if !welcome.starts_with("Connected: Universal Robots Dashboard Server") {
            return Err(DashboardError::Refused {
                command: "(welcome)".into(),
                reply: welcome.trim().into(),
            });
        }
        Ok(Self {
            addr,
            writer: s,
            reader,
        })
    }

    /// Sends one command and returns the reply line.
    pub fn command(&mut self, cmd: &str) -> Result<String, DashboardError> {
        let addr = self.addr;
        let io = |source| DashboardError::Io { addr, source };
        self.writer
            .write_all(format!("{cmd}\n").as_bytes())
            .map_err(io)?;
        let mut line = String::new();
        if self.reader.read_line(&mut line).map_err(io)? == 0 {
            return Err(io(std::io::Error::new(
                std::io::ErrorKind::UnexpectedEof,
                "connection closed",
            )));
        }
        Ok(line.trim_end().to_string())
    }

    fn expect(&mut self, cmd: &str, ok: impl Fn(&str) -> bool) -> Result<String, DashboardError> {
        let reply = self.command(cmd)?;
        if ok(&reply) {
            Ok(reply)
        } else {
            Err(DashboardError::Refused {
                command: cmd.into(),
                reply,
            })
        }
    }

    /// `power on`.
    pub fn power_on(&mut self) -> Result<(), DashboardError> {
        self.expect("power on", |r| r == "Powering on").map(drop)
    }

    /// `brake release`.
    pub fn brake_release(&mut self) -> Result<(), DashboardError> {
        self.expect("brake release", |r| r == "Brake releasing")
            .map(drop)
    }

    /// `play`.
    pub fn play(&mut self) -> Result<(), DashboardError> {
        self.expect("play", |r| r == "Starting program").map(drop)
    }

    /// `stop`.
    pub fn stop(&mut self) -> Result<(), DashboardError> {
        self.expect("stop", |r| r == "Stopped").map(drop)
    }

    /// `unlock protective stop` (the controller refuses within 5 s of the stop).
    pub fn unlock_protective_stop(&mut self) -> Result<(), DashboardError> {
        self.expect("unlock protective stop", |r| {
            r == "Protective stop releasing"
        })
        .map(drop)
    }

    /// `robotmode`, e.g. `RUNNING`.
    pub fn robot_mode(&mut self) -> Result<String, DashboardError> {
        let r = self.expect("robotmode", |r| r.starts_with("Robotmode: "))?;
        Ok(r["Robotmode: ".len()..].to_string())
    }

    /// `safetystatus`, e.g. `NORMAL` or `PROTECTIVE_STOP`.
    pub fn safety_status(&mut self) -> Result<String, DashboardError> {
        let r = self.expect("safetystatus", |r| r.starts_with("Safetystatus: "))?;
        Ok(r["Safetystatus: ".len()..].to_string())
    }

    /// `is in remote control` (PolyScope 5.6+; required for external control).
    pub fn is_in_remote_control(&mut self) -> Result<bool, DashboardError> {
        Ok(self.command("is in remote control")?.contains("true"))
    }
}
