//! `mcrl inspect`: what is in a log file, without ingesting it — `rosbag info` and `mcap info`
//! in one. Counts and timestamps come from the file's indexes (MCAP message indexes and
//! summary, bag index-data records) where they exist; chunks are decompressed only when no
//! index covers them (or with `verify`), and message payloads are never decoded: the stamps
//! reported are log times.

mod bag;
mod mcap;
mod records;

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;

use mcrl_schemas::{TopicMap, Upsampling, CHANNELS};
use serde::Serialize;

use std::sync::Arc;

use bytes::Bytes;

use crate::source::chunks::{decompress, ChunkJob, Compression};
use crate::source::{file_kind, LogFormat, SourceError};
use records::LogFile;

/// The report on one log file.
#[derive(Clone, Debug, Serialize)]
pub struct FileReport {
    pub path: String,
    /// `mcap` or `bag`.
    pub format: String,
    /// MCAP header profile (e.g. `ros1`, `ros2`); `ros1` for bags.
    pub profile: String,
    /// The writer named in the MCAP header; empty for bags.
    pub library: String,
    /// Message encodings of the channels (`ros1`, `cdr`, ...).
    pub encodings: Vec<String>,
    /// Chunk compressions seen (`none` for uncompressed chunks); empty when not chunked.
    pub compression: Vec<String>,
    pub bytes: u64,
    pub chunks: u64,
    /// Where the counts and stamps came from: `index` (no chunk decompressed) or `scan`.
    pub counts_from: String,
    pub start_ns: Option<u64>,
    pub end_ns: Option<u64>,
    pub duration_s: f64,
    pub messages: u64,
    pub topics: Vec<TopicReport>,
    /// How the topic map reads this file.
    pub map: MapReport,
    pub problems: Vec<Problem>,
}

/// One topic of a file (several MCAP channels on one topic are added together).
#[derive(Clone, Debug, Serialize)]
pub struct TopicReport {
    pub topic: String,
    #[serde(rename = "type")]
    pub type_name: String,
    pub encoding: String,
    pub messages: u64,
    /// Messages per second over the topic's own first-to-last span; 0 with fewer than two.
    pub rate_hz: f64,
    pub first_ns: Option<u64>,
    pub last_ns: Option<u64>,
    /// The longest time between consecutive messages (in log-time order), seconds.
    pub largest_gap_s: f64,
    /// The map's frame channels this topic feeds.
    pub channels: Vec<String>,
    pub camera: bool,
}

/// What the topic map makes of the file.
#[derive(Clone, Debug, Default, Serialize)]
pub struct MapReport {
    pub name: String,
    /// The first camera source present in the file; None: frames only, no triplets.
    pub camera_topic: Option<String>,
    /// Channels the map leaves out: null in `frames`.
    pub absent_channels: Vec<String>,
    /// Channels the map names but whose topics the file lacks (`camera` when it names camera
    /// topics and the file has none): ingest refuses the file.
    pub missing_channels: Vec<String>,
}

/// Something wrong with a file, by kind: `cut_off`, `missing_summary`, `missing_index`,
/// `unsorted_chunks`, `out_of_order`, `crc`, `count_mismatch`, `corrupt`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct Problem {
    pub kind: String,
    pub message: String,
}

impl Problem {
    pub(crate) fn new(kind: &str, message: impl Into<String>) -> Problem {
        Problem {
            kind: kind.to_string(),
            message: message.into(),
        }
    }
}

/// Reads one log file's metadata; `verify` also checks every CRC the file carries (and that
/// every chunk decompresses).
pub fn inspect_file(path: &Path, map: &TopicMap, verify: bool) -> Result<FileReport, SourceError> {
    let (format, mut collected) = match file_kind(path)? {
        LogFormat::Mcap => ("mcap", mcap::inspect(path, verify)?),
        LogFormat::Bag => ("bag", bag::inspect(path, verify)?),
    };
    collected.note_out_of_order();
    Ok(collected.report(path, format, map))
}

/// A channel (MCAP) or connection (bag) of the file.
#[derive(Clone, Debug, Default)]
pub(crate) struct ChannelInfo {
    pub topic: String,
    pub type_name: String,
    pub encoding: String,
}

/// Where one chunk's compressed records lie in the file (bag or MCAP), and how to check them.
pub(crate) struct ChunkSpan<'a> {
    pub offset: u64,
    pub data_offset: u64,
    pub data_len: u64,
    /// The container's name for the compression, for the problem it makes when unknown.
    pub compression_name: &'a str,
    /// `None` when mcrl cannot read `compression_name`.
    pub compression: Option<Compression>,
    pub uncompressed_size: u64,
    pub crc: Option<u32>,
}

