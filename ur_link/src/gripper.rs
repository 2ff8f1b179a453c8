//! Client of the Robotiq gripper socket (URCap, port 63352): `SET`/`GET` lines, `ack` replies.

use std::io::{BufRead, BufReader, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

/// Why a gripper exchange failed.
#[derive(Debug, thiserror::Error)]
pub enum GripperError {
    /// Connecting or talking failed.
    #[error("gripper socket at {addr}: {source}")]
    Io {
        /// Server address.
        addr: SocketAddr,
        /// Cause.
        source: std::io::Error,
    },
    /// An unexpected reply.
    #[error("gripper `{command}` answered {reply:?}")]
    Refused {
        /// Command sent.
        command: String,
        /// Reply.
        reply: String,
    },
    /// Activation did not finish.
    #[error("gripper not activated after {0:?}")]
    ActivationTimeout(Duration),
}

/// A Robotiq gripper connection.
pub struct GripperClient {
    addr: SocketAddr,
    writer: TcpStream,
    reader: BufReader<TcpStream>,
}

impl GripperClient {
    /// Connects.
    pub fn connect(addr: SocketAddr, timeout: Duration) -> Result<Self, GripperError> {
        let io = |source| GripperError::Io { addr, source };
        let s = TcpStream::connect_timeout(&addr, timeout).map_err(io)?;
        s.set_read_timeout(Some(timeout)).map_err(io)?;
        s.set_nodelay(true).map_err(io)?;
        Ok(Self {
            addr,
            reader: BufReader::new(s.try_clone().map_err(io)?),
            writer: s,
        })
    }

    fn exchange(&mut self, cmd: &str) -> Result<String, GripperError> {
        let addr = self.addr;
        let io = |source| GripperError::Io { addr, source };
        self.writer
            .write_all(format!("{cmd}\n").as_bytes())
            .map_err(io)?;
        let mut line = String::new();
        self.reader.read_line(&mut line).map_err(io)?;
        Ok(line.trim_end().to_string())
    }

    fn set(&mut self, cmd: &str) -> Result<(), GripperError> {
        let reply = self.exchange(cmd)?;
        if reply == "ack" {
            Ok(())
        } else {
            Err(GripperError::Refused {
                command: cmd.into(),
                reply,
            })
        }
    }

    fn get(&mut self, var: &str) -> Result<u32, GripperError> {
        let cmd = format!("GET {var}");
        let reply = self.exchange(&cmd)?;
        reply
            .strip_prefix(var)
            .and_then(|v| v.trim().parse().ok())
            .ok_or(GripperError::Refused {
                command: cmd,
                reply,
            })
    }

    /// Activates the gripper and waits until it reports ready (`STA 3`).
    pub fn activate(&mut self, timeout: Duration) -> Result<(), GripperError> {
        self.set("SET ACT 1")?;
        let until = Instant::now() + timeout;
        while Instant::now() < until {
            if self.get("STA")? == 3 {
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        Err(GripperError::ActivationTimeout(timeout))
    }

    /// Moves to `position` (0 open – 255 closed) with `speed` and `force` (0–255).
    pub fn go_to(&mut self, position: u8, speed: u8, force: u8) -> Result<(), GripperError> {
        self.set(&format!("SET POS {position} SPE {speed} FOR {force} GTO 1"))
    }

    /// Current position (0–255).
    pub fn position(&mut self) -> Result<u8, GripperError> {
        Ok(self.get("POS")?.min(255) as u8)
    }
}
