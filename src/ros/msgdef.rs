//! ROS message definitions (`.msg` text of ROS 1 bags, `ros2msg` schemas of MCAP, db3 type names).
//!
//! A schema is the top-level definition followed by its dependencies, each introduced by a line of
//! `=` characters and a `MSG: pkg/Name` line. The same grammar covers ROS 1 and ROS 2; ROS 2 adds
//! bounded sequences (`T[<=N]`, `string<=N`) and default values, which decoding ignores.

use std::collections::BTreeMap;

/// Errors while parsing a message definition.
#[derive(Debug, thiserror::Error)]
pub enum DefError {
    /// A line could not be read as `TYPE NAME`.
    #[error("bad field line {line:?} in definition of {ty}")]
    BadLine { ty: String, line: String },
    /// A field refers to a type that neither the schema nor the built-in set defines.
    #[error("type {missing} used by {ty} is not defined in the schema")]
    Missing { ty: String, missing: String },
    /// Definitions nest deeper than any real message (a cycle).
    #[error("message definition of {0} is recursive or nested too deeply")]
    TooDeep(String),
}

/// Primitive wire types.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Prim {
    Bool,
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
    String,
    /// ROS 1 `time` (u32 sec, u32 nsec).
    Time,
    /// ROS 1 `duration` (i32 sec, i32 nsec).
    Duration,
}

impl Prim {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "bool" => Prim::Bool,
            "int8" => Prim::I8,
            "uint8" | "byte" | "char" => Prim::U8,
            "int16" => Prim::I16,
            "uint16" => Prim::U16,
            "int32" => Prim::I32,
            "uint32" => Prim::U32,
            "int64" => Prim::I64,
            "uint64" => Prim::U64,
            "float32" => Prim::F32,
            "float64" => Prim::F64,
            "string" | "wstring" => Prim::String,
            "time" => Prim::Time,
            "duration" => Prim::Duration,
            _ => return None,
        })
    }

    /// Size on the wire (strings: their length prefix).
    pub fn size(self) -> usize {
        match self {
            Prim::Bool | Prim::I8 | Prim::U8 => 1,
            Prim::I16 | Prim::U16 => 2,
            Prim::I32 | Prim::U32 | Prim::F32 | Prim::String => 4,
            Prim::I64 | Prim::U64 | Prim::F64 | Prim::Time | Prim::Duration => 8,
        }
    }
}

/// Element type of a field.
#[derive(Debug, Clone, PartialEq)]
pub enum FieldType {
    Prim(Prim),
    /// Index into [`Schema::types`].
    Msg(usize),
}

/// Array shape of a field.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shape {
    Scalar,
    Fixed(usize),
    /// Dynamic or bounded sequence: a length prefix on the wire.
    Seq,
}

#[derive(Debug, Clone)]
pub struct Field {
    pub name: String,
    pub ty: FieldType,
    pub shape: Shape,
}

#[derive(Debug, Clone)]
pub struct MsgType {
    pub name: String,
    pub fields: Vec<Field>,
}

impl MsgType {
    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.fields.iter().position(|f| f.name == name)
    }
}

/// A resolved schema: `types[0]` is the top-level message.
#[derive(Debug, Clone)]
pub struct Schema {
    pub types: Vec<MsgType>,
}

/// Normalises `pkg/msg/Name` and `pkg/Name` to `pkg/Name`.
pub fn normalize_type_name(name: &str) -> String {
    let parts: Vec<&str> = name.split('/').collect();
    match parts.as_slice() {
        [pkg, "msg", n] => format!("{pkg}/{n}"),
        _ => name.to_string(),
    }
}

fn package_of(name: &str) -> &str {
    name.split('/').next().unwrap_or("")
}

impl Schema {
    /// Parses a definition for `top_type`; types missing from the text are taken from the built-in
    /// set of standard messages (for db3 files and schemaless channels).
    pub fn parse(top_type: &str, text: &str) -> Result<Schema, DefError> {
        let top = normalize_type_name(top_type);
        let mut raw: BTreeMap<String, String> = BTreeMap::new();
        let mut current = top.clone();
        let mut body = String::new();
        for line in text.lines() {
            let t = line.trim();
            if t.len() >= 3 && t.chars().all(|c| c == '=') {
                raw.entry(current.clone())
                    .or_insert(std::mem::take(&mut body));
                continue;
            }
            if let Some(rest) = t.strip_prefix("MSG:") {
                current = normalize_type_name(rest.trim());
                continue;
            }
            body.push_str(line);
            body.push('\n');
        }
        raw.entry(current).or_insert(body);
        let mut schema = Schema { types: Vec::new() };
        let mut index: BTreeMap<String, usize> = BTreeMap::new();
        schema.resolve(&top, &raw, &mut index, 0)?;
        Ok(schema)
    }