/// A chunk's records, decompressed (and CRC-checked where `span.crc` is set). A compression
/// mcrl cannot read or a chunk that fails to decompress is recorded as a `corrupt` problem and
/// gives `None`, so that inspection goes on; only a failed read of the file is an error.
pub(crate) fn decompress_chunk(
    collected: &mut Collected,
    file: &mut LogFile,
    span: ChunkSpan<'_>,
) -> Result<Option<Bytes>, SourceError> {
    let Some(compression) = span.compression else {
        let message = format!(
            "the chunk at byte {} uses compression {:?}, which mcrl cannot read",
            span.offset, span.compression_name
        );
        collected.problem("corrupt", message);
        return Ok(None);
    };
    let compressed = file
        .read_at(span.data_offset, span.data_len)?
        .ok_or_else(|| file.corrupt(span.offset, "the chunk runs past the end of the file"))?;
    let job = ChunkJob {
        path: Arc::from(file.path()),
        offset: span.offset,
        compression,
        compressed: Bytes::from(compressed),
        uncompressed_size: span.uncompressed_size,
        crc: span.crc,
        partial: false,
    };
    match decompress(&job) {
        Ok(records) => Ok(Some(records)),
        Err(e) => {
            collected.problem("corrupt", e.to_string());
            Ok(None)
        }
    }
}

/// What a reader gathers from one file, turned into a [`FileReport`] at the end.
#[derive(Debug, Default)]
pub(crate) struct Collected {
    pub profile: String,
    pub library: String,
    pub bytes: u64,
    pub chunks: u64,
    pub decompressed_chunks: u64,
    pub compression: BTreeSet<String>,
    pub channels: BTreeMap<u32, ChannelInfo>,
    /// Log times per channel, in file order.
    pub times: HashMap<u32, Vec<u64>>,
    /// Per-channel counts a summary or index claims, checked against what was found.
    pub claimed_counts: Option<BTreeMap<u32, u64>>,
    pub problems: Vec<Problem>,
}

impl Collected {
    pub fn problem(&mut self, kind: &str, message: impl Into<String>) {
        let problem = Problem::new(kind, message);
        if !self.problems.contains(&problem) {
            self.problems.push(problem);
        }
    }

    pub fn add_time(&mut self, channel: u32, log_time_ns: u64) {
        self.times.entry(channel).or_default().push(log_time_ns);
    }

    fn note_out_of_order(&mut self) {
        let late: usize = self
            .times
            .values()
            .map(|t| t.windows(2).filter(|w| w[1] < w[0]).count())
            .sum();
        if late > 0 {
            self.problem(
                "out_of_order",
                format!(
                    "{late} messages come after a later-stamped message of their topic (log time)"
                ),
            );
        }
    }

    fn check_claimed_counts(&mut self) {
        let Some(claimed) = self.claimed_counts.take() else {
            return;
        };
        for (channel, count) in claimed {
            let found = self.times.get(&channel).map_or(0, |t| t.len() as u64);
            if found != count {
                let topic = self
                    .channels
                    .get(&channel)
                    .map_or("?", |c| c.topic.as_str());
                let message = format!(
                    "the summary counts {count} messages on channel {channel} ({topic}) but the file holds {found}"
                );
                self.problem("count_mismatch", message);
            }
        }
    }

    fn report(mut self, path: &Path, format: &str, map: &TopicMap) -> FileReport {
        self.check_claimed_counts();
        let mut topics = self.topic_reports();
        let map_report = annotate(&mut topics, map);
        let start_ns = topics.iter().filter_map(|t| t.first_ns).min();
        let end_ns = topics.iter().filter_map(|t| t.last_ns).max();
        let encodings: BTreeSet<String> =
            self.channels.values().map(|c| c.encoding.clone()).collect();
        FileReport {
            path: path.display().to_string(),
            format: format.to_string(),
            profile: self.profile,
            library: self.library,
            encodings: encodings.into_iter().collect(),
            compression: self.compression.into_iter().collect(),
            bytes: self.bytes,
            chunks: self.chunks,
            counts_from: if self.decompressed_chunks == 0 {
                "index"
            } else {
                "scan"
            }
            .to_string(),
            start_ns,
            end_ns,
            duration_s: match (start_ns, end_ns) {
                (Some(a), Some(b)) => (b - a) as f64 / 1e9,
                _ => 0.0,
            },
            messages: topics.iter().map(|t| t.messages).sum(),
            topics,
            map: map_report,
            problems: self.problems,
        }
    }

    fn topic_reports(&mut self) -> Vec<TopicReport> {
        let mut by_topic: BTreeMap<String, (ChannelInfo, Vec<u64>)> = BTreeMap::new();
        for (id, info) in &self.channels {
            let entry = by_topic
                .entry(info.topic.clone())
                .or_insert_with(|| (info.clone(), Vec::new()));
            entry.1.extend(self.times.remove(id).unwrap_or_default());
        }
        by_topic
            .into_values()
            .map(|(info, mut times)| {
                times.sort_unstable();
                topic_report(info, &times)
            })
            .collect()
    }
}

