//! Parser for ROS `.msg` definition texts (ros1msg and ros2msg) into a compiled [`MessageLayout`].
//!
//! The text is the top-level definition followed by dependency sections, each introduced by a line
//! of `=` characters and a `MSG: pkg/Type` (or `pkg/msg/Type`) line. Only types reachable from the
//! top-level type are compiled. Constants and ROS 2 default values are recognised and skipped,
//! since they do not appear on the wire.

use std::collections::HashMap;
use std::sync::Arc;

use super::extract::{self, Program};
use super::DecodeError;
use crate::source::SchemaDef;

/// Which dialect the definition is written in; it decides what `Header`, `time` and
/// `duration` mean on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DefinitionFlavor {
    Ros1,
    Ros2,
}

/// A type with a fixed wire layout that is read directly rather than through a nested struct.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Primitive {
    Bool,
    Int8,
    UInt8,
    Int16,
    UInt16,
    Int32,
    UInt32,
    Int64,
    UInt64,
    Float32,
    Float64,
    String,
    WString,
    /// ROS 1 `time`: uint32 sec, uint32 nsec.
    Time,
    /// ROS 1 `duration`: int32 sec, int32 nsec.
    Duration,
    /// `builtin_interfaces/Time` and `builtin_interfaces/Duration`: int32 sec, uint32 nanosec.
    Ros2Time,
}

impl Primitive {
    /// Size on the wire, or None for variable-length strings.
    pub fn fixed_size(self) -> Option<usize> {
        use Primitive::*;
        match self {
            Bool | Int8 | UInt8 => Some(1),
            Int16 | UInt16 => Some(2),
            Int32 | UInt32 | Float32 => Some(4),
            Int64 | UInt64 | Float64 | Time | Duration | Ros2Time => Some(8),
            String | WString => None,
        }
    }

    /// CDR alignment: each primitive aligns to its own size; the two-word time types align to 4
    /// because CDR treats them as a struct of two 4-byte integers.
    pub fn cdr_alignment(self) -> usize {
        use Primitive::*;
        match self {
            Bool | Int8 | UInt8 => 1,
            Int16 | UInt16 => 2,
            Int32 | UInt32 | Float32 | String | WString | Time | Duration | Ros2Time => 4,
            Int64 | UInt64 | Float64 => 8,
        }
    }

    /// Whether the field holds a time or duration (which has `sec` and `nsec` parts).
    pub fn is_time(self) -> bool {
        matches!(
            self,
            Primitive::Time | Primitive::Duration | Primitive::Ros2Time
        )
    }

    fn from_name(name: &str, flavor: DefinitionFlavor) -> Option<Primitive> {
        use Primitive::*;
        Some(match name {
            "bool" => Bool,
            "int8" => Int8,
            // ROS 1 `byte` is documented as int8 but used for raw bytes; ROS 2 `byte` is an octet.
            "byte" | "uint8" => UInt8,
            // ROS 1 `char` is an alias of uint8; ROS 2 `char` is a single byte too.
            "char" => UInt8,
            "int16" => Int16,
            "uint16" => UInt16,
            "int32" => Int32,
            "uint32" => UInt32,
            "int64" => Int64,
            "uint64" => UInt64,
            "float32" => Float32,
            "float64" => Float64,
            "string" => String,
            "wstring" => WString,
            "time" if flavor == DefinitionFlavor::Ros1 => Time,
            "duration" if flavor == DefinitionFlavor::Ros1 => Duration,
            "time" | "duration" => Ros2Time,
            _ => return None,
        })
    }
}

/// What a field holds: a primitive or a nested message (an index into [`MessageLayout::types`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FieldKind {
    Primitive(Primitive),
    Message(usize),
}

/// Whether a field is a single value or an array, and how the array length is carried.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ArrayKind {
    Single,
    /// `T[N]`: no length on the wire.
    Fixed(usize),
    /// `T[]` or `T[<=N]`: a uint32 element count precedes the elements.
    Dynamic,
}

/// One field of a compiled message type.
#[derive(Debug, Clone)]
pub struct FieldDef {
    pub name: String,
    pub kind: FieldKind,
    pub array: ArrayKind,
}

