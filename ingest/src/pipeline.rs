//! Ingest of one log, streaming: messages are read in file order, the mapped fields decoded,
//! pushed through the resampler and the window assembler, and frames and triplets written to a
//! staging folder as they complete; only chosen camera frames are decoded, on the rayon pool
//! while the reading goes on.
//! At the end the log is published atomically with its catalog row.

use std::collections::{HashSet, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

// FxHash: the topic maps are looked up several times per message, and SipHash showed in the
// profile (5 % of a message-heavy ingest); topic names are not attacker-chosen keys.
use rustc_hash::FxHashMap as HashMap;

use mcrl_schemas::channels::FRAME_STEP_NS;
use mcrl_schemas::tables::{
    frames_schema, triplets_schema, META_CHANNELS, META_SYNC, META_TOPIC_MAP, META_VERSION,
};
use mcrl_schemas::{TopicMap, Upsampling, CHANNELS};
use mcrl_store::TopicStats;
use mcrl_store::{part_file_name, rel};
use mcrl_store::{
    CatalogEntry, FileRecord, LogStaging, ParquetSink, PublishedFiles, Store, TableKind,
};
use serde::Serialize;

use crate::background::{panic_message, Background};
use crate::error::IngestError;
use crate::frames::FramesBatcher;
use crate::observation::{make_observation, CameraFrame, Observation, ObservationError};
use crate::ros::{image_view, FieldExtractor, MessageLayout};
use crate::source::{self, LogFormat, MessageEncoding, RawMessage};
use crate::split::SplitRule;
use crate::sync::{Frame, Resampler, StreamSpec, SyncParams};
use crate::triplets::{
    triplets_batch, CompleteWindow, TripletRow, Window, WindowAssembler, WindowCounts,
};

/// Everything that shapes an ingest.
#[derive(Clone, Debug)]
pub struct IngestOptions {
    pub topic_map: TopicMap,
    pub params: SyncParams,
    pub split: SplitRule,
    /// Redo logs whose content hash is already in the catalog.
    pub force: bool,
    /// Decide every skip by the content hash, even for a file whose size and modification time
    /// are those recorded in the catalog (for tools that rewrite a file and restore its mtime).
    pub rehash: bool,
    /// Drop non-finite, duplicate and out-of-order samples with a warning instead of failing.
    pub lenient: bool,
    /// How long (log time) to wait for a preferred alternative topic before using a fallback,
    /// when the file has no summary that lists its topics.
    pub topic_grace_ns: i64,
    /// Where the published files of an `s3://` store are (a listing of the bucket), for the
    /// check before a skip; `None`: in the store folder itself.
    pub published: Option<Arc<PublishedFiles>>,
}

impl Default for IngestOptions {
    fn default() -> Self {
        IngestOptions {
            topic_map: TopicMap::tartandrive(),
            params: SyncParams::default(),
            split: SplitRule::default(),
            force: false,
            rehash: false,
            lenient: false,
            topic_grace_ns: 2_000_000_000,
            published: None,
        }
    }
}

/// What happened to one log.
#[derive(Clone, Debug, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum LogStatus {
    Ingested,
    Skipped,
    Failed,
}

/// What showed that a skipped log is unchanged.
#[derive(Clone, Copy, Debug, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum SkipCheck {
    /// Same size and modification time as recorded: the file was not read.
    SizeAndMtime,
    /// Same BLAKE3 content hash: the file was read once, to hash it.
    ContentHash,
}

/// How old a file's modification time must be, when ingest looks at it, for the catalog to
/// record it as a skip key. A write within the same timestamp tick would leave the mtime as it
/// was, and some file systems tick in seconds; a file this old has settled (the race that git's
/// "racily clean" index entries guard against).
const MTIME_SETTLED: Duration = Duration::from_secs(2);

/// The per-log part of the JSON summary.
#[derive(Clone, Debug, Serialize)]
pub struct LogReport {
    pub path: String,
    pub log_id: String,
    pub status: LogStatus,
    /// For a skipped log: what showed it unchanged.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub skip_check: Option<SkipCheck>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    pub split: String,
    pub bytes: u64,
    pub seconds: f64,
    /// Time spent making the observations (JPEG decode, crop, resize, encode), summed over
    /// the threads that made them: with one job, the part of `seconds` that is image work.
    pub observation_seconds: f64,
    pub frames: u64,
    pub valid_frames: u64,
    pub triplets: u64,
    pub dropped_invalid_windows: u64,
    pub dropped_no_image_windows: u64,
    pub dropped_samples: u64,
    pub topics: Vec<TopicStats>,
    /// Channels the topic map leaves out: null in this log's frames (SPEC §11).
    pub absent_channels: Vec<String>,
    pub warnings: Vec<String>,
}

impl LogReport {
    pub fn new(path: &Path, log_id: &str) -> LogReport {
        LogReport {
            path: path.display().to_string(),
            log_id: log_id.to_string(),
            status: LogStatus::Failed,
            skip_check: None,
            error: None,
            split: String::new(),
            bytes: 0,
            seconds: 0.0,
            observation_seconds: 0.0,
            frames: 0,
            valid_frames: 0,
            triplets: 0,
            dropped_invalid_windows: 0,
            dropped_no_image_windows: 0,
            dropped_samples: 0,
            topics: Vec::new(),
            absent_channels: Vec::new(),
            warnings: Vec::new(),
        }
    }
}

fn nanos_since_epoch(t: SystemTime) -> Option<i64> {
    t.duration_since(UNIX_EPOCH)
        .ok()
        .and_then(|d| i64::try_from(d.as_nanos()).ok())
}

