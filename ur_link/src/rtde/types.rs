//! RTDE data types and values (`docs/ur_link.md` §2): name, wire size, big-endian encoding.

/// An RTDE data type.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RtdeType {
    /// 1 byte, 0 or 1.
    Bool,
    /// 1 byte.
    Uint8,
    /// 4 bytes.
    Uint32,
    /// 8 bytes.
    Uint64,
    /// 4 bytes, signed.
    Int32,
    /// 8 bytes, IEEE 754.
    Double,
    /// 3 doubles.
    Vector3d,
    /// 6 doubles.
    Vector6d,
    /// 6 signed 32-bit integers.
    Vector6Int32,
    /// 6 unsigned 32-bit integers.
    Vector6Uint32,
}

impl RtdeType {
    /// Every type.
    pub const ALL: [RtdeType; 10] = [
        RtdeType::Bool,
        RtdeType::Uint8,
        RtdeType::Uint32,
        RtdeType::Uint64,
        RtdeType::Int32,
        RtdeType::Double,
        RtdeType::Vector3d,
        RtdeType::Vector6d,
        RtdeType::Vector6Int32,
        RtdeType::Vector6Uint32,
    ];

    /// Bytes on the wire.
    pub fn size(self) -> usize {
        match self {
            RtdeType::Bool | RtdeType::Uint8 => 1,
            RtdeType::Uint32 | RtdeType::Int32 => 4,
            RtdeType::Uint64 | RtdeType::Double => 8,
            RtdeType::Vector3d | RtdeType::Vector6Int32 | RtdeType::Vector6Uint32 => 24,
            RtdeType::Vector6d => 48,
        }
    }

    /// The name used in setup replies.
    pub fn name(self) -> &'static str {
        match self {
            RtdeType::Bool => "BOOL",
            RtdeType::Uint8 => "UINT8",
            RtdeType::Uint32 => "UINT32",
            RtdeType::Uint64 => "UINT64",
            RtdeType::Int32 => "INT32",
            RtdeType::Double => "DOUBLE",
            RtdeType::Vector3d => "VECTOR3D",
            RtdeType::Vector6d => "VECTOR6D",
            RtdeType::Vector6Int32 => "VECTOR6INT32",
            RtdeType::Vector6Uint32 => "VECTOR6UINT32",
        }
    }

    /// Parses a type name.
    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.name() == s)
    }

    /// The zero value of this type.
    pub fn zero(self) -> Value {
        match self {
            RtdeType::Bool => Value::Bool(false),
            RtdeType::Uint8 => Value::Uint8(0),
            RtdeType::Uint32 => Value::Uint32(0),
            RtdeType::Uint64 => Value::Uint64(0),
            RtdeType::Int32 => Value::Int32(0),
            RtdeType::Double => Value::Double(0.0),
            RtdeType::Vector3d => Value::Vector3d([0.0; 3]),
            RtdeType::Vector6d => Value::Vector6d([0.0; 6]),
            RtdeType::Vector6Int32 => Value::Vector6Int32([0; 6]),
            RtdeType::Vector6Uint32 => Value::Vector6Uint32([0; 6]),
        }
    }
}

/// A value of one RTDE field.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Value {
    /// BOOL.
    Bool(bool),
    /// UINT8.
    Uint8(u8),
    /// UINT32.
    Uint32(u32),
    /// UINT64.
    Uint64(u64),
    /// INT32.
    Int32(i32),
    /// DOUBLE.
    Double(f64),
    /// VECTOR3D.
    Vector3d([f64; 3]),
    /// VECTOR6D.
    Vector6d([f64; 6]),
    /// VECTOR6INT32.
    Vector6Int32([i32; 6]),
    /// VECTOR6UINT32.
    Vector6Uint32([u32; 6]),
}

impl Value {
    /// The value's type.
    pub fn rtde_type(&self) -> RtdeType {
        match self {
            Value::Bool(_) => RtdeType::Bool,
            Value::Uint8(_) => RtdeType::Uint8,
            Value::Uint32(_) => RtdeType::Uint32,
            Value::Uint64(_) => RtdeType::Uint64,
            Value::Int32(_) => RtdeType::Int32,
            Value::Double(_) => RtdeType::Double,
            Value::Vector3d(_) => RtdeType::Vector3d,
            Value::Vector6d(_) => RtdeType::Vector6d,
            Value::Vector6Int32(_) => RtdeType::Vector6Int32,
            Value::Vector6Uint32(_) => RtdeType::Vector6Uint32,
        }
    }

