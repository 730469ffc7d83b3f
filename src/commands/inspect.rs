//! `mcrl inspect`: what is in a log file before ingesting it (see `mcrl_ingest::inspect_file`).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use mcrl_schemas::TopicMap;

/// Show what is in MCAP files and ROS 1 bags: `rosbag info` and `mcap info` in one.
///
/// For each file: format, profile, encoding, compression, time range and duration; per topic
/// its type, message count, rate, first and last stamp (log time) and largest gap; which
/// channel of the topic map each topic feeds, which channels are absent, which topic is the
/// camera; and problems (unsorted chunks, a cut-off file, a missing summary or index, and with
/// --verify CRC failures). Counts come from the file's indexes where it has them; chunks are
/// decompressed only where no index covers them, and messages are never decoded.
///
/// The exit code is 1 when a file cannot be read, or (with --verify) when a CRC fails.
///
/// Examples:
///
///   mcrl inspect logs/20210910_13.bag
///
///   mcrl inspect logs/ --topics my_robot.toml --json
///
///   mcrl inspect run.mcap --verify
#[derive(Args)]
#[command(verbatim_doc_comment)]
pub struct InspectArgs {
    /// Log files, or folders searched for .mcap and .bag files.
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Topic map TOML to read the files with (default: the built-in TartanDrive map).
    #[arg(long)]
    topics: Option<PathBuf>,
    /// Also check every CRC the file carries and that every chunk decompresses (reads it all).
    #[arg(long)]
    verify: bool,
    /// One JSON object per file (an array for several files).
    #[arg(long)]
    json: bool,
}

pub fn run(args: InspectArgs) -> anyhow::Result<ExitCode> {
    let map = match &args.topics {
        Some(path) => TopicMap::from_file(path)?,
        None => TopicMap::tartandrive(),
    };
    let files = mcrl_ingest::expand_inputs(&args.inputs).map_err(anyhow::Error::msg)?;
    anyhow::ensure!(!files.is_empty(), "no .mcap or .bag files under the inputs");
    let mut reports = Vec::new();
    let mut failed = false;
    for file in &files {
        match mcrl_ingest::inspect_file(file, &map, args.verify) {
            Ok(report) => {
                failed |= report.problems.iter().any(|p| p.kind == "crc");
                reports.push(report);
            }
            Err(e) => {
                eprintln!("error: {e}");
                failed = true;
            }
        }
    }
    if args.json {
        let text = if reports.len() == 1 && files.len() == 1 {
            serde_json::to_string_pretty(&reports[0])
        } else {
            serde_json::to_string_pretty(&reports)
        };
        println!("{}", text.context("rendering the report as JSON")?);
    } else {
        let texts: Vec<String> = reports.iter().map(mcrl_ingest::render_text).collect();
        print!("{}", texts.join("\n"));
    }
    Ok(if failed {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    })
}
