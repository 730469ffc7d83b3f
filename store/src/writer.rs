//! Parquet writing with the contract's settings: zstd, per-table row-group sizes (small for the
//! image-heavy triplets, large for the narrow frames), and the mcrl key-value metadata.
//!
//! Every file is hashed as it is written: its footer records the BLAKE3 of the bytes before the
//! footer ([`META_BODY_BLAKE3`], [`META_BODY_BYTES`]), so that any file of the store can be
//! checked on its own, and [`ParquetSink::finish_file`] returns the size and BLAKE3 of the whole
//! file, which the catalog records for the files of a log.

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow::array::RecordBatch;
use arrow::datatypes::SchemaRef;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;

use crate::error::StoreError;

/// Key-value metadata: the BLAKE3 (hex) of the file's bytes before its footer.
pub const META_BODY_BLAKE3: &str = "mcrl.body_blake3";
/// Key-value metadata: how many bytes [`META_BODY_BLAKE3`] covers (from the start of the file).
pub const META_BODY_BYTES: &str = "mcrl.body_bytes";

/// A file as written: size, BLAKE3 of the whole file (hex) and rows.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct WrittenFile {
    pub size: u64,
    pub blake3: String,
    pub rows: usize,
}

/// A file that hashes and counts the bytes written through it.
struct HashingWriter {
    file: File,
    hasher: blake3::Hasher,
    bytes: u64,
}

impl std::io::Write for HashingWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.file.write(buf)?;
        self.hasher.update(&buf[..n]);
        self.bytes += n as u64;
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

/// Which table a file belongs to; decides its row-group size.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TableKind {
    Logs,
    Frames,
    Triplets,
    Embeddings,
}

impl TableKind {
    /// Rows per row group. A triplet row carries a JPEG and 26 KB of floats, so 256 rows keeps a
    /// row group near 10 MB: large enough to scan fast, small enough to shuffle and stream.
    pub fn row_group_rows(self) -> usize {
        match self {
            TableKind::Logs => 1024,
            TableKind::Frames => 65_536,
            TableKind::Triplets => 256,
            TableKind::Embeddings => 16_384,
        }
    }
}

/// Writer properties for a table: zstd and the given key-value metadata.
pub fn writer_properties(kind: TableKind, metadata: &[(String, String)]) -> WriterProperties {
    let zstd = ZstdLevel::try_new(3).unwrap_or_default();
    WriterProperties::builder()
        .set_compression(Compression::ZSTD(zstd))
        .set_max_row_group_row_count(Some(kind.row_group_rows()))
        // Dictionaries do not pay for float columns (nearly every value is distinct), and their
        // encoders hold up to a page of values per column while a row group is open.
        .set_dictionary_enabled(kind == TableKind::Logs)
        .set_key_value_metadata(Some(
            metadata
                .iter()
                .map(|(k, v)| KeyValue::new(k.clone(), v.clone()))
                .collect(),
        ))
        .build()
}

/// A Parquet file being written, batch by batch.
pub struct ParquetSink {
    path: PathBuf,
    writer: ArrowWriter<HashingWriter>,
    rows: usize,
}

impl ParquetSink {
    pub fn create(
        path: &Path,
        schema: SchemaRef,
        kind: TableKind,
        metadata: &[(String, String)],
    ) -> Result<ParquetSink, StoreError> {
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(StoreError::io("cannot create", parent))?;
        }
        let file = File::create(path).map_err(StoreError::io("cannot create", path))?;
        let file = HashingWriter {
            file,
            hasher: blake3::Hasher::new(),
            bytes: 0,
        };
        let writer = ArrowWriter::try_new(file, schema, Some(writer_properties(kind, metadata)))
            .map_err(|source| StoreError::Parquet {
                path: path.to_path_buf(),
                source,
            })?;
        Ok(ParquetSink {
            path: path.to_path_buf(),
            writer,
            rows: 0,
        })
    }

    pub fn write(&mut self, batch: &RecordBatch) -> Result<(), StoreError> {
        self.rows += batch.num_rows();
        self.writer
            .write(batch)
            .map_err(|source| StoreError::Parquet {
                path: self.path.clone(),
                source,
            })
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Writes the footer and syncs the file to disk, so a rename after this publishes a whole file.
    pub fn finish(self) -> Result<usize, StoreError> {
        Ok(self.finish_file()?.rows)
    }

    /// [`ParquetSink::finish`], returning the file's size and BLAKE3 as well. The footer
    /// records the BLAKE3 of the bytes before it (the row groups).
    pub fn finish_file(mut self) -> Result<WrittenFile, StoreError> {
        let path = self.path;
        let parquet_err = |source| StoreError::Parquet {
            path: path.clone(),
            source,
        };
        // Every row group out and through the buffer, so that the hasher has seen the body.
        self.writer.flush().map_err(parquet_err)?;
        self.writer
            .sync()
            .map_err(StoreError::io("cannot write", &path))?;
        let body = self.writer.inner();
        let (body_hash, body_bytes) = (body.hasher.finalize(), body.bytes);
        self.writer.append_key_value_metadata(KeyValue::new(
            META_BODY_BLAKE3.to_string(),
            body_hash.to_hex().to_string(),
        ));
        self.writer.append_key_value_metadata(KeyValue::new(
            META_BODY_BYTES.to_string(),
            body_bytes.to_string(),
        ));
        let mut file = self.writer.into_inner().map_err(parquet_err)?;
        std::io::Write::flush(&mut file).map_err(StoreError::io("cannot write", &path))?;
        file.file
            .sync_all()
            .map_err(StoreError::io("cannot sync", &path))?;
        Ok(WrittenFile {
            size: file.bytes,
            blake3: file.hasher.finalize().to_hex().to_string(),
            rows: self.rows,
        })
    }
}

/// Writes whole batches to one file.
pub fn write_file(
    path: &Path,
    schema: SchemaRef,
    kind: TableKind,
    metadata: &[(String, String)],
    batches: &[RecordBatch],
) -> Result<usize, StoreError> {
    let mut sink = ParquetSink::create(path, schema, kind, metadata)?;
    for batch in batches {
        sink.write(batch)?;
    }
    sink.finish()
}

/// Reads every batch of a Parquet file (for small tables such as the catalog).
pub fn read_file(path: &Path) -> Result<Vec<RecordBatch>, StoreError> {
    let file = File::open(path).map_err(StoreError::io("cannot open", path))?;
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| StoreError::ReadParquet {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    reader
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| StoreError::ReadParquet {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
}