    fn resolve(
        &mut self,
        name: &str,
        raw: &BTreeMap<String, String>,
        index: &mut BTreeMap<String, usize>,
        depth: usize,
    ) -> Result<usize, DefError> {
        if let Some(&i) = index.get(name) {
            return Ok(i);
        }
        if depth > 32 {
            return Err(DefError::TooDeep(name.to_string()));
        }
        let text = match raw.get(name) {
            Some(t) => t.clone(),
            None => match super::builtin::definition(name) {
                Some(t) => t.to_string(),
                None => {
                    return Err(DefError::Missing {
                        ty: "schema".into(),
                        missing: name.to_string(),
                    });
                }
            },
        };
        let slot = self.types.len();
        self.types.push(MsgType {
            name: name.to_string(),
            fields: Vec::new(),
        });
        index.insert(name.to_string(), slot);
        let mut fields = Vec::new();
        for line in text.lines() {
            let line = line.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let mut it = line.split_whitespace();
            let (Some(ty), Some(fname)) = (it.next(), it.next()) else {
                return Err(DefError::BadLine {
                    ty: name.into(),
                    line: line.into(),
                });
            };
            // Constants (`int32 X=1`, or `X = 1`) carry no data on the wire.
            if fname.contains('=') || it.next() == Some("=") || ty.replace("<=", "").contains('=') {
                continue;
            }
            let (base, shape) = match ty.find('[') {
                Some(p) => {
                    let inner = ty[p + 1..].trim_end_matches(']');
                    let shape = if inner.is_empty() || inner.starts_with("<=") {
                        Shape::Seq
                    } else {
                        match inner.parse::<usize>() {
                            Ok(n) => Shape::Fixed(n),
                            Err(_) => {
                                return Err(DefError::BadLine {
                                    ty: name.into(),
                                    line: line.into(),
                                });
                            }
                        }
                    };
                    (&ty[..p], shape)
                }
                None => (ty, Shape::Scalar),
            };
            // Bounded strings (`string<=10`) are plain strings on the wire.
            let base = base.split("<=").next().unwrap_or(base);
            let fty = if let Some(p) = Prim::parse(base) {
                FieldType::Prim(p)
            } else {
                let full = if base == "Header" {
                    "std_msgs/Header".to_string()
                } else if base.contains('/') {
                    normalize_type_name(base)
                } else {
                    format!("{}/{}", package_of(name), base)
                };
                let full = if raw.contains_key(&full) || super::builtin::definition(&full).is_some()
                {
                    full
                } else if raw.contains_key(base) {
                    base.to_string()
                } else {
                    return Err(DefError::Missing {
                        ty: name.into(),
                        missing: full,
                    });
                };
                FieldType::Msg(self.resolve(&full, raw, index, depth + 1)?)
            };
            fields.push(Field {
                name: fname.to_string(),
                ty: fty,
                shape,
            });
        }
        self.types[slot].fields = fields;
        Ok(slot)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_dependencies_constants_and_bounds() {
        let text = "uint8 A=1\nHeader header\nfloat64[9] k\nstring<=8 s\nint32[<=4] b\ngeometry_msgs/Point[] pts\n\
                    ================================================================================\n\
                    MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n";
        let s = Schema::parse("my_pkg/msg/Thing", text).expect("parse");
        // Point was written as a bare name; it resolves through the raw map.
        let top = &s.types[0];
        assert_eq!(top.fields.len(), 5);
        assert_eq!(top.fields[1].shape, Shape::Fixed(9));
        assert_eq!(top.fields[3].shape, Shape::Seq);
        assert!(matches!(top.fields[2].ty, FieldType::Prim(Prim::String)));
    }

    #[test]
    fn missing_type_is_an_error() {
        let err = Schema::parse("a/B", "c/D x\n").expect_err("must fail");
        assert!(err.to_string().contains("c/D"));
    }
}
