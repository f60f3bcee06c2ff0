//! msgpack values, encoded the way msgpack-python packs with `use_bin_type=True` (smallest form),
//! and decoded with bounds on depth, element count and size. Plus openpi's numpy tagged maps.

use super::{Limits, WireError};

#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    Nil,
    Bool(bool),
    /// Decoding yields `Int` only for negative numbers; non-negative ones come back as `UInt`.
    Int(i64),
    UInt(u64),
    F32(f32),
    F64(f64),
    Str(String),
    Bin(Vec<u8>),
    Array(Vec<Value>),
    Map(Vec<(Value, Value)>),
    Ext(i8, Vec<u8>),
}

impl From<NdArray> for Value {
    /// The tagged map, moving the data (no copy, unlike [`Value::from_ndarray`]).
    fn from(a: NdArray) -> Self {
        Value::Map(vec![
            (Value::Bin(b"__ndarray__".to_vec()), Value::Bool(true)),
            (Value::Bin(b"data".to_vec()), Value::Bin(a.data)),
            (Value::Bin(b"dtype".to_vec()), Value::Str(a.dtype)),
            (
                Value::Bin(b"shape".to_vec()),
                Value::Array(a.shape.iter().map(|&d| Value::UInt(d as u64)).collect()),
            ),
        ])
    }
}

impl From<&str> for Value {
    fn from(s: &str) -> Self {
        Value::Str(s.to_string())
    }
}
impl From<String> for Value {
    fn from(s: String) -> Self {
        Value::Str(s)
    }
}
impl From<bool> for Value {
    fn from(b: bool) -> Self {
        Value::Bool(b)
    }
}
impl From<i64> for Value {
    fn from(v: i64) -> Self {
        Value::Int(v)
    }
}
impl From<u64> for Value {
    fn from(v: u64) -> Self {
        Value::UInt(v)
    }
}
impl From<f64> for Value {
    fn from(v: f64) -> Self {
        Value::F64(v)
    }
}
impl From<f32> for Value {
    fn from(v: f32) -> Self {
        Value::F32(v)
    }
}

// ---------------------------------------------------------------- encode

/// Encodes `v`. Panics only if a string/bin/array/map/ext is longer than 2^32 - 1, which msgpack
/// cannot represent; use [`try_encode`] where such sizes may occur.
pub fn encode(v: &Value) -> Vec<u8> {
    match try_encode(v) {
        Ok(b) => b,
        Err(e) => panic!("msgpack encode: {e}"),
    }
}

pub fn try_encode(v: &Value) -> Result<Vec<u8>, WireError> {
    let mut out = Vec::new();
    encode_into(v, &mut out)?;
    Ok(out)
}

fn len32(n: usize, what: &str) -> Result<u32, WireError> {
    u32::try_from(n)
        .map_err(|_| WireError::Encode(format!("{what} of length {n} exceeds msgpack's 2^32-1")))
}

fn encode_into(v: &Value, out: &mut Vec<u8>) -> Result<(), WireError> {
    match v {
        Value::Nil => out.push(0xc0),
        Value::Bool(false) => out.push(0xc2),
        Value::Bool(true) => out.push(0xc3),
        Value::Int(i) if *i >= 0 => encode_uint(*i as u64, out),
        Value::Int(i) => {
            let i = *i;
            if i >= -32 {
                out.push(i as i8 as u8);
            } else if i >= i64::from(i8::MIN) {
                out.push(0xd0);
                out.push(i as i8 as u8);
            } else if i >= i64::from(i16::MIN) {
                out.push(0xd1);
                out.extend_from_slice(&(i as i16).to_be_bytes());
            } else if i >= i64::from(i32::MIN) {
                out.push(0xd2);
                out.extend_from_slice(&(i as i32).to_be_bytes());
            } else {
                out.push(0xd3);
                out.extend_from_slice(&i.to_be_bytes());
            }
        }
        Value::UInt(u) => encode_uint(*u, out),
        Value::F32(f) => {
            out.push(0xca);
            out.extend_from_slice(&f.to_be_bytes());
        }
        Value::F64(f) => {
            out.push(0xcb);
            out.extend_from_slice(&f.to_be_bytes());
        }
        Value::Str(s) => {
            let n = len32(s.len(), "str")?;
            if n < 32 {
                out.push(0xa0 | n as u8);
            } else {
                head(out, n, [0xd9, 0xda, 0xdb]);
            }
            out.extend_from_slice(s.as_bytes());
        }
        Value::Bin(b) => {
            head(out, len32(b.len(), "bin")?, [0xc4, 0xc5, 0xc6]);
            out.extend_from_slice(b);
        }
        Value::Array(items) => {
            let n = len32(items.len(), "array")?;
            if n < 16 {
                out.push(0x90 | n as u8);
            } else {
                head16(out, n, [0xdc, 0xdd]);
            }
            for it in items {
                encode_into(it, out)?;
            }
        }
        Value::Map(pairs) => {
            let n = len32(pairs.len(), "map")?;
            if n < 16 {
                out.push(0x80 | n as u8);
            } else {
                head16(out, n, [0xde, 0xdf]);
            }
            for (k, v) in pairs {
                encode_into(k, out)?;
                encode_into(v, out)?;
            }
        }
        Value::Ext(t, data) => {
            let n = len32(data.len(), "ext")?;
            match n {
                1 => out.push(0xd4),
                2 => out.push(0xd5),
                4 => out.push(0xd6),
                8 => out.push(0xd7),
                16 => out.push(0xd8),
                _ => head(out, n, [0xc7, 0xc8, 0xc9]),
            }
            out.push(*t as u8);
            out.extend_from_slice(data);
        }
    }
    Ok(())
}

fn encode_uint(u: u64, out: &mut Vec<u8>) {
    if u < 128 {
        out.push(u as u8);
    } else if u <= u64::from(u8::MAX) {
        out.extend_from_slice(&[0xcc, u as u8]);
    } else if u <= u64::from(u16::MAX) {
        out.push(0xcd);
        out.extend_from_slice(&(u as u16).to_be_bytes());
    } else if u <= u64::from(u32::MAX) {
        out.push(0xce);
        out.extend_from_slice(&(u as u32).to_be_bytes());
    } else {
        out.push(0xcf);
        out.extend_from_slice(&u.to_be_bytes());
    }
}

/// 8/16/32-bit length head.
fn head(out: &mut Vec<u8>, n: u32, tags: [u8; 3]) {
    if n <= 0xff {
        out.extend_from_slice(&[tags[0], n as u8]);
    } else {
        head16(out, n, [tags[1], tags[2]]);
    }
}

fn head16(out: &mut Vec<u8>, n: u32, tags: [u8; 2]) {
    if n <= 0xffff {
        out.push(tags[0]);
        out.extend_from_slice(&(n as u16).to_be_bytes());
    } else {
        out.push(tags[1]);
        out.extend_from_slice(&n.to_be_bytes());
    }
}