/// One compiled message type.
#[derive(Debug, Clone)]
pub struct MessageType {
    /// Canonical `pkg/Type` name (the `/msg/` part of ROS 2 names removed).
    pub name: String,
    pub fields: Vec<FieldDef>,
    /// A lower bound on the encoded size in bytes, used to reject impossible array counts.
    pub min_size: usize,
}

/// A compiled message definition: the top-level type is `types[0]`.
#[derive(Debug)]
pub struct MessageLayout {
    pub flavor: DefinitionFlavor,
    pub types: Vec<MessageType>,
    /// Program that reads `header.stamp.sec` and `header.stamp.nsec` when the first field is a
    /// Header.
    pub(crate) stamp_plan: Option<Program>,
}

impl MessageLayout {
    /// Compiles the schema's definition text. Call once per schema and cache the result.
    pub fn parse(schema: &SchemaDef) -> Result<Arc<MessageLayout>, DecodeError> {
        let flavor = match schema.encoding.as_str() {
            "ros1msg" => DefinitionFlavor::Ros1,
            "ros2msg" => DefinitionFlavor::Ros2,
            other => {
                return Err(DecodeError::UnsupportedSchemaEncoding {
                    schema: schema.name.clone(),
                    encoding: other.to_string(),
                })
            }
        };
        Self::parse_text(&schema.name, &schema.text, flavor)
    }

    /// Compiles a definition text for the named top-level type.
    pub fn parse_text(
        type_name: &str,
        text: &str,
        flavor: DefinitionFlavor,
    ) -> Result<Arc<MessageLayout>, DecodeError> {
        let root_name = canonical_type_name(type_name);
        let sections = split_sections(&root_name, text)?;
        let mut compiler = Compiler {
            flavor,
            sections: &sections,
            by_name: HashMap::new(),
            types: Vec::new(),
            in_progress: Vec::new(),
        };
        compiler.compile(&root_name, 0, &root_name)?;
        let mut layout = MessageLayout {
            flavor,
            types: compiler.types,
            stamp_plan: None,
        };
        layout.stamp_plan = extract::header_stamp_plan(&layout);
        Ok(Arc::new(layout))
    }

    /// The top-level message type.
    pub fn root(&self) -> &MessageType {
        // `parse_text` always compiles the root first, so index 0 exists.
        &self.types[0]
    }

    /// Canonical name of the top-level type.
    pub fn type_name(&self) -> &str {
        &self.root().name
    }

    /// Whether the first field of the top-level type is a `std_msgs/Header` named `header`.
    pub fn has_header(&self) -> bool {
        self.stamp_plan.is_some()
    }
}

/// `pkg/msg/Type` → `pkg/Type`; other names unchanged.
pub(crate) fn canonical_type_name(name: &str) -> String {
    let name = name.trim();
    let parts: Vec<&str> = name.split('/').collect();
    if parts.len() == 3 {
        format!("{}/{}", parts[0], parts[2])
    } else {
        name.to_string()
    }
}

struct Section<'t> {
    /// (1-based line number in the whole text, line text).
    lines: Vec<(usize, &'t str)>,
}

fn split_sections<'t>(
    root_name: &str,
    text: &'t str,
) -> Result<HashMap<String, Section<'t>>, DecodeError> {
    let mut sections: HashMap<String, Section<'t>> = HashMap::new();
    let mut current_name = root_name.to_string();
    let mut current = Section { lines: Vec::new() };
    let mut expecting_msg_line = false;
    for (index, raw_line) in text.lines().enumerate() {
        let line_no = index + 1;
        let line = raw_line.trim();
        if line.len() >= 3 && line.bytes().all(|b| b == b'=') {
            sections.insert(
                std::mem::take(&mut current_name),
                std::mem::replace(&mut current, Section { lines: Vec::new() }),
            );
            expecting_msg_line = true;
            continue;
        }
        if expecting_msg_line {
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            match line.strip_prefix("MSG:") {
                Some(name) => {
                    current_name = canonical_type_name(name);
                    expecting_msg_line = false;
                    continue;
                }
                None => {
                    return Err(DecodeError::InvalidDefinition {
                        type_name: root_name.to_string(),
                        line: line_no,
                        reason: format!(
                            "expected a `MSG: pkg/Type` line after the separator, found {line:?}"
                        ),
                    })
                }
            }
        }
        current.lines.push((line_no, raw_line));
    }
    if !expecting_msg_line {
        sections.insert(current_name, current);
    }
    Ok(sections)
}