    /// Writes the value big-endian into `out` (exactly `rtde_type().size()` bytes).
    #[inline]
    pub fn write(&self, out: &mut [u8]) {
        match *self {
            Value::Bool(b) => out[0] = b as u8,
            Value::Uint8(v) => out[0] = v,
            Value::Uint32(v) => out[..4].copy_from_slice(&v.to_be_bytes()),
            Value::Uint64(v) => out[..8].copy_from_slice(&v.to_be_bytes()),
            Value::Int32(v) => out[..4].copy_from_slice(&v.to_be_bytes()),
            Value::Double(v) => out[..8].copy_from_slice(&v.to_be_bytes()),
            Value::Vector3d(v) => v
                .iter()
                .enumerate()
                .for_each(|(k, x)| out[8 * k..8 * k + 8].copy_from_slice(&x.to_be_bytes())),
            Value::Vector6d(v) => v
                .iter()
                .enumerate()
                .for_each(|(k, x)| out[8 * k..8 * k + 8].copy_from_slice(&x.to_be_bytes())),
            Value::Vector6Int32(v) => v
                .iter()
                .enumerate()
                .for_each(|(k, x)| out[4 * k..4 * k + 4].copy_from_slice(&x.to_be_bytes())),
            Value::Vector6Uint32(v) => v
                .iter()
                .enumerate()
                .for_each(|(k, x)| out[4 * k..4 * k + 4].copy_from_slice(&x.to_be_bytes())),
        }
    }

    /// Reads a value of type `t` from `b` (at least `t.size()` bytes).
    #[inline]
    pub fn read(t: RtdeType, b: &[u8]) -> Value {
        let f = |k: usize| f64::from_be_bytes(b[8 * k..8 * k + 8].try_into().expect("8 bytes"));
        let i = |k: usize| i32::from_be_bytes(b[4 * k..4 * k + 4].try_into().expect("4 bytes"));
        let u = |k: usize| u32::from_be_bytes(b[4 * k..4 * k + 4].try_into().expect("4 bytes"));
        match t {
            RtdeType::Bool => Value::Bool(b[0] != 0),
            RtdeType::Uint8 => Value::Uint8(b[0]),
            RtdeType::Uint32 => Value::Uint32(u(0)),
            RtdeType::Uint64 => {
                Value::Uint64(u64::from_be_bytes(b[..8].try_into().expect("8 bytes")))
            }
            RtdeType::Int32 => Value::Int32(i(0)),
            RtdeType::Double => Value::Double(f(0)),
            RtdeType::Vector3d => Value::Vector3d(std::array::from_fn(f)),
            RtdeType::Vector6d => Value::Vector6d(std::array::from_fn(f)),
            RtdeType::Vector6Int32 => Value::Vector6Int32(std::array::from_fn(i)),
            RtdeType::Vector6Uint32 => Value::Vector6Uint32(std::array::from_fn(u)),
        }
    }

    /// As a double, for DOUBLE (and integer types, converted).
    pub fn as_f64(&self) -> Option<f64> {
        match *self {
            Value::Double(v) => Some(v),
            Value::Int32(v) => Some(v as f64),
            Value::Uint32(v) => Some(v as f64),
            Value::Uint8(v) => Some(v as f64),
            Value::Uint64(v) => Some(v as f64),
            Value::Bool(v) => Some(v as u8 as f64),
            _ => None,
        }
    }

    /// As a 6-vector of doubles.
    pub fn as_vec6(&self) -> Option<[f64; 6]> {
        if let Value::Vector6d(v) = *self {
            Some(v)
        } else {
            None
        }
    }

    /// As a signed integer, for the integer types.
    pub fn as_i64(&self) -> Option<i64> {
        match *self {
            Value::Int32(v) => Some(v as i64),
            Value::Uint32(v) => Some(v as i64),
            Value::Uint8(v) => Some(v as i64),
            Value::Uint64(v) => i64::try_from(v).ok(),
            Value::Bool(v) => Some(v as i64),
            _ => None,
        }
    }
}
