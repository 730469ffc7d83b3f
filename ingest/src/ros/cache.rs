//! A per-reader cache of compiled layouts, keyed by the schema the reader hands out with every
//! message, so each definition text is parsed once per file rather than once per message.

use std::collections::HashMap;
use std::sync::Arc;

use rustc_hash::FxHashMap;

use super::{DecodeError, MessageLayout};
use crate::source::SchemaDef;

/// A compiled layout, or the error its definition gave (returned again on every lookup).
type Compiled = Result<Arc<MessageLayout>, DecodeError>;

/// Compiled layouts by schema. Readers share one `Arc<SchemaDef>` per channel/connection, so the
/// pointer is a cheap key; the cache keeps the `Arc` alive so the address cannot be reused. A
/// schema whose text equals an earlier one (another channel of the same type) is found by value.
#[derive(Default)]
pub struct LayoutCache {
    /// Looked up once per message: FxHash, not SipHash.
    by_pointer: FxHashMap<usize, (Arc<SchemaDef>, Compiled)>,
    by_value: HashMap<SchemaDef, Compiled>,
}

impl LayoutCache {
    pub fn new() -> Self {
        Self::default()
    }

    /// The compiled layout for `schema` (or the error its definition gave, again).
    pub fn get(&mut self, schema: &Arc<SchemaDef>) -> Result<Arc<MessageLayout>, DecodeError> {
        let key = Arc::as_ptr(schema) as usize;
        if let Some((_, compiled)) = self.by_pointer.get(&key) {
            return compiled.clone();
        }
        let compiled = match self.by_value.get(schema.as_ref()) {
            Some(compiled) => compiled.clone(),
            None => {
                let compiled = MessageLayout::parse(schema);
                self.by_value
                    .insert(schema.as_ref().clone(), compiled.clone());
                compiled
            }
        };
        self.by_pointer
            .insert(key, (Arc::clone(schema), compiled.clone()));
        compiled
    }
}
