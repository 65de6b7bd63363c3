//! Schema-driven decoding of serialized ROS messages (ROS 2 CDR of either endianness, ROS 1).
//!
//! Decoding walks a [`Schema`] and yields a [`Value`] tree that borrows byte arrays from the
//! input, so a multi-megabyte PointCloud2 payload is never copied here. Every length read from
//! the wire is checked against the bytes left before anything is allocated.

use super::msgdef::{FieldType, Prim, Schema, Shape};
use std::borrow::Cow;

/// Errors while decoding one message.
#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    #[error("message ends at byte {at} while reading {what} ({len} bytes total)")]
    Truncated { what: String, at: usize, len: usize },
    #[error("length {n} of {what} at byte {at} exceeds the {left} bytes left")]
    OversizedLength {
        what: String,
        n: u64,
        at: usize,
        left: usize,
    },
    #[error("unsupported CDR encapsulation {0:#06x}")]
    Encapsulation(u16),
    #[error("field {field} missing or of unexpected type in {ty}")]
    Field { ty: String, field: String },
}

/// Wire format of a message body.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wire {
    /// ROS 2: CDR with a 4-byte encapsulation header.
    Cdr,
    /// ROS 1: little endian, packed, u32 length prefixes.
    Ros1,
}

/// A decoded value.
#[derive(Debug, Clone)]
pub enum Value<'a> {
    Bool(bool),
    Int(i64),
    UInt(u64),
    Float(f64),
    Str(Cow<'a, str>),
    /// uint8/int8 arrays (the payload of clouds and images), borrowed.
    Bytes(&'a [u8]),
    /// Float arrays kept flat (covariances, ranges).
    Floats(Vec<f64>),
    /// Integer arrays of 16 to 64 bits (uint64 beyond `i64::MAX` stays an `Array`), kept flat:
    /// per-point arrays of simulator truth run to tens of thousands of elements a message.
    Ints(Vec<i64>),
    Array(Vec<Value<'a>>),
    /// Fields in schema order; `.1` indexes into `Schema::types`.
    Msg(Vec<Value<'a>>, usize),
    /// ROS 1 time/duration as nanoseconds.
    Stamp(i64),
}

impl<'a> Value<'a> {
    pub fn as_f64(&self) -> Option<f64> {
        match *self {
            Value::Float(v) => Some(v),
            Value::Int(v) => Some(v as f64),
            Value::UInt(v) => Some(v as f64),
            _ => None,
        }
    }
    pub fn as_u64(&self) -> Option<u64> {
        match *self {
            Value::UInt(v) => Some(v),
            Value::Int(v) if v >= 0 => Some(v as u64),
            Value::Bool(b) => Some(b as u64),
            _ => None,
        }
    }
    pub fn as_i64(&self) -> Option<i64> {
        match *self {
            Value::Int(v) => Some(v),
            Value::UInt(v) => i64::try_from(v).ok(),
            _ => None,
        }
    }
    pub fn as_bool(&self) -> Option<bool> {
        match *self {
            Value::Bool(b) => Some(b),
            Value::UInt(v) => Some(v != 0),
            _ => None,
        }
    }
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }
}

/// A decoded message with access to fields by name.
pub struct Msg<'s, 'a> {
    pub schema: &'s Schema,
    pub value: Value<'a>,
}

/// A view of one struct value.
#[derive(Clone, Copy)]
pub struct View<'s, 'v, 'a> {
    schema: &'s Schema,
    fields: &'v [Value<'a>],
    ty: usize,
}

impl<'s, 'a> Msg<'s, 'a> {
    pub fn root<'v>(&'v self) -> View<'s, 'v, 'a> {
        match &self.value {
            Value::Msg(f, t) => View {
                schema: self.schema,
                fields: f,
                ty: *t,
            },
            _ => View {
                schema: self.schema,
                fields: &[],
                ty: 0,
            },
        }
    }
}