// ---------------------------------------------------------------- decode

/// Decodes exactly one value filling all of `data`.
pub fn decode(data: &[u8], limits: &Limits) -> Result<Value, WireError> {
    if data.len() > limits.max_message {
        return Err(WireError::TooLarge {
            what: "msgpack input",
            size: data.len() as u64,
            limit: limits.max_message as u64,
        });
    }
    let mut d = Decoder {
        data,
        pos: 0,
        items: 0,
        limits,
    };
    let v = d.value(0)?;
    if d.pos != data.len() {
        return Err(WireError::TrailingBytes {
            count: data.len() - d.pos,
        });
    }
    Ok(v)
}

struct Decoder<'a> {
    data: &'a [u8],
    pos: usize,
    items: usize,
    limits: &'a Limits,
}

impl<'a> Decoder<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], WireError> {
        let rest = self.data.len() - self.pos;
        if n > rest {
            return Err(WireError::Truncated {
                offset: self.pos,
                needed: n - rest,
            });
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn byte(&mut self) -> Result<u8, WireError> {
        Ok(self.take(1)?[0])
    }

    fn be<const N: usize>(&mut self) -> Result<[u8; N], WireError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }

    fn len(&mut self, width: usize) -> Result<usize, WireError> {
        Ok(match width {
            1 => usize::from(self.byte()?),
            2 => usize::from(u16::from_be_bytes(self.be()?)),
            _ => u32::from_be_bytes(self.be()?) as usize,
        })
    }

    /// Claims `n` elements, each needing at least `min_bytes` of input, before allocating.
    fn claim(&mut self, n: usize, min_bytes: usize) -> Result<(), WireError> {
        self.items = self.items.saturating_add(n);
        if self.items > self.limits.max_items {
            return Err(WireError::TooLarge {
                what: "msgpack element count",
                size: self.items as u64,
                limit: self.limits.max_items as u64,
            });
        }
        let rest = self.data.len() - self.pos;
        let need = n.saturating_mul(min_bytes);
        if need > rest {
            return Err(WireError::Truncated {
                offset: self.pos,
                needed: need - rest,
            });
        }
        Ok(())
    }

    fn int(v: i64) -> Value {
        if v >= 0 {
            Value::UInt(v as u64)
        } else {
            Value::Int(v)
        }
    }

    fn value(&mut self, depth: usize) -> Result<Value, WireError> {
        let at = self.pos;
        let tag = self.byte()?;
        Ok(match tag {
            0x00..=0x7f => Value::UInt(u64::from(tag)),
            0x80..=0x8f => self.map(usize::from(tag & 0x0f), depth)?,
            0x90..=0x9f => self.array(usize::from(tag & 0x0f), depth)?,
            0xa0..=0xbf => self.string(usize::from(tag & 0x1f))?,
            0xc0 => Value::Nil,
            0xc1 => {
                return Err(WireError::Invalid {
                    offset: at,
                    msg: "reserved byte 0xc1".into(),
                })
            }
            0xc2 => Value::Bool(false),
            0xc3 => Value::Bool(true),
            0xc4..=0xc6 => {
                let n = self.len(1 << (tag - 0xc4))?;
                Value::Bin(self.take(n)?.to_vec())
            }
            0xc7..=0xc9 => {
                let n = self.len(1 << (tag - 0xc7))?;
                let t = self.byte()? as i8;
                Value::Ext(t, self.take(n)?.to_vec())
            }
            0xca => Value::F32(f32::from_be_bytes(self.be()?)),
            0xcb => Value::F64(f64::from_be_bytes(self.be()?)),
            0xcc => Value::UInt(u64::from(self.byte()?)),
            0xcd => Value::UInt(u64::from(u16::from_be_bytes(self.be()?))),
            0xce => Value::UInt(u64::from(u32::from_be_bytes(self.be()?))),
            0xcf => Value::UInt(u64::from_be_bytes(self.be()?)),
            0xd0 => Self::int(i64::from(self.byte()? as i8)),
            0xd1 => Self::int(i64::from(i16::from_be_bytes(self.be()?))),
            0xd2 => Self::int(i64::from(i32::from_be_bytes(self.be()?))),
            0xd3 => Self::int(i64::from_be_bytes(self.be()?)),
            0xd4..=0xd8 => {
                let t = self.byte()? as i8;
                Value::Ext(t, self.take(1 << (tag - 0xd4))?.to_vec())
            }
            0xd9..=0xdb => {
                let n = self.len(1 << (tag - 0xd9))?;
                self.string(n)?
            }
            0xdc | 0xdd => {
                let n = self.len(2 << (tag - 0xdc))?;
                self.array(n, depth)?
            }
            0xde | 0xdf => {
                let n = self.len(2 << (tag - 0xde))?;
                self.map(n, depth)?
            }
            0xe0..=0xff => Value::Int(i64::from(tag as i8)),
        })
    }

    fn string(&mut self, n: usize) -> Result<Value, WireError> {
        let at = self.pos;
        let b = self.take(n)?;
        match std::str::from_utf8(b) {
            Ok(s) => Ok(Value::Str(s.to_string())),
            Err(e) => Err(WireError::Invalid {
                offset: at,
                msg: format!("str is not UTF-8: {e}"),
            }),
        }
    }

    fn enter(&self, depth: usize) -> Result<usize, WireError> {
        if depth >= self.limits.max_depth {
            return Err(WireError::TooDeep {
                limit: self.limits.max_depth,
            });
        }
        Ok(depth + 1)
    }

    fn array(&mut self, n: usize, depth: usize) -> Result<Value, WireError> {
        let depth = self.enter(depth)?;
        self.claim(n, 1)?;
        let mut items = Vec::with_capacity(n);
        for _ in 0..n {
            items.push(self.value(depth)?);
        }
        Ok(Value::Array(items))
    }

    fn map(&mut self, n: usize, depth: usize) -> Result<Value, WireError> {
        let depth = self.enter(depth)?;
        self.claim(n, 2)?;
        let mut pairs = Vec::with_capacity(n);
        for _ in 0..n {
            let k = self.value(depth)?;
            let v = self.value(depth)?;
            pairs.push((k, v));
        }
        Ok(Value::Map(pairs))
    }
}

// ---------------------------------------------------------------- accessors

impl Value {
    /// A map from string keys (encoded as msgpack str).
    pub fn map<K: Into<String>>(pairs: impl IntoIterator<Item = (K, Value)>) -> Value {
        Value::Map(
            pairs
                .into_iter()
                .map(|(k, v)| (Value::Str(k.into()), v))
                .collect(),
        )
    }

