//! Parquet writing with the contract's settings: zstd, per-table row-group sizes (small for the
//! image-heavy triplets, large for the narrow frames), and the mcrl key-value metadata.

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow::array::RecordBatch;
use arrow::datatypes::SchemaRef;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;

use crate::error::StoreError;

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
    writer: ArrowWriter<File>,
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
        let path = self.path;
        let file = self
            .writer
            .into_inner()
            .map_err(|source| StoreError::Parquet {
                path: path.clone(),
                source,
            })?;
        file.sync_all()
            .map_err(StoreError::io("cannot sync", &path))?;
        Ok(self.rows)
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