/// The log id of a file: its stem, made safe for a Hive folder name.
pub fn log_id_of(path: &Path) -> String {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_else(|| "log".into());
    stem.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "-_.".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// BLAKE3 of the file's bytes, hex. Read in blocks into one reusable buffer (hashed on the
/// rayon pool) rather than memory-mapped: a mapped file's pages count in the process's
/// resident set, which would make peak RSS grow with the length of the log.
pub fn content_hash(path: &Path) -> Result<String, IngestError> {
    const BLOCK: usize = 8 << 20;
    let io_error = |source| IngestError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut file = std::fs::File::open(path).map_err(io_error)?;
    let mut hasher = blake3::Hasher::new();
    let mut block = vec![0u8; BLOCK];
    loop {
        let mut filled = 0;
        while filled < BLOCK {
            match std::io::Read::read(&mut file, &mut block[filled..]) {
                Ok(0) => break,
                Ok(n) => filled += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(io_error(e)),
            }
        }
        hasher.update_rayon(&block[..filled]);
        if filled < BLOCK {
            break;
        }
    }
    Ok(hasher.finalize().to_hex().to_string())
}

/// One decoded field group of a topic feeding one resampler stream.
struct StreamFeed {
    stream: usize,
    /// Positions of this stream's values in the topic's extracted vector.
    slots: Vec<usize>,
}

/// How the messages of one topic are used.
struct TopicPlan {
    fields: Vec<String>,
    feeds: Vec<StreamFeed>,
}

struct TopicCounter {
    type_name: String,
    messages: i64,
    first_ns: i64,
    last_ns: i64,
}

/// Streams and topic plans from a resolved choice of source per channel.
fn build_plans(
    map: &TopicMap,
    chosen: &HashMap<String, usize>,
) -> (Vec<StreamSpec>, HashMap<String, TopicPlan>) {
    let mut specs: Vec<StreamSpec> = Vec::new();
    let mut plans: HashMap<String, TopicPlan> = HashMap::default();
    let mut stream_of: HashMap<(String, Upsampling, bool), usize> = HashMap::default();
    for (index, channel) in CHANNELS.iter().enumerate() {
        let Some(source) = map.channel(channel.name) else {
            continue;
        };
        let Some(&alt) = chosen.get(channel.name) else {
            continue;
        };
        let field_source = &source.sources[alt];
        let upsampling = map.upsampling(channel.name);
        let key = (field_source.topic.clone(), upsampling, source.relative);
        let stream = *stream_of.entry(key).or_insert_with(|| {
            specs.push(StreamSpec {
                name: field_source.topic.clone(),
                channels: Vec::new(),
                upsampling,
                relative: source.relative,
            });
            specs.len() - 1
        });
        specs[stream].channels.push(index);
        let plan = plans
            .entry(field_source.topic.clone())
            .or_insert_with(|| TopicPlan {
                fields: Vec::new(),
                feeds: Vec::new(),
            });
        let slot = match plan.fields.iter().position(|f| *f == field_source.field) {
            Some(slot) => slot,
            None => {
                plan.fields.push(field_source.field.clone());
                plan.fields.len() - 1
            }
        };
        match plan.feeds.iter_mut().find(|f| f.stream == stream) {
            Some(feed) => feed.slots.push(slot),
            None => plan.feeds.push(StreamFeed {
                stream,
                slots: vec![slot],
            }),
        }
    }
    (specs, plans)
}

/// The chosen alternative per mapped channel, and the camera topic (None: frames only).
type SourceChoice = (HashMap<String, usize>, Option<String>);

/// A decoded sample waiting for topic resolution.
struct Pending {
    topic: Arc<str>,
    t_ns: i64,
    offset: u64,
    values: Vec<f64>,
}

/// A complete window whose observation is being made. Its camera frame went to the task and
/// is dropped with it, not kept with the window until a batch of triplets is written.
struct Observing {
    window: Window,
    image_t_ns: i64,
    task: Background<TimedObservation>,
}

/// An observation, or why the camera frame gave none, and how long making it took.
type TimedObservation = (Result<Observation, ObservationError>, Duration);

/// The state of one log being ingested.
struct LogIngest<'a> {
    path: PathBuf,
    log_id: String,
    opts: &'a IngestOptions,
    /// Index of the chosen alternative for each mapped channel, once resolved.
    chosen: Option<HashMap<String, usize>>,
    camera_topic: Option<String>,
    plans: HashMap<String, TopicPlan>,
    resampler: Option<Resampler>,
    windows: WindowAssembler,
    /// Complete windows, in order, whose observations are being made on the pool.
    observing: VecDeque<Observing>,
    /// Triplets whose observation is made, not yet written.
    triplet_rows: Vec<TripletRow>,
    frames: FramesBatcher,
    frames_sink: ParquetSink,
    triplets_sink: ParquetSink,
    pending_samples: Vec<Pending>,
    pending_camera: Vec<(Arc<str>, CameraFrame)>,
    encoding: Option<MessageEncoding>,
    /// Extractors of every candidate topic, used before resolution.
    candidate_extractors: HashMap<String, (Vec<String>, Option<FieldExtractor>)>,
    layouts: HashMap<usize, Arc<MessageLayout>>,
    seen: HashMap<String, TopicCounter>,
    first_log_ns: Option<i64>,
    frame_buf: Vec<Frame>,
    /// Per topic, the positions of its plan's fields in its candidate field list (set once the
    /// topics are resolved, so no message looks them up by name).
    slots: HashMap<String, Vec<usize>>,
    /// Buffers reused from message to message.
    values_buf: Vec<f64>,
    plan_values_buf: Vec<f64>,
    feed_buf: Vec<f64>,
    report: LogReport,
    triplets_written: u64,
    staging_t0: Option<i64>,
}

/// Most windows whose observation is being made at once, per pool thread. Each holds its
/// camera frame, and so the decompressed chunk the frame is a slice of: with 32 in flight the
/// peak RSS of a 30 min log grew by about 40 MB, while two per thread already keep the pool
/// busy (a window completes every 2 s of log, far apart next to the milliseconds an image
/// takes).
const OBSERVING_PER_THREAD: usize = 2;
/// Triplets written to the staging Parquet file at once.
const TRIPLET_BATCH: usize = 32;
/// Camera frames held while the topic choice is pending.
const PENDING_CAMERA_CAP: usize = 64;
/// How long (log time) a required topic may stay absent in a file without a topic list.
const MISSING_TOPIC_WAIT_NS: i64 = 60_000_000_000;

