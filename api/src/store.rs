//! The server's door to the store: every path, table and Parquet read goes through
//! `mcrl-store` (its typed readers) and `mcrl-sql` (its one SQL registration); this module
//! keeps the names the handlers use (their errors become [`ApiError`]s through `From`).

use std::path::Path;

use datafusion::prelude::SessionContext;
use mcrl_sql::StoreTables;
use mcrl_store::Store;

use crate::error::ApiError;

pub use mcrl_store::{TripletMeta, WindowData};

type Result<T> = std::result::Result<T, ApiError>;

/// A fingerprint of the embeddings and triplets folders; it changes whenever a file is added,
/// removed or rewritten.
pub fn fingerprint(root: &Path) -> u64 {
    Store::at(root).change_fingerprint()
}

/// The stored JPEG of one triplet (`None` when the file has no image column).
pub fn read_image(path: &Path, row: u32) -> Result<Option<Vec<u8>>> {
    Ok(mcrl_store::read_image(path, row)?)
}

/// The `state` and `action` windows of one triplet, when stored.
pub fn read_window(path: &Path, row: u32) -> Result<WindowData> {
    Ok(mcrl_store::read_window(path, row)?)
}

/// Registers the store's tables on a DataFusion context exactly as `mcrl sql` does (the
/// contract schemas; an empty or missing table answers with no rows). Returns their names.
pub async fn register_tables(ctx: &SessionContext, root: &Path) -> Result<Vec<String>> {
    Ok(Store::at(root).register_tables(ctx)?)
}
