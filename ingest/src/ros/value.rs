//! Generic decoding of a whole message into a borrowed [`Value`] tree, plus the field-skipping
//! walk shared with the fast extractor.

use super::msgdef::{ArrayKind, FieldDef, FieldKind, MessageLayout, MessageType, Primitive};
use super::wire::{Cursor, OutOfBounds};
use super::DecodeError;
use crate::source::MessageEncoding;

/// A decoded value. Strings and byte arrays borrow from the message buffer, names from the layout.
#[derive(Debug, Clone, PartialEq)]
pub enum Value<'a> {
    Bool(bool),
    I64(i64),
    U64(u64),
    F64(f64),
    Str(&'a str),
    /// `uint8[]`, `byte[]`, `char[]` (fixed or variable), wstrings and strings that are not UTF-8.
    Bytes(&'a [u8]),
    Array(Vec<Value<'a>>),
    Struct(Vec<(&'a str, Value<'a>)>),
    /// `time`, `duration`, `builtin_interfaces/Time` and `/Duration`.
    Time {
        sec: i64,
        nsec: i64,
    },
}

impl<'a> Value<'a> {
    /// Follows a dotted path such as `pose.pose.position.x` or `position_covariance[4]`
    /// (`name.4` works too). Time values answer `sec`, `nsec` and `nanosec`.
    pub fn get_path(&self, path: &str) -> Option<&Value<'a>> {
        let mut current = self;
        for segment in path.split('.').filter(|s| !s.is_empty()) {
            let (name, indices) = split_indices(segment)?;
            if !name.is_empty() {
                current = current.get_child(name)?;
            }
            for index in indices {
                current = match current {
                    Value::Array(items) => items.get(index)?,
                    _ => return None,
                };
            }
        }
        Some(current)
    }

    fn get_child(&self, name: &str) -> Option<&Value<'a>> {
        match self {
            Value::Struct(fields) => fields.iter().find(|(n, _)| *n == name).map(|(_, v)| v),
            Value::Array(items) => name.parse::<usize>().ok().and_then(|i| items.get(i)),
            _ => None,
        }
    }

    /// Numbers, bools (0/1) and times (seconds) as f64.
    pub fn as_f64(&self) -> Option<f64> {
        match *self {
            Value::Bool(b) => Some(f64::from(u8::from(b))),
            Value::I64(v) => Some(v as f64),
            Value::U64(v) => Some(v as f64),
            Value::F64(v) => Some(v),
            Value::Time { sec, nsec } => Some(sec as f64 + nsec as f64 * 1e-9),
            _ => None,
        }
    }

    /// Integers (and bools) as i64; None for floats and values that do not fit.
    pub fn as_i64(&self) -> Option<i64> {
        match *self {
            Value::Bool(b) => Some(i64::from(b)),
            Value::I64(v) => Some(v),
            Value::U64(v) => i64::try_from(v).ok(),
            _ => None,
        }
    }

    /// A time as nanoseconds (may be negative for durations).
    pub fn as_time_ns(&self) -> Option<i128> {
        match *self {
            Value::Time { sec, nsec } => Some(i128::from(sec) * 1_000_000_000 + i128::from(nsec)),
            _ => None,
        }
    }

    pub fn as_str(&self) -> Option<&'a str> {
        match *self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    pub fn as_bytes(&self) -> Option<&'a [u8]> {
        match *self {
            Value::Bytes(b) => Some(b),
            Value::Str(s) => Some(s.as_bytes()),
            _ => None,
        }
    }
}

/// `name[1][2]` → ("name", [1, 2]).
pub(crate) fn split_indices(segment: &str) -> Option<(&str, Vec<usize>)> {
    let Some(open) = segment.find('[') else {
        return Some((segment, Vec::new()));
    };
    let name = &segment[..open];
    let mut indices = Vec::new();
    let mut rest = &segment[open..];
    while let Some(after_open) = rest.strip_prefix('[') {
        let close = after_open.find(']')?;
        indices.push(after_open[..close].trim().parse().ok()?);
        rest = &after_open[close + 1..];
    }
    if rest.is_empty() {
        Some((name, indices))
    } else {
        None
    }
}