struct Compiler<'s, 't> {
    flavor: DefinitionFlavor,
    sections: &'s HashMap<String, Section<'t>>,
    by_name: HashMap<String, usize>,
    types: Vec<MessageType>,
    in_progress: Vec<String>,
}

/// Built-in definitions of the well-known types a file may omit (some writers leave out
/// `std_msgs/Header`). Custom types are never built in.
fn builtin_definition(name: &str, flavor: DefinitionFlavor) -> Option<&'static str> {
    match (name, flavor) {
        ("std_msgs/Header", DefinitionFlavor::Ros1) => {
            Some("uint32 seq\ntime stamp\nstring frame_id\n")
        }
        ("std_msgs/Header", DefinitionFlavor::Ros2) => {
            Some("builtin_interfaces/Time stamp\nstring frame_id\n")
        }
        _ => None,
    }
}

impl<'s, 't> Compiler<'s, 't> {
    /// Compiles the type `name` and returns its index in `types`.
    fn compile(
        &mut self,
        name: &str,
        referenced_at_line: usize,
        referencing_type: &str,
    ) -> Result<usize, DecodeError> {
        if let Some(&index) = self.by_name.get(name) {
            return Ok(index);
        }
        if self.in_progress.iter().any(|n| n == name) {
            return Err(DecodeError::InvalidDefinition {
                type_name: referencing_type.to_string(),
                line: referenced_at_line,
                reason: format!("type {name} contains itself"),
            });
        }
        let owned_lines: Vec<(usize, String)>;
        let lines: Vec<(usize, &str)> = match self.sections.get(name) {
            Some(section) => section.lines.clone(),
            None => match builtin_definition(name, self.flavor) {
                Some(text) => {
                    owned_lines = text.lines().map(|l| (0, l.to_string())).collect();
                    owned_lines.iter().map(|(n, l)| (*n, l.as_str())).collect()
                }
                None => {
                    return Err(DecodeError::UnknownType {
                        type_name: referencing_type.to_string(),
                        line: referenced_at_line,
                        referenced: name.to_string(),
                    })
                }
            },
        };
        self.in_progress.push(name.to_string());
        // Reserve the slot first so the root type is always index 0 and parents precede children.
        let index = self.types.len();
        self.types.push(MessageType {
            name: name.to_string(),
            fields: Vec::new(),
            min_size: 0,
        });
        let package = name.split('/').next().unwrap_or("").to_string();
        let mut fields = Vec::new();
        for (line_no, raw_line) in lines {
            let Some(parsed) =
                parse_field_line(raw_line).map_err(|reason| DecodeError::InvalidDefinition {
                    type_name: name.to_string(),
                    line: line_no,
                    reason,
                })?
            else {
                continue;
            };
            let kind = self.resolve_kind(&parsed.base_type, &package, line_no, name)?;
            fields.push(FieldDef {
                name: parsed.name,
                kind,
                array: parsed.array,
            });
        }
        self.in_progress.pop();
        let min_size = fields
            .iter()
            .map(|f| self.field_min_size(f))
            .fold(0usize, usize::saturating_add);
        if let Some(slot) = self.types.get_mut(index) {
            slot.fields = fields;
            slot.min_size = min_size;
        }
        self.by_name.insert(name.to_string(), index);
        Ok(index)
    }

