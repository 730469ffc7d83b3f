//! Encoding a query's result while it streams, under a byte cap.
//!
//! The result is encoded batch by batch (each batch cut into slices of about [`SLICE_BYTES`])
//! into one buffer that refuses to grow past `--sql-max-bytes`. The answer is sent only once the
//! whole result is encoded, so a client gets either a complete 200 body or a clean 422 saying
//! that the result is too large — never a 200 whose body breaks off half-way (the status line
//! of a streamed body would already be out when the cap is hit). The buffer is what the cap
//! bounds, so memory per query stays at most the cap plus one encoded row.

use std::io::Write;
use std::sync::Arc;

use arrow::array::RecordBatch;
use arrow::datatypes::Schema;

use crate::error::ApiError;
use crate::responses::SqlColumn;

/// Target size of one slice of a batch handed to the encoder (so that the cap is checked, and
/// a cancelled query notices, at least this often).
pub const SLICE_BYTES: usize = 1 << 20;

/// A `Vec<u8>` that refuses writes past `cap` bytes.
pub struct CappedBuf {
    buf: Vec<u8>,
    cap: usize,
    exceeded: bool,
}

impl CappedBuf {
    pub fn new(cap: usize) -> Self {
        Self {
            buf: Vec::new(),
            cap,
            exceeded: false,
        }
    }
}

