//! Shared fixtures: the mcrl binary, the test venv's Python, and logs written once per run.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use arrow::array::RecordBatch;

pub fn mcrl() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mcrl"))
}

/// Runs mcrl with arguments; returns the output (never panics on a non-zero exit).
pub fn run_mcrl(args: &[&str]) -> Output {
    mcrl().args(args).output().expect("the mcrl binary runs")
}

/// `mcrl train` arguments for the tiny model the tests train on CPU: model `tiny`, the
/// swin-nano preset, one epoch over train and test at `batch`; `extra` adds flags.
#[cfg(feature = "torch")]
pub fn tiny_train_args<'a>(store: &'a str, batch: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut args = vec![
        "train",
        "--store",
        store,
        "--model-id",
        "tiny",
        "--device",
        "cpu",
        "--vision",
        "swin-nano",
        "--epochs",
        "1",
        "--batch-size",
        batch,
        "--splits",
        "train,test",
    ];
    args.extend_from_slice(extra);
    args
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).to_string()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

/// The Python of the test venv (`make venv`), which has the independent writers installed.
pub fn python() -> PathBuf {
    let candidates = [
        std::env::var_os("MCRL_PYTHON").map(PathBuf::from),
        Some(Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python")),
    ];
    for c in candidates.into_iter().flatten() {
        if c.exists() {
            return c;
        }
    }
    panic!(
        "the test venv is missing: run `make test` (or `make venv`), which installs the \
         independent MCAP/bag writers these tests compare against"
    );
}

pub fn fixture_script(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// A folder that lives for the whole test run.
pub fn scratch(name: &str) -> PathBuf {
    static ROOT: OnceLock<tempfile::TempDir> = OnceLock::new();
    let root = ROOT.get_or_init(|| tempfile::tempdir().expect("temp dir"));
    let dir = root.path().join(name);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

/// The manifest of the independent-writer fixtures (written once per run).
pub fn independent_fixtures() -> &'static serde_json::Value {
    static MANIFEST: OnceLock<serde_json::Value> = OnceLock::new();
    MANIFEST.get_or_init(|| {
        let out = scratch("independent");
        let o = Command::new(python())
            .arg(fixture_script("make_fixtures.py"))
            .arg(&out)
            .args([
                "--seconds",
                "8.5",
                "--rosbag2",
                "--width",
                "128",
                "--height",
                "64",
            ])
            .output()
            .expect("python runs");
        assert!(
            o.status.success(),
            "make_fixtures.py failed: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        serde_json::from_slice(&o.stdout).expect("the fixture script prints a JSON manifest")
    })
}

/// A few logs from `mcrl synth` (written once per run).
pub fn synth_logs() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let out = scratch("synth");
        let o = run_mcrl(&[
            "synth",
            "--out",
            out.to_str().unwrap(),
            "--logs",
            "3",
            "--seconds",
            "20",
            "--seed",
            "3",
            "--width",
            "256",
            "--height",
            "136",
        ]);
        assert!(o.status.success(), "synth failed: {}", stderr(&o));
        out
    })
}

/// The MCAP files of `synth_logs()`, sorted.
pub fn synth_mcap_files() -> Vec<PathBuf> {
    let mut logs: Vec<_> = std::fs::read_dir(synth_logs())
        .expect("the synth logs folder")
        .map(|e| e.expect("a folder entry").path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    logs.sort();
    logs
}

/// Reads every batch of every Parquet file under `dir` (recursively, sorted).
pub fn read_parquet_dir(dir: &Path) -> Vec<RecordBatch> {
    let mut files = Vec::new();
    collect(dir, &mut files);
    files.sort();
    let mut batches = Vec::new();
    for f in files {
        let file = std::fs::File::open(&f).unwrap();
        let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
            .unwrap()
            .build()
            .unwrap();
        for b in reader {
            batches.push(b.unwrap());
        }
    }
    batches
}

fn collect(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            collect(&p, out);
        } else if p.extension().is_some_and(|x| x == "parquet") {
            out.push(p);
        }
    }
}

/// Ingests `inputs` into `store` with extra args, returning the parsed JSON summary and output.
pub fn ingest_json(inputs: &[&Path], store: &Path, extra: &[&str]) -> (serde_json::Value, Output) {
    let mut cmd = mcrl();
    cmd.arg("ingest");
    for i in inputs {
        cmd.arg(i);
    }
    cmd.arg("--store").arg(store).arg("--json").args(extra);
    let o = cmd.output().expect("mcrl runs");
    let json = serde_json::from_slice(&o.stdout).unwrap_or_else(|e| {
        panic!(
            "ingest printed no JSON ({e}); stderr: {}",
            String::from_utf8_lossy(&o.stderr)
        )
    });
    (json, o)
}

/// Column values of a Float32 column over batches.
pub fn f32_column(batches: &[RecordBatch], name: &str) -> Vec<Option<f32>> {
    use arrow::array::{Array, AsArray};
    use arrow::datatypes::Float32Type;
    let mut out = Vec::new();
    for b in batches {
        let col = b
            .column_by_name(name)
            .unwrap_or_else(|| panic!("no column {name}"));
        let col = col.as_primitive::<Float32Type>();
        for i in 0..col.len() {
            out.push(col.is_valid(i).then(|| col.value(i)));
        }
    }
    out
}

pub fn i64_column(batches: &[RecordBatch], name: &str) -> Vec<i64> {
    use arrow::array::AsArray;
    use arrow::datatypes::Int64Type;
    batches
        .iter()
        .flat_map(|b| {
            b.column_by_name(name)
                .unwrap_or_else(|| panic!("no column {name}"))
                .as_primitive::<Int64Type>()
                .values()
                .to_vec()
        })
        .collect()
}
