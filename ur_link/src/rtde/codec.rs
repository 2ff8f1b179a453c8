//! RTDE framing and packages (`docs/ur_link.md` §2): `u16 size (incl. header) | u8 type | payload`,
//! big-endian, protocol v2 with the v1 layouts where they differ.
//!
//! Handshake packages are decoded into owned values (they happen once). Data packages are encoded
//! and decoded through a [`Recipe`] into caller-provided buffers, so the 500 Hz path allocates
//! nothing.

use std::io::Read;

use super::types::{RtdeType, Value};

/// Header bytes of every package.
pub const HEADER_LEN: usize = 3;
/// Largest package the size field allows.
pub const MAX_PACKAGE: usize = u16::MAX as usize;
/// UR's limit on the comma-separated names of one recipe, bytes.
pub const MAX_RECIPE_NAMES: usize = 2048;
/// The protocol version we speak.
pub const PROTOCOL_V2: u16 = 2;
/// The fallback.
pub const PROTOCOL_V1: u16 = 1;

/// Package types.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum PackageType {
    /// `V`.
    RequestProtocolVersion = b'V',
    /// `v`.
    GetUrcontrolVersion = b'v',
    /// `M`.
    TextMessage = b'M',
    /// `U`.
    DataPackage = b'U',
    /// `O`.
    SetupOutputs = b'O',
    /// `I`.
    SetupInputs = b'I',
    /// `S`.
    Start = b'S',
    /// `P`.
    Pause = b'P',
}

impl PackageType {
    /// From the type byte.
    pub fn from_u8(b: u8) -> Option<Self> {
        Some(match b {
            b'V' => Self::RequestProtocolVersion,
            b'v' => Self::GetUrcontrolVersion,
            b'M' => Self::TextMessage,
            b'U' => Self::DataPackage,
            b'O' => Self::SetupOutputs,
            b'I' => Self::SetupInputs,
            b'S' => Self::Start,
            b'P' => Self::Pause,
            _ => return None,
        })
    }

    /// The type character.
    pub fn char(self) -> char {
        self as u8 as char
    }
}

/// Why bytes are not a valid RTDE exchange.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RtdeError {
    /// Fewer bytes than the package needs.
    #[error("package truncated: {need} bytes needed, {have} present")]
    Truncated {
        /// Bytes needed.
        need: usize,
        /// Bytes present.
        have: usize,
    },
    /// The size field is below the header length.
    #[error("package size field {size} is smaller than the 3-byte header")]
    SizeTooSmall {
        /// The size field.
        size: usize,
    },
    /// Unknown type byte (the frame was skipped).
    #[error("unknown package type {0:#04x}")]
    UnknownType(u8),
    /// The payload has the wrong length for its type.
    #[error("'{ptype}' payload is {got} bytes, expected {expected}")]
    PayloadSize {
        /// Package type.
        ptype: char,
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// The package does not fit the buffer.
    #[error("package of {size} bytes does not fit the {max}-byte buffer")]
    Oversized {
        /// Size.
        size: usize,
        /// Buffer.
        max: usize,
    },
    /// Recipe names longer than UR's limit.
    #[error("recipe names take {bytes} bytes, over the controller's limit of 2048")]
    RecipeTooLong {
        /// Length.
        bytes: usize,
    },
    /// Text that is not UTF-8.
    #[error("'{0}' package text is not UTF-8")]
    NotUtf8(char),
    /// A setup reply named a type we do not know.
    #[error("unknown RTDE type name {0:?}")]
    UnknownTypeName(String),
    /// The controller does not know some fields.
    #[error("field(s) not found by the controller: {0} (check the names against the RTDE guide)")]
    NotFound(String),
    /// Input fields owned by another connection.
    #[error(
        "input field(s) in use by another RTDE client: {0} (is another program controlling the robot?)"
    )]
    InUse(String),
    /// A data package for a recipe that was not set up.
    #[error("data package for recipe {0}, which was never set up")]
    UnknownRecipe(u8),
    /// Output frequency out of range.
    #[error("output frequency {0} Hz is outside 1–500 Hz")]
    BadFrequency(f64),
    /// A value does not match the recipe's type.
    #[error("value {index} has type {got:?}, the recipe expects {expected:?}")]
    TypeMismatch {
        /// Position in the recipe.
        index: usize,
        /// Expected type.
        expected: RtdeType,
        /// Given type.
        got: RtdeType,
    },
    /// The peer closed the connection.
    #[error("connection closed by the peer")]
    Closed,
    /// Nothing arrived within the socket's read timeout.
    #[error("no data within the read timeout")]
    Timeout,
    /// An I/O error.
    #[error("i/o error: {0}")]
    Io(String),
    /// A reply that does not answer the request.
    #[error("unexpected '{got}' package while waiting for '{expected}'")]
    Unexpected {
        /// Awaited type.
        expected: char,
        /// Received type.
        got: char,
    },
    /// The controller refused (protocol version, start, pause).
    #[error("controller refused '{0}'")]
    Refused(char),
}

