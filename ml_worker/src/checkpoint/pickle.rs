//! A reader for the Python pickles trainers write next to their weights (RoboManipBaselines'
//! `model_meta_info.pkl`: nested dicts, lists, strings, numbers and numpy arrays and scalars).
//!
//! candle's pickle module reads the tensors of a `.ckpt` but neither the protocol-4 opcodes
//! (`FRAME`, `MEMOIZE`, `SHORT_BINUNICODE`, `STACK_GLOBAL`) nor numpy's `_reconstruct` /
//! `__setstate__` that `pickle.dump` of such a dict produces, so this module does. Nothing is
//! executed: only the numpy constructors and a few builtins are understood; anything else is kept
//! as an opaque object and reported by name if a caller needs it.

use std::cell::RefCell;
use std::collections::HashMap;
use std::rc::Rc;

/// A decoded Python value.
#[derive(Debug, Clone, PartialEq)]
pub enum PyValue {
    /// `None`.
    None,
    /// `bool`.
    Bool(bool),
    /// `int`.
    Int(i64),
    /// `float`.
    Float(f64),
    /// `str`.
    Str(String),
    /// `bytes` or `bytearray`.
    Bytes(Vec<u8>),
    /// `list`.
    List(Vec<PyValue>),
    /// `tuple`.
    Tuple(Vec<PyValue>),
    /// `dict`, in insertion order.
    Dict(Vec<(PyValue, PyValue)>),
    /// A numpy array or scalar.
    Array(NdArray),
    /// A numpy dtype descriptor (`numpy.dtype('f8')`).
    Dtype(String),
    /// A global (class or function) reference: `module.name`.
    Global(String),
    /// An object the reader does not model: the callable and its arguments.
    Object(Box<PyValue>, Box<PyValue>),
}

/// A numpy array, with its values widened to f64 (the metadata holds f64, f32, ints and bools).
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    /// Shape (empty for a scalar).
    pub shape: Vec<usize>,
    /// numpy dtype string, e.g. `f8`, `u1`.
    pub dtype: String,
    /// Values in C order.
    pub values: Vec<f64>,
}

impl PyValue {
    /// The value under `key` of a dict with string keys.
    pub fn get(&self, key: &str) -> Option<&PyValue> {
        match self {
            Self::Dict(items) => items
                .iter()
                .find(|(k, _)| matches!(k, Self::Str(s) if s == key))
                .map(|(_, v)| v),
            _ => None,
        }
    }

    /// The string, if this is one.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Self::Str(s) => Some(s),
            _ => None,
        }
    }

    /// A number (int, float, bool or a numpy scalar / one-element array) as f64.
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Self::Int(i) => Some(*i as f64),
            Self::Float(f) => Some(*f),
            Self::Bool(b) => Some(*b as u8 as f64),
            Self::Array(a) if a.values.len() == 1 => Some(a.values[0]),
            _ => None,
        }
    }

    /// A boolean.
    pub fn as_bool(&self) -> Option<bool> {
        match self {
            Self::Bool(b) => Some(*b),
            Self::Int(i) => Some(*i != 0),
            _ => None,
        }
    }

    /// A list, tuple or 1-D array of numbers as f64 values.
    pub fn as_f64_vec(&self) -> Option<Vec<f64>> {
        match self {
            Self::List(v) | Self::Tuple(v) => v.iter().map(PyValue::as_f64).collect(),
            Self::Array(a) => Some(a.values.clone()),
            _ => None,
        }
    }

    /// A list or tuple of strings.
    pub fn as_str_vec(&self) -> Option<Vec<String>> {
        match self {
            Self::List(v) | Self::Tuple(v) => {
                v.iter().map(|x| x.as_str().map(str::to_string)).collect()
            }
            _ => None,
        }
    }

    /// The keys of a dict with string keys, in order.
    pub fn keys(&self) -> Vec<&str> {
        match self {
            Self::Dict(items) => items.iter().filter_map(|(k, _)| k.as_str()).collect(),
            _ => vec![],
        }
    }
}

/// Why a pickle could not be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PickleError {
    /// The data ended inside an opcode.
    #[error("truncated at byte {0}")]
    Truncated(usize),
    /// An opcode this reader does not know.
    #[error("unsupported opcode 0x{op:02x} at byte {at}")]
    Opcode {
        /// The opcode.
        op: u8,
        /// Its position.
        at: usize,
    },
    /// The opcodes do not form a valid pickle.
    #[error("malformed pickle at byte {at}: {what}")]
    Malformed {
        /// Position.
        at: usize,
        /// What was wrong.
        what: String,
    },
}

struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], PickleError> {
        if self.pos + n > self.data.len() {
            return Err(PickleError::Truncated(self.data.len()));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16, PickleError> {
        Ok(u16::from_le_bytes(
            self.take(2)?.try_into().expect("2 bytes"),
        ))
    }
    fn u32(&mut self) -> Result<u32, PickleError> {
        Ok(u32::from_le_bytes(
            self.take(4)?.try_into().expect("4 bytes"),
        ))
    }
    fn u64(&mut self) -> Result<u64, PickleError> {
        Ok(u64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }
    fn line(&mut self) -> Result<String, PickleError> {
        let rest = &self.data[self.pos..];
        let n = rest
            .iter()
            .position(|b| *b == b'\n')
            .ok_or(PickleError::Truncated(self.data.len()))?;
        let s = String::from_utf8_lossy(&rest[..n]).into_owned();
        self.pos += n + 1;
        Ok(s)
    }
}

/// A value under construction. Pickles memoize containers before filling them (and numpy arrays
/// before `BUILD` gives them their data), so the memo and the stack share nodes and every later
/// mutation is seen through both, as in Python.
type Node = Rc<RefCell<Val>>;

#[derive(Debug)]
enum Val {
    Done(PyValue),
    List(Vec<Node>),
    Tuple(Vec<Node>),
    Dict(Vec<(Node, Node)>),
    Mark,
}

fn node(v: PyValue) -> Node {
    Rc::new(RefCell::new(Val::Done(v)))
}

/// Deepest nesting accepted (a recursive structure would otherwise never finish).
const MAX_DEPTH: usize = 64;

fn freeze(n: &Node, depth: usize, at: usize) -> Result<PyValue, PickleError> {
    if depth > MAX_DEPTH {
        return Err(PickleError::Malformed {
            at,
            what: "nesting too deep (a recursive structure?)".into(),
        });
    }
    let v = n.try_borrow().map_err(|_| PickleError::Malformed {
        at,
        what: "a container contains itself".into(),
    })?;
    Ok(match &*v {
        Val::Done(p) => p.clone(),
        Val::List(items) => PyValue::List(
            items
                .iter()
                .map(|i| freeze(i, depth + 1, at))
                .collect::<Result<_, _>>()?,
        ),
        Val::Tuple(items) => PyValue::Tuple(
            items
                .iter()
                .map(|i| freeze(i, depth + 1, at))
                .collect::<Result<_, _>>()?,
        ),
        Val::Dict(items) => PyValue::Dict(
            items
                .iter()
                .map(|(k, v)| Ok((freeze(k, depth + 1, at)?, freeze(v, depth + 1, at)?)))
                .collect::<Result<_, PickleError>>()?,
        ),
        Val::Mark => {
            return Err(PickleError::Malformed {
                at,
                what: "a MARK where a value belongs".into(),
            });
        }
    })
}

/// Decodes one pickle (protocols 2 to 5, in-band data only).
pub fn loads(data: &[u8]) -> Result<PyValue, PickleError> {
    let mut r = Reader { data, pos: 0 };
    let mut stack: Vec<Node> = Vec::new();
    let mut memo: HashMap<u32, Node> = HashMap::new();
    let bad = |at: usize, what: &str| PickleError::Malformed {
        at,
        what: what.to_string(),
    };
    loop {
        let at = r.pos;
        let op = r.u8()?;
        macro_rules! pop {
            () => {
                stack.pop().ok_or_else(|| bad(at, "stack underflow"))?
            };
        }
        let pop_mark = |stack: &mut Vec<Node>| -> Result<Vec<Node>, PickleError> {
            let m = stack
                .iter()
                .rposition(|v| matches!(*v.borrow(), Val::Mark))
                .ok_or_else(|| bad(at, "no MARK"))?;
            let items = stack.split_off(m + 1);
            stack.pop();
            Ok(items)
        };
        let push = |stack: &mut Vec<Node>, v: PyValue| stack.push(node(v));
        match op {
            0x80 => {
                r.u8()?; // PROTO
            }
            0x95 => {
                r.u64()?; // FRAME: a length hint only
            }
            b'.' => break, // STOP
            b'(' => stack.push(Rc::new(RefCell::new(Val::Mark))),
            b'N' => push(&mut stack, PyValue::None),
            0x88 => push(&mut stack, PyValue::Bool(true)),
            0x89 => push(&mut stack, PyValue::Bool(false)),
            b'J' => push(&mut stack, PyValue::Int(r.u32()? as i32 as i64)),
            b'K' => push(&mut stack, PyValue::Int(r.u8()? as i64)),
            b'M' => push(&mut stack, PyValue::Int(r.u16()? as i64)),
            0x8a => {
                let n = r.u8()? as usize;
                let b = r.take(n)?;
                if n > 8 {
                    return Err(bad(at, "LONG1 wider than 64 bits"));
                }
                let mut v: i64 = 0;
                for (i, byte) in b.iter().enumerate() {
                    v |= (*byte as i64) << (8 * i);
                }
                if n > 0 && n < 8 && b[n - 1] & 0x80 != 0 {
                    v -= 1i64 << (8 * n);
                }
                push(&mut stack, PyValue::Int(v));
            }
            b'G' => {
                let b: [u8; 8] = r.take(8)?.try_into().expect("8 bytes");
                push(&mut stack, PyValue::Float(f64::from_be_bytes(b)));
            }
            0x8c => {
                let n = r.u8()? as usize;
                push(&mut stack, PyValue::Str(utf8(r.take(n)?, at)?));
            }
            b'X' => {
                let n = r.u32()? as usize;
                push(&mut stack, PyValue::Str(utf8(r.take(n)?, at)?));
            }
            0x8d => {
                let n = r.u64()? as usize;
                push(&mut stack, PyValue::Str(utf8(r.take(n)?, at)?));
            }
            b'C' => {
                let n = r.u8()? as usize;
                push(&mut stack, PyValue::Bytes(r.take(n)?.to_vec()));
            }
            b'B' => {
                let n = r.u32()? as usize;
                push(&mut stack, PyValue::Bytes(r.take(n)?.to_vec()));
            }
            0x8e | 0x96 => {
                let n = r.u64()? as usize;
                push(&mut stack, PyValue::Bytes(r.take(n)?.to_vec()));
            }
            b']' => stack.push(Rc::new(RefCell::new(Val::List(vec![])))),
            b'}' => stack.push(Rc::new(RefCell::new(Val::Dict(vec![])))),
            b')' => stack.push(Rc::new(RefCell::new(Val::Tuple(vec![])))),
            b'l' => {
                let items = pop_mark(&mut stack)?;
                stack.push(Rc::new(RefCell::new(Val::List(items))));
            }
            b't' => {
                let items = pop_mark(&mut stack)?;
                stack.push(Rc::new(RefCell::new(Val::Tuple(items))));
            }
            b'd' => {
                let items = pop_mark(&mut stack)?;
                stack.push(Rc::new(RefCell::new(Val::Dict(pairs(items, at)?))));
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                if stack.len() < n {
                    return Err(bad(at, "stack underflow"));
                }
                let items = stack.split_off(stack.len() - n);
                stack.push(Rc::new(RefCell::new(Val::Tuple(items))));
            }
            b'a' | b'e' => {
                let items = if op == b'a' {
                    vec![pop!()]
                } else {
                    pop_mark(&mut stack)?
                };
                let target = stack
                    .last()
                    .ok_or_else(|| bad(at, "APPEND without a list"))?;
                match &mut *target.borrow_mut() {
                    Val::List(l) => l.extend(items),
                    _ => return Err(bad(at, "APPEND to a non-list")),
                }
            }
            b's' | b'u' => {
                let items = if op == b's' {
                    let v = pop!();
                    let k = pop!();
                    vec![(k, v)]
                } else {
                    let items = pop_mark(&mut stack)?;
                    pairs(items, at)?
                };
                let target = stack
                    .last()
                    .ok_or_else(|| bad(at, "SETITEM without a dict"))?;
                match &mut *target.borrow_mut() {
                    Val::Dict(d) => d.extend(items),
                    _ => return Err(bad(at, "SETITEM on a non-dict")),
                }
            }
            b'c' => {
                let module = r.line()?;
                let name = r.line()?;
                push(&mut stack, PyValue::Global(format!("{module}.{name}")));
            }
            0x93 => {
                let name = freeze(&pop!(), 0, at)?;
                let module = freeze(&pop!(), 0, at)?;
                match (module, name) {
                    (PyValue::Str(m), PyValue::Str(n)) => {
                        push(&mut stack, PyValue::Global(format!("{m}.{n}")))
                    }
                    _ => return Err(bad(at, "STACK_GLOBAL needs two strings")),
                }
            }
            b'R' | 0x81 => {
                // REDUCE / NEWOBJ
                let args = freeze(&pop!(), 0, at)?;
                let callable = freeze(&pop!(), 0, at)?;
                push(&mut stack, reduce(callable, args, at)?);
            }
            b'b' => {
                // BUILD mutates the object in place, so memoized references see its state.
                let state = freeze(&pop!(), 0, at)?;
                let target = stack
                    .last()
                    .ok_or_else(|| bad(at, "BUILD without an object"))?;
                let obj = freeze(target, 0, at)?;
                let built = build(obj, state, at)?;
                *target.borrow_mut() = match built {
                    PyValue::Dict(items) => {
                        Val::Dict(items.into_iter().map(|(k, v)| (node(k), node(v))).collect())
                    }
                    other => Val::Done(other),
                };
            }
            b'q' => {
                let i = r.u8()? as u32;
                memo.insert(i, stack.last().cloned().ok_or_else(|| bad(at, "BINPUT"))?);
            }
            b'r' => {
                let i = r.u32()?;
                memo.insert(
                    i,
                    stack
                        .last()
                        .cloned()
                        .ok_or_else(|| bad(at, "LONG_BINPUT"))?,
                );
            }
            0x94 => {
                let i = memo.len() as u32;
                memo.insert(i, stack.last().cloned().ok_or_else(|| bad(at, "MEMOIZE"))?);
            }
            b'h' => {
                let i = r.u8()? as u32;
                stack.push(memo.get(&i).cloned().ok_or_else(|| bad(at, "BINGET"))?);
            }
            b'j' => {
                let i = r.u32()?;
                stack.push(
                    memo.get(&i)
                        .cloned()
                        .ok_or_else(|| bad(at, "LONG_BINGET"))?,
                );
            }
            b'0' => {
                pop!();
            }
            op => return Err(PickleError::Opcode { op, at }),
        }
    }
    let v = stack.pop().ok_or_else(|| bad(r.pos, "empty at STOP"))?;
    freeze(&v, 0, r.pos)
}

fn utf8(b: &[u8], at: usize) -> Result<String, PickleError> {
    String::from_utf8(b.to_vec()).map_err(|_| PickleError::Malformed {
        at,
        what: "string is not UTF-8".into(),
    })
}

fn pairs(items: Vec<Node>, at: usize) -> Result<Vec<(Node, Node)>, PickleError> {
    if !items.len().is_multiple_of(2) {
        return Err(PickleError::Malformed {
            at,
            what: "odd number of dict items".into(),
        });
    }
    let mut out = Vec::with_capacity(items.len() / 2);
    let mut it = items.into_iter();
    while let (Some(k), Some(v)) = (it.next(), it.next()) {
        out.push((k, v));
    }
    Ok(out)
}

fn is_numpy(name: &str, what: &str) -> bool {
    name == format!("numpy.core.multiarray.{what}")
        || name == format!("numpy._core.multiarray.{what}")
}

fn reduce(callable: PyValue, args: PyValue, at: usize) -> Result<PyValue, PickleError> {
    let PyValue::Global(name) = &callable else {
        return Ok(PyValue::Object(Box::new(callable), Box::new(args)));
    };
    let PyValue::Tuple(a) = &args else {
        return Ok(PyValue::Object(Box::new(callable), Box::new(args)));
    };
    if name == "numpy.dtype"
        && let Some(PyValue::Str(d)) = a.first()
    {
        return Ok(PyValue::Dtype(d.clone()));
    }
    if is_numpy(name, "_reconstruct") {
        // The array's contents arrive with BUILD (`__setstate__`).
        return Ok(PyValue::Array(NdArray {
            shape: vec![],
            dtype: String::new(),
            values: vec![],
        }));
    }
    if is_numpy(name, "scalar")
        && let (Some(PyValue::Dtype(d)), Some(PyValue::Bytes(b))) = (a.first(), a.get(1))
    {
        let values = decode(d, b, at)?;
        return Ok(PyValue::Array(NdArray {
            shape: vec![],
            dtype: d.clone(),
            values,
        }));
    }
    if name == "collections.OrderedDict" || name == "builtins.dict" {
        return Ok(PyValue::Dict(vec![]));
    }
    if name == "_codecs.encode" {
        // Protocol-2 bytes: `_codecs.encode(str, 'latin1')`.
        if let Some(PyValue::Str(s)) = a.first() {
            return Ok(PyValue::Bytes(s.chars().map(|c| c as u32 as u8).collect()));
        }
    }
    Ok(PyValue::Object(Box::new(callable), Box::new(args)))
}

fn build(obj: PyValue, state: PyValue, at: usize) -> Result<PyValue, PickleError> {
    match obj {
        // numpy.dtype state: (version, byte order, …); '<', '|' and '=' are little-endian here.
        PyValue::Dtype(d) => {
            if let PyValue::Tuple(s) = &state
                && let Some(PyValue::Str(order)) = s.get(1)
                && order == ">"
                && !d.ends_with('1')
            {
                return Err(PickleError::Malformed {
                    at,
                    what: format!("big-endian numpy dtype >{d} is not supported"),
                });
            }
            Ok(PyValue::Dtype(d))
        }
        // ndarray.__setstate__((version, shape, dtype, is_fortran, data)).
        PyValue::Array(_) => {
            let PyValue::Tuple(s) = state else {
                return Err(PickleError::Malformed {
                    at,
                    what: "numpy array state is not a tuple".into(),
                });
            };
            let (shape, dtype, fortran, data) = match s.as_slice() {
                [_, shape, dtype, fortran, data] => (shape, dtype, fortran, data),
                _ => {
                    return Err(PickleError::Malformed {
                        at,
                        what: "numpy array state has an unexpected length".into(),
                    });
                }
            };
            let shape: Vec<usize> = match shape {
                PyValue::Tuple(v) => v
                    .iter()
                    .map(|x| x.as_f64().map(|f| f as usize))
                    .collect::<Option<_>>()
                    .unwrap_or_default(),
                _ => vec![],
            };
            let PyValue::Dtype(d) = dtype else {
                return Err(PickleError::Malformed {
                    at,
                    what: "numpy array without a dtype".into(),
                });
            };
            let PyValue::Bytes(b) = data else {
                return Err(PickleError::Malformed {
                    at,
                    what: format!("numpy array of dtype {d} holds objects, not numbers"),
                });
            };
            let mut values = decode(d, b, at)?;
            let n: usize = shape.iter().product();
            if values.len() != n {
                return Err(PickleError::Malformed {
                    at,
                    what: format!(
                        "numpy array of shape {shape:?} holds {} values",
                        values.len()
                    ),
                });
            }
            if fortran.as_bool() == Some(true) && shape.len() == 2 {
                let (r, c) = (shape[0], shape[1]);
                values = (0..r * c).map(|i| values[(i % c) * r + i / c]).collect();
            }
            Ok(PyValue::Array(NdArray {
                shape,
                dtype: d.clone(),
                values,
            }))
        }
        PyValue::Dict(mut d) => {
            if let PyValue::Dict(extra) = state {
                d.extend(extra);
            }
            Ok(PyValue::Dict(d))
        }
        other => Ok(PyValue::Object(Box::new(other), Box::new(state))),
    }
}

fn decode(dtype: &str, b: &[u8], at: usize) -> Result<Vec<f64>, PickleError> {
    let chunks = |n: usize| b.chunks_exact(n);
    let v: Vec<f64> = match dtype {
        "f8" => chunks(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8")))
            .collect(),
        "f4" => chunks(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4")) as f64)
            .collect(),
        "i8" => chunks(8)
            .map(|c| i64::from_le_bytes(c.try_into().expect("8")) as f64)
            .collect(),
        "i4" => chunks(4)
            .map(|c| i32::from_le_bytes(c.try_into().expect("4")) as f64)
            .collect(),
        "u1" | "b1" => b.iter().map(|x| *x as f64).collect(),
        "i1" => b.iter().map(|x| *x as i8 as f64).collect(),
        other => {
            return Err(PickleError::Malformed {
                at,
                what: format!("numpy dtype {other} is not supported"),
            });
        }
    };
    Ok(v)
}
