//! The baseline of the ingest benchmark: the floor of reading every message of an MCAP file
//! with the `mcap` crate and doing nothing with it. `mcrl bench ingest` reports ingest speed as
//! a ratio over this floor, measured in the same run on the same files.

use std::path::Path;
use std::time::Instant;

/// What reading a file took.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ReadFloor {
    pub messages: u64,
    pub payload_bytes: u64,
    pub file_bytes: u64,
    pub seconds: f64,
}

/// Reads the whole file and iterates over every message with `mcap::MessageStream`.
pub fn mcap_read_floor(path: &Path) -> Result<ReadFloor, String> {
    let started = Instant::now();
    let buf = std::fs::read(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let mut messages = 0u64;
    let mut payload_bytes = 0u64;
    let stream = mcap::MessageStream::new(&buf)
        .map_err(|e| format!("{} is not readable by the mcap crate: {e}", path.display()))?;
    for message in stream {
        let message = message.map_err(|e| format!("{}: {e}", path.display()))?;
        messages += 1;
        payload_bytes += message.data.len() as u64;
    }
    Ok(ReadFloor {
        messages,
        payload_bytes,
        file_bytes: buf.len() as u64,
        seconds: started.elapsed().as_secs_f64(),
    })
}