impl From<std::io::Error> for RtdeError {
    fn from(e: std::io::Error) -> Self {
        match e.kind() {
            std::io::ErrorKind::UnexpectedEof
            | std::io::ErrorKind::ConnectionReset
            | std::io::ErrorKind::ConnectionAborted
            | std::io::ErrorKind::BrokenPipe => RtdeError::Closed,
            std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut => RtdeError::Timeout,
            _ => RtdeError::Io(e.to_string()),
        }
    }
}

/// Text message (`M`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TextMessage {
    /// Text.
    pub message: String,
    /// Source (v2 only).
    pub source: String,
    /// Level: 0 exception, 1 error, 2 warning, 3 info.
    pub level: u8,
}

/// Controller software version (`v` reply).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UrVersion {
    /// Major (5 for e-Series).
    pub major: u32,
    /// Minor.
    pub minor: u32,
    /// Bugfix.
    pub bugfix: u32,
    /// Build.
    pub build: u32,
}

/// Packages a client sends.
#[derive(Debug, Clone, PartialEq)]
pub enum ClientPackage {
    /// `V` with the requested version.
    RequestProtocolVersion(u16),
    /// `v`.
    GetUrcontrolVersion,
    /// `M`.
    Text(TextMessage),
    /// `O`: frequency (v2) and field names.
    SetupOutputs {
        /// Hz; `None` in protocol v1.
        frequency: Option<f64>,
        /// Field names.
        names: Vec<String>,
    },
    /// `I`: field names.
    SetupInputs {
        /// Field names.
        names: Vec<String>,
    },
    /// `S`.
    Start,
    /// `P`.
    Pause,
    /// `U`: recipe id (v2) and raw values.
    Data {
        /// Input recipe id; `None` in v1.
        recipe_id: Option<u8>,
        /// Packed values.
        payload: Vec<u8>,
    },
}

/// Packages a controller sends.
#[derive(Debug, Clone, PartialEq)]
pub enum ControllerPackage {
    /// `V` reply.
    ProtocolVersionAccepted(bool),
    /// `v` reply.
    UrcontrolVersion(UrVersion),
    /// `M`.
    Text(TextMessage),
    /// `O` reply: recipe id (v2) and one type name (or `NOT_FOUND`) per field.
    SetupOutputsReply {
        /// Recipe id; `None` in v1.
        recipe_id: Option<u8>,
        /// Type names.
        types: Vec<String>,
    },
    /// `I` reply: recipe id (v2) and one type name (or `NOT_FOUND`, `IN_USE`) per field.
    SetupInputsReply {
        /// Recipe id; `None` in v1.
        recipe_id: Option<u8>,
        /// Type names.
        types: Vec<String>,
    },
    /// `S` reply.
    StartAccepted(bool),
    /// `P` reply.
    PauseAccepted(bool),
    /// `U`.
    Data {
        /// Output recipe id; `None` in v1.
        recipe_id: Option<u8>,
        /// Packed values.
        payload: Vec<u8>,
    },
}

/// Splits one package off the front of `bytes`: its type and payload, and its total length.
pub fn split_package(bytes: &[u8]) -> Result<(u8, &[u8], usize), RtdeError> {
    if bytes.len() < HEADER_LEN {
        return Err(RtdeError::Truncated {
            need: HEADER_LEN,
            have: bytes.len(),
        });
    }
    let size = u16::from_be_bytes([bytes[0], bytes[1]]) as usize;
    if size < HEADER_LEN {
        return Err(RtdeError::SizeTooSmall { size });
    }
    if bytes.len() < size {
        return Err(RtdeError::Truncated {
            need: size,
            have: bytes.len(),
        });
    }
    Ok((bytes[2], &bytes[HEADER_LEN..size], size))
}

