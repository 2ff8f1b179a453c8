//! A blocking RTDE client (`docs/ur_link.md` §2): handshake `V → v → O → I → S`, TCP_NODELAY, every package
//! read in order. After set-up, [`RtdeClient::receive`] and [`RtdeClient::send`] work in
//! preallocated buffers (no allocation per package).

use std::io::Write;
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

use super::codec::{
    ClientPackage, ControllerPackage, FrameReader, PROTOCOL_V1, PROTOCOL_V2, Recipe, RtdeError,
    UrVersion, resolve_types,
};
use super::types::Value;

/// An RTDE connection.
pub struct RtdeClient {
    read_timeout: Duration,
    stream: TcpStream,
    reader: FrameReader,
    version: u16,
    outputs: Option<Recipe>,
    inputs: Vec<Recipe>,
    out_values: Vec<Value>,
    send_buf: Vec<u8>,
    /// Text messages received (logged, not returned).
    pub text_messages: u64,
    /// Output packages skipped because a newer one was already buffered (the reader lagged).
    pub skipped_packages: u64,
}

impl RtdeClient {
    /// Connects with a connect timeout; `read_timeout` bounds every later read.
    pub fn connect(
        addr: SocketAddr,
        connect_timeout: Duration,
        read_timeout: Duration,
    ) -> Result<Self, RtdeError> {
        let stream = TcpStream::connect_timeout(&addr, connect_timeout)
            .map_err(|e| RtdeError::Io(format!("cannot connect to RTDE at {addr}: {e}")))?;
        stream.set_nodelay(true)?;
        stream.set_read_timeout(Some(read_timeout))?;
        Ok(Self {
            read_timeout,
            stream,
            reader: FrameReader::new(),
            version: PROTOCOL_V2,
            outputs: None,
            inputs: Vec::new(),
            out_values: Vec::new(),
            send_buf: vec![0u8; super::codec::MAX_PACKAGE],
            text_messages: 0,
            skipped_packages: 0,
        })
    }

    /// Sets how long a read may wait (one `setsockopt`, only when it changes).
    pub fn set_read_timeout(&mut self, timeout: Duration) -> Result<(), RtdeError> {
        if timeout != self.read_timeout {
            self.stream
                .set_read_timeout(Some(timeout.max(Duration::from_micros(1))))?;
            self.read_timeout = timeout;
        }
        Ok(())
    }

    /// Negotiated protocol version.
    pub fn version(&self) -> u16 {
        self.version
    }

    /// Sends a request and returns the reply package (text messages in between are counted).
    fn request(&mut self, p: ClientPackage) -> Result<ControllerPackage, RtdeError> {
        let mut buf = Vec::new();
        p.encode(self.version, &mut buf)?;
        self.stream.write_all(&buf)?;
        loop {
            let (t, payload) = self.reader.read_package(&mut self.stream)?;
            match ControllerPackage::decode(t, payload, self.version)? {
                ControllerPackage::Text(m) => {
                    self.text_messages += 1;
                    tracing::info!("controller: {}", m.message);
                }
                // Data of an earlier recipe may still be in flight (after a pause).
                ControllerPackage::Data { .. } => {}
                reply => return Ok(reply),
            }
        }
    }

    /// Negotiates protocol v2, falling back to v1.
    pub fn negotiate(&mut self) -> Result<u16, RtdeError> {
        for v in [PROTOCOL_V2, PROTOCOL_V1] {
            match self.request(ClientPackage::RequestProtocolVersion(v))? {
                ControllerPackage::ProtocolVersionAccepted(true) => {
                    self.version = v;
                    return Ok(v);
                }
                ControllerPackage::ProtocolVersionAccepted(false) => {}
                other => return Err(unexpected('V', &other)),
            }
        }
        Err(RtdeError::Refused('V'))
    }

    /// Asks the controller's software version.
    pub fn controller_version(&mut self) -> Result<UrVersion, RtdeError> {
        match self.request(ClientPackage::GetUrcontrolVersion)? {
            ControllerPackage::UrcontrolVersion(v) => Ok(v),
            other => Err(unexpected('v', &other)),
        }
    }