    /// Map lookup by a key stored as str or as bin (Python `b"..."` keys).
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Map(pairs) => pairs.iter().find(|(k, _)| k.key_eq(key)).map(|(_, v)| v),
            _ => None,
        }
    }

    fn key_eq(&self, key: &str) -> bool {
        match self {
            Value::Str(s) => s == key,
            Value::Bin(b) => b == key.as_bytes(),
            _ => false,
        }
    }

    pub fn as_map(&self) -> Option<&[(Value, Value)]> {
        match self {
            Value::Map(p) => Some(p),
            _ => None,
        }
    }

    pub fn as_array(&self) -> Option<&[Value]> {
        match self {
            Value::Array(a) => Some(a),
            _ => None,
        }
    }

    /// Str, or Bin holding UTF-8 (what a `raw=True` packer or a bytes value gives).
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            Value::Bin(b) => std::str::from_utf8(b).ok(),
            _ => None,
        }
    }

    /// Text as openpi's Python side would see it after `.item()`: a str, UTF-8 bin, a numpy
    /// string scalar map, or a string ndarray holding exactly one element (e.g. a 0-d `<U7`
    /// prompt, what `np.array("pick up")` packs to).
    pub fn text(&self) -> Option<String> {
        if let Some(s) = self.as_str() {
            return Some(s.to_string());
        }
        let one = |v: Value| match v {
            Value::Str(s) => Some(s),
            Value::Bin(b) => String::from_utf8(b).ok(),
            _ => None,
        };
        if self.is_ndarray() {
            let a = self.as_ndarray().ok()?;
            if a.len() != 1 || !a.dtype().ok()?.is_string() {
                return None;
            }
            return a.strings().ok()?.pop();
        }
        one(self.npgeneric().ok()??)
    }

    pub fn as_bin(&self) -> Option<&[u8]> {
        match self {
            Value::Bin(b) => Some(b),
            _ => None,
        }
    }

    /// Bool, or a numpy bool scalar.
    pub fn as_bool(&self) -> Option<bool> {
        match self {
            Value::Bool(b) => Some(*b),
            Value::Map(_) => match self.npgeneric().ok()?? {
                Value::Bool(b) => Some(b),
                _ => None,
            },
            _ => None,
        }
    }

    /// Any integer that fits i64, including numpy integer scalars; floats are not converted.
    pub fn as_i64(&self) -> Option<i64> {
        match self {
            Value::Int(i) => Some(*i),
            Value::UInt(u) => i64::try_from(*u).ok(),
            Value::Map(_) => self.npgeneric().ok()??.as_i64(),
            _ => None,
        }
    }

    pub fn as_u64(&self) -> Option<u64> {
        match self {
            Value::Int(i) => u64::try_from(*i).ok(),
            Value::UInt(u) => Some(*u),
            Value::Map(_) => self.npgeneric().ok()??.as_u64(),
            _ => None,
        }
    }

    /// Any number (int, float, numpy scalar) as f64.
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Int(i) => Some(*i as f64),
            Value::UInt(u) => Some(*u as f64),
            Value::F32(f) => Some(f64::from(*f)),
            Value::F64(f) => Some(*f),
            Value::Map(_) => self.npgeneric().ok()??.as_f64(),
            _ => None,
        }
    }

    pub fn is_ndarray(&self) -> bool {
        self.get("__ndarray__").is_some()
    }

    /// A numpy scalar map as a plain number (Bool, Int/UInt, F32/F64). `Ok(None)` if this is not
    /// an `__npgeneric__` map. Accepts both `data` forms: raw bytes (unimem_sim's protocol.py) and a
    /// native msgpack number (openpi-client's msgpack_numpy, which packs `obj.item()`).
    pub fn npgeneric(&self) -> Result<Option<Value>, WireError> {
        if self.get("__npgeneric__").is_none() {
            return Ok(None);
        }
        let dtype = self
            .get("dtype")
            .and_then(Value::as_str)
            .ok_or_else(|| WireError::NdArray("npgeneric without a string dtype".into()))?;
        let dt = Dtype::parse(dtype)?;
        if dt.is_string() {
            // openpi's msgpack_numpy packs `obj.item()` (a str, or bytes without the NUL padding);
            // unimem_sim's protocol.py packs `obj.tobytes()` (UTF-32 for `U`, padded bytes for `S`).
            return match (dt.kind, self.get("data")) {
                ('U', Some(Value::Str(s))) => Ok(Some(Value::Str(s.clone()))),
                ('S', Some(Value::Str(s))) => Ok(Some(Value::Bin(s.as_bytes().to_vec()))),
                ('U', Some(Value::Bin(b))) if b.len() == dt.size => dt.text_item(b).map(Some),
                ('S', Some(Value::Bin(b))) if b.len() <= dt.size => dt.text_item(b).map(Some),
                (_, Some(Value::Bin(b))) => Err(WireError::NdArray(format!(
                    "npgeneric {dtype} has {} data bytes, expected {}",
                    b.len(),
                    dt.size
                ))),
                _ => Err(WireError::NdArray(format!(
                    "npgeneric {dtype} without str or bin data"
                ))),
            };
        }
        match self.get("data") {
            Some(Value::Bin(b)) => {
                if b.len() != dt.size {
                    return Err(WireError::NdArray(format!(
                        "npgeneric {dtype} has {} data bytes, expected {}",
                        b.len(),
                        dt.size
                    )));
                }
                Ok(Some(dt.scalar(b)))
            }
            Some(
                v @ (Value::Bool(_)
                | Value::Int(_)
                | Value::UInt(_)
                | Value::F32(_)
                | Value::F64(_)),
            ) => Ok(Some(v.clone())),
            _ => Err(WireError::NdArray(format!(
                "npgeneric {dtype} without bin or number data"
            ))),
        }
    }

    /// Tagged map for `a`, as numpy/msgpack-numpy writes it (bin keys, str dtype).
    pub fn from_ndarray(a: &NdArray) -> Value {
        Value::from(a.clone())
    }

    /// Reads a tagged numpy array map, checking dtype and that data holds product(shape) items.
    pub fn as_ndarray(&self) -> Result<NdArray, WireError> {
        if !matches!(self, Value::Map(_)) {
            return Err(WireError::NdArray(format!(
                "expected an ndarray map, got {}",
                self.kind()
            )));
        }
        match self.get("__ndarray__") {
            Some(v) if v.as_bool() == Some(true) => {}
            _ => {
                return Err(WireError::NdArray(
                    "map has no __ndarray__: true tag".into(),
                ))
            }
        }
        let dtype = self
            .get("dtype")
            .and_then(Value::as_str)
            .ok_or_else(|| WireError::NdArray("ndarray without a string dtype".into()))?
            .to_string();
        let data = match self.get("data") {
            Some(Value::Bin(b)) => b.clone(),
            _ => return Err(WireError::NdArray("ndarray data is not bin".into())),
        };
        let shape = self
            .get("shape")
            .and_then(Value::as_array)
            .ok_or_else(|| WireError::NdArray("ndarray shape is not an array".into()))?
            .iter()
            .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
            .collect::<Option<Vec<usize>>>()
            .ok_or_else(|| {
                WireError::NdArray("ndarray shape has a non-integer or negative entry".into())
            })?;
        NdArray::new(dtype, shape, data)
    }

    /// Short name of the variant, for error messages.
    pub fn kind(&self) -> &'static str {
        match self {
            Value::Nil => "nil",
            Value::Bool(_) => "bool",
            Value::Int(_) | Value::UInt(_) => "int",
            Value::F32(_) | Value::F64(_) => "float",
            Value::Str(_) => "str",
            Value::Bin(_) => "bin",
            Value::Array(_) => "array",
            Value::Map(_) => "map",
            Value::Ext(..) => "ext",
        }
    }
}