impl<'a> LogIngest<'a> {
    fn fail_schema(
        &self,
        topic: &str,
        type_name: &str,
        source: crate::ros::DecodeError,
    ) -> IngestError {
        IngestError::Schema {
            path: self.path.clone(),
            topic: topic.to_string(),
            type_name: type_name.to_string(),
            source: Box::new(source),
        }
    }

    fn layout_for(&mut self, msg: &RawMessage) -> Result<Arc<MessageLayout>, IngestError> {
        let key = Arc::as_ptr(&msg.schema) as usize;
        if let Some(layout) = self.layouts.get(&key) {
            return Ok(Arc::clone(layout));
        }
        let layout = MessageLayout::parse(&msg.schema)
            .map_err(|e| self.fail_schema(&msg.topic, &msg.schema.name, e))?;
        self.layouts.insert(key, Arc::clone(&layout));
        Ok(layout)
    }

    /// The stamp of a message: header.stamp when present and non-zero, else log time.
    fn stamp_of(&self, layout: &MessageLayout, msg: &RawMessage) -> Result<i64, IngestError> {
        let stamp = layout
            .header_stamp_ns(&msg.data, msg.encoding)
            .map_err(|source| self.decode_err(msg, source))?;
        Ok(stamp.unwrap_or(msg.log_time_ns) as i64)
    }

    fn decode_err(&self, msg: &RawMessage, source: crate::ros::DecodeError) -> IngestError {
        IngestError::Decode {
            path: self.path.clone(),
            topic: msg.topic.to_string(),
            offset: msg.offset,
            source: Box::new(source),
        }
    }

    /// Tries to fix the source of every channel: the first alternative present, unless a better
    /// one may still come (within the grace period, when the file has no topic list). A channel
    /// none of whose topics is present fails the log once the file's topic list, the end of the
    /// file, or a minute of log time says it will not come.
    fn try_resolve(
        &mut self,
        now_ns: i64,
        final_call: bool,
        listed: Option<&HashSet<String>>,
    ) -> Result<bool, IngestError> {
        if self.chosen.is_some() {
            return Ok(true);
        }
        let Some((chosen, camera)) = self.choose_sources(now_ns, final_call, listed)? else {
            return Ok(false);
        };
        self.start_streams(chosen, camera)?;
        Ok(true)
    }

    /// The chosen alternative of every mapped channel and the camera topic; None while a
    /// better choice may still come.
    fn choose_sources(
        &self,
        now_ns: i64,
        final_call: bool,
        listed: Option<&HashSet<String>>,
    ) -> Result<Option<SourceChoice>, IngestError> {
        let map = &self.opts.topic_map;
        let known = |topic: &str| -> bool {
            match listed {
                Some(list) => list.contains(topic),
                None => self.seen.contains_key(topic),
            }
        };
        let waited = self
            .first_log_ns
            .map_or(0, |first| now_ns.saturating_sub(first));
        let patient = listed.is_none() && !final_call && waited < self.opts.topic_grace_ns;
        let give_up = final_call || listed.is_some() || waited > MISSING_TOPIC_WAIT_NS;
        let mut chosen = HashMap::default();
        for (name, source) in &map.channels {
            match source.sources.iter().position(|s| known(&s.topic)) {
                Some(0) => {
                    chosen.insert(name.clone(), 0);
                }
                Some(_) if patient => return Ok(None),
                Some(k) => {
                    chosen.insert(name.clone(), k);
                }
                None if !give_up => return Ok(None),
                None => {
                    let wanted = source.sources.iter().map(|s| s.topic.as_str());
                    return Err(self.missing_topic(listed, name, wanted));
                }
            }
        }
        let camera = map
            .camera_sources()
            .iter()
            .find(|c| known(&c.topic))
            .map(|c| c.topic.clone());
        // A map without [camera] reads frames only; one that names a camera needs it.
        if camera.is_none() && !map.camera_sources().is_empty() {
            if !give_up {
                return Ok(None);
            }
            let wanted = map.camera_sources().iter().map(|c| c.topic.as_str());
            return Err(self.missing_topic(listed, "camera", wanted));
        }
        Ok(Some((chosen, camera)))
    }