/// Appends a package to `out`.
fn frame(out: &mut Vec<u8>, ptype: PackageType, payload: &[u8]) -> Result<(), RtdeError> {
    let size = HEADER_LEN + payload.len();
    if size > MAX_PACKAGE {
        return Err(RtdeError::Oversized {
            size,
            max: MAX_PACKAGE,
        });
    }
    out.extend_from_slice(&(size as u16).to_be_bytes());
    out.push(ptype as u8);
    out.extend_from_slice(payload);
    Ok(())
}

fn names_payload(names: &[String]) -> Result<Vec<u8>, RtdeError> {
    let joined = names.join(",");
    if joined.len() > MAX_RECIPE_NAMES {
        return Err(RtdeError::RecipeTooLong {
            bytes: joined.len(),
        });
    }
    Ok(joined.into_bytes())
}

fn parse_names(ptype: char, b: &[u8]) -> Result<Vec<String>, RtdeError> {
    let s = std::str::from_utf8(b).map_err(|_| RtdeError::NotUtf8(ptype))?;
    // ur_rtde sends a trailing comma; empty entries are not names.
    Ok(s.split(',')
        .map(str::trim)
        .filter(|n| !n.is_empty())
        .map(String::from)
        .collect())
}

fn text_payload(t: &TextMessage, version: u16) -> Vec<u8> {
    let mut p = Vec::new();
    if version >= PROTOCOL_V2 {
        let m = &t.message.as_bytes()[..t.message.len().min(255)];
        let s = &t.source.as_bytes()[..t.source.len().min(255)];
        p.push(m.len() as u8);
        p.extend_from_slice(m);
        p.push(s.len() as u8);
        p.extend_from_slice(s);
        p.push(t.level);
    } else {
        p.push(t.level);
        p.extend_from_slice(t.message.as_bytes());
    }
    p
}

fn parse_text(b: &[u8], version: u16) -> Result<TextMessage, RtdeError> {
    let text = |b: &[u8]| String::from_utf8(b.to_vec()).map_err(|_| RtdeError::NotUtf8('M'));
    if version >= PROTOCOL_V2 {
        let need = |n: usize| {
            if b.len() < n {
                Err(RtdeError::Truncated {
                    need: n,
                    have: b.len(),
                })
            } else {
                Ok(())
            }
        };
        need(1)?;
        let ml = b[0] as usize;
        need(1 + ml + 1)?;
        let sl = b[1 + ml] as usize;
        need(1 + ml + 1 + sl + 1)?;
        if b.len() != ml + sl + 3 {
            return Err(RtdeError::PayloadSize {
                ptype: 'M',
                expected: ml + sl + 3,
                got: b.len(),
            });
        }
        Ok(TextMessage {
            message: text(&b[1..1 + ml])?,
            source: text(&b[2 + ml..2 + ml + sl])?,
            level: b[2 + ml + sl],
        })
    } else {
        if b.is_empty() {
            return Err(RtdeError::Truncated { need: 1, have: 0 });
        }
        Ok(TextMessage {
            message: text(&b[1..])?,
            source: String::new(),
            level: b[0],
        })
    }
}

/// A data package's recipe id (v2 only) and its packed values, copied out.
fn split_data(b: &[u8], version: u16) -> Result<(Option<u8>, Vec<u8>), RtdeError> {
    if version >= PROTOCOL_V2 {
        match b.split_first() {
            Some((&id, rest)) => Ok((Some(id), rest.to_vec())),
            None => Err(RtdeError::Truncated { need: 1, have: 0 }),
        }
    } else {
        Ok((None, b.to_vec()))
    }
}

fn exact(ptype: char, b: &[u8], n: usize) -> Result<(), RtdeError> {
    if b.len() == n {
        Ok(())
    } else {
        Err(RtdeError::PayloadSize {
            ptype,
            expected: n,
            got: b.len(),
        })
    }
}

impl ClientPackage {
    /// Appends the encoded package to `out`.
    pub fn encode(&self, version: u16, out: &mut Vec<u8>) -> Result<(), RtdeError> {
        use PackageType as T;
        match self {
            Self::RequestProtocolVersion(v) => {
                frame(out, T::RequestProtocolVersion, &v.to_be_bytes())
            }
            Self::GetUrcontrolVersion => frame(out, T::GetUrcontrolVersion, &[]),
            Self::Text(t) => frame(out, T::TextMessage, &text_payload(t, version)),
            Self::SetupOutputs { frequency, names } => {
                let mut p = Vec::new();
                if version >= PROTOCOL_V2 {
                    p.extend_from_slice(&frequency.unwrap_or(500.0).to_be_bytes());
                }
                p.extend_from_slice(&names_payload(names)?);
                frame(out, T::SetupOutputs, &p)
            }
            Self::SetupInputs { names } => frame(out, T::SetupInputs, &names_payload(names)?),
            Self::Start => frame(out, T::Start, &[]),
            Self::Pause => frame(out, T::Pause, &[]),
            Self::Data { recipe_id, payload } => {
                let mut p = Vec::with_capacity(payload.len() + 1);
                if version >= PROTOCOL_V2 {
                    p.push(recipe_id.unwrap_or(1));
                }
                p.extend_from_slice(payload);
                frame(out, T::DataPackage, &p)
            }
        }
    }

