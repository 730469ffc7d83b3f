//! `mcrl verify`: the store's `fsck`. Checks every file of the tables against what was recorded
//! when it was published (`mcrl_store::verify`), reports damage by log and file, and with
//! `--repair` re-derives what it can: a log whose source file is still where its catalog row
//! says is re-ingested (as `mcrl ingest --force` of that one file) and re-embedded with each
//! model that had embeddings of it (`mcrl embed --log-id`, in `mcrl-train`); anything else is
//! quarantined out of the tables, with a record of what was moved.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use mcrl_ingest::{IngestOptions, LogStatus, SplitRule, SyncParams};
use mcrl_schemas::TopicMap;
use mcrl_store::{quarantine, verify, Level, LogVerdict, QuarantineRecord, VerifyReport};
use mcrl_store::{ProblemKind, Remote, Store, StoreUrl};
use serde::Serialize;

/// Check every file of the store; with --repair, re-ingest or quarantine damaged logs.
///
/// Like `git fsck`: every file of the tables is checked against what was recorded when it was
/// published, and damage is reported by log and file. Checked:
///
///   - each catalog row (logs/part-<log_id>.parquet): it reads, and its bytes hash to what its
///     footer records;
///   - each frames and triplets file the row lists: there, with the size, rows and BLAKE3 the
///     catalog recorded, and a readable Parquet footer; Parquet files in the log's folders that
///     the row does not list (SQL would read them);
///   - each embeddings file: a readable footer, the hash its footer records, one row per
///     triplet of the log;
///   - the rows of all frames and triplets of a log against the catalog's n_frames, n_triplets;
///   - files of logs without a catalog row (orphans).
///
/// Files from before checksums were recorded (older stores) and files of other writers are
/// "unverified": their footers and rows are checked, their bytes cannot be. --quick checks
/// sizes, footers and rows only (a few KB per file); the default also reads every byte once.
///
/// With --repair, each damaged log is
///
///   - re-ingested from its source file, when that file is still where the catalog row says
///     (as `mcrl ingest --force` of that one file, with the split, synchronisation and topic
///     map the log was ingested with), then re-embedded with every model that had embeddings
///     of it (`mcrl embed --model-id M --log-id L`, which needs libtorch);
///   - for damaged embeddings alone: those are quarantined and computed again;
///   - otherwise quarantined: its catalog row and files are moved under
///     <store>/_quarantine/<log_id>/<time>/ (paths kept), with quarantine.json saying what was
///     moved and why. SQL, serve and train no longer see the log; ingesting its source again
///     brings it back.
///
/// Run --repair when no ingest or embed is writing to the store. Works on local folders and
/// s3:// stores alike (an s3:// repair re-ingests into --work-dir and uploads).
///
/// The exit code is 0 when the store is sound (after --repair: when it is sound afterwards),
/// 1 when damage was found and remains.
///
/// Examples:
///
///   mcrl verify --store store/
///
///   mcrl verify --store store/ --repair
///
///   mcrl verify --store s3://fleet/store --quick --json > verify.json
#[derive(Args)]
#[command(verbatim_doc_comment)]
pub struct VerifyArgs {
    /// Store root: a local folder, a file:// URL or s3://bucket/prefix (checked in place).
    #[arg(long)]
    store: String,
    /// Re-ingest, re-embed or quarantine the damaged logs (see above).
    #[arg(long)]
    repair: bool,
    /// Sizes, footers and row counts only; no checksums.
    #[arg(long)]
    quick: bool,
    /// Print the report as JSON on stdout (for scripts).
    #[arg(long)]
    json: bool,
    /// Files checked at once.
    #[arg(long, short = 'j', default_value_t = 8)]
    jobs: usize,
    /// Local work folder for repairs of an s3:// store (default: a cache folder named after the
    /// URL).
    #[arg(long)]
    work_dir: Option<PathBuf>,
    /// Topic map TOML for a re-ingest whose log's own files no longer say which map it was
    /// ingested with (default: the built-in TartanDrive map).
    #[arg(long)]
    topics: Option<PathBuf>,
    /// Re-ingest with `mcrl ingest --lenient` (drop bad samples instead of failing the log).
    #[arg(long)]
    lenient: bool,
    /// Device for re-embedding: auto, cpu, cuda or cuda:N.
    #[arg(long, default_value = "auto")]
    embed_device: String,
}