/// Decodes a whole message into a tree.
pub fn decode<'a>(
    layout: &'a MessageLayout,
    data: &'a [u8],
    encoding: MessageEncoding,
) -> Result<Value<'a>, DecodeError> {
    let mut cursor = Cursor::new(data, encoding, layout.type_name())?;
    decode_struct(layout, 0, &mut cursor)
}

pub(crate) fn out_of_bounds(
    error: OutOfBounds,
    message_type: &MessageType,
    field: &FieldDef,
    len: usize,
) -> DecodeError {
    DecodeError::Truncated {
        type_name: message_type.name.clone(),
        field: field.name.clone(),
        offset: error.offset,
        needed: error.needed,
        len,
    }
}

/// Reads a uint32 element count and rejects counts that cannot fit in what is left of the message.
pub(crate) fn read_count(
    cursor: &mut Cursor<'_>,
    element_min_size: usize,
    message_type: &MessageType,
    field: &FieldDef,
) -> Result<usize, DecodeError> {
    let offset = cursor.position();
    let count = cursor
        .u32()
        .map_err(|e| out_of_bounds(e, message_type, field, cursor.len()))?;
    let remaining = cursor.remaining();
    let fits = if element_min_size == 0 {
        // Empty element types take no bytes; still refuse absurd counts so a corrupt length
        // cannot make us loop for minutes.
        count <= 1 << 20
    } else {
        u64::from(count).saturating_mul(element_min_size as u64) <= remaining as u64
    };
    if !fits {
        return Err(DecodeError::ImpossibleLength {
            type_name: message_type.name.clone(),
            field: field.name.clone(),
            count: u64::from(count),
            offset,
            remaining,
        });
    }
    Ok(count as usize)
}

pub(crate) fn element_min_size(layout: &MessageLayout, kind: FieldKind) -> usize {
    match kind {
        FieldKind::Primitive(p) => p.fixed_size().unwrap_or(4),
        FieldKind::Message(index) => layout.types.get(index).map_or(0, |t| t.min_size),
    }
}

/// Number of elements of a field (1 for single values), reading the count for dynamic arrays.
pub(crate) fn element_count(
    layout: &MessageLayout,
    cursor: &mut Cursor<'_>,
    message_type: &MessageType,
    field: &FieldDef,
) -> Result<usize, DecodeError> {
    match field.array {
        ArrayKind::Single => Ok(1),
        ArrayKind::Fixed(n) => Ok(n),
        ArrayKind::Dynamic => read_count(
            cursor,
            element_min_size(layout, field.kind),
            message_type,
            field,
        ),
    }
}

fn message_type(layout: &MessageLayout, index: usize) -> Result<&MessageType, DecodeError> {
    layout
        .types
        .get(index)
        .ok_or_else(|| DecodeError::InvalidDefinition {
            type_name: layout.type_name().to_string(),
            line: 0,
            reason: format!("internal type index {index} is out of range"),
        })
}

fn decode_struct<'a>(
    layout: &'a MessageLayout,
    type_index: usize,
    cursor: &mut Cursor<'a>,
) -> Result<Value<'a>, DecodeError> {
    let message_type = message_type(layout, type_index)?;
    let mut fields = Vec::with_capacity(message_type.fields.len());
    for field in &message_type.fields {
        let value = decode_field(layout, message_type, field, cursor)?;
        fields.push((field.name.as_str(), value));
    }
    Ok(Value::Struct(fields))
}

fn decode_field<'a>(
    layout: &'a MessageLayout,
    message_type: &MessageType,
    field: &FieldDef,
    cursor: &mut Cursor<'a>,
) -> Result<Value<'a>, DecodeError> {
    let len = cursor.len();
    if field.array == ArrayKind::Single {
        return decode_element(layout, message_type, field, cursor);
    }
    let count = element_count(layout, cursor, message_type, field)?;
    if let FieldKind::Primitive(Primitive::UInt8) = field.kind {
        let bytes = cursor
            .take(count)
            .map_err(|e| out_of_bounds(e, message_type, field, len))?;
        return Ok(Value::Bytes(bytes));
    }
    // A fixed array may claim more elements than the message holds; cap the reservation.
    let mut items = Vec::with_capacity(count.min(cursor.remaining()));
    for _ in 0..count {
        items.push(decode_element(layout, message_type, field, cursor)?);
    }
    Ok(Value::Array(items))
}