impl<'s, 'v, 'a> View<'s, 'v, 'a> {
    pub fn type_name(&self) -> &str {
        &self.schema.types[self.ty].name
    }
    fn err(&self, field: &str) -> DecodeError {
        DecodeError::Field {
            ty: self.type_name().to_string(),
            field: field.to_string(),
        }
    }
    pub fn get(&self, name: &str) -> Result<&'v Value<'a>, DecodeError> {
        let i = self.schema.types[self.ty]
            .index_of(name)
            .ok_or_else(|| self.err(name))?;
        self.fields.get(i).ok_or_else(|| self.err(name))
    }
    pub fn has(&self, name: &str) -> bool {
        self.schema.types[self.ty].index_of(name).is_some()
    }
    pub fn msg(&self, name: &str) -> Result<View<'s, 'v, 'a>, DecodeError> {
        match self.get(name)? {
            Value::Msg(f, t) => Ok(View {
                schema: self.schema,
                fields: f,
                ty: *t,
            }),
            _ => Err(self.err(name)),
        }
    }
    pub fn f64(&self, name: &str) -> Result<f64, DecodeError> {
        self.get(name)?.as_f64().ok_or_else(|| self.err(name))
    }
    pub fn u64(&self, name: &str) -> Result<u64, DecodeError> {
        self.get(name)?.as_u64().ok_or_else(|| self.err(name))
    }
    pub fn bool(&self, name: &str) -> Result<bool, DecodeError> {
        self.get(name)?.as_bool().ok_or_else(|| self.err(name))
    }
    pub fn str(&self, name: &str) -> Result<&'v str, DecodeError> {
        self.get(name)?.as_str().ok_or_else(|| self.err(name))
    }
    pub fn bytes(&self, name: &str) -> Result<&'a [u8], DecodeError> {
        match self.get(name)? {
            Value::Bytes(b) => Ok(b),
            _ => Err(self.err(name)),
        }
    }
    pub fn floats(&self, name: &str) -> Result<&'v [f64], DecodeError> {
        match self.get(name)? {
            Value::Floats(b) => Ok(b),
            _ => Err(self.err(name)),
        }
    }
    pub fn ints(&self, name: &str) -> Result<&'v [i64], DecodeError> {
        match self.get(name)? {
            Value::Ints(b) => Ok(b),
            _ => Err(self.err(name)),
        }
    }
    /// Elements of an array of messages.
    pub fn msgs(&self, name: &str) -> Result<Vec<View<'s, 'v, 'a>>, DecodeError> {
        match self.get(name)? {
            Value::Array(items) => items
                .iter()
                .map(|v| match v {
                    Value::Msg(f, t) => Ok(View {
                        schema: self.schema,
                        fields: f,
                        ty: *t,
                    }),
                    _ => Err(self.err(name)),
                })
                .collect(),
            _ => Err(self.err(name)),
        }
    }
    /// A stamp in nanoseconds: ROS 2 `builtin_interfaces/Time` or ROS 1 `time`.
    pub fn stamp_ns(&self, name: &str) -> Result<i64, DecodeError> {
        match self.get(name)? {
            Value::Stamp(ns) => Ok(*ns),
            Value::Msg(..) => {
                let t = self.msg(name)?;
                let sec = t.get("sec")?.as_i64().ok_or_else(|| self.err(name))?;
                let nsec = t.get("nanosec")?.as_i64().ok_or_else(|| self.err(name))?;
                Ok(sec * 1_000_000_000 + nsec)
            }
            _ => Err(self.err(name)),
        }
    }
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    /// Alignment origin (after the CDR header); `None` for ROS 1 (packed).
    origin: Option<usize>,
    big: bool,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], DecodeError> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.buf.len())
            .ok_or_else(|| DecodeError::Truncated {
                what: what.to_string(),
                at: self.pos,
                len: self.buf.len(),
            })?;
        let s = &self.buf[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn align(&mut self, n: usize) {
        if let Some(o) = self.origin {
            let rel = self.pos - o;
            let pad = (n - rel % n) % n;
            self.pos = (self.pos + pad).min(self.buf.len());
        }
    }
    fn arr<const N: usize>(&mut self, what: &str) -> Result<[u8; N], DecodeError> {
        self.align(N);
        let s = self.take(N, what)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        if self.big {
            a.reverse();
        }
        Ok(a)
    }
    fn u32(&mut self, what: &str) -> Result<u32, DecodeError> {
        Ok(u32::from_le_bytes(self.arr::<4>(what)?))
    }
    /// A sequence length, bounded by the bytes that are left at `min_elem` bytes per element.
    fn len(&mut self, what: &str, min_elem: usize) -> Result<usize, DecodeError> {
        let at = self.pos;
        let n = self.u32(what)? as usize;
        let left = self.buf.len() - self.pos;
        if n.saturating_mul(min_elem.max(1)) > left {
            return Err(DecodeError::OversizedLength {
                what: what.into(),
                n: n as u64,
                at,
                left,
            });
        }
        Ok(n)
    }
    fn prim(&mut self, p: Prim, what: &str) -> Result<Value<'a>, DecodeError> {
        Ok(match p {
            Prim::Bool => Value::Bool(self.take(1, what)?[0] != 0),
            Prim::I8 => Value::Int(self.take(1, what)?[0] as i8 as i64),
            Prim::U8 => Value::UInt(self.take(1, what)?[0] as u64),
            Prim::I16 => Value::Int(i16::from_le_bytes(self.arr(what)?) as i64),
            Prim::U16 => Value::UInt(u16::from_le_bytes(self.arr(what)?) as u64),
            Prim::I32 => Value::Int(i32::from_le_bytes(self.arr(what)?) as i64),
            Prim::U32 => Value::UInt(u32::from_le_bytes(self.arr(what)?) as u64),
            Prim::I64 => Value::Int(i64::from_le_bytes(self.arr(what)?)),
            Prim::U64 => Value::UInt(u64::from_le_bytes(self.arr(what)?)),
            Prim::F32 => Value::Float(f32::from_le_bytes(self.arr(what)?) as f64),
            Prim::F64 => Value::Float(f64::from_le_bytes(self.arr(what)?)),
            Prim::String => {
                let n = self.len(what, 1)?;
                let raw = self.take(n, what)?;
                // CDR counts the NUL terminator; ROS 1 does not write one.
                let raw = if self.origin.is_some() {
                    raw.strip_suffix(&[0]).unwrap_or(raw)
                } else {
                    raw
                };
                Value::Str(String::from_utf8_lossy(raw))
            }
            Prim::Time => {
                let s = self.u32(what)? as i64;
                let ns = self.u32(what)? as i64;
                Value::Stamp(s * 1_000_000_000 + ns)
            }
            Prim::Duration => {
                let s = self.u32(what)? as i32 as i64;
                let ns = self.u32(what)? as i32 as i64;
                Value::Stamp(s * 1_000_000_000 + ns)
            }
        })
    }

    fn msg(&mut self, schema: &Schema, ty: usize, depth: usize) -> Result<Value<'a>, DecodeError> {
        let t = &schema.types[ty];
        let mut out = Vec::with_capacity(t.fields.len());
        for f in &t.fields {
            let n = match f.shape {
                Shape::Scalar => {
                    out.push(self.one(schema, &f.ty, &f.name, depth)?);
                    continue;
                }
                Shape::Fixed(n) => n,
                Shape::Seq => {
                    let min = match f.ty {
                        FieldType::Prim(p) => p.size(),
                        FieldType::Msg(_) => 0,
                    };
                    self.len(&f.name, min)?
                }
            };
            out.push(match f.ty {
                FieldType::Prim(Prim::U8 | Prim::I8) => Value::Bytes(self.take(n, &f.name)?),
                FieldType::Prim(p @ (Prim::F32 | Prim::F64)) => {
                    Value::Floats(self.numbers(p, n, &f.name, |b| match b.len() {
                        4 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                        _ => f64::from_le_bytes(b.try_into().unwrap_or([0; 8])),
                    })?)
                }
                FieldType::Prim(
                    p @ (Prim::I16 | Prim::U16 | Prim::I32 | Prim::U32 | Prim::I64),
                ) => Value::Ints(self.numbers(p, n, &f.name, |b| match p {
                    Prim::I16 => i16::from_le_bytes([b[0], b[1]]) as i64,
                    Prim::U16 => u16::from_le_bytes([b[0], b[1]]) as i64,
                    Prim::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as i64,
                    Prim::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as i64,
                    _ => i64::from_le_bytes(b.try_into().unwrap_or([0; 8])),
                })?),
                _ => {
                    let mut v = Vec::with_capacity(n.min(1024));
                    for _ in 0..n {
                        v.push(self.one(schema, &f.ty, &f.name, depth)?);
                    }
                    Value::Array(v)
                }
            });
        }
        Ok(Value::Msg(out, ty))
    }

    /// `n` fixed-size numbers in one pass: CDR aligns the first element only (the size of each
    /// is its alignment), and `get` sees each element's bytes little-endian.
    fn numbers<T>(
        &mut self,
        p: Prim,
        n: usize,
        what: &str,
        get: impl Fn(&[u8]) -> T,
    ) -> Result<Vec<T>, DecodeError> {
        let size = p.size();
        if n == 0 {
            return Ok(Vec::new());
        }
        self.align(size);
        let bytes = n
            .checked_mul(size)
            .ok_or_else(|| DecodeError::OversizedLength {
                what: what.into(),
                n: n as u64,
                at: self.pos,
                left: self.buf.len() - self.pos,
            })?;
        let raw = self.take(bytes, what)?;
        let big = self.big;
        Ok(raw
            .chunks_exact(size)
            .map(|c| {
                if big {
                    let mut b = [0u8; 8];
                    for (d, s) in b[..size].iter_mut().zip(c.iter().rev()) {
                        *d = *s;
                    }
                    get(&b[..size])
                } else {
                    get(c)
                }
            })
            .collect())
    }

    fn one(
        &mut self,
        schema: &Schema,
        ty: &FieldType,
        name: &str,
        depth: usize,
    ) -> Result<Value<'a>, DecodeError> {
        match ty {
            FieldType::Prim(p) => self.prim(*p, name),
            FieldType::Msg(i) => self.msg(schema, *i, depth + 1),
        }
    }
}