// ---------------------------------------------------------------- numpy

/// A numpy dtype string (`<f4`, `|u1`, `>i2`, `<U5`, `|S3`, ...) reduced to what conversion needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dtype {
    /// `f`, `i`, `u`, `b`; or numpy's fixed-width strings: `U` (UTF-32 code units), `S` (bytes).
    pub kind: char,
    /// Bytes per element (numpy's itemsize: four per character for `U`, so `<U5` is 20).
    pub size: usize,
    pub big_endian: bool,
}

impl Dtype {
    pub fn parse(s: &str) -> Result<Dtype, WireError> {
        let bad = || {
            WireError::NdArray(format!(
                "unsupported dtype {s:?} (expected e.g. <f4, <f8, |u1, <i8, |b1, <U5, |S3)"
            ))
        };
        let mut c = s.chars();
        let order = c.next().ok_or_else(bad)?;
        let kind = c.next().ok_or_else(bad)?;
        let n: usize = c.as_str().parse().map_err(|_| bad())?;
        let big_endian = match order {
            '<' | '|' | '=' => cfg!(target_endian = "big") && order == '=',
            '>' => true,
            _ => return Err(bad()),
        };
        // String widths count characters; `<U0`/`|S0` are numpy's empty-string scalars.
        let size = match kind {
            'f' if matches!(n, 2 | 4 | 8) => n,
            'i' | 'u' if matches!(n, 1 | 2 | 4 | 8) => n,
            'b' if n == 1 => n,
            'S' => n,
            'U' => n.checked_mul(4).ok_or_else(bad)?,
            _ => return Err(bad()),
        };
        Ok(Dtype {
            kind,
            size,
            big_endian,
        })
    }

    /// `U` or `S`: elements are text, not numbers.
    pub fn is_string(&self) -> bool {
        matches!(self.kind, 'U' | 'S')
    }

    /// One `U` element as a Str, one `S` element as a Bin; trailing NULs are numpy's padding.
    fn text_item(&self, b: &[u8]) -> Result<Value, WireError> {
        if self.kind == 'S' {
            let end = b.iter().rposition(|&x| x != 0).map_or(0, |i| i + 1);
            return Ok(Value::Bin(b[..end].to_vec()));
        }
        let mut s: String = b
            .chunks_exact(4)
            .map(|c| {
                let c = [c[0], c[1], c[2], c[3]];
                let u = if self.big_endian {
                    u32::from_be_bytes(c)
                } else {
                    u32::from_le_bytes(c)
                };
                char::from_u32(u).ok_or_else(|| {
                    WireError::NdArray(format!("U string holds {u:#x}, not a Unicode scalar"))
                })
            })
            .collect::<Result<_, _>>()?;
        s.truncate(s.trim_end_matches('\0').len());
        Ok(Value::Str(s))
    }

    fn word(&self, b: &[u8]) -> u64 {
        let mut v = 0u64;
        if self.big_endian {
            for &x in b {
                v = (v << 8) | u64::from(x);
            }
        } else {
            for &x in b.iter().rev() {
                v = (v << 8) | u64::from(x);
            }
        }
        v
    }

    /// One numeric element (exactly `size` bytes) as a Value; callers rule out string kinds.
    fn scalar(&self, b: &[u8]) -> Value {
        let w = self.word(b);
        let bits = 8 * self.size as u32;
        match self.kind {
            'b' => Value::Bool(w != 0),
            'u' => Value::UInt(w),
            'i' => {
                let shift = 64 - bits;
                Decoder::int(((w << shift) as i64) >> shift)
            }
            _ => match self.size {
                2 => Value::F32(half::f16::from_bits(w as u16).to_f32()),
                4 => Value::F32(f32::from_bits(w as u32)),
                _ => Value::F64(f64::from_bits(w)),
            },
        }
    }
}

/// Most elements of a zero-width (`<U0`, `|S0`) array, the same bound as msgpack's element cap.
const MAX_EMPTY_ITEMS: usize = 1 << 20;

/// A numpy array as carried on the wire: C-order bytes in `dtype`.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    pub dtype: String,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

impl NdArray {
    /// Checks that `dtype` is supported and `data` holds exactly product(shape) elements.
    pub fn new(dtype: String, shape: Vec<usize>, data: Vec<u8>) -> Result<NdArray, WireError> {
        let dt = Dtype::parse(&dtype)?;
        let items = shape
            .iter()
            .try_fold(1usize, |acc, &d| acc.checked_mul(d))
            .ok_or_else(|| WireError::NdArray(format!("shape {shape:?} overflows")))?;
        // Zero-width strings take no data bytes, so the data length bounds nothing here.
        if dt.size == 0 && items > MAX_EMPTY_ITEMS {
            return Err(WireError::NdArray(format!(
                "{dtype} array of shape {shape:?}: more than {MAX_EMPTY_ITEMS} zero-width items"
            )));
        }
        let want = items
            .checked_mul(dt.size)
            .ok_or_else(|| WireError::NdArray(format!("shape {shape:?} overflows")))?;
        if data.len() != want {
            return Err(WireError::NdArray(format!(
                "{dtype} array of shape {shape:?} needs {want} data bytes, got {}",
                data.len()
            )));
        }
        Ok(NdArray { dtype, shape, data })
    }

    pub fn f32(shape: Vec<usize>, values: &[f32]) -> Result<NdArray, WireError> {
        NdArray::new(
            "<f4".into(),
            shape,
            values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        )
    }

    pub fn u8(shape: Vec<usize>, data: Vec<u8>) -> Result<NdArray, WireError> {
        NdArray::new("|u1".into(), shape, data)
    }

    pub fn dtype(&self) -> Result<Dtype, WireError> {
        Dtype::parse(&self.dtype)
    }