    /// The error for a channel none of whose topics the log has, naming the topics it has.
    fn missing_topic<'t>(
        &self,
        listed: Option<&HashSet<String>>,
        channel: &str,
        wanted: impl Iterator<Item = &'t str>,
    ) -> IngestError {
        let mut present: Vec<String> = match listed {
            Some(list) => list.iter().cloned().collect(),
            None => self.seen.keys().cloned().collect(),
        };
        present.sort();
        IngestError::MissingTopic {
            path: self.path.clone(),
            channel: channel.to_string(),
            wanted: wanted.collect::<Vec<_>>().join(" or "),
            present: if present.is_empty() {
                "none".into()
            } else {
                present.join(", ")
            },
        }
    }

    /// Builds the resampler for the chosen sources and replays what was decoded while waiting,
    /// dropping the alternatives not chosen.
    fn start_streams(
        &mut self,
        chosen: HashMap<String, usize>,
        camera: Option<String>,
    ) -> Result<(), IngestError> {
        let (specs, plans) = build_plans(&self.opts.topic_map, &chosen);
        self.resampler = Some(Resampler::new(specs, &self.opts.params));
        self.plans = plans;
        self.slots = self
            .plans
            .keys()
            .filter_map(|topic| Some((topic.clone(), self.candidate_slots(topic)?)))
            .collect();
        self.chosen = Some(chosen);
        self.camera_topic = camera;
        for p in std::mem::take(&mut self.pending_samples) {
            if let Some(slots) = self.candidate_slots(&p.topic) {
                let values: Vec<f64> = slots
                    .iter()
                    .map(|&i| p.values.get(i).copied().unwrap_or(f64::NAN))
                    .collect();
                self.feed(&p.topic, p.t_ns, p.offset, &values)?;
            }
        }
        for (topic, frame) in std::mem::take(&mut self.pending_camera) {
            if self.camera_topic.as_deref() == Some(&*topic) {
                if let Some(r) = self.resampler.as_mut() {
                    r.push_camera(frame.stamp_ns);
                }
                self.windows.push_camera(frame);
            }
        }
        Ok(())
    }

    /// For a topic, the indices (into its candidate field list) of the fields its plan needs.
    fn candidate_slots(&self, topic: &str) -> Option<Vec<usize>> {
        let plan = self.plans.get(topic)?;
        let (fields, _) = self.candidate_extractors.get(topic)?;
        plan.fields
            .iter()
            .map(|f| fields.iter().position(|c| c == f))
            .collect()
    }

    /// Pushes one decoded sample (values in the topic plan's field order) into the resampler.
    fn feed(
        &mut self,
        topic: &str,
        t_ns: i64,
        offset: u64,
        values: &[f64],
    ) -> Result<(), IngestError> {
        let Some(plan) = self.plans.get(topic) else {
            return Ok(());
        };
        let Some(resampler) = self.resampler.as_mut() else {
            return Ok(());
        };
        // Check every stream first, so that a refused sample leaves no stream half-updated.
        // The streams' values lie one after another in `scratch`, in feed order.
        let mut scratch = std::mem::take(&mut self.feed_buf);
        scratch.clear();
        for feed in &plan.feeds {
            let start = scratch.len();
            scratch.extend(feed.slots.iter().map(|&s| values[s]));
            if let Err(source) = resampler.check(feed.stream, t_ns, &scratch[start..]) {
                if self.opts.lenient {
                    self.report.dropped_samples += 1;
                    if self.report.dropped_samples <= 10 {
                        self.report.warnings.push(format!(
                            "{}: topic {topic}, message at byte offset {offset}: {source}; sample dropped",
                            self.path.display()
                        ));
                    }
                    self.feed_buf = scratch;
                    return Ok(());
                }
                return Err(IngestError::BadSample {
                    path: self.path.clone(),
                    topic: topic.to_string(),
                    offset,
                    source,
                });
            }
        }
        let mut frames = std::mem::take(&mut self.frame_buf);
        let mut start = 0;
        for feed in &plan.feeds {
            let v = &scratch[start..start + feed.slots.len()];
            start += feed.slots.len();
            // Checked above; a failure here cannot happen, but is reported rather than unwrapped.
            resampler
                .push(feed.stream, t_ns, v, &mut frames)
                .map_err(|source| IngestError::BadSample {
                    path: self.path.clone(),
                    topic: topic.to_string(),
                    offset,
                    source,
                })?;
        }
        self.feed_buf = scratch;
        if let Some(t0) = resampler.t0() {
            if self.staging_t0.is_none() {
                self.staging_t0 = Some(t0);
                self.windows.set_t0(t0);
            }
        }
        for frame in frames.drain(..) {
            self.route_frame(frame)?;
        }
        self.frame_buf = frames;
        Ok(())
    }

    /// At the end of the log: the frames the synchroniser still held (`--sync reference`
    /// aligns a second once every stream has passed it), routed like those of `feed`.
    fn finish_sync(&mut self) -> Result<(), IngestError> {
        let mut frames = Vec::new();
        if let Some(r) = self.resampler.as_mut() {
            r.finish(&mut frames);
            self.report.warnings.extend(r.take_warnings());
        }
        for frame in frames {
            self.route_frame(frame)?;
        }
        Ok(())
    }

    /// A frame goes to the frames table and, when the map reads a camera, to the windows.
    fn route_frame(&mut self, frame: Frame) -> Result<(), IngestError> {
        self.frames.push(&frame);
        if self.frames.is_full() {
            self.flush_frames()?;
        }
        if self.opts.topic_map.camera_sources().is_empty() {
            return Ok(());
        }
        if let Some(window) = self.windows.push_frame(frame) {
            self.observe(window)?;
        }
        Ok(())
    }

    fn flush_frames(&mut self) -> Result<(), IngestError> {
        if self.frames.is_empty() {
            return Ok(());
        }
        let batch = self.frames.take().map_err(|source| IngestError::Arrow {
            path: self.path.clone(),
            context: "building a frames batch",
            source,
        })?;
        self.frames_sink
            .write(&batch)
            .map_err(|source| IngestError::Store {
                path: self.path.clone(),
                source,
            })
    }

    /// Hands a complete window's camera frame to the pool, so that its observation is made
    /// while later messages are read, and takes in the observations already made.
    fn observe(&mut self, complete: CompleteWindow) -> Result<(), IngestError> {
        let (w, h) = (self.opts.params.image_width, self.opts.params.image_height);
        let CompleteWindow { window, camera } = complete;
        let image_t_ns = camera.stamp_ns;
        let task = Background::spawn(move || {
            let started = Instant::now();
            let obs = make_observation(&camera, w, h);
            (obs, started.elapsed())
        });
        self.observing.push_back(Observing {
            window,
            image_t_ns,
            task,
        });
        let cap = OBSERVING_PER_THREAD * rayon::current_num_threads();
        while let Some(Observing { task, .. }) = self.observing.front_mut() {
            if !task.is_ready() && self.observing.len() <= cap {
                break;
            }
            self.take_observation()?;
        }
        if self.triplet_rows.len() >= TRIPLET_BATCH {
            self.write_triplets()?;
        }
        Ok(())
    }

    /// The oldest window's observation (waited for, or made here): a triplet row, or a
    /// dropped window with a warning when its camera frame cannot be decoded.
    fn take_observation(&mut self) -> Result<(), IngestError> {
        let Some(Observing {
            window,
            image_t_ns,
            task,
        }) = self.observing.pop_front()
        else {
            return Ok(());
        };
        let (obs, took) = task.wait().map_err(|message| IngestError::Panic {
            path: self.path.clone(),
            message: format!(
                "making the observation of window {}: {message}",
                window.index
            ),
        })?;
        self.report.observation_seconds += took.as_secs_f64();
        match obs {
            Ok(obs) => self.triplet_rows.push(TripletRow {
                image_t_ns,
                window,
                jpeg: obs.jpeg,
                width: obs.width,
                height: obs.height,
            }),
            Err(e) => {
                self.windows.counts.dropped_no_image += 1;
                self.windows.counts.complete = self.windows.counts.complete.saturating_sub(1);
                self.report.warnings.push(format!(
                    "{}: camera topic {}: {e}; window {} dropped",
                    self.path.display(),
                    self.camera_topic.as_deref().unwrap_or("?"),
                    window.index
                ));
            }
        }
        Ok(())
    }

    /// At the end of the log: every observation still being made, then the last triplets.
    fn finish_observations(&mut self) -> Result<(), IngestError> {
        while !self.observing.is_empty() {
            self.take_observation()?;
        }
        self.write_triplets()
    }

    fn write_triplets(&mut self) -> Result<(), IngestError> {
        if self.triplet_rows.is_empty() {
            return Ok(());
        }
        let rows = std::mem::take(&mut self.triplet_rows);
        let batch = triplets_batch(&self.log_id, &rows, self.opts.params.window_frames).map_err(
            |source| IngestError::Arrow {
                path: self.path.clone(),
                context: "building a triplets batch",
                source,
            },
        )?;
        self.triplets_written += rows.len() as u64;
        self.triplets_sink
            .write(&batch)
            .map_err(|source| IngestError::Store {
                path: self.path.clone(),
                source,
            })
    }

    fn handle(
        &mut self,
        msg: RawMessage,
        listed: Option<&HashSet<String>>,
    ) -> Result<(), IngestError> {
        let now = msg.log_time_ns as i64;
        self.first_log_ns.get_or_insert(now);
        self.encoding.get_or_insert(msg.encoding);
        let is_channel = self.candidate_extractors.contains_key(&*msg.topic);
        let is_camera = self
            .opts
            .topic_map
            .camera_sources()
            .iter()
            .any(|c| *c.topic == *msg.topic);
        let stamp = if is_channel || is_camera {
            let layout = self.layout_for(&msg)?;
            let stamp = self.stamp_of(&layout, &msg)?;
            if is_camera {
                self.offer_camera(&layout, &msg, stamp)?;
            }
            if is_channel {
                self.offer_sample(&layout, &msg, stamp)?;
            }
            stamp
        } else {
            // Unmapped topics count towards the rates only, by log time.
            now
        };
        // Looked up by &str first: an entry (and its String) is made once per topic.
        let counter = match self.seen.get_mut(&*msg.topic) {
            Some(counter) => counter,
            None => self
                .seen
                .entry(msg.topic.to_string())
                .or_insert_with(|| TopicCounter {
                    type_name: msg.schema.name.clone(),
                    messages: 0,
                    first_ns: stamp,
                    last_ns: stamp,
                }),
        };
        counter.messages += 1;
        counter.first_ns = counter.first_ns.min(stamp);
        counter.last_ns = counter.last_ns.max(stamp);
        self.try_resolve(now, false, listed)?;
        Ok(())
    }

    /// A camera message: kept undecoded for the window assembler to choose from.
    fn offer_camera(
        &mut self,
        layout: &MessageLayout,
        msg: &RawMessage,
        stamp: i64,
    ) -> Result<(), IngestError> {
        if self.chosen.is_some() && self.camera_topic.as_deref() != Some(&*msg.topic) {
            return Ok(());
        }
        let view = image_view(layout, &msg.data, msg.encoding)
            .map_err(|source| self.decode_err(msg, source))?;
        let frame = CameraFrame {
            stamp_ns: stamp,
            offset: msg.offset,
            width: view.width,
            height: view.height,
            step: view.step,
            encoding: view.encoding.map(str::to_string),
            format: view.format.map(str::to_string),
            data: msg.data.slice_ref(view.data),
        };
        if self.chosen.is_some() {
            if let Some(r) = self.resampler.as_mut() {
                r.push_camera(stamp);
            }
            self.windows.push_camera(frame);
        } else {
            if self.pending_camera.len() >= PENDING_CAMERA_CAP {
                self.pending_camera.remove(0);
            }
            self.pending_camera.push((Arc::clone(&msg.topic), frame));
        }
        Ok(())
    }

    /// A message of a channel topic: its candidate fields decoded and fed (or held until the
    /// topic choice is made).
    fn offer_sample(
        &mut self,
        layout: &Arc<MessageLayout>,
        msg: &RawMessage,
        stamp: i64,
    ) -> Result<(), IngestError> {
        let topic = &*msg.topic;
        if self.chosen.is_some() && !self.plans.contains_key(topic) {
            return Ok(());
        }
        let Some((fields, extractor)) = self.candidate_extractors.get(topic) else {
            return Ok(());
        };
        if extractor
            .as_ref()
            .is_none_or(|ex| !Arc::ptr_eq(ex.layout(), layout))
        {
            let refs: Vec<&str> = fields.iter().map(String::as_str).collect();
            let compiled = layout
                .compile_paths(&refs)
                .map_err(|e| self.fail_schema(topic, &msg.schema.name, e))?;
            if let Some(entry) = self.candidate_extractors.get_mut(topic) {
                entry.1 = Some(compiled);
            }
        }
        let mut values = std::mem::take(&mut self.values_buf);
        if let Some((_, Some(ex))) = self.candidate_extractors.get(topic) {
            ex.extract(&msg.data, msg.encoding, &mut values)
                .map_err(|source| self.decode_err(msg, source))?;
        }
        if self.chosen.is_none() {
            self.pending_samples.push(Pending {
                topic: Arc::clone(&msg.topic),
                t_ns: stamp,
                offset: msg.offset,
                values,
            });
            return Ok(());
        }
        let mut plan_values = std::mem::take(&mut self.plan_values_buf);
        let result = match self.slots.get(topic) {
            Some(slots) => {
                plan_values.clear();
                plan_values.extend(
                    slots
                        .iter()
                        .map(|&i| values.get(i).copied().unwrap_or(f64::NAN)),
                );
                self.feed(topic, stamp, msg.offset, &plan_values)
            }
            None => Ok(()),
        };
        self.values_buf = values;
        self.plan_values_buf = plan_values;
        result
    }
}