    fn resolve_kind(
        &mut self,
        base_type: &str,
        package: &str,
        line_no: usize,
        current_type: &str,
    ) -> Result<FieldKind, DecodeError> {
        if let Some(primitive) = Primitive::from_name(base_type, self.flavor) {
            return Ok(FieldKind::Primitive(primitive));
        }
        let candidates: Vec<String> = if base_type == "Header" {
            vec!["std_msgs/Header".to_string()]
        } else if base_type.contains('/') {
            vec![canonical_type_name(base_type)]
        } else {
            // Unqualified names resolve in the current package first, then std_msgs.
            vec![
                format!("{package}/{base_type}"),
                format!("std_msgs/{base_type}"),
            ]
        };
        for candidate in &candidates {
            if matches!(
                candidate.as_str(),
                "builtin_interfaces/Time" | "builtin_interfaces/Duration"
            ) {
                return Ok(FieldKind::Primitive(Primitive::Ros2Time));
            }
            if self.by_name.contains_key(candidate)
                || self.sections.contains_key(candidate)
                || builtin_definition(candidate, self.flavor).is_some()
            {
                let index = self.compile(candidate, line_no, current_type)?;
                return Ok(FieldKind::Message(index));
            }
        }
        Err(DecodeError::UnknownType {
            type_name: current_type.to_string(),
            line: line_no,
            referenced: base_type.to_string(),
        })
    }

    fn field_min_size(&self, field: &FieldDef) -> usize {
        let element = match field.kind {
            // A string is at least its 4-byte length.
            FieldKind::Primitive(p) => p.fixed_size().unwrap_or(4),
            FieldKind::Message(index) => self.types.get(index).map_or(0, |t| t.min_size),
        };
        match field.array {
            ArrayKind::Single => element,
            ArrayKind::Fixed(n) => element.saturating_mul(n),
            ArrayKind::Dynamic => 4,
        }
    }
}

struct ParsedField {
    base_type: String,
    name: String,
    array: ArrayKind,
}

/// Parses one line; Ok(None) for blank lines, comments and constants.
fn parse_field_line(raw_line: &str) -> Result<Option<ParsedField>, String> {
    let line = raw_line.trim();
    if line.is_empty() || line.starts_with('#') {
        return Ok(None);
    }
    let (type_token, rest) = match line.find(char::is_whitespace) {
        Some(split) => (&line[..split], line[split..].trim_start()),
        None => return Err(format!("expected `type name`, found only {line:?}")),
    };
    let name_end = rest
        .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
        .unwrap_or(rest.len());
    let name = &rest[..name_end];
    if name.is_empty() {
        return Err(format!("expected a field name after type {type_token:?}"));
    }
    let raw_after_name = &rest[name_end..];
    let after_name = raw_after_name.trim_start();
    // A name ends at white space, a comment or a constant's `=`; `name[[` or `na-me` is a typo.
    if !(raw_after_name.is_empty()
        || raw_after_name.starts_with(char::is_whitespace)
        || raw_after_name.starts_with(['#', '=']))
    {
        return Err(format!(
            "field name {:?} is followed by {:?}; expected white space, a comment or `=`",
            name,
            raw_after_name.chars().next().unwrap_or(' ')
        ));
    }
    if after_name.starts_with('=') {
        // A constant (`int32 FOO=1`, `string S=abc # not a comment`): not on the wire.
        return Ok(None);
    }
    // Anything else after the name is a comment or a ROS 2 default value; neither is on the wire.
    let (base_type, array) = parse_type_token(type_token)?;
    Ok(Some(ParsedField {
        base_type,
        name: name.to_string(),
        array,
    }))
}

/// Splits `float64[9]`, `int32[]`, `string<=10[<=3]` into the base type and array kind.
fn parse_type_token(token: &str) -> Result<(String, ArrayKind), String> {
    let (base, array) = match token.find('[') {
        Some(open) => {
            let Some(inner) = token[open + 1..].strip_suffix(']') else {
                return Err(format!("array type {token:?} lacks its closing `]`"));
            };
            let array = if inner.is_empty() || inner.starts_with("<=") {
                ArrayKind::Dynamic
            } else {
                let size: usize = inner
                    .parse()
                    .map_err(|_| format!("array size {inner:?} in {token:?} is not a number"))?;
                ArrayKind::Fixed(size)
            };
            (&token[..open], array)
        }
        None => (token, ArrayKind::Single),
    };
    // Bounded strings (`string<=10`) are plain strings on the wire.
    let base = match base.find("<=") {
        Some(bound) => &base[..bound],
        None => base,
    };
    if base.is_empty()
        || !base
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '/')
    {
        return Err(format!("{token:?} is not a valid type name"));
    }
    Ok((base.to_string(), array))
}