    /// Decodes one package (type byte and payload from [`split_package`]).
    pub fn decode(ptype: u8, b: &[u8], version: u16) -> Result<Self, RtdeError> {
        use PackageType as T;
        let t = PackageType::from_u8(ptype).ok_or(RtdeError::UnknownType(ptype))?;
        Ok(match t {
            T::RequestProtocolVersion => {
                exact('V', b, 2)?;
                Self::RequestProtocolVersion(u16::from_be_bytes([b[0], b[1]]))
            }
            T::GetUrcontrolVersion => {
                exact('v', b, 0)?;
                Self::GetUrcontrolVersion
            }
            T::TextMessage => Self::Text(parse_text(b, version)?),
            T::SetupOutputs => {
                let (frequency, names) = if version >= PROTOCOL_V2 {
                    if b.len() < 8 {
                        return Err(RtdeError::Truncated {
                            need: 8,
                            have: b.len(),
                        });
                    }
                    (
                        Some(f64::from_be_bytes(b[..8].try_into().expect("8 bytes"))),
                        &b[8..],
                    )
                } else {
                    (None, b)
                };
                if names.len() > MAX_RECIPE_NAMES {
                    return Err(RtdeError::RecipeTooLong { bytes: names.len() });
                }
                Self::SetupOutputs {
                    frequency,
                    names: parse_names('O', names)?,
                }
            }
            T::SetupInputs => {
                if b.len() > MAX_RECIPE_NAMES {
                    return Err(RtdeError::RecipeTooLong { bytes: b.len() });
                }
                Self::SetupInputs {
                    names: parse_names('I', b)?,
                }
            }
            T::Start => {
                exact('S', b, 0)?;
                Self::Start
            }
            T::Pause => {
                exact('P', b, 0)?;
                Self::Pause
            }
            T::DataPackage => {
                let (recipe_id, payload) = split_data(b, version)?;
                Self::Data { recipe_id, payload }
            }
        })
    }
}

impl ControllerPackage {
    /// Appends the encoded package to `out`.
    pub fn encode(&self, version: u16, out: &mut Vec<u8>) -> Result<(), RtdeError> {
        use PackageType as T;
        let v2 = version >= PROTOCOL_V2;
        let with_id = |id: &Option<u8>, rest: &[u8]| {
            let mut p = Vec::with_capacity(rest.len() + 1);
            if v2 {
                p.push(id.unwrap_or(0));
            }
            p.extend_from_slice(rest);
            p
        };
        match self {
            Self::ProtocolVersionAccepted(ok) => {
                frame(out, T::RequestProtocolVersion, &[*ok as u8])
            }
            Self::UrcontrolVersion(v) => {
                let mut p = Vec::with_capacity(16);
                for x in [v.major, v.minor, v.bugfix, v.build] {
                    p.extend_from_slice(&x.to_be_bytes());
                }
                frame(out, T::GetUrcontrolVersion, &p)
            }
            Self::Text(t) => frame(out, T::TextMessage, &text_payload(t, version)),
            Self::SetupOutputsReply { recipe_id, types } => frame(
                out,
                T::SetupOutputs,
                &with_id(recipe_id, types.join(",").as_bytes()),
            ),
            Self::SetupInputsReply { recipe_id, types } => frame(
                out,
                T::SetupInputs,
                &with_id(recipe_id, types.join(",").as_bytes()),
            ),
            Self::StartAccepted(ok) => frame(out, T::Start, &[*ok as u8]),
            Self::PauseAccepted(ok) => frame(out, T::Pause, &[*ok as u8]),
            Self::Data { recipe_id, payload } => {
                frame(out, T::DataPackage, &with_id(recipe_id, payload))
            }
        }
    }