impl Write for CappedBuf {
    fn write(&mut self, data: &[u8]) -> std::io::Result<usize> {
        if self.buf.len() + data.len() > self.cap {
            self.exceeded = true;
            return Err(std::io::Error::other("result larger than the byte cap"));
        }
        self.buf.extend_from_slice(data);
        Ok(data.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// Result encodings.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    Json,
    Arrow,
}

pub const ARROW_STREAM_MIME: &str = "application/vnd.apache.arrow.stream";

/// A streaming encoder into a [`CappedBuf`].
pub enum Encoder {
    /// `{"columns": [{"name", "type"}], "rows": [{...}, ...], "row_count": n}`; rows come
    /// before the count so that they can be written as they arrive.
    Json(arrow::json::ArrayWriter<CappedBuf>),
    Arrow(Box<arrow::ipc::writer::StreamWriter<CappedBuf>>),
}

impl Encoder {
    pub fn new(format: Format, schema: &Arc<Schema>, cap: usize) -> Result<Self, ApiError> {
        let mut buf = CappedBuf::new(cap);
        match format {
            Format::Json => {
                let columns: Vec<SqlColumn> = schema
                    .fields()
                    .iter()
                    .map(|f| SqlColumn {
                        name: f.name().clone(),
                        data_type: f.data_type().to_string(),
                    })
                    .collect();
                let head = serde_json::to_string(&columns)
                    .map_err(|e| ApiError::Internal(format!("JSON writer: {e}")))?;
                write!(buf, "{{\"columns\":{head},\"rows\":").map_err(|_| too_large(cap, 0))?;
                Ok(Encoder::Json(arrow::json::ArrayWriter::new(buf)))
            }
            Format::Arrow => arrow::ipc::writer::StreamWriter::try_new(buf, schema)
                .map(|w| Encoder::Arrow(Box::new(w)))
                .map_err(|_| too_large(cap, 0)),
        }
    }

    fn exceeded(&self) -> bool {
        match self {
            Encoder::Json(w) => w.get_ref().exceeded,
            Encoder::Arrow(w) => w.get_ref().exceeded,
        }
    }

    /// Encodes one slice; `Err(None)` means the byte cap was reached.
    fn write_slice(&mut self, b: &RecordBatch) -> Result<(), Option<ApiError>> {
        let r = match self {
            Encoder::Json(w) => w.write(b).map_err(|e| {
                ApiError::NotAcceptable(format!(
                    "a result column cannot be written as JSON ({e}); ask for format \"arrow\""
                ))
            }),
            Encoder::Arrow(w) => w
                .write(b)
                .map_err(|e| ApiError::Internal(format!("Arrow writer: {e}"))),
        };
        match r {
            Ok(()) => Ok(()),
            Err(_) if self.exceeded() => Err(None),
            Err(e) => Err(Some(e)),
        }
    }

    /// Encodes a batch in slices of about [`SLICE_BYTES`], yielding between slices so that a
    /// cancelled query stops here too. `rows_before` is for the error message.
    pub async fn write(&mut self, batch: &RecordBatch, rows_before: usize) -> Result<(), ApiError> {
        let n = batch.num_rows();
        if n == 0 {
            return Ok(());
        }
        let per_row = (batch.get_array_memory_size() / n).max(1);
        let step = (SLICE_BYTES / per_row).clamp(1, 4096);
        let mut at = 0;
        while at < n {
            let len = step.min(n - at);
            match self.write_slice(&batch.slice(at, len)) {
                Ok(()) => {}
                Err(None) => return Err(too_large(self.cap(), rows_before + at)),
                Err(Some(e)) => return Err(e),
            }
            at += len;
            if at < n {
                tokio::task::yield_now().await;
            }
        }
        Ok(())
    }

    fn cap(&self) -> usize {
        match self {
            Encoder::Json(w) => w.get_ref().cap,
            Encoder::Arrow(w) => w.get_ref().cap,
        }
    }

    /// Closes the encoding and returns the body.
    pub fn finish(self, rows: usize) -> Result<Vec<u8>, ApiError> {
        let cap = self.cap();
        match self {
            Encoder::Json(mut w) => {
                w.finish().map_err(|_| too_large(cap, rows))?;
                let mut buf = w.into_inner();
                write!(buf, ",\"row_count\":{rows}}}").map_err(|_| too_large(cap, rows))?;
                Ok(buf.buf)
            }
            Encoder::Arrow(mut w) => {
                w.finish().map_err(|_| too_large(cap, rows))?;
                let buf = w
                    .into_inner()
                    .map_err(|e| ApiError::Internal(format!("Arrow writer: {e}")))?;
                Ok(buf.buf)
            }
        }
    }
}

fn too_large(cap: usize, rows: usize) -> ApiError {
    ApiError::ResultTooLarge { cap, rows }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{ArrayRef, Int64Array, StringArray};
    use arrow::datatypes::{DataType, Field};

    fn batch(rows: usize) -> RecordBatch {
        let schema = Arc::new(Schema::new(vec![
            Field::new("n", DataType::Int64, false),
            Field::new("s", DataType::Utf8, false),
        ]));
        let n: ArrayRef = Arc::new(Int64Array::from_iter_values(0..rows as i64));
        let s: ArrayRef = Arc::new(StringArray::from_iter_values(
            (0..rows).map(|i| format!("row-{i}")),
        ));
        RecordBatch::try_new(schema, vec![n, s]).expect("batch")
    }

    #[tokio::test]
    async fn json_is_complete_under_the_cap() {
        let b = batch(3);
        let mut e = Encoder::new(Format::Json, &b.schema(), 1 << 20).expect("encoder");
        e.write(&b, 0).await.expect("write");
        let body = e.finish(3).expect("finish");
        let v: serde_json::Value = serde_json::from_slice(&body).expect("json");
        assert_eq!(v["row_count"], 3);
        assert_eq!(v["rows"][2]["s"], "row-2");
        assert_eq!(v["columns"][0]["name"], "n");
        let mut e = Encoder::new(Format::Json, &b.schema(), 1 << 20).expect("encoder");
        let empty = e.write(&b.slice(0, 0), 0).await;
        assert!(empty.is_ok());
        let v: serde_json::Value =
            serde_json::from_slice(&e.finish(0).expect("finish")).expect("json");
        assert_eq!(v["rows"], serde_json::json!([]));
    }

    #[tokio::test]
    async fn the_cap_is_enforced_while_encoding() {
        let b = batch(100_000);
        for format in [Format::Json, Format::Arrow] {
            let mut e = Encoder::new(format, &b.schema(), 64 * 1024).expect("encoder");
            let err = e.write(&b, 0).await.expect_err("over the cap");
            let ApiError::ResultTooLarge { cap, rows } = err else {
                panic!("{err:?}");
            };
            assert_eq!(cap, 64 * 1024);
            assert!(rows < 100_000, "{rows}");
            // The buffer itself never went past the cap.
            let len = match &e {
                Encoder::Json(w) => w.get_ref().buf.len(),
                Encoder::Arrow(w) => w.get_ref().buf.len(),
            };
            assert!(len <= 64 * 1024, "{len}");
        }
    }

    #[tokio::test]
    async fn arrow_round_trips() {
        let b = batch(5000);
        let mut e = Encoder::new(Format::Arrow, &b.schema(), 1 << 24).expect("encoder");
        e.write(&b, 0).await.expect("write");
        let body = e.finish(5000).expect("finish");
        let r = arrow::ipc::reader::StreamReader::try_new(std::io::Cursor::new(body), None)
            .expect("reader");
        let n: usize = r.map(|b| b.expect("batch").num_rows()).sum();
        assert_eq!(n, 5000);
    }
}