fn decode_element<'a>(
    layout: &'a MessageLayout,
    message_type: &MessageType,
    field: &FieldDef,
    cursor: &mut Cursor<'a>,
) -> Result<Value<'a>, DecodeError> {
    use Primitive::*;
    let len = cursor.len();
    let oob = |e| out_of_bounds(e, message_type, field, len);
    let primitive = match field.kind {
        FieldKind::Message(index) => return decode_struct(layout, index, cursor),
        FieldKind::Primitive(p) => p,
    };
    Ok(match primitive {
        Bool => Value::Bool(cursor.u8().map_err(oob)? != 0),
        Int8 => Value::I64(i64::from(cursor.u8().map_err(oob)? as i8)),
        UInt8 => Value::U64(u64::from(cursor.u8().map_err(oob)?)),
        Int16 => Value::I64(i64::from(cursor.u16().map_err(oob)? as i16)),
        UInt16 => Value::U64(u64::from(cursor.u16().map_err(oob)?)),
        Int32 => Value::I64(i64::from(cursor.u32().map_err(oob)? as i32)),
        UInt32 => Value::U64(u64::from(cursor.u32().map_err(oob)?)),
        Int64 => Value::I64(cursor.u64().map_err(oob)? as i64),
        UInt64 => Value::U64(cursor.u64().map_err(oob)?),
        Float32 => Value::F64(f64::from(f32::from_bits(cursor.u32().map_err(oob)?))),
        Float64 => Value::F64(f64::from_bits(cursor.u64().map_err(oob)?)),
        String => {
            let bytes = cursor.string_bytes().map_err(oob)?;
            match std::str::from_utf8(bytes) {
                Ok(text) => Value::Str(text),
                Err(_) => Value::Bytes(bytes),
            }
        }
        WString => Value::Bytes(cursor.wstring_bytes().map_err(oob)?),
        Time | Duration | Ros2Time => {
            let (sec, nsec) = cursor.time(primitive).map_err(oob)?;
            Value::Time { sec, nsec }
        }
    })
}

/// Skips one field (all its elements) without building anything.
pub(crate) fn skip_field(
    layout: &MessageLayout,
    message_type: &MessageType,
    field: &FieldDef,
    cursor: &mut Cursor<'_>,
) -> Result<(), DecodeError> {
    let count = element_count(layout, cursor, message_type, field)?;
    skip_elements(layout, message_type, field, cursor, count)
}

/// Skips `count` elements of the field's element type.
pub(crate) fn skip_elements(
    layout: &MessageLayout,
    message_type: &MessageType,
    field: &FieldDef,
    cursor: &mut Cursor<'_>,
    count: usize,
) -> Result<(), DecodeError> {
    let len = cursor.len();
    match field.kind {
        FieldKind::Primitive(primitive) => match primitive.fixed_size() {
            Some(size) => cursor
                .skip_primitives(primitive, size, count)
                .map_err(|e| out_of_bounds(e, message_type, field, len)),
            None => {
                for _ in 0..count {
                    let skipped = if primitive == Primitive::String {
                        cursor.string_bytes()
                    } else {
                        cursor.wstring_bytes()
                    };
                    skipped.map_err(|e| out_of_bounds(e, message_type, field, len))?;
                }
                Ok(())
            }
        },
        FieldKind::Message(index) => {
            let nested = message_type_ref(layout, index)?;
            for _ in 0..count {
                skip_struct(layout, nested, cursor)?;
            }
            Ok(())
        }
    }
}

pub(crate) fn message_type_ref(
    layout: &MessageLayout,
    index: usize,
) -> Result<&MessageType, DecodeError> {
    message_type(layout, index)
}

pub(crate) fn skip_struct(
    layout: &MessageLayout,
    message_type: &MessageType,
    cursor: &mut Cursor<'_>,
) -> Result<(), DecodeError> {
    for field in &message_type.fields {
        skip_field(layout, message_type, field, cursor)?;
    }
    Ok(())
}