/// Metadata written into every Parquet file of a log.
fn parquet_metadata(opts: &IngestOptions) -> Vec<(String, String)> {
    let channels: Vec<&str> = CHANNELS.iter().map(|c| c.name).collect();
    vec![
        (
            META_CHANNELS.into(),
            serde_json::to_string(&channels).unwrap_or_default(),
        ),
        (
            META_SYNC.into(),
            serde_json::to_string(&opts.params).unwrap_or_default(),
        ),
        (META_TOPIC_MAP.into(), opts.topic_map.to_toml()),
        (META_VERSION.into(), env!("CARGO_PKG_VERSION").into()),
    ]
}

/// Ingests one log into the store. Never panics on bad input; the report says what happened.
pub fn ingest_log(
    store: &Store,
    path: &Path,
    opts: &IngestOptions,
    progress: &(dyn Fn(u64) + Sync),
) -> LogReport {
    let log_id = log_id_of(path);
    let mut report = LogReport::new(path, &log_id);
    let started = Instant::now();
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        ingest_log_inner(store, path, &log_id, opts, progress, &mut report)
    }));
    let outcome = match result {
        Ok(r) => r,
        Err(panic) => Err(IngestError::Panic {
            path: path.to_path_buf(),
            message: panic_message(&*panic),
        }),
    };
    match outcome {
        Ok(status) => report.status = status,
        Err(e) => {
            report.status = LogStatus::Failed;
            report.error = Some(e.to_string());
        }
    }
    report.seconds = started.elapsed().as_secs_f64();
    report
}