/// Decodes one message body.
pub fn decode<'s, 'a>(
    schema: &'s Schema,
    wire: Wire,
    data: &'a [u8],
) -> Result<Msg<'s, 'a>, DecodeError> {
    let (origin, big) = match wire {
        Wire::Ros1 => (None, false),
        Wire::Cdr => {
            if data.len() < 4 {
                return Err(DecodeError::Truncated {
                    what: "CDR header".into(),
                    at: 0,
                    len: data.len(),
                });
            }
            let kind = u16::from_be_bytes([data[0], data[1]]);
            match kind {
                0x0000 => (Some(4), true),
                0x0001 => (Some(4), false),
                k => return Err(DecodeError::Encapsulation(k)),
            }
        }
    };
    let mut r = Reader {
        buf: data,
        pos: origin.unwrap_or(0),
        origin,
        big,
    };
    let value = r.msg(schema, 0, 0)?;
    Ok(Msg { schema, value })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros::cdr::CdrWriter;

    fn schema(name: &str) -> Schema {
        let text = crate::ros::builtin::ros2msg_schema(name).expect("builtin");
        Schema::parse(name, &text).expect("parse")
    }

    #[test]
    fn cdr_round_trip_of_a_header_and_aligned_doubles() {
        let s = schema("geometry_msgs/PoseStamped");
        let mut w = CdrWriter::new();
        w.i32(12);
        w.u32(34);
        w.string("odom");
        for v in [1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0] {
            w.f64(v);
        }
        let bytes = w.finish();
        let m = decode(&s, Wire::Cdr, &bytes).expect("decode");
        let root = m.root();
        let h = root.msg("header").expect("header");
        assert_eq!(h.stamp_ns("stamp").expect("stamp"), 12_000_000_034);
        assert_eq!(h.str("frame_id").expect("frame"), "odom");
        let p = root
            .msg("pose")
            .and_then(|p| p.msg("position"))
            .expect("pos");
        assert_eq!(p.f64("z").expect("z"), 3.0);
    }

    #[test]
    fn big_endian_cdr_decodes() {
        let s = schema("builtin_interfaces/Time");
        let bytes = [0x00, 0x00, 0, 0, 0, 0, 0, 7, 0, 0, 0, 9];
        let m = decode(&s, Wire::Cdr, &bytes).expect("decode");
        assert_eq!(m.root().u64("nanosec").expect("ns"), 9);
        assert_eq!(m.root().get("sec").expect("s").as_i64(), Some(7));
    }

    /// ActorStates in CDR of either endianness: uint32 and float32 arrays decode in bulk to the
    /// same values, with the padding before each array honoured.
    #[test]
    fn numeric_arrays_decode_in_either_endianness() {
        let s = schema("sogm_msgs/ActorStates");
        for big in [false, true] {
            let mut b: Vec<u8> = vec![0x00, if big { 0x00 } else { 0x01 }, 0, 0];
            let u32b = |b: &mut Vec<u8>, v: u32| {
                while (b.len() - 4) % 4 != 0 {
                    b.push(0);
                }
                b.extend(if big {
                    v.to_be_bytes()
                } else {
                    v.to_le_bytes()
                });
            };
            u32b(&mut b, 5); // stamp sec
            u32b(&mut b, 6); // nanosec
            u32b(&mut b, 2); // frame_id "m" + NUL
            b.extend(b"m\0");
            u32b(&mut b, 3); // id
            for v in [7u32, 8, 4_000_000_000] {
                u32b(&mut b, v);
            }
            for base in [1.5f32, -2.0, 0.25, 3.0] {
                u32b(&mut b, 3);
                for k in 0..3 {
                    u32b(&mut b, (base * (k + 1) as f32).to_bits());
                }
            }
            u32b(&mut b, 3); // behaviour
            b.extend([1u8, 2, 3]);
            let m = decode(&s, Wire::Cdr, &b).expect("decode");
            let r = m.root();
            assert_eq!(
                r.ints("id").expect("id"),
                &[7, 8, 4_000_000_000],
                "big {big}"
            );
            assert_eq!(r.floats("x").expect("x"), &[1.5, 3.0, 4.5]);
            assert_eq!(r.floats("vy").expect("vy"), &[3.0, 6.0, 9.0]);
            assert_eq!(r.bytes("behaviour").expect("b"), &[1, 2, 3]);
            // A cut array is an error, not a short read.
            assert!(decode(&s, Wire::Cdr, &b[..b.len() - 20]).is_err());
        }
    }

    #[test]
    fn oversized_sequence_length_is_rejected_before_allocation() {
        let s = schema("std_msgs/String");
        let bytes = [0x00, 0x01, 0, 0, 0xff, 0xff, 0xff, 0x7f, b'a'];
        let err = decode(&s, Wire::Cdr, &bytes).err().expect("must fail");
        assert!(matches!(err, DecodeError::OversizedLength { .. }), "{err}");
    }
}