/// What `--repair` did to one log.
#[derive(Clone, Debug, Serialize)]
struct Repair {
    log_id: String,
    /// `reingested`, `reembedded` (damaged embeddings only) or `quarantined`.
    action: &'static str,
    /// A sentence: what was done and why.
    detail: String,
    /// Models whose embeddings of the log were computed again.
    reembedded: Vec<String>,
    /// Problems left (a re-embed that failed, say).
    errors: Vec<String>,
    /// What was moved into quarantine (whole log, or damaged embeddings).
    quarantined: Vec<QuarantineRecord>,
}

#[derive(Serialize)]
struct Summary<'a> {
    sound: bool,
    #[serde(flatten)]
    report: &'a VerifyReport,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    repairs: Vec<Repair>,
    /// The verify after the repairs.
    #[serde(skip_serializing_if = "Option::is_none")]
    after: Option<After<'a>>,
}

#[derive(Serialize)]
struct After<'a> {
    sound: bool,
    damaged: &'a [LogVerdict],
}

/// The store as `--store` names it: where it is read, and how it is repaired.
struct Target {
    remote: Remote,
    /// A local store's folder (None: object storage).
    local: Option<PathBuf>,
}

impl Target {
    fn open(url: &str) -> anyhow::Result<Target> {
        match StoreUrl::parse(url)? {
            StoreUrl::Local(path) => {
                Store::open_existing(&path)?;
                Ok(Target {
                    remote: Remote::local(&path)?,
                    local: Some(path),
                })
            }
            parsed => Ok(Target {
                remote: Remote::from_url(&parsed)?,
                local: None,
            }),
        }
    }
}

pub fn run(args: VerifyArgs) -> anyhow::Result<ExitCode> {
    let target = Target::open(&args.store)?;
    let level = if args.quick {
        Level::Footers
    } else {
        Level::Checksums
    };
    let runtime = tokio::runtime::Runtime::new()?;
    let report = runtime
        .block_on(verify(&target.remote, &args.store, level, args.jobs))
        .with_context(|| format!("cannot verify {}", args.store))?;
    if !args.repair || report.is_sound() {
        print(&args, &report, Vec::new(), None)?;
        return Ok(exit(report.is_sound()));
    }
    let mut repairs = Vec::new();
    for verdict in &report.damaged {
        let repair = repair_log(&args, &target, &runtime, verdict);
        if !args.json {
            eprintln!("repair {}: {}", repair.log_id, repair.detail);
            for e in &repair.errors {
                eprintln!("  error: {e}");
            }
        }
        repairs.push(repair);
    }
    let after = runtime
        .block_on(verify(&target.remote, &args.store, level, args.jobs))
        .with_context(|| format!("cannot verify {} after the repairs", args.store))?;
    print(&args, &report, repairs, Some(&after))?;
    Ok(exit(after.is_sound()))
}

fn exit(sound: bool) -> ExitCode {
    if sound {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    }
}