/// What ingest knows of a log file before reading it.
struct SourceFacts {
    len: u64,
    /// Its modification time, when readable.
    mtime_ns: Option<i64>,
    /// The modification time recorded in the catalog: only one old enough to have settled.
    settled_mtime_ns: Option<i64>,
    split: String,
}

impl SourceFacts {
    fn of(path: &Path, opts: &IngestOptions, log_id: &str) -> Result<SourceFacts, IngestError> {
        let looked_at = SystemTime::now();
        let meta = std::fs::metadata(path).map_err(|source| IngestError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mtime = meta.modified().ok();
        let settled = mtime.filter(|m| {
            looked_at
                .duration_since(*m)
                .is_ok_and(|age| age >= MTIME_SETTLED)
        });
        Ok(SourceFacts {
            len: meta.len(),
            mtime_ns: mtime.and_then(nanos_since_epoch),
            settled_mtime_ns: settled.and_then(nanos_since_epoch),
            split: opts.split.split_of(log_id),
        })
    }
}

/// The skip decision, and the content hash if it had to read the file for it.
struct SkipDecision {
    skipped: bool,
    known_hash: Option<String>,
}

/// The skip decision: only a log in the catalog with the same split and size can be
/// unchanged. If its modification time is also the one recorded (recorded only once settled),
/// it is skipped unread; otherwise it is hashed before it is read. A log that is not skipped
/// is hashed by the one read that decodes it.
fn decide_skip(
    store: &Store,
    path: &Path,
    log_id: &str,
    opts: &IngestOptions,
    facts: &SourceFacts,
    report: &mut LogReport,
) -> Result<SkipDecision, IngestError> {
    let store_err = |source| IngestError::Store {
        path: path.to_path_buf(),
        source,
    };
    let not_skipped = |known_hash| SkipDecision {
        skipped: false,
        known_hash,
    };
    if opts.force {
        return Ok(not_skipped(None));
    }
    let Some(entry) = store.catalog_entry(log_id).map_err(store_err)? else {
        return Ok(not_skipped(None));
    };
    // Also redone when the synchronisation parameters differ (say, --sync reference).
    let same_params =
        serde_json::from_str::<SyncParams>(&entry.sync_params).is_ok_and(|p| p == opts.params);
    if entry.split != facts.split || entry.size_bytes != facts.len as i64 || !same_params {
        return Ok(not_skipped(None));
    }
    let same_mtime = entry.source_mtime_ns.is_some() && entry.source_mtime_ns == facts.mtime_ns;
    let mut known_hash = None;
    let check = if same_mtime && !opts.rehash {
        Some(SkipCheck::SizeAndMtime)
    } else {
        let hash = content_hash(path)?;
        let same = entry.content_hash == hash;
        known_hash = Some(hash);
        same.then_some(SkipCheck::ContentHash)
    };
    if check == Some(SkipCheck::ContentHash) {
        record_settled_mtime(store, path, &entry, facts, report);
    }
    // The log's published files must still be those recorded: their sizes are checked on
    // every skip (a stat each), their checksums when the source was hashed anyway (it changed
    // its mtime, or --rehash). Damage is re-ingested.
    let damage = match check {
        Some(c) => store.check_log_files(
            &entry,
            opts.published.as_deref(),
            c == SkipCheck::ContentHash,
        ),
        None => Vec::new(),
    };
    if !damage.is_empty() {
        let what: Vec<String> = damage.iter().map(|p| p.to_string()).collect();
        report.warnings.push(format!(
            "{}: re-ingested, unchanged but its published files are damaged: {}",
            path.display(),
            what.join("; ")
        ));
        return Ok(not_skipped(known_hash));
    }
    let Some(check) = check else {
        return Ok(not_skipped(known_hash));
    };
    report.skip_check = Some(check);
    report.frames = entry.n_frames as u64;
    report.valid_frames = entry.n_valid_frames as u64;
    report.triplets = entry.n_triplets as u64;
    report.topics = entry.topics;
    report.absent_channels = entry.absent_channels;
    Ok(SkipDecision {
        skipped: true,
        known_hash,
    })
}

/// An unchanged log that was touched (or copied without its mtime): the new mtime is recorded
/// so that the next run skips it unread instead of hashing it again.
fn record_settled_mtime(
    store: &Store,
    path: &Path,
    entry: &CatalogEntry,
    facts: &SourceFacts,
    report: &mut LogReport,
) {
    if facts.settled_mtime_ns.is_none() || entry.source_mtime_ns == facts.settled_mtime_ns {
        return;
    }
    let updated = CatalogEntry {
        source_mtime_ns: facts.settled_mtime_ns,
        ..entry.clone()
    };
    if let Err(e) = store.update_catalog_entry(entry, &updated) {
        report.warnings.push(format!(
            "{}: unchanged, but its new modification time could not be recorded \
             in the catalog, so the next run will hash it again: {e}",
            path.display()
        ));
    }
}

/// The topics with messages, when the file's summary or index counts every topic.
fn listed_topics(src: &dyn source::MessageSource) -> Option<HashSet<String>> {
    let topics = src.topics();
    if topics.is_empty() || topics.iter().any(|t| t.message_count.is_none()) {
        return None;
    }
    Some(
        topics
            .iter()
            .filter(|t| t.message_count.unwrap_or(0) > 0)
            .map(|t| t.topic.clone())
            .collect(),
    )
}

impl<'a> LogIngest<'a> {
    /// A log's ingest state, writing into `staging`.
    fn new(
        path: &Path,
        log_id: &str,
        opts: &'a IngestOptions,
        staging: &LogStaging,
    ) -> Result<LogIngest<'a>, IngestError> {
        let store_err = |source| IngestError::Store {
            path: path.to_path_buf(),
            source,
        };
        let metadata = parquet_metadata(opts);
        let frames_file = staging.frames_file();
        let frames_sink =
            ParquetSink::create(&frames_file, frames_schema(), TableKind::Frames, &metadata)
                .map_err(store_err)?;
        let triplets_file = staging.triplets_file();
        let triplets_sink = ParquetSink::create(
            &triplets_file,
            triplets_schema(),
            TableKind::Triplets,
            &metadata,
        )
        .map_err(store_err)?;
        Ok(LogIngest {
            path: path.to_path_buf(),
            log_id: log_id.to_string(),
            opts,
            chosen: None,
            camera_topic: None,
            plans: HashMap::default(),
            resampler: None,
            windows: WindowAssembler::new(&opts.params),
            observing: VecDeque::new(),
            triplet_rows: Vec::new(),
            frames: FramesBatcher::new(log_id, &opts.topic_map.absent_channels()),
            frames_sink,
            triplets_sink,
            pending_samples: Vec::new(),
            pending_camera: Vec::new(),
            encoding: None,
            candidate_extractors: candidate_extractors(&opts.topic_map),
            layouts: HashMap::default(),
            seen: HashMap::default(),
            first_log_ns: None,
            frame_buf: Vec::new(),
            slots: HashMap::default(),
            values_buf: Vec::new(),
            plan_values_buf: Vec::new(),
            feed_buf: Vec::new(),
            report: LogReport::new(path, log_id),
            triplets_written: 0,
            staging_t0: None,
        })
    }

