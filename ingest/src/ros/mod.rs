//! ROS message definitions and wire decoding, driven only by the definition text carried in a log.
//!
//! A schema is compiled once into a [`MessageLayout`] (see [`msgdef`]); messages are then either
//! decoded into a [`Value`] tree ([`decode`]) or, on the hot path, walked once by a
//! [`FieldExtractor`] that reads only the requested numeric fields and skips everything else.
//! Both the ROS 1 wire format and CDR (ROS 2, both byte orders) are supported.

mod cache;
mod extract;
mod msgdef;
mod value;
mod wire;

#[cfg(test)]
pub(crate) mod tests;

pub use cache::LayoutCache;
pub use extract::{image_view, FieldExtractor, ImageView};
pub use msgdef::{
    ArrayKind, DefinitionFlavor, FieldDef, FieldKind, MessageLayout, MessageType, Primitive,
};
pub use value::{decode, Value};

/// Everything that can go wrong compiling a definition or decoding a message.
///
/// Decoding errors name the message type, the field and the byte offset inside the message; the
/// caller adds the file and topic, which this module does not know.
#[derive(Debug, Clone, thiserror::Error)]
pub enum DecodeError {
    /// The definition text does not follow the ROS .msg grammar.
    #[error("the message definition of {type_name} does not parse at line {line}: {reason}")]
    InvalidDefinition {
        type_name: String,
        line: usize,
        reason: String,
    },
    /// A field refers to a type that has no `MSG:` section and is not a well-known type.
    #[error(
        "the message definition of {type_name} refers at line {line} to type {referenced}, \
         which the definition text does not define"
    )]
    UnknownType {
        type_name: String,
        line: usize,
        referenced: String,
    },
    /// The schema is not a `.msg` style definition.
    #[error("schema {schema} has encoding {encoding:?}; only \"ros1msg\" and \"ros2msg\" can be decoded")]
    UnsupportedSchemaEncoding { schema: String, encoding: String },
    /// The message ended (or a length field pointed) beyond its last byte.
    #[error(
        "message of type {type_name} is truncated: field {field} needs {needed} bytes at byte offset \
         {offset} but the message is only {len} bytes long"
    )]
    Truncated {
        type_name: String,
        field: String,
        offset: usize,
        needed: usize,
        len: usize,
    },
    /// An array length that cannot possibly fit in the message (corrupt data).
    #[error(
        "message of type {type_name} is corrupt: field {field} claims {count} elements at byte offset \
         {offset} but only {remaining} bytes remain"
    )]
    ImpossibleLength {
        type_name: String,
        field: String,
        count: u64,
        offset: usize,
        remaining: usize,
    },
    /// The 4-byte CDR encapsulation header is missing or names an unsupported representation.
    #[error(
        "CDR message of type {type_name} has an unsupported encapsulation header {header:02x?}"
    )]
    BadEncapsulation { type_name: String, header: Vec<u8> },
    /// A requested field path does not exist.
    #[error("message type {type_name} has no field {path}; its fields are: {available}")]
    NoSuchField {
        type_name: String,
        path: String,
        available: String,
    },
    /// A requested field path exists but is not something the caller can use that way.
    #[error("field {path} of message type {type_name} {reason}")]
    UnusableField {
        type_name: String,
        path: String,
        reason: String,
    },
}
