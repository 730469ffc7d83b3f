//! `mcrl sql`: DataFusion over the store's tables, in process or on a Ballista cluster
//! (`--cluster`, see [`super::cluster`]).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, ValueEnum};

#[derive(Clone, Copy, ValueEnum)]
enum Format {
    Table,
    Csv,
    Json,
    Parquet,
}

/// Run SQL over the store: tables `logs`, `frames`, `triplets`, `embeddings`.
///
/// Partition keys are columns: `split` and `log` on triplets, `log` on frames, `model` on
/// embeddings. Examples:
///
///   mcrl sql "SELECT split, avg(accel_z_std) FROM triplets GROUP BY split" --store store/
///
///   mcrl sql "SELECT triplet_id, accel_z_std FROM triplets ORDER BY accel_z_std DESC LIMIT 10" --store store/
///
///   mcrl sql "SELECT log_id, n_triplets, duration_s FROM logs" --store store/ --format csv
///
/// With --cluster df://HOST:PORT the query runs on an Apache DataFusion Ballista cluster (see
/// `mcrl cluster --help`; needs mcrl built with `--features ballista`) with the same tables.
/// The executors read the store's files themselves: a local store by absolute path (run them
/// on the same machine or on machines that mount it at the same path), an s3:// store with
/// their own AWS_* variables.
#[derive(Args)]
#[command(verbatim_doc_comment)]
pub struct SqlArgs {
    /// The query.
    query: String,
    /// Store root: a local folder, a file:// URL or s3://bucket/prefix (queried in place).
    #[arg(long)]
    store: String,
    /// Output format.
    #[arg(long, value_enum, default_value = "table")]
    format: Format,
    /// Write to this file instead of stdout (required for parquet).
    #[arg(long, short = 'o')]
    output: Option<PathBuf>,
    /// Run on the Ballista scheduler at this URL, df://HOST:PORT, instead of in this process.
    /// The executors must see the store: a local folder at the same absolute path, or the
    /// same s3:// bucket.
    #[arg(long, value_name = "df://HOST:PORT")]
    cluster: Option<String>,
}

pub fn run(args: SqlArgs) -> anyhow::Result<ExitCode> {
    let (schema, batches) = match &args.cluster {
        Some(cluster) => super::cluster::query(cluster, &args.store, &args.query)?,
        None => {
            let runtime = tokio::runtime::Runtime::new()?;
            runtime.block_on(super::remote::query(&args.store, &args.query))?
        }
    };
    let mut out: Box<dyn std::io::Write> = match &args.output {
        Some(path) => Box::new(
            std::fs::File::create(path)
                .with_context(|| format!("cannot create {}", path.display()))?,
        ),
        None => Box::new(std::io::stdout().lock()),
    };
    match args.format {
        Format::Table => {
            let text = arrow::util::pretty::pretty_format_batches(&batches)?;
            writeln!(out, "{text}")?;
        }
        Format::Csv => {
            let mut writer = arrow::csv::WriterBuilder::new()
                .with_header(true)
                .build(out);
            for batch in &batches {
                writer.write(batch)?;
            }
        }
        Format::Json => {
            if batches.iter().all(|b| b.num_rows() == 0) {
                // The writer prints nothing for no rows; an empty result is still JSON.
                writeln!(out, "[]")?;
            } else {
                let mut writer = arrow::json::ArrayWriter::new(&mut out);
                let refs: Vec<&arrow::array::RecordBatch> = batches.iter().collect();
                writer.write_batches(&refs)?;
                writer.finish()?;
                drop(writer);
                writeln!(out)?;
            }
        }
        Format::Parquet => {
            let Some(path) = &args.output else {
                anyhow::bail!("--format parquet needs --output FILE");
            };
            drop(out);
            mcrl_store::write_file(path, schema, mcrl_store::TableKind::Logs, &[], &batches)?;
        }
    }
    Ok(ExitCode::SUCCESS)
}