    fn numeric_dtype(&self) -> Result<Dtype, WireError> {
        let dt = self.dtype()?;
        if dt.is_string() {
            return Err(WireError::NdArray(format!(
                "{} is a string array, not numbers",
                self.dtype
            )));
        }
        Ok(dt)
    }

    /// Elements of a `U` array, or of an `S` array holding UTF-8, in C order (numpy's values:
    /// trailing NULs dropped).
    pub fn strings(&self) -> Result<Vec<String>, WireError> {
        self.text_items()?
            .into_iter()
            .enumerate()
            .map(|(i, v)| match v {
                Value::Str(s) => Ok(s),
                Value::Bin(b) => String::from_utf8(b).map_err(|_| {
                    WireError::NdArray(format!("{} element {i} is not UTF-8", self.dtype))
                }),
                _ => unreachable!("text_item yields Str or Bin"),
            })
            .collect()
    }

    /// Elements of an `S` array as bytes (numpy's values: trailing NULs dropped).
    pub fn byte_strings(&self) -> Result<Vec<Vec<u8>>, WireError> {
        if self.dtype()?.kind != 'S' {
            return Err(WireError::NdArray(format!(
                "{} is not a bytes (S) array",
                self.dtype
            )));
        }
        Ok(self
            .text_items()?
            .into_iter()
            .map(|v| match v {
                Value::Bin(b) => b,
                _ => unreachable!("S elements are Bin"),
            })
            .collect())
    }

    fn text_items(&self) -> Result<Vec<Value>, WireError> {
        let dt = self.dtype()?;
        if !dt.is_string() {
            return Err(WireError::NdArray(format!(
                "{} is a numeric array, not strings",
                self.dtype
            )));
        }
        if dt.size == 0 {
            // Zero-width items: every element is the empty string (and `chunks_exact(0)` panics).
            let empty = if dt.kind == 'U' {
                Value::Str(String::new())
            } else {
                Value::Bin(Vec::new())
            };
            return Ok(vec![empty; self.len()]);
        }
        self.data
            .chunks_exact(dt.size)
            .map(|b| dt.text_item(b))
            .collect()
    }

    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Elements as f32 from any numeric dtype (ints and f8 are rounded to the nearest f32).
    pub fn to_f32_vec(&self) -> Result<Vec<f32>, WireError> {
        let dt = self.numeric_dtype()?;
        Ok(self
            .data
            .chunks_exact(dt.size)
            .map(|b| match dt.scalar(b) {
                Value::Bool(v) => f32::from(u8::from(v)),
                Value::UInt(v) => v as f32,
                Value::Int(v) => v as f32,
                Value::F32(v) => v,
                Value::F64(v) => v as f32,
                _ => unreachable!("Dtype::scalar yields numbers only"),
            })
            .collect())
    }