    /// Every message of the source, then the end of the synchronisation and the last writes.
    fn read_all(
        &mut self,
        src: &mut dyn source::MessageSource,
        listed: Option<&HashSet<String>>,
        total_bytes: u64,
        progress: &(dyn Fn(u64) + Sync),
    ) -> Result<(), IngestError> {
        if listed.is_some() {
            self.try_resolve(0, false, listed)?;
        }
        let mut reported = 0u64;
        let mut count = 0u64;
        while let Some(msg) = src.next_message() {
            self.handle(msg?, listed)?;
            count += 1;
            if count.is_multiple_of(1024) {
                let read = src.bytes_read();
                progress(read.saturating_sub(reported));
                reported = read;
            }
        }
        progress(total_bytes.saturating_sub(reported));
        Ok(())
    }

    /// Fails a log some of whose mapped streams never had a sample, or that is too short for
    /// one window; returns (frames, valid frames, t0, t1).
    fn check_outcome(&self) -> Result<(u64, u64, i64, i64), IngestError> {
        let resampler = self.resampler.as_ref();
        if let Some(silent) = resampler
            .map(|r| r.silent_streams())
            .filter(|s| !s.is_empty())
        {
            let mut present: Vec<String> = self.seen.keys().cloned().collect();
            present.sort();
            return Err(IngestError::MissingTopic {
                path: self.path.clone(),
                channel: "its mapped channels".into(),
                wanted: silent.join(", "),
                present: present.join(", "),
            });
        }
        let (n_frames, n_valid) = resampler.map(|r| r.frames_emitted()).unwrap_or((0, 0));
        let (t0, t1) = resampler
            .map(|r| (r.t0().unwrap_or(0), r.t1().unwrap_or(0)))
            .unwrap_or((0, 0));
        let window_s = self.opts.params.window_frames as f64 * FRAME_STEP_NS as f64 / 1e9;
        if (n_frames as usize) < self.opts.params.window_frames {
            return Err(IngestError::TooShort {
                path: self.path.clone(),
                seconds: n_frames as f64 * FRAME_STEP_NS as f64 / 1e9,
                window_s,
            });
        }
        Ok((n_frames, n_valid, t0, t1))
    }

    /// Per-topic message counts and rates (by stamp), sorted by topic.
    fn topic_stats(&self) -> Vec<TopicStats> {
        let mut topics: Vec<TopicStats> = self
            .seen
            .iter()
            .map(|(topic, c)| {
                let span = (c.last_ns - c.first_ns) as f64 / 1e9;
                TopicStats {
                    topic: topic.clone(),
                    type_name: c.type_name.clone(),
                    messages: c.messages,
                    rate_hz: if c.messages > 1 && span > 0.0 {
                        (c.messages - 1) as f64 / span
                    } else {
                        0.0
                    },
                }
            })
            .collect();
        topics.sort_by(|a, b| a.topic.cmp(&b.topic));
        topics
    }
}

/// Every field each candidate topic of the map may be read for.
fn candidate_extractors(map: &TopicMap) -> HashMap<String, (Vec<String>, Option<FieldExtractor>)> {
    let mut extractors: HashMap<String, (Vec<String>, Option<FieldExtractor>)> = HashMap::default();
    for source in map.channels.values() {
        for fs in &source.sources {
            let entry = extractors
                .entry(fs.topic.clone())
                .or_insert_with(|| (Vec::new(), None));
            if !entry.0.contains(&fs.field) {
                entry.0.push(fs.field.clone());
            }
        }
    }
    extractors
}