    /// Sets up the output recipe at `frequency` Hz.
    pub fn setup_outputs(&mut self, names: &[&str], frequency: f64) -> Result<&Recipe, RtdeError> {
        if !(frequency.is_finite() && (1.0..=500.0).contains(&frequency)) {
            return Err(RtdeError::BadFrequency(frequency));
        }
        let names: Vec<String> = names.iter().map(|s| s.to_string()).collect();
        let frequency = (self.version >= PROTOCOL_V2).then_some(frequency);
        match self.request(ClientPackage::SetupOutputs {
            frequency,
            names: names.clone(),
        })? {
            ControllerPackage::SetupOutputsReply { recipe_id, types } => {
                let types = resolve_types(&names, &types)?;
                self.out_values = types.iter().map(|t| t.zero()).collect();
                self.outputs = Some(Recipe::new(recipe_id.unwrap_or(1), names, types));
                Ok(self.outputs.as_ref().expect("just set"))
            }
            other => Err(unexpected('O', &other)),
        }
    }

    /// Sets up an input recipe; returns its id.
    pub fn setup_inputs(&mut self, names: &[&str]) -> Result<u8, RtdeError> {
        let names: Vec<String> = names.iter().map(|s| s.to_string()).collect();
        match self.request(ClientPackage::SetupInputs {
            names: names.clone(),
        })? {
            ControllerPackage::SetupInputsReply { recipe_id, types } => {
                let types = resolve_types(&names, &types)?;
                let id = recipe_id.unwrap_or(1);
                self.inputs.push(Recipe::new(id, names, types));
                Ok(id)
            }
            other => Err(unexpected('I', &other)),
        }
    }

    /// Starts the output stream.
    pub fn start(&mut self) -> Result<(), RtdeError> {
        match self.request(ClientPackage::Start)? {
            ControllerPackage::StartAccepted(true) => Ok(()),
            ControllerPackage::StartAccepted(false) => Err(RtdeError::Refused('S')),
            other => Err(unexpected('S', &other)),
        }
    }

    /// Pauses the output stream.
    pub fn pause(&mut self) -> Result<(), RtdeError> {
        match self.request(ClientPackage::Pause)? {
            ControllerPackage::PauseAccepted(true) => Ok(()),
            ControllerPackage::PauseAccepted(false) => Err(RtdeError::Refused('P')),
            other => Err(unexpected('P', &other)),
        }
    }

    /// Blocks for the next output data package and returns its values (no allocation). When the
    /// caller fell behind and several packages are buffered, the newest is returned and the
    /// others are counted in `skipped_packages`: the servo then sees the timestamp jump, counts
    /// the missed cycles and advances one step, instead of replaying the backlog in a burst.
    pub fn receive(&mut self) -> Result<&[Value], RtdeError> {
        let Some(recipe) = self.outputs.as_ref() else {
            return Err(RtdeError::UnknownRecipe(0));
        };
        loop {
            let (t, payload, skipped) = self.reader.read_newest(&mut self.stream, b'U')?;
            self.skipped_packages += skipped;
            match t {
                b'U' => {
                    let values = if self.version >= PROTOCOL_V2 {
                        match payload.split_first() {
                            Some((&id, rest)) if id == recipe.id => rest,
                            Some((&id, _)) => return Err(RtdeError::UnknownRecipe(id)),
                            None => return Err(RtdeError::Truncated { need: 1, have: 0 }),
                        }
                    } else {
                        payload
                    };
                    recipe.decode_values(values, &mut self.out_values)?;
                    return Ok(&self.out_values);
                }
                b'M' => self.text_messages += 1,
                other => {
                    return Err(RtdeError::Unexpected {
                        expected: 'U',
                        got: other as char,
                    });
                }
            }
        }
    }

    /// Sends an input data package of recipe `id` (no allocation).
    pub fn send(&mut self, id: u8, values: &[Value]) -> Result<(), RtdeError> {
        let recipe = self
            .inputs
            .iter()
            .find(|r| r.id == id)
            .ok_or(RtdeError::UnknownRecipe(id))?;
        let n = recipe.encode(self.version, values, &mut self.send_buf)?;
        self.stream.write_all(&self.send_buf[..n])?;
        Ok(())
    }
}

fn unexpected(expected: char, got: &ControllerPackage) -> RtdeError {
    let c = match got {
        ControllerPackage::ProtocolVersionAccepted(_) => 'V',
        ControllerPackage::UrcontrolVersion(_) => 'v',
        ControllerPackage::Text(_) => 'M',
        ControllerPackage::SetupOutputsReply { .. } => 'O',
        ControllerPackage::SetupInputsReply { .. } => 'I',
        ControllerPackage::StartAccepted(_) => 'S',
        ControllerPackage::PauseAccepted(_) => 'P',
        ControllerPackage::Data { .. } => 'U',
    };
    RtdeError::Unexpected { expected, got: c }
}
