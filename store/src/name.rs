//! The one rule for the names that become folder names in the store: split names
//! (`split=<name>`), log ids (`log=<id>`) and model ids (`models/<id>`, `model=<id>`).
//!
//! A name is a plain folder name of ASCII letters, digits, `_`, `-` and `.`, not starting with
//! `.`: no separator can climb out of its table, no `=` can fake a partition key, no hidden or
//! `.`/`..` folder is made, and the same name is a valid key on every object store. Log ids
//! are made to fit the rule by `mcrl_ingest`'s `log_id_of`; splits and model ids are names a
//! user types, checked here before anything is written.

use std::fmt;

use crate::error::StoreError;

/// What a name names (for the error message).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NameKind {
    Split,
    Log,
    Model,
}

impl NameKind {
    fn noun(self) -> &'static str {
        match self {
            NameKind::Split => "split name",
            NameKind::Log => "log id",
            NameKind::Model => "model id",
        }
    }
}

/// The longest name accepted: well under the 255 bytes of a folder name on common file
/// systems once `model=` or `split=` is prefixed.
const MAX_LEN: usize = 200;

/// A checked split name, log id or model id.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct PartitionName(String);

impl PartitionName {
    /// `value` if it follows the rule of the module doc, else an error that names it.
    pub fn new(kind: NameKind, value: &str) -> Result<PartitionName, StoreError> {
        check_name(kind, value)?;
        Ok(PartitionName(value.to_string()))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for PartitionName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl AsRef<str> for PartitionName {
    fn as_ref(&self) -> &str {
        &self.0
    }
}

/// Checks `value` against the rule of the module doc without keeping it.
pub fn check_name(kind: NameKind, value: &str) -> Result<(), StoreError> {
    let plain = |c: char| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.');
    let why = if value.is_empty() {
        Some("is empty".to_string())
    } else if value.starts_with('.') {
        Some("starts with '.'".to_string())
    } else if value.len() > MAX_LEN {
        Some(format!("is longer than {MAX_LEN} bytes"))
    } else {
        value
            .chars()
            .find(|&c| !plain(c))
            .map(|c| format!("holds {c:?}"))
    };
    match why {
        None => Ok(()),
        Some(why) => Err(StoreError::Invalid(format!(
            "the {} {value:?} {why}: it must be a plain name of letters, digits, '_', '-' or '.' (not starting with '.')",
            kind.noun()
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plain_names_pass_and_path_tricks_do_not() {
        for good in ["train", "20210910_13", "gru-simclr", "m.v2", "A_b-9"] {
            assert_eq!(
                PartitionName::new(NameKind::Model, good).unwrap().as_str(),
                good
            );
        }
        let long = "a".repeat(MAX_LEN + 1);
        for bad in [
            "",
            ".",
            "..",
            ".hidden",
            "a/b",
            "..\\x",
            "k=v",
            "has space",
            "é",
            "a\n",
            &long,
        ] {
            assert!(check_name(NameKind::Split, bad).is_err(), "{bad:?} passed");
        }
        assert!(check_name(NameKind::Log, &"a".repeat(MAX_LEN)).is_ok());
    }

    #[test]
    fn the_error_names_the_kind_and_the_reason() {
        let err = check_name(NameKind::Split, "a/b").unwrap_err().to_string();
        assert!(err.starts_with("the split name \"a/b\" holds '/'"), "{err}");
        let err = check_name(NameKind::Model, ".x").unwrap_err().to_string();
        assert!(err.contains("model id \".x\" starts with '.'"), "{err}");
        let err = check_name(NameKind::Log, "").unwrap_err().to_string();
        assert!(err.contains("log id \"\" is empty"), "{err}");
    }
}