fn print(
    args: &VerifyArgs,
    report: &VerifyReport,
    repairs: Vec<Repair>,
    after: Option<&VerifyReport>,
) -> anyhow::Result<()> {
    if args.json {
        let summary = Summary {
            sound: after.map_or(report.is_sound(), |a| a.is_sound()),
            report,
            repairs,
            after: after.map(|a| After {
                sound: a.is_sound(),
                damaged: &a.damaged,
            }),
        };
        println!("{}", serde_json::to_string_pretty(&summary)?);
        return Ok(());
    }
    let what = match report.level {
        Level::Checksums => "sizes, footers, rows and checksums",
        Level::Footers => "sizes, footers and rows",
    };
    eprintln!(
        "verified {} ({what}): {} logs, {} files, {:.1} MB ({:.1} MB hashed) in {:.2} s; {} \
         unverified (no checksum recorded)",
        report.store,
        report.logs,
        report.files,
        report.bytes as f64 / 1e6,
        report.bytes_hashed as f64 / 1e6,
        report.seconds,
        report.unverified
    );
    for v in &report.damaged {
        let source = v
            .source_path
            .as_deref()
            .map(|s| format!(", source {s}"))
            .unwrap_or_default();
        let split = v
            .split
            .as_deref()
            .map(|s| format!("split {s}"))
            .unwrap_or_else(|| "no catalog row".into());
        eprintln!("damaged log {} ({split}{source}):", v.log_id);
        for p in &v.problems {
            eprintln!("  {} [{}]: {}", p.file, p.kind.name(), p.detail);
        }
    }
    match after {
        None if report.is_sound() => eprintln!("the store is sound"),
        None => eprintln!(
            "{} damaged logs; `mcrl verify --store {} --repair` re-ingests or quarantines them",
            report.damaged.len(),
            report.store
        ),
        Some(a) if a.is_sound() => eprintln!("repaired: the store is sound"),
        Some(a) => {
            eprintln!(
                "after the repairs, {} logs are still damaged:",
                a.damaged.len()
            );
            for line in a.problem_lines() {
                eprintln!("  {line}");
            }
        }
    }
    Ok(())
}

/// Repairs one log (see the command's help); never fails, the repair says what went wrong.
fn repair_log(
    args: &VerifyArgs,
    target: &Target,
    runtime: &tokio::runtime::Runtime,
    verdict: &LogVerdict,
) -> Repair {
    let mut repair = Repair {
        log_id: verdict.log_id.clone(),
        action: "quarantined",
        detail: String::new(),
        reembedded: Vec::new(),
        errors: Vec::new(),
        quarantined: Vec::new(),
    };
    // Damaged embeddings alone: out of the tables, then computed again.
    if verdict.entry.is_some() && verdict.only_embeddings_damaged() {
        reembed_damaged(args, target, runtime, verdict, &mut repair);
        return repair;
    }
    // A source to re-ingest from.
    let source = verdict
        .entry
        .as_ref()
        .map(|e| PathBuf::from(&e.source_path))
        .filter(|p| p.is_file());
    if let (Some(entry), Some(path)) = (&verdict.entry, &source) {
        match reingest(args, target, verdict, entry, path) {
            Ok(warnings) => {
                repair.action = "reingested";
                repair.errors.extend(warnings);
                reembed_reingested(args, target, runtime, verdict, &mut repair);
                repair.detail = format!(
                    "re-ingested from {}{}",
                    path.display(),
                    if repair.reembedded.is_empty() {
                        String::new()
                    } else {
                        format!(", re-embedded with {}", repair.reembedded.join(", "))
                    }
                );
                return repair;
            }
            Err(e) => repair.errors.push(format!(
                "cannot re-ingest {}: {e:#}; quarantined instead",
                path.display()
            )),
        }
    }
    quarantine_log(target, runtime, verdict, source.is_some(), &mut repair);
    repair
}

/// Moves `files` of the log out of the tables into a quarantine folder, recorded in `repair`;
/// false (with the error recorded) when they could not be moved.
fn move_out(
    target: &Target,
    runtime: &tokio::runtime::Runtime,
    verdict: &LogVerdict,
    files: &[String],
    repair: &mut Repair,
) -> bool {
    match runtime.block_on(quarantine(&target.remote, verdict, files)) {
        Ok(record) => {
            if let Some(root) = &target.local {
                for m in &record.moved {
                    prune_empty_parents(root, &m.from);
                }
            }
            repair.quarantined.push(record);
            true
        }
        Err(e) => {
            repair.errors.push(format!("cannot quarantine: {e}"));
            false
        }
    }
}