    /// Decodes one package (type byte and payload from [`split_package`]).
    pub fn decode(ptype: u8, b: &[u8], version: u16) -> Result<Self, RtdeError> {
        use PackageType as T;
        let v2 = version >= PROTOCOL_V2;
        let t = PackageType::from_u8(ptype).ok_or(RtdeError::UnknownType(ptype))?;
        let split_id = |c: char, b: &[u8]| -> Result<(Option<u8>, Vec<String>), RtdeError> {
            if v2 {
                if b.is_empty() {
                    return Err(RtdeError::Truncated { need: 1, have: 0 });
                }
                Ok((Some(b[0]), parse_names(c, &b[1..])?))
            } else {
                Ok((None, parse_names(c, b)?))
            }
        };
        Ok(match t {
            T::RequestProtocolVersion => {
                exact('V', b, 1)?;
                Self::ProtocolVersionAccepted(b[0] != 0)
            }
            T::GetUrcontrolVersion => {
                exact('v', b, 16)?;
                let u =
                    |k: usize| u32::from_be_bytes(b[4 * k..4 * k + 4].try_into().expect("4 bytes"));
                Self::UrcontrolVersion(UrVersion {
                    major: u(0),
                    minor: u(1),
                    bugfix: u(2),
                    build: u(3),
                })
            }
            T::TextMessage => Self::Text(parse_text(b, version)?),
            T::SetupOutputs => {
                let (recipe_id, types) = split_id('O', b)?;
                Self::SetupOutputsReply { recipe_id, types }
            }
            T::SetupInputs => {
                let (recipe_id, types) = split_id('I', b)?;
                Self::SetupInputsReply { recipe_id, types }
            }
            T::Start => {
                exact('S', b, 1)?;
                Self::StartAccepted(b[0] != 0)
            }
            T::Pause => {
                exact('P', b, 1)?;
                Self::PauseAccepted(b[0] != 0)
            }
            T::DataPackage => {
                let (recipe_id, payload) = split_data(b, version)?;
                Self::Data { recipe_id, payload }
            }
        })
    }
}

/// Turns a setup reply's type names into types, surfacing `NOT_FOUND` and `IN_USE` by name.
pub fn resolve_types(names: &[String], types: &[String]) -> Result<Vec<RtdeType>, RtdeError> {
    let pick = |tag: &str| -> Vec<String> {
        names
            .iter()
            .zip(types)
            .filter(|(_, t)| t.as_str() == tag)
            .map(|(n, _)| n.clone())
            .collect()
    };
    let in_use = pick("IN_USE");
    if !in_use.is_empty() {
        return Err(RtdeError::InUse(in_use.join(", ")));
    }
    let not_found = pick("NOT_FOUND");
    if !not_found.is_empty() {
        return Err(RtdeError::NotFound(not_found.join(", ")));
    }
    if types.len() != names.len() {
        return Err(RtdeError::PayloadSize {
            ptype: 'O',
            expected: names.len(),
            got: types.len(),
        });
    }
    types
        .iter()
        .map(|t| RtdeType::from_name(t).ok_or_else(|| RtdeError::UnknownTypeName(t.clone())))
        .collect()
}

/// A set-up recipe: what each data package of it carries, in order.
#[derive(Debug, Clone, PartialEq)]
pub struct Recipe {
    /// Recipe id (v2).
    pub id: u8,
    /// Field names.
    pub names: Vec<String>,
    /// Field types.
    pub types: Vec<RtdeType>,
    /// Packed size of the values, bytes.
    pub values_len: usize,
}

impl Recipe {
    /// A recipe of `names` with `types`.
    pub fn new(id: u8, names: Vec<String>, types: Vec<RtdeType>) -> Self {
        let values_len = types.iter().map(|t| t.size()).sum();
        Self {
            id,
            names,
            types,
            values_len,
        }
    }