fn topic_report(info: ChannelInfo, sorted_times: &[u64]) -> TopicReport {
    let first_ns = sorted_times.first().copied();
    let last_ns = sorted_times.last().copied();
    let span_s = match (first_ns, last_ns) {
        (Some(a), Some(b)) => (b - a) as f64 / 1e9,
        _ => 0.0,
    };
    let largest_gap_ns = sorted_times
        .windows(2)
        .map(|w| w[1] - w[0])
        .max()
        .unwrap_or(0);
    TopicReport {
        topic: info.topic,
        type_name: info.type_name,
        encoding: info.encoding,
        messages: sorted_times.len() as u64,
        rate_hz: if span_s > 0.0 {
            (sorted_times.len() - 1) as f64 / span_s
        } else {
            0.0
        },
        first_ns,
        last_ns,
        largest_gap_s: largest_gap_ns as f64 / 1e9,
        channels: Vec::new(),
        camera: false,
    }
}

/// Marks which channels each topic feeds (the first source present wins, as in ingest), the
/// camera topic, and the channels the map leaves out or the file lacks.
fn annotate(topics: &mut [TopicReport], map: &TopicMap) -> MapReport {
    let present = |topic: &str| topics.iter().any(|t| t.topic == topic);
    let mut report = MapReport {
        name: map.name.clone().unwrap_or_else(|| "unnamed".to_string()),
        camera_topic: map
            .camera_sources()
            .iter()
            .map(|c| c.topic.clone())
            .find(|t| present(t)),
        ..MapReport::default()
    };
    let mut feeds: Vec<(String, String)> = Vec::new();
    for channel in CHANNELS
        .iter()
        .filter(|c| c.upsampling != Upsampling::Derived)
    {
        match map.channel(channel.name) {
            None => report.absent_channels.push(channel.name.to_string()),
            Some(source) => match source.sources.iter().find(|s| present(&s.topic)) {
                Some(s) => feeds.push((s.topic.clone(), channel.name.to_string())),
                None => report.missing_channels.push(channel.name.to_string()),
            },
        }
    }
    if report.camera_topic.is_none() && !map.camera_sources().is_empty() {
        report.missing_channels.push("camera".to_string());
    }
    for topic in topics.iter_mut() {
        topic.channels = feeds
            .iter()
            .filter(|(t, _)| *t == topic.topic)
            .map(|(_, c)| c.clone())
            .collect();
        topic.camera = report.camera_topic.as_deref() == Some(topic.topic.as_str());
    }
    report
}

/// The human-readable report.
pub fn render_text(report: &FileReport) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let time = |t: Option<u64>| t.map_or("-".to_string(), |t| format!("{:.3}", t as f64 / 1e9));
    let _ = writeln!(out, "path:        {}", report.path);
    let _ = writeln!(
        out,
        "format:      {} (profile {:?}, library {:?})",
        report.format, report.profile, report.library
    );
    let _ = writeln!(out, "encoding:    {}", report.encodings.join(", "));
    let _ = writeln!(
        out,
        "compression: {} ({} chunks; counts from {})",
        if report.compression.is_empty() {
            "not chunked".to_string()
        } else {
            report.compression.join(", ")
        },
        report.chunks,
        report.counts_from
    );
    let _ = writeln!(
        out,
        "time:        {} .. {} ({:.3} s), {} messages, {} bytes",
        time(report.start_ns),
        time(report.end_ns),
        report.duration_s,
        report.messages,
        report.bytes
    );
    let _ = writeln!(out, "topics:");
    for t in &report.topics {
        let feeds = if t.camera {
            " -> camera".to_string()
        } else if t.channels.is_empty() {
            String::new()
        } else {
            format!(" -> {}", t.channels.join(" "))
        };
        let _ = writeln!(
            out,
            "  {:<40} {:<32} {:>8} msgs {:>9.2} Hz  {} .. {}  gap {:.3} s{feeds}",
            t.topic,
            t.type_name,
            t.messages,
            t.rate_hz,
            time(t.first_ns),
            time(t.last_ns),
            t.largest_gap_s
        );
    }
    render_map(&mut out, &report.map);
    for p in &report.problems {
        let _ = writeln!(out, "problem:     [{}] {}", p.kind, p.message);
    }
    out
}

fn render_map(out: &mut String, map: &MapReport) {
    use std::fmt::Write;
    let list = |v: &[String]| {
        if v.is_empty() {
            "none".to_string()
        } else {
            v.join(" ")
        }
    };
    let _ = writeln!(out, "map:         {}", map.name);
    let camera_none = if map.missing_channels.iter().any(|c| c == "camera") {
        "missing (the map names camera topics the file lacks)"
    } else {
        "none (frames only, no triplets)"
    };
    let _ = writeln!(
        out,
        "  camera:    {}",
        map.camera_topic.as_deref().unwrap_or(camera_none)
    );
    let _ = writeln!(out, "  absent:    {}", list(&map.absent_channels));
    let _ = writeln!(out, "  missing:   {}", list(&map.missing_channels));
}

#[cfg(test)]
mod tests;