/// A log whose only damage is in embeddings: those are quarantined and computed again.
fn reembed_damaged(
    args: &VerifyArgs,
    target: &Target,
    runtime: &tokio::runtime::Runtime,
    verdict: &LogVerdict,
    repair: &mut Repair,
) {
    repair.action = "reembedded";
    for model in &verdict.damaged_models {
        if move_out(
            target,
            runtime,
            verdict,
            &verdict.embedding_files(model),
            repair,
        ) {
            reembed(args, target, runtime, verdict, model, repair);
        }
    }
    repair.detail = format!(
        "quarantined the damaged embeddings of {} and computed them again with {}",
        verdict.damaged_models.join(", "),
        if repair.reembedded.is_empty() {
            "no model (see the errors)".to_string()
        } else {
            repair.reembedded.join(", ")
        }
    );
}

/// Embeds a re-ingested log again with every model that had embedded it.
fn reembed_reingested(
    args: &VerifyArgs,
    target: &Target,
    runtime: &tokio::runtime::Runtime,
    verdict: &LogVerdict,
    repair: &mut Repair,
) {
    for model in &verdict.embedded_by {
        // Damaged embeddings go first, so that the embed finds none and computes them; sound
        // ones are stale now and the embed replaces them.
        if verdict.damaged_models.contains(model)
            && !move_out(
                target,
                runtime,
                verdict,
                &verdict.embedding_files(model),
                repair,
            )
        {
            continue;
        }
        reembed(args, target, runtime, verdict, model, repair);
    }
}

/// Quarantines the whole log, which could not be re-ingested (`has_source`: its source file is
/// there, so the re-ingest failed).
fn quarantine_log(
    target: &Target,
    runtime: &tokio::runtime::Runtime,
    verdict: &LogVerdict,
    has_source: bool,
    repair: &mut Repair,
) {
    let why = match (&verdict.entry, has_source) {
        (Some(e), false) => format!("its source file {} is gone", e.source_path),
        (Some(_), true) => "its re-ingest failed".to_string(),
        (None, _)
            if verdict
                .problems
                .iter()
                .any(|p| p.kind == ProblemKind::Catalog) =>
        {
            "its catalog row cannot be read, so its source is unknown".to_string()
        }
        (None, _) => "it has no catalog row".to_string(),
    };
    if move_out(target, runtime, verdict, &verdict.files, repair) {
        let folder = repair
            .quarantined
            .last()
            .map(|q| q.folder.clone())
            .unwrap_or_default();
        repair.detail = format!(
            "quarantined ({why}): {} files moved to {folder}/, recorded in {folder}/quarantine.json",
            repair.quarantined.last().map_or(0, |q| q.moved.len())
        );
    } else {
        repair.detail = format!("could not be quarantined ({why})");
    }
}