    /// Position of a field.
    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }

    /// Length of a whole data package of this recipe, bytes.
    pub fn package_len(&self, version: u16) -> usize {
        HEADER_LEN + (version >= PROTOCOL_V2) as usize + self.values_len
    }

    /// Writes a whole data package into `out`; returns its length. No allocation.
    pub fn encode(
        &self,
        version: u16,
        values: &[Value],
        out: &mut [u8],
    ) -> Result<usize, RtdeError> {
        let len = self.package_len(version);
        if len > MAX_PACKAGE {
            return Err(RtdeError::Oversized {
                size: len,
                max: MAX_PACKAGE,
            });
        }
        if out.len() < len {
            return Err(RtdeError::Oversized {
                size: len,
                max: out.len(),
            });
        }
        if values.len() != self.types.len() {
            return Err(RtdeError::PayloadSize {
                ptype: 'U',
                expected: self.types.len(),
                got: values.len(),
            });
        }
        out[..2].copy_from_slice(&(len as u16).to_be_bytes());
        out[2] = PackageType::DataPackage as u8;
        let mut at = HEADER_LEN;
        if version >= PROTOCOL_V2 {
            out[at] = self.id;
            at += 1;
        }
        for (index, (v, &t)) in values.iter().zip(&self.types).enumerate() {
            if v.rtde_type() != t {
                return Err(RtdeError::TypeMismatch {
                    index,
                    expected: t,
                    got: v.rtde_type(),
                });
            }
            v.write(&mut out[at..at + t.size()]);
            at += t.size();
        }
        Ok(len)
    }

    /// Decodes the values of a data package's payload (after the recipe id in v2) into `out`.
    /// No allocation.
    pub fn decode_values(&self, values: &[u8], out: &mut [Value]) -> Result<(), RtdeError> {
        if values.len() != self.values_len {
            return Err(RtdeError::PayloadSize {
                ptype: 'U',
                expected: self.values_len,
                got: values.len(),
            });
        }
        if out.len() < self.types.len() {
            return Err(RtdeError::PayloadSize {
                ptype: 'U',
                expected: self.types.len(),
                got: out.len(),
            });
        }
        let mut at = 0;
        for (slot, &t) in out.iter_mut().zip(&self.types) {
            *slot = Value::read(t, &values[at..at + t.size()]);
            at += t.size();
        }
        Ok(())
    }
}

/// Reads whole packages from a byte stream through a fixed buffer (allocated once).
pub struct FrameReader {
    buf: Box<[u8]>,
    start: usize,
    end: usize,
}

impl Default for FrameReader {
    fn default() -> Self {
        Self::new()
    }
}

impl FrameReader {
    /// A reader that holds any package the size field allows.
    pub fn new() -> Self {
        Self {
            buf: vec![0u8; 2 * MAX_PACKAGE].into_boxed_slice(),
            start: 0,
            end: 0,
        }
    }

    /// Bytes buffered but not yet returned as packages.
    pub fn buffered(&self) -> usize {
        self.end - self.start
    }

    /// Reads at least one package from `src`; when a backlog of whole packages is already
    /// buffered, returns the newest of type `want` and counts the older ones it skipped (so a
    /// reader that fell behind catches up in one step, never in a burst). No allocation.
    pub fn read_newest<R: Read>(
        &mut self,
        src: &mut R,
        want: u8,
    ) -> Result<(u8, &[u8], u64), RtdeError> {
        let (t, first) = self.read_range(src)?;
        let (mut t, mut range, mut skipped) = (t, first, 0u64);
        loop {
            let avail = &self.buf[self.start..self.end];
            match split_package(avail) {
                Ok((nt, _, size)) if nt == want && t == want => {
                    let s = self.start;
                    self.start += size;
                    skipped += 1;
                    t = nt;
                    range = s + HEADER_LEN..s + size;
                }
                _ => break,
            }
        }
        Ok((t, &self.buf[range], skipped))
    }

    /// Reads from `src` until one whole package is buffered, and returns it.
    pub fn read_package<R: Read>(&mut self, src: &mut R) -> Result<(u8, &[u8]), RtdeError> {
        let (t, range) = self.read_range(src)?;
        Ok((t, &self.buf[range]))
    }

    /// Like [`FrameReader::read_package`], returning where the payload lies in the buffer.
    fn read_range<R: Read>(
        &mut self,
        src: &mut R,
    ) -> Result<(u8, std::ops::Range<usize>), RtdeError> {
        loop {
            let avail = &self.buf[self.start..self.end];
            match split_package(avail) {
                Ok((t, _, size)) => {
                    let s = self.start;
                    self.start += size;
                    return Ok((t, s + HEADER_LEN..s + size));
                }
                Err(RtdeError::Truncated { .. }) => {}
                Err(e) => {
                    self.start = self.end;
                    return Err(e);
                }
            }
            if self.start > 0 {
                self.buf.copy_within(self.start..self.end, 0);
                self.end -= self.start;
                self.start = 0;
            }
            let n = src.read(&mut self.buf[self.end..])?;
            if n == 0 {
                return Err(RtdeError::Closed);
            }
            self.end += n;
        }
    }
}
