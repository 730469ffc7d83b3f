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

/// The same floor through the `mcap` crate's streaming reader (`sans_io::LinearReader`, chunks
/// decompressed by the crate as they stream, serially, 1 MiB reads, no CRC checks). The ingest
/// reads through the same reader but takes the chunks whole and decompresses them on the rayon
/// pool ([`source_floor`]).
pub fn mcap_linear_floor(path: &Path) -> Result<ReadFloor, String> {
    use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
    use std::io::Read;
    let started = Instant::now();
    let mut file =
        std::fs::File::open(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default().with_record_length_limit(1 << 30),
    );
    let (mut messages, mut payload_bytes, mut file_bytes) = (0u64, 0u64, 0u64);
    while let Some(event) = reader.next_event() {
        match event.map_err(|e| format!("{}: {e}", path.display()))? {
            LinearReadEvent::ReadRequest(need) => {
                let n = file
                    .read(reader.insert(need.max(1 << 20)))
                    .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
                file_bytes += n as u64;
                reader.notify_read(n);
            }
            LinearReadEvent::Record { opcode, data } => {
                if opcode == mcap::records::op::MESSAGE {
                    messages += 1;
                    // channel u16, sequence u32, log and publish time u64 each.
                    payload_bytes += data.len().saturating_sub(22) as u64;
                }
            }
        }
    }
    Ok(ReadFloor {
        messages,
        payload_bytes,
        file_bytes,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// The streaming reader that the ingest uses (`source::open`: for MCAP, the `mcap` crate's
/// `LinearReader` with chunks decompressed a few ahead on the calling thread's rayon pool, and
/// the content hash on the way), reading every message and doing nothing with it.
pub fn source_floor(path: &Path) -> Result<ReadFloor, String> {
    let started = Instant::now();
    let mut source = crate::source::open(path).map_err(|e| e.to_string())?;
    let (mut messages, mut payload_bytes) = (0u64, 0u64);
    while let Some(message) = source.next_message() {
        let message = message.map_err(|e| e.to_string())?;
        messages += 1;
        payload_bytes += message.data.len() as u64;
    }
    Ok(ReadFloor {
        messages,
        payload_bytes,
        file_bytes: source.bytes_read(),
        seconds: started.elapsed().as_secs_f64(),
    })
}