    /// Elements as u8: `|u1`/`|b1` as is; other integer dtypes if every value is in 0..=255.
    pub fn to_u8_vec(&self) -> Result<Vec<u8>, WireError> {
        let dt = self.numeric_dtype()?;
        if dt.size == 1 && dt.kind != 'i' {
            return Ok(self.data.clone());
        }
        if dt.kind == 'f' {
            return Err(WireError::NdArray(format!(
                "cannot convert {} to u8 without a scale",
                self.dtype
            )));
        }
        self.data
            .chunks_exact(dt.size)
            .enumerate()
            .map(|(i, b)| {
                dt.scalar(b)
                    .as_u64()
                    .and_then(|v| u8::try_from(v).ok())
                    .ok_or_else(|| {
                        WireError::NdArray(format!("{} element {i} is outside 0..=255", self.dtype))
                    })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lim() -> Limits {
        Limits::default()
    }

    fn rt(v: &Value) -> Value {
        decode(&encode(v), &lim()).unwrap()
    }

    #[test]
    fn scalars_smallest_encoding() {
        let cases: Vec<(Value, Vec<u8>)> = vec![
            (Value::Nil, vec![0xc0]),
            (Value::Bool(false), vec![0xc2]),
            (Value::Bool(true), vec![0xc3]),
            (Value::UInt(0), vec![0x00]),
            (Value::UInt(127), vec![0x7f]),
            (Value::UInt(128), vec![0xcc, 0x80]),
            (Value::UInt(255), vec![0xcc, 0xff]),
            (Value::UInt(256), vec![0xcd, 0x01, 0x00]),
            (Value::UInt(65535), vec![0xcd, 0xff, 0xff]),
            (Value::UInt(65536), vec![0xce, 0, 1, 0, 0]),
            (
                Value::UInt(u64::from(u32::MAX)),
                vec![0xce, 0xff, 0xff, 0xff, 0xff],
            ),
            (Value::UInt(1 << 32), vec![0xcf, 0, 0, 0, 1, 0, 0, 0, 0]),
            (
                Value::UInt(u64::MAX),
                vec![0xcf, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff],
            ),
            (Value::Int(5), vec![0x05]),
            (Value::Int(200), vec![0xcc, 200]),
            (Value::Int(-1), vec![0xff]),
            (Value::Int(-32), vec![0xe0]),
            (Value::Int(-33), vec![0xd0, 0xdf]),
            (Value::Int(-128), vec![0xd0, 0x80]),
            (Value::Int(-129), vec![0xd1, 0xff, 0x7f]),
            (Value::Int(-32768), vec![0xd1, 0x80, 0x00]),
            (Value::Int(-32769), vec![0xd2, 0xff, 0xff, 0x7f, 0xff]),
            (Value::Int(i64::from(i32::MIN)), vec![0xd2, 0x80, 0, 0, 0]),
            (
                Value::Int(i64::from(i32::MIN) - 1),
                vec![0xd3, 0xff, 0xff, 0xff, 0xff, 0x7f, 0xff, 0xff, 0xff],
            ),
            (Value::Int(i64::MIN), vec![0xd3, 0x80, 0, 0, 0, 0, 0, 0, 0]),
            (Value::F32(1.5), vec![0xca, 0x3f, 0xc0, 0, 0]),
            (Value::F64(1.5), vec![0xcb, 0x3f, 0xf8, 0, 0, 0, 0, 0, 0]),
        ];
        for (v, bytes) in cases {
            assert_eq!(encode(&v), bytes, "{v:?}");
            let back = decode(&bytes, &lim()).unwrap();
            let want = match v {
                Value::Int(i) if i >= 0 => Value::UInt(i as u64),
                ref o => o.clone(),
            };
            assert_eq!(back, want);
        }
        // Signed encodings of non-negative numbers (other packers) decode to UInt.
        assert_eq!(decode(&[0xd0, 0x05], &lim()).unwrap(), Value::UInt(5));
        assert_eq!(
            decode(&[0xd3, 0, 0, 0, 0, 0, 0, 0, 9], &lim()).unwrap(),
            Value::UInt(9)
        );
        // NaN and infinities survive bit-exactly.
        for f in [f64::NAN, f64::INFINITY, -0.0] {
            match rt(&Value::F64(f)) {
                Value::F64(g) => assert_eq!(g.to_bits(), f.to_bits()),
                o => panic!("{o:?}"),
            }
        }
        match rt(&Value::F32(f32::NAN)) {
            Value::F32(g) => assert!(g.is_nan()),
            o => panic!("{o:?}"),
        }
    }

    #[test]
    fn str_bin_boundaries() {
        for (n, tag, head_len) in [
            (0, 0xa0, 1),
            (31, 0xbf, 1),
            (32, 0xd9, 2),
            (255, 0xd9, 2),
            (256, 0xda, 3),
            (65535, 0xda, 3),
            (65536, 0xdb, 5),
        ] {
            let v = Value::Str("é".repeat(n / 2) + &"x".repeat(n % 2));
            let b = encode(&v);
            assert_eq!(b[0], tag, "str len {n}");
            assert_eq!(b.len(), head_len + n);
            assert_eq!(rt(&v), v);
        }
        for (n, tag, head_len) in [
            (0, 0xc4, 2),
            (255, 0xc4, 2),
            (256, 0xc5, 3),
            (65535, 0xc5, 3),
            (65536, 0xc6, 5),
        ] {
            let v = Value::Bin((0..n).map(|i| i as u8).collect());
            let b = encode(&v);
            assert_eq!(b[0], tag, "bin len {n}");
            assert_eq!(b.len(), head_len + n);
            assert_eq!(rt(&v), v);
        }
    }

    #[test]
    fn array_map_ext_boundaries() {
        for (n, tag) in [
            (0, 0x90),
            (15, 0x9f),
            (16, 0xdc),
            (65535, 0xdc),
            (65536, 0xdd),
        ] {
            let v = Value::Array((0..n).map(|i| Value::UInt(i as u64 % 200)).collect());
            assert_eq!(encode(&v)[0], tag, "array len {n}");
            assert_eq!(rt(&v), v);
        }
        for (n, tag) in [
            (0, 0x80),
            (15, 0x8f),
            (16, 0xde),
            (65535, 0xde),
            (65536, 0xdf),
        ] {
            let v = Value::Map(
                (0..n)
                    .map(|i| (Value::Str(format!("k{i}")), Value::Int(-(i as i64) - 1)))
                    .collect(),
            );
            assert_eq!(encode(&v)[0], tag, "map len {n}");
            assert_eq!(rt(&v), v);
        }
        for (n, tag) in [
            (1, 0xd4),
            (2, 0xd5),
            (4, 0xd6),
            (8, 0xd7),
            (16, 0xd8),
            (0, 0xc7),
            (3, 0xc7),
            (256, 0xc8),
            (65536, 0xc9),
        ] {
            let v = Value::Ext(-3, vec![7; n]);
            assert_eq!(encode(&v)[0], tag, "ext len {n}");
            assert_eq!(rt(&v), v);
        }
    }

    fn sample() -> Value {
        Value::map([
            ("nil", Value::Nil),
            ("t", Value::Bool(true)),
            ("neg", Value::Int(-70000)),
            ("big", Value::UInt(1 << 40)),
            ("f32", Value::F32(0.25)),
            ("f64", Value::F64(-2.5e10)),
            ("s", Value::from("History: grabbed box")),
            ("bin", Value::Bin(vec![1, 2, 3, 0, 255])),
            (
                "arr",
                Value::Array(vec![
                    Value::UInt(1),
                    Value::Array(vec![Value::Nil]),
                    Value::map([("x", Value::UInt(3))]),
                ]),
            ),
            ("ext", Value::Ext(5, vec![1, 2, 3])),
            (
                "img",
                Value::from_ndarray(&NdArray::u8(vec![2, 2, 3], (0..12).collect()).unwrap()),
            ),
        ])
    }

    #[test]
    fn nested_round_trip() {
        let v = sample();
        assert_eq!(rt(&v), v);
    }

    #[test]
    fn truncated_prefixes_are_errors() {
        let b = encode(&sample());
        for n in 0..b.len() {
            assert!(decode(&b[..n], &lim()).is_err(), "prefix {n} decoded");
        }
        assert!(matches!(
            decode(&[b.as_slice(), &[0xc0]].concat(), &lim()),
            Err(WireError::TrailingBytes { count: 1 })
        ));
    }

    #[test]
    fn garbage_never_panics() {
        // Deterministic xorshift garbage, plus mutations of a valid message.
        let mut s = 0x9e3779b97f4a7c15u64;
        let mut next = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        };
        let base = encode(&sample());
        for _ in 0..20_000 {
            let len = (next() % 64) as usize;
            let g: Vec<u8> = (0..len).map(|_| next() as u8).collect();
            let _ = decode(&g, &lim());
            let mut m = base.clone();
            for _ in 0..1 + next() % 4 {
                let i = (next() as usize) % m.len();
                m[i] = next() as u8;
            }
            let _ = decode(&m, &lim());
        }
        // Huge claimed counts must fail fast without allocating.
        for b in [
            &[0xdd, 0xff, 0xff, 0xff, 0xff][..],
            &[0xdf, 0xff, 0xff, 0xff, 0xff],
            &[0xc6, 0xff, 0xff, 0xff, 0xff],
            &[0xdb, 0x7f, 0xff, 0xff, 0xff],
        ] {
            assert!(decode(b, &lim()).is_err());
        }
        assert!(matches!(
            decode(&[0xc1], &lim()),
            Err(WireError::Invalid { .. })
        ));
        assert!(matches!(
            decode(&[0xa2, 0xff, 0xfe], &lim()),
            Err(WireError::Invalid { .. })
        ));
    }

    #[test]
    fn depth_items_size_limits() {
        let l = Limits {
            max_depth: 4,
            max_items: 10,
            max_message: 64,
            ..Limits::default()
        };
        let mut v = Value::Nil;
        for _ in 0..4 {
            v = Value::Array(vec![v]);
        }
        assert_eq!(decode(&encode(&v), &l).unwrap(), v);
        let v5 = Value::Array(vec![v]);
        assert!(matches!(
            decode(&encode(&v5), &l),
            Err(WireError::TooDeep { limit: 4 })
        ));
        // 200k nested arrays: rejected by depth, no stack overflow.
        let deep = vec![0x91u8; 200_000];
        assert!(matches!(
            decode(&deep, &Limits::default()),
            Err(WireError::TooDeep { .. })
        ));
        let many = Value::Array(vec![Value::Nil; 11]);
        assert!(matches!(
            decode(&encode(&many), &l),
            Err(WireError::TooLarge {
                what: "msgpack element count",
                ..
            })
        ));
        let ten = Value::Array(vec![Value::Nil; 10]);
        assert!(decode(&encode(&ten), &l).is_ok());
        let big = Value::Bin(vec![0; 100]);
        assert!(matches!(
            decode(&encode(&big), &l),
            Err(WireError::TooLarge {
                what: "msgpack input",
                ..
            })
        ));
    }

    #[test]
    fn map_get_str_and_bin_keys() {
        let v = Value::Map(vec![
            (Value::Bin(b"a".to_vec()), Value::UInt(1)),
            (Value::Str("b".into()), Value::UInt(2)),
            (Value::UInt(3), Value::UInt(3)),
        ]);
        assert_eq!(v.get("a"), Some(&Value::UInt(1)));
        assert_eq!(v.get("b"), Some(&Value::UInt(2)));
        assert_eq!(v.get("3"), None);
        assert_eq!(Value::Nil.get("a"), None);
    }

    #[test]
    fn ndarray_tagged_map() {
        let a = NdArray::f32(vec![2, 3], &[0.0, 1.0, -2.5, 3.25, 1e-3, 7.0]).unwrap();
        let v = Value::from_ndarray(&a);
        assert_eq!(Value::from(a.clone()), v);
        // Exactly numpy's layout: bin keys, str dtype.
        assert_eq!(v.get("dtype"), Some(&Value::Str("<f4".into())));
        assert!(matches!(v.as_map().unwrap()[0].0, Value::Bin(_)));
        let back = rt(&v).as_ndarray().unwrap();
        assert_eq!(back, a);
        assert_eq!(
            back.to_f32_vec().unwrap(),
            vec![0.0, 1.0, -2.5, 3.25, 1e-3, 7.0]
        );
        assert!(NdArray::f32(vec![2, 2], &[1.0]).is_err());
        assert!(NdArray::u8(vec![usize::MAX, 2], vec![]).is_err());

        let mk = |dtype: &str, shape: Vec<u64>, data: Vec<u8>| {
            Value::Map(vec![
                (Value::Bin(b"__ndarray__".to_vec()), Value::Bool(true)),
                (Value::Bin(b"data".to_vec()), Value::Bin(data)),
                (Value::Bin(b"dtype".to_vec()), Value::Str(dtype.into())),
                (
                    Value::Bin(b"shape".to_vec()),
                    Value::Array(shape.into_iter().map(Value::UInt).collect()),
                ),
            ])
        };
        let f8: Vec<u8> = [1.5f64, -2.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        assert_eq!(
            mk("<f8", vec![2], f8)
                .as_ndarray()
                .unwrap()
                .to_f32_vec()
                .unwrap(),
            vec![1.5, -2.0]
        );
        let i8s: Vec<u8> = [-3i64, 300].iter().flat_map(|v| v.to_le_bytes()).collect();
        let a = mk("<i8", vec![2], i8s).as_ndarray().unwrap();
        assert_eq!(a.to_f32_vec().unwrap(), vec![-3.0, 300.0]);
        assert!(a.to_u8_vec().is_err());
        let i4: Vec<u8> = [7i32, 255].iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(
            mk("<i4", vec![2], i4)
                .as_ndarray()
                .unwrap()
                .to_u8_vec()
                .unwrap(),
            vec![7, 255]
        );
        assert_eq!(
            mk("|b1", vec![3], vec![1, 0, 1])
                .as_ndarray()
                .unwrap()
                .to_f32_vec()
                .unwrap(),
            vec![1.0, 0.0, 1.0]
        );
        assert_eq!(
            mk("|u1", vec![1, 2], vec![9, 200])
                .as_ndarray()
                .unwrap()
                .to_u8_vec()
                .unwrap(),
            vec![9, 200]
        );
        assert_eq!(
            mk(">i2", vec![1], vec![0xff, 0xfe])
                .as_ndarray()
                .unwrap()
                .to_f32_vec()
                .unwrap(),
            vec![-2.0]
        );
        assert_eq!(
            mk("<f2", vec![2], vec![0x00, 0x3c, 0x00, 0xc0])
                .as_ndarray()
                .unwrap()
                .to_f32_vec()
                .unwrap(),
            vec![1.0, -2.0]
        );
        assert_eq!(mk("<f4", vec![0, 3], vec![]).as_ndarray().unwrap().len(), 0);
        assert!(mk("<f4", vec![2], vec![0; 7]).as_ndarray().is_err());
        assert_eq!(
            mk("<U5", vec![1], vec![0; 20])
                .as_ndarray()
                .unwrap()
                .strings()
                .unwrap(),
            vec![String::new()]
        );
        assert!(mk("<U5", vec![1], vec![0; 20])
            .as_ndarray()
            .unwrap()
            .to_f32_vec()
            .is_err());
        assert!(mk("|O", vec![1], vec![0; 8]).as_ndarray().is_err());
        assert!(mk("<f3", vec![1], vec![0; 3]).as_ndarray().is_err());
        let neg = Value::Map(vec![
            (Value::Str("__ndarray__".into()), Value::Bool(true)),
            (Value::Str("data".into()), Value::Bin(vec![])),
            (Value::Str("dtype".into()), Value::Str("<f4".into())),
            (
                Value::Str("shape".into()),
                Value::Array(vec![Value::Int(-1)]),
            ),
        ]);
        assert!(neg.as_ndarray().is_err());
        assert!(Value::UInt(3).as_ndarray().is_err());
    }

    #[test]
    fn npgeneric_both_forms() {
        // unimem_sim protocol.py: raw bytes.
        let raw = Value::Map(vec![
            (Value::Bin(b"__npgeneric__".to_vec()), Value::Bool(true)),
            (
                Value::Bin(b"data".to_vec()),
                Value::Bin(0.5f32.to_le_bytes().to_vec()),
            ),
            (Value::Bin(b"dtype".to_vec()), Value::Str("<f4".into())),
        ]);
        assert_eq!(raw.npgeneric().unwrap(), Some(Value::F32(0.5)));
        assert_eq!(raw.as_f64(), Some(0.5));
        // openpi-client msgpack_numpy: obj.item().
        let item = Value::Map(vec![
            (Value::Bin(b"__npgeneric__".to_vec()), Value::Bool(true)),
            (Value::Bin(b"data".to_vec()), Value::Int(-4)),
            (Value::Bin(b"dtype".to_vec()), Value::Str("<i8".into())),
        ]);
        assert_eq!(item.as_i64(), Some(-4));
        let b = Value::Map(vec![
            (Value::Bin(b"__npgeneric__".to_vec()), Value::Bool(true)),
            (Value::Bin(b"data".to_vec()), Value::Bin(vec![1])),
            (Value::Bin(b"dtype".to_vec()), Value::Str("|b1".into())),
        ]);
        assert_eq!(b.as_bool(), Some(true));
        let short = Value::Map(vec![
            (Value::Bin(b"__npgeneric__".to_vec()), Value::Bool(true)),
            (Value::Bin(b"data".to_vec()), Value::Bin(vec![1, 2])),
            (Value::Bin(b"dtype".to_vec()), Value::Str("<f4".into())),
        ]);
        assert!(short.npgeneric().is_err());
        assert_eq!(short.as_f64(), None);
        assert_eq!(Value::map([("x", Value::Nil)]).npgeneric().unwrap(), None);
    }

    fn nd(dtype: &str, shape: Vec<u64>, data: Vec<u8>) -> Value {
        Value::Map(vec![
            (Value::Bin(b"__ndarray__".to_vec()), Value::Bool(true)),
            (Value::Bin(b"data".to_vec()), Value::Bin(data)),
            (Value::Bin(b"dtype".to_vec()), Value::Str(dtype.into())),
            (
                Value::Bin(b"shape".to_vec()),
                Value::Array(shape.into_iter().map(Value::UInt).collect()),
            ),
        ])
    }

    fn utf32(items: &[&str], width: usize, big: bool) -> Vec<u8> {
        let mut out = Vec::new();
        for s in items {
            let mut cs: Vec<u32> = s.chars().map(u32::from).collect();
            cs.resize(width, 0);
            for c in cs {
                out.extend(if big {
                    c.to_be_bytes()
                } else {
                    c.to_le_bytes()
                });
            }
        }
        out
    }

    #[test]
    fn numpy_string_arrays() {
        // np.array(["a", "bcd", ""]): '<U3', NUL-padded UTF-32LE.
        let a = nd("<U3", vec![3], utf32(&["a", "bcd", ""], 3, false));
        let a = a.as_ndarray().unwrap();
        assert_eq!(a.strings().unwrap(), vec!["a", "bcd", ""]);
        assert!(a.to_f32_vec().is_err() && a.to_u8_vec().is_err());
        assert!(a.byte_strings().is_err());
        let be = nd(">U2", vec![1], utf32(&["hé"], 2, true));
        assert_eq!(be.as_ndarray().unwrap().strings().unwrap(), vec!["hé"]);
        // A 0-d prompt, as np.array("pick up") packs.
        let p = nd("<U7", vec![], utf32(&["pick up"], 7, false));
        assert_eq!(p.text().as_deref(), Some("pick up"));
        assert_eq!(
            nd("<U3", vec![3], utf32(&["a", "b", "c"], 3, false)).text(),
            None
        );
        // np.array([b"xy", b"z"]): '|S2'; interior NULs stay, trailing ones are padding.
        let b = nd("|S2", vec![2], b"xyz\0".to_vec()).as_ndarray().unwrap();
        assert_eq!(
            b.byte_strings().unwrap(),
            vec![b"xy".to_vec(), b"z".to_vec()]
        );
        assert_eq!(b.strings().unwrap(), vec!["xy", "z"]);
        assert!(b.to_u8_vec().is_err(), "|S1-like bytes are not u8 pixels");
        let s1 = nd("|S1", vec![2], b"a\0".to_vec()).as_ndarray().unwrap();
        assert!(s1.to_u8_vec().is_err());
        let nul = nd("|S3", vec![1], b"a\0b".to_vec()).as_ndarray().unwrap();
        assert_eq!(nul.byte_strings().unwrap(), vec![b"a\0b".to_vec()]);
        let bad_utf8 = nd("|S1", vec![1], vec![0xff]).as_ndarray().unwrap();
        assert!(bad_utf8.strings().is_err());
        // Not a Unicode scalar (a surrogate), a length mismatch, zero-width items.
        let sur = nd("<U1", vec![1], 0xd800u32.to_le_bytes().to_vec());
        assert!(sur.as_ndarray().unwrap().strings().is_err());
        assert!(nd("<U2", vec![1], vec![0; 4]).as_ndarray().is_err());
        let empty = nd("<U0", vec![2, 2], vec![]).as_ndarray().unwrap();
        assert_eq!(empty.strings().unwrap(), vec![""; 4]);
        assert!(nd("<U0", vec![1 << 40, 1 << 40], vec![])
            .as_ndarray()
            .is_err());
        assert!(nd("<U0", vec![u64::MAX, 2], vec![]).as_ndarray().is_err());
        assert!(Dtype::parse("<U99999999999999999999").is_err());
        assert!(Dtype::parse("<U4611686018427387904").is_err());
    }

    #[test]
    fn numpy_string_scalars() {
        let g = |dtype: &str, data: Value| {
            Value::Map(vec![
                (Value::Bin(b"__npgeneric__".to_vec()), Value::Bool(true)),
                (Value::Bin(b"data".to_vec()), data),
                (Value::Bin(b"dtype".to_vec()), Value::Str(dtype.into())),
            ])
        };
        // openpi's msgpack_numpy: obj.item().
        let u = g("<U5", Value::Str("hello".into()));
        assert_eq!(u.npgeneric().unwrap(), Some(Value::Str("hello".into())));
        assert_eq!(u.text().as_deref(), Some("hello"));
        assert_eq!(u.as_f64(), None);
        let s = g("|S3", Value::Bin(b"ab".to_vec()));
        assert_eq!(s.npgeneric().unwrap(), Some(Value::Bin(b"ab".to_vec())));
        // unimem_sim's protocol.py: obj.tobytes().
        let raw = g("<U3", Value::Bin(utf32(&["hé"], 3, false)));
        assert_eq!(raw.text().as_deref(), Some("hé"));
        assert!(g("<U3", Value::Bin(vec![0; 8])).npgeneric().is_err());
        assert!(g("|S2", Value::Bin(b"abc".to_vec())).npgeneric().is_err());
        assert!(g("<U3", Value::UInt(1)).npgeneric().is_err());
        assert_eq!(
            g("<U0", Value::Str(String::new())).text().as_deref(),
            Some("")
        );
    }

    #[test]
    fn f16_through_half() {
        let v = |bits: u16| {
            nd("<f2", vec![1], bits.to_le_bytes().to_vec())
                .as_ndarray()
                .unwrap()
                .to_f32_vec()
                .unwrap()[0]
        };
        assert_eq!(v(0x3c00), 1.0);
        assert_eq!(v(0xc000), -2.0);
        assert_eq!(v(0x0001), 2f32.powi(-24)); // smallest subnormal
        assert_eq!(v(0x8000).to_bits(), (-0.0f32).to_bits());
        assert_eq!(v(0x7bff), 65504.0); // largest finite
        assert_eq!(v(0xfc00), f32::NEG_INFINITY);
        assert!(v(0x7e00).is_nan());
        let be = nd(">f2", vec![1], vec![0x3c, 0x00]).as_ndarray().unwrap();
        assert_eq!(be.to_f32_vec().unwrap(), vec![1.0]);
    }
}
