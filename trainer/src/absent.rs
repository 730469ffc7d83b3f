//! Logs whose topic map left channels out (SPEC §11): every architecture reads all 27
//! channels (action 0–1, state 2–26), so training and embedding refuse such logs unless the
//! user asks for zeros in their place (`--fill-absent zero`, recorded in the model's config).

use std::collections::HashSet;
use std::path::Path;

use mcrl_store::Store;
use serde::{Deserialize, Serialize};

use crate::TrainError;

/// What the encoders see in a channel a log lacks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FillAbsent {
    /// Zeros (the value ingest writes into triplets for an absent channel).
    Zero,
}

impl std::str::FromStr for FillAbsent {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "zero" => Ok(FillAbsent::Zero),
            o => Err(format!("unknown --fill-absent `{o}` (expected zero)")),
        }
    }
}

/// Fails when one of `logs` lacks channels and `fill` is None, naming the logs and channels;
/// returns the logs that lack some (read with zeros under `fill`).
pub fn check_absent_channels<'a>(
    store: &Path,
    logs: impl IntoIterator<Item = &'a str>,
    fill: Option<FillAbsent>,
    what: &str,
) -> Result<Vec<String>, TrainError> {
    let wanted: HashSet<&str> = logs.into_iter().collect();
    let mut lacking: Vec<(String, Vec<String>)> = Store::at(store)
        .catalog()?
        .into_iter()
        .filter(|e| wanted.contains(e.log_id.as_str()) && !e.absent_channels.is_empty())
        .map(|e| (e.log_id, e.absent_channels))
        .collect();
    lacking.sort();
    if lacking.is_empty() || fill.is_some() {
        return Ok(lacking.into_iter().map(|(log, _)| log).collect());
    }
    let named: Vec<String> = lacking
        .iter()
        .take(10)
        .map(|(log, channels)| format!("{log} ({})", channels.join(", ")))
        .collect();
    let more = match lacking.len() {
        n if n > 10 => format!(" and {} more", n - 10),
        _ => String::new(),
    };
    Err(TrainError::Config(format!(
        "{what} reads all 27 channels, but {} logs lack some (their topic map left them out): {}{more}. \
         Ingest them with a map that has these channels, leave their splits out, or pass \
         --fill-absent zero to feed zeros in their place",
        lacking.len(),
        named.join("; ")
    )))
}