/// What a finished log's catalog row records beyond the facts of its source.
struct LogOutcome {
    hash: String,
    format: LogFormat,
    encoding: Option<MessageEncoding>,
    frames: (u64, u64),
    span: (i64, i64),
    triplets: u64,
    counts: WindowCounts,
    camera_topic: String,
    topics: Vec<TopicStats>,
    files: Vec<FileRecord>,
    absent: Vec<String>,
}

fn catalog_entry(
    path: &Path,
    log_id: &str,
    opts: &IngestOptions,
    facts: &SourceFacts,
    outcome: LogOutcome,
) -> CatalogEntry {
    let (t0, t1) = outcome.span;
    CatalogEntry {
        log_id: log_id.to_string(),
        source_path: path
            .canonicalize()
            .unwrap_or_else(|_| path.to_path_buf())
            .display()
            .to_string(),
        content_hash: outcome.hash,
        size_bytes: facts.len as i64,
        source_mtime_ns: facts.settled_mtime_ns,
        format: match outcome.format {
            LogFormat::Mcap => "mcap".into(),
            LogFormat::Bag => "bag".into(),
        },
        message_encoding: match outcome.encoding {
            Some(MessageEncoding::Cdr) => "cdr".into(),
            _ => "ros1".into(),
        },
        split: facts.split.clone(),
        t0_ns: t0,
        t1_ns: t1,
        duration_s: (t1 - t0) as f64 / 1e9,
        n_frames: outcome.frames.0 as i64,
        n_valid_frames: outcome.frames.1 as i64,
        n_triplets: outcome.triplets as i64,
        dropped_invalid_windows: outcome.counts.dropped_invalid as i64,
        dropped_no_image_windows: outcome.counts.dropped_no_image as i64,
        camera_topic: outcome.camera_topic,
        topics: outcome.topics,
        sync_params: serde_json::to_string(&opts.params).unwrap_or_default(),
        ingested_at_ns: SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_nanos() as i64)
            .unwrap_or(0),
        mcrl_version: env!("CARGO_PKG_VERSION").into(),
        files: Some(outcome.files),
        absent_channels: outcome.absent,
    }
}

fn ingest_log_inner(
    store: &Store,
    path: &Path,
    log_id: &str,
    opts: &IngestOptions,
    progress: &(dyn Fn(u64) + Sync),
    report: &mut LogReport,
) -> Result<LogStatus, IngestError> {
    let store_err = |source| IngestError::Store {
        path: path.to_path_buf(),
        source,
    };
    let facts = SourceFacts::of(path, opts, log_id)?;
    report.bytes = facts.len;
    report.split = facts.split.clone();
    let skip = decide_skip(store, path, log_id, opts, &facts, report)?;
    if skip.skipped {
        progress(facts.len);
        return Ok(LogStatus::Skipped);
    }
    let format = source::file_kind(path)?;
    let mut src = source::open(path)?;
    let listed = listed_topics(&*src);
    let staging = LogStaging::new(store, log_id).map_err(store_err)?;
    let mut ingest = LogIngest::new(path, log_id, opts, &staging)?;
    ingest.read_all(&mut *src, listed.as_ref(), facts.len, progress)?;
    let hash = match skip.known_hash {
        Some(hash) => hash,
        None => src.content_hash()?,
    };
    let mut warnings = src.take_warnings();
    ingest.try_resolve(i64::MAX, true, listed.as_ref())?;
    ingest.finish_sync()?;
    ingest.flush_frames()?;
    ingest.finish_observations()?;
    let (n_frames, n_valid, t0, t1) = ingest.check_outcome()?;
    let topics = ingest.topic_stats();
    warnings.append(&mut ingest.report.warnings);
    let absent = absent_channels(path, &opts.topic_map, &mut warnings);
    let outcome = LogOutcome {
        hash,
        format,
        encoding: ingest.encoding,
        frames: (n_frames, n_valid),
        span: (t0, t1),
        triplets: ingest.triplets_written,
        counts: ingest.windows.counts.clone(),
        camera_topic: ingest.camera_topic.clone().unwrap_or_default(),
        topics: topics.clone(),
        files: Vec::new(),
        absent: absent.clone(),
    };
    report.dropped_samples = ingest.report.dropped_samples;
    report.observation_seconds = ingest.report.observation_seconds;
    let files = finish_files(ingest, log_id, &facts.split).map_err(store_err)?;
    let entry = catalog_entry(path, log_id, opts, &facts, LogOutcome { files, ..outcome });
    entry.write(&staging.catalog_file()).map_err(store_err)?;
    staging.publish(store, &facts.split).map_err(store_err)?;

    report.frames = n_frames;
    report.valid_frames = n_valid;
    report.triplets = entry.n_triplets as u64;
    report.dropped_invalid_windows = entry.dropped_invalid_windows as u64;
    report.dropped_no_image_windows = entry.dropped_no_image_windows as u64;
    report.topics = topics;
    report.absent_channels = absent;
    report.warnings.extend(warnings);
    Ok(LogStatus::Ingested)
}

/// The channels the map leaves out; a map without a camera is warned about (no triplets).
fn absent_channels(path: &Path, map: &TopicMap, warnings: &mut Vec<String>) -> Vec<String> {
    if map.camera_sources().is_empty() {
        warnings.push(format!(
            "{}: the topic map has no [camera]: frames only, no triplets",
            path.display()
        ));
    }
    map.absent_channels()
        .into_iter()
        .map(str::to_string)
        .collect()
}

/// Closes the staging Parquet files; returns what `mcrl verify` and the next ingest's skip
/// decision check the published files against.
fn finish_files(
    ingest: LogIngest,
    log_id: &str,
    split: &str,
) -> Result<Vec<FileRecord>, mcrl_store::StoreError> {
    let LogIngest {
        frames_sink,
        triplets_sink,
        ..
    } = ingest;
    let frames_file = frames_sink.finish_file()?;
    let triplets_file = triplets_sink.finish_file()?;
    Ok(vec![
        FileRecord::of(
            format!("{}/{}", rel::frames_dir(log_id), part_file_name(0)),
            &frames_file,
        ),
        FileRecord::of(
            format!("{}/{}", rel::triplets_dir(split, log_id), part_file_name(0)),
            &triplets_file,
        ),
    ])
}
