//! The `mcrl` command line: one binary for ingest, sql, train, embed, eval and serve.
fn main() {}