/// Re-ingests one log from `path` into the store, as `mcrl ingest --force` of that file would,
/// with the split, synchronisation and topic map recorded for it. Returns warnings.
fn reingest(
    args: &VerifyArgs,
    target: &Target,
    verdict: &LogVerdict,
    entry: &mcrl_store::CatalogEntry,
    path: &Path,
) -> anyhow::Result<Vec<String>> {
    let id = mcrl_ingest::log_id_of(path);
    anyhow::ensure!(
        id == verdict.log_id,
        "{} would be log {id}, not {}",
        path.display(),
        verdict.log_id
    );
    let params: SyncParams = serde_json::from_str(&entry.sync_params).with_context(|| {
        format!(
            "the catalog row of log {} holds synchronisation parameters that do not parse",
            verdict.log_id
        )
    })?;
    let mut warnings = Vec::new();
    let topic_map = match (&verdict.topic_map, &args.topics) {
        (Some(toml), _) => TopicMap::from_toml(toml, "the log's own Parquet metadata")?,
        (None, Some(file)) => TopicMap::from_file(file)?,
        (None, None) => {
            warnings.push(format!(
                "log {}: no readable file records the topic map it was ingested with; \
                 re-ingested with the built-in TartanDrive map (--topics FILE gives another)",
                verdict.log_id
            ));
            TopicMap::tartandrive()
        }
    };
    let url = match &target.local {
        Some(root) => root.display().to_string(),
        None => args.store.clone(),
    };
    let ingesting = super::remote::Ingesting::open(&url, args.work_dir.as_deref())?;
    let opts = IngestOptions {
        topic_map,
        params,
        split: SplitRule::Fixed(entry.split.clone()),
        force: true,
        lenient: args.lenient,
        published: ingesting.published.clone(),
        ..IngestOptions::default()
    };
    let summary = mcrl_ingest::ingest_paths(
        &ingesting.store,
        &[path.to_path_buf()],
        &opts,
        None,
        1,
        &|_| {},
    )
    .map_err(anyhow::Error::msg)?;
    let summary = ingesting.finish(summary);
    let log = summary.logs.first().context("the ingest reported no log")?;
    if log.status != LogStatus::Ingested {
        anyhow::bail!(
            "{}",
            log.error.as_deref().unwrap_or("the log was not ingested")
        );
    }
    warnings.extend(log.warnings.iter().cloned());
    Ok(warnings)
}

/// Computes the embeddings of one log again with `model` (`mcrl embed --log-id`), when the
/// model's folder is in the store.
fn reembed(
    args: &VerifyArgs,
    target: &Target,
    runtime: &tokio::runtime::Runtime,
    verdict: &LogVerdict,
    model: &str,
    repair: &mut Repair,
) {
    let config = mcrl_store::rel::model_config_file(model);
    let has_model = match &target.local {
        Some(root) => root.join(&config).is_file(),
        None => runtime
            .block_on(target.remote.list(&mcrl_store::rel::model_dir(model)))
            .is_ok_and(|keys| keys.contains_key(&config)),
    };
    if !has_model {
        repair.errors.push(format!(
            "model {model} is not in the store ({config} is missing), so the embeddings of log {} \
             were not computed again",
            verdict.log_id
        ));
        return;
    }
    let exe = match std::env::current_exe() {
        Ok(exe) => exe,
        Err(e) => {
            repair.errors.push(format!(
                "cannot find this executable to run `mcrl embed`: {e}"
            ));
            return;
        }
    };
    let mut cmd = std::process::Command::new(exe);
    cmd.args([
        "embed",
        "--store",
        &args.store,
        "--model-id",
        model,
        "--log-id",
        &verdict.log_id,
        "--device",
        &args.embed_device,
    ]);
    if let Some(dir) = &args.work_dir {
        cmd.arg("--work-dir").arg(dir);
    }
    match cmd.output() {
        Ok(o) if o.status.success() => repair.reembedded.push(model.to_string()),
        Ok(o) => repair.errors.push(format!(
            "`mcrl embed --model-id {model} --log-id {}` failed: {}",
            verdict.log_id,
            String::from_utf8_lossy(&o.stderr).trim()
        )),
        Err(e) => repair
            .errors
            .push(format!("cannot run `mcrl embed --model-id {model}`: {e}")),
    }
}

/// Removes the folders of `rel` (a file path relative to `root`) that a quarantine left empty,
/// up to but not including the table folder.
fn prune_empty_parents(root: &Path, rel: &str) {
    let mut dir = root.join(rel);
    while dir.pop() {
        let Ok(inner) = dir.strip_prefix(root) else {
            return;
        };
        if inner.components().count() <= 1 || std::fs::remove_dir(&dir).is_err() {
            return;
        }
    }
}
