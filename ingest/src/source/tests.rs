//! Tests for the MCAP and bag readers: small files written in the test (MCAP with the `mcap`
//! crate's writer, bags with a tiny writer below), then truncated and corrupted on purpose.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use super::*;
use crate::ros::tests::XorShift;
use crate::ros::{decode, MessageLayout, Value};

type Expected = Vec<(String, u64, Vec<u8>)>;

const IMU_DEF: &str = "Header header\nfloat64 x\n================================================================================\nMSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id\n";

/// A ROS 1 `pkg/Imu`-like message: Header(seq, stamp, frame_id) + float64 x.
fn ros1_message(index: u64) -> Vec<u8> {
    let mut bytes = Vec::new();
    bytes.extend_from_slice(&(index as u32).to_le_bytes());
    bytes.extend_from_slice(&(1000 + index as u32).to_le_bytes());
    bytes.extend_from_slice(&5u32.to_le_bytes());
    bytes.extend_from_slice(&2u32.to_le_bytes());
    bytes.extend_from_slice(b"f1");
    bytes.extend_from_slice(&(index as f64 * 0.5).to_le_bytes());
    bytes
}

fn temp_dir() -> tempfile::TempDir {
    tempfile::tempdir().expect("temp dir")
}

struct McapSpec {
    compression: Option<::mcap::Compression>,
    use_chunks: bool,
    summary: bool,
    messages: u64,
}

fn write_mcap(path: &Path, spec: &McapSpec) -> Expected {
    write_mcap_with_attachment(path, spec, None)
}

/// [`write_mcap`], with an attachment of `attachment_len` bytes halfway through the messages.
fn write_mcap_with_attachment(
    path: &Path,
    spec: &McapSpec,
    attachment_len: Option<usize>,
) -> Expected {
    let mut options = ::mcap::WriteOptions::new()
        .compression(spec.compression)
        .use_chunks(spec.use_chunks)
        .chunk_size(Some(2048));
    if !spec.summary {
        options = options
            .emit_summary_records(false)
            .emit_summary_offsets(false)
            .emit_statistics(false)
            .emit_message_indexes(false)
            .emit_chunk_indexes(false);
    }
    let file = std::io::BufWriter::new(std::fs::File::create(path).expect("create"));
    let mut writer = options.create(file).expect("writer");
    let imu_schema = writer
        .add_schema("pkg/Imu", "ros1msg", IMU_DEF.as_bytes())
        .expect("schema");
    let cdr_schema = writer
        .add_schema("pkg/msg/Blob", "ros2msg", b"uint8[] data\n")
        .expect("schema");
    let imu = writer
        .add_channel(imu_schema, "/imu", "ros1", &BTreeMap::new())
        .expect("channel");
    let blob = writer
        .add_channel(cdr_schema, "/blob", "cdr", &BTreeMap::new())
        .expect("channel");
    let json_schema = writer
        .add_schema("Json", "jsonschema", b"{}")
        .expect("schema");
    let json = writer
        .add_channel(json_schema, "/json", "json", &BTreeMap::new())
        .expect("channel");
    let mut expected = Vec::new();
    for index in 0..spec.messages {
        let (channel_id, topic, data) = if index % 3 == 2 {
            let mut cdr = vec![0, 1, 0, 0];
            cdr.extend_from_slice(&(index as u32).to_le_bytes());
            cdr.extend(std::iter::repeat_n(index as u8, index as usize % 7));
            (blob, "/blob", cdr)
        } else {
            (imu, "/imu", ros1_message(index))
        };
        let header = ::mcap::records::MessageHeader {
            channel_id,
            sequence: index as u32,
            log_time: index * 1000,
            publish_time: 0,
        };
        writer
            .write_to_known_channel(&header, &data)
            .expect("write");
        expected.push((topic.to_string(), index * 1000, data));
        if let Some(len) = attachment_len.filter(|_| index == spec.messages / 2) {
            writer
                .attach(&::mcap::Attachment {
                    log_time: index * 1000,
                    create_time: 0,
                    name: "map.bin".into(),
                    media_type: "application/octet-stream".into(),
                    data: std::borrow::Cow::Owned((0..len).map(|i| (i % 251) as u8).collect()),
                })
                .expect("attach");
        }
        if index == 5 {
            let header = ::mcap::records::MessageHeader {
                channel_id: json,
                sequence: 0,
                log_time: 1,
                publish_time: 0,
            };
            writer
                .write_to_known_channel(&header, b"{}")
                .expect("write");
        }
    }
    writer.finish().expect("finish");
    drop(writer);
    expected
}

struct ReadOutcome {
    messages: Expected,
    warnings: Vec<String>,
    error: Option<SourceError>,
    topics: Vec<TopicInfo>,
}

fn read_all(path: &Path) -> ReadOutcome {
    let mut source = match open(path) {
        Ok(source) => source,
        Err(error) => {
            return ReadOutcome {
                messages: Vec::new(),
                warnings: Vec::new(),
                error: Some(error),
                topics: Vec::new(),
            }
        }
    };
    let mut messages = Vec::new();
    let mut error = None;
    while let Some(next) = source.next_message() {
        match next {
            Ok(message) => messages.push((
                message.topic.to_string(),
                message.log_time_ns,
                message.data.to_vec(),
            )),
            Err(e) => {
                error = Some(e);
                break;
            }
        }
    }
    assert!(
        source.next_message().is_none(),
        "a finished source stays finished"
    );
    ReadOutcome {
        messages,
        warnings: source.take_warnings(),
        error,
        topics: source.topics(),
    }
}

#[test]
fn mcap_reads_every_compression_and_layout_in_order() {
    let dir = temp_dir();
    let variants = [
        (Some(::mcap::Compression::Zstd), true, true),
        (Some(::mcap::Compression::Lz4), true, true),
        (None, true, true),
        (None, false, true),
        (Some(::mcap::Compression::Zstd), true, false),
        (None, false, false),
    ];
    for (index, (compression, use_chunks, summary)) in variants.into_iter().enumerate() {
        let path = dir.path().join(format!("log{index}.bin"));
        let expected = write_mcap(
            &path,
            &McapSpec {
                compression,
                use_chunks,
                summary,
                messages: 300,
            },
        );
        assert_eq!(file_kind(&path).unwrap(), LogFormat::Mcap);
        let outcome = read_all(&path);
        assert!(outcome.error.is_none(), "{:?}", outcome.error);
        assert_eq!(outcome.messages, expected, "variant {index}");
        assert_eq!(
            outcome.warnings.len(),
            1,
            "one warning for the json topic: {:?}",
            outcome.warnings
        );
        assert!(outcome.warnings[0].contains("/json"));
        let imu = outcome
            .topics
            .iter()
            .find(|t| t.topic == "/imu")
            .expect("imu topic");
        assert_eq!(imu.type_name, "pkg/Imu");
        assert_eq!(imu.message_count, summary.then_some(200), "variant {index}");
    }
}

#[test]
fn mcap_messages_decode_through_their_schema() {
    let dir = temp_dir();
    let path = dir.path().join("decode.mcap");
    write_mcap(
        &path,
        &McapSpec {
            compression: Some(::mcap::Compression::Zstd),
            use_chunks: true,
            summary: true,
            messages: 10,
        },
    );
    let mut source = open(&path).unwrap();
    let message = source.next_message().unwrap().unwrap();
    let layout = MessageLayout::parse(&message.schema).unwrap();
    assert_eq!(
        layout
            .header_stamp_ns(&message.data, message.encoding)
            .unwrap(),
        Some(1_000_000_000_005)
    );
    let tree = decode(&layout, &message.data, message.encoding).unwrap();
    assert_eq!(tree.get_path("header.frame_id"), Some(&Value::Str("f1")));
}

#[test]
fn mcap_lookahead_depth_does_not_change_the_order() {
    let dir = temp_dir();
    let path = dir.path().join("order.mcap");
    let expected = write_mcap(
        &path,
        &McapSpec {
            compression: Some(::mcap::Compression::Lz4),
            use_chunks: true,
            summary: true,
            messages: 500,
        },
    );
    for lookahead in [1, 3, 64] {
        let mut source = McapSource::open(&path).unwrap();
        source.set_lookahead(lookahead);
        let mut got = Vec::new();
        while let Some(message) = source.next_message() {
            let message = message.unwrap();
            got.push((
                message.topic.to_string(),
                message.log_time_ns,
                message.data.to_vec(),
            ));
        }
        assert_eq!(got, expected);
        assert_eq!(
            source.bytes_read(),
            std::fs::metadata(&path).unwrap().len() - source_tail_len(&path)
        );
    }
}

/// Bytes after the DataEnd record (the reader stops there): the summary, footer and magic.
fn source_tail_len(path: &Path) -> u64 {
    let bytes = std::fs::read(path).unwrap();
    let mut position = 8usize;
    while position + 9 <= bytes.len() {
        let length =
            u64::from_le_bytes(bytes[position + 1..position + 9].try_into().unwrap()) as usize;
        let end = position + 9 + length;
        if bytes[position] == 0x0F {
            return (bytes.len() - end) as u64;
        }
        position = end;
    }
    0
}

/// Offsets of the top-level chunk records.
fn chunk_offsets(bytes: &[u8]) -> Vec<usize> {
    let mut offsets = Vec::new();
    let mut position = 8usize;
    while position + 9 <= bytes.len() {
        let length =
            u64::from_le_bytes(bytes[position + 1..position + 9].try_into().unwrap()) as usize;
        if bytes[position] == 0x06 {
            offsets.push(position);
        }
        position += 9 + length;
    }
    offsets
}

fn is_prefix(got: &Expected, expected: &Expected) -> bool {
    got.len() <= expected.len() && got[..] == expected[..got.len()]
}

#[test]
fn truncated_mcap_yields_messages_before_the_cut_and_warns() {
    let dir = temp_dir();
    for (name, compression, use_chunks) in [
        ("zstd", Some(::mcap::Compression::Zstd), true),
        ("plain", None, false),
        ("lz4", Some(::mcap::Compression::Lz4), true),
    ] {
        let full = dir.path().join(format!("{name}.mcap"));
        let expected = write_mcap(
            &full,
            &McapSpec {
                compression,
                use_chunks,
                summary: true,
                messages: 200,
            },
        );
        let bytes = std::fs::read(&full).unwrap();
        let data_end = bytes.len() - source_tail_len(&full) as usize;
        let cut_path = dir.path().join(format!("{name}-cut.mcap"));
        let mut previous = 0;
        for cut in (9..data_end)
            .step_by(97)
            .chain([data_end - 1, data_end - 20])
        {
            std::fs::write(&cut_path, &bytes[..cut]).unwrap();
            let outcome = read_all(&cut_path);
            assert!(
                outcome.error.is_none(),
                "{name} cut at {cut}: {:?}",
                outcome.error
            );
            assert!(
                is_prefix(&outcome.messages, &expected),
                "{name} cut at {cut}"
            );
            let truncation = outcome
                .warnings
                .iter()
                .find(|w| w.contains("cut off") || w.contains("without"));
            let truncation = truncation.unwrap_or_else(|| {
                panic!("{name} cut at {cut}: no warning in {:?}", outcome.warnings)
            });
            assert!(truncation.contains("byte offset"), "{truncation}");
            if cut < data_end - 20 {
                assert!(
                    outcome.messages.len() >= previous,
                    "a longer prefix never yields fewer messages"
                );
                previous = outcome.messages.len();
            }
        }
        // Unchunked: every message whose record ends before the cut is read.
        if !use_chunks {
            std::fs::write(&cut_path, &bytes[..data_end / 2]).unwrap();
            assert!(read_all(&cut_path).messages.len() > 50);
        }
    }
}

#[test]
fn mcap_chunk_crc_mismatch_is_an_error_and_crc_zero_is_accepted() {
    let dir = temp_dir();
    let path = dir.path().join("crc.mcap");
    let expected = write_mcap(
        &path,
        &McapSpec {
            compression: None,
            use_chunks: true,
            summary: true,
            messages: 100,
        },
    );
    let bytes = std::fs::read(&path).unwrap();
    let chunk = chunk_offsets(&bytes)[1];
    let crc_at = chunk + 9 + 24;

    let mut corrupted = bytes.clone();
    corrupted[crc_at] ^= 0x01;
    std::fs::write(&path, &corrupted).unwrap();
    let outcome = read_all(&path);
    match outcome.error {
        Some(SourceError::ChunkCrc { offset, .. }) => assert_eq!(offset, chunk as u64),
        other => panic!("expected a CRC error, got {other:?}"),
    }
    assert!(!outcome.messages.is_empty() && is_prefix(&outcome.messages, &expected));

    let mut no_crc = bytes.clone();
    no_crc[crc_at..crc_at + 4].copy_from_slice(&[0, 0, 0, 0]);
    std::fs::write(&path, &no_crc).unwrap();
    let outcome = read_all(&path);
    assert!(outcome.error.is_none());
    assert_eq!(outcome.messages, expected);
}

#[test]
fn mcap_unknown_compression_is_named_in_the_error() {
    let dir = temp_dir();
    let path = dir.path().join("zzz.mcap");
    write_mcap(
        &path,
        &McapSpec {
            compression: Some(::mcap::Compression::Zstd),
            use_chunks: true,
            summary: true,
            messages: 20,
        },
    );
    let mut bytes = std::fs::read(&path).unwrap();
    let chunk = chunk_offsets(&bytes)[0];
    let name_at = chunk + 9 + 28 + 4;
    assert_eq!(&bytes[name_at..name_at + 4], b"zstd");
    bytes[name_at..name_at + 4].copy_from_slice(b"brot");
    let error = error_reading(&path, &bytes);
    assert!(
        error.contains("\"brot\"")
            && error.contains(&format!("byte offset {chunk}"))
            && error.contains("zzz.mcap"),
        "{error}"
    );
}

fn mcap_record(opcode: u8, body: &[u8]) -> Vec<u8> {
    let mut record = vec![opcode];
    record.extend_from_slice(&(body.len() as u64).to_le_bytes());
    record.extend_from_slice(body);
    record
}

/// Writes `bytes` to `path` and returns the error that reading it ends with.
fn error_reading(path: &Path, bytes: &[u8]) -> String {
    std::fs::write(path, bytes).unwrap();
    read_all(path).error.expect("an error").to_string()
}

#[test]
fn mcap_message_on_an_undefined_channel_is_an_error() {
    let dir = temp_dir();
    let path = dir.path().join("orphan.mcap");
    let mut bytes = MCAP_MAGIC.to_vec();
    let mut body = 9u16.to_le_bytes().to_vec();
    body.extend_from_slice(&[0; 4 + 8 + 8]);
    bytes.extend(mcap_record(0x05, &body));
    let error = error_reading(&path, &bytes);
    assert!(
        error.contains("channel 9") && error.contains("byte offset 8"),
        "{error}"
    );
}

#[test]
fn a_malformed_or_oversized_mcap_record_is_an_error_naming_its_offset() {
    let dir = temp_dir();
    let path = dir.path().join("malformed.mcap");
    // A schema whose name claims 1,000 bytes in a body of 12.
    let mut body = 1u16.to_le_bytes().to_vec();
    body.extend_from_slice(&1000u32.to_le_bytes());
    body.extend_from_slice(b"pkg/Im");
    let mut bytes = MCAP_MAGIC.to_vec();
    bytes.extend(mcap_record(0x03, &body));
    let error = error_reading(&path, &bytes);
    assert!(
        error.contains("malformed.mcap")
            && error.contains("schema record does not parse")
            && error.contains("field 'name'")
            && error.contains("byte offset 8"),
        "{error}"
    );
    // A message record that claims 2 GiB: refused before anything is read into memory.
    let mut bytes = MCAP_MAGIC.to_vec();
    bytes.push(0x05);
    bytes.extend_from_slice(&(2u64 << 30).to_le_bytes());
    bytes.extend_from_slice(&[0; 64]);
    let error = error_reading(&path, &bytes);
    assert!(
        error.contains("claims 2147483648 bytes") && error.contains("byte offset 8"),
        "{error}"
    );
}

#[test]
fn a_large_attachment_is_streamed_past_and_the_messages_after_it_are_read() {
    let dir = temp_dir();
    for (name, compression, use_chunks) in [
        ("zstd", Some(::mcap::Compression::Zstd), true),
        ("plain", None, false),
    ] {
        let path = dir.path().join(format!("attached-{name}.mcap"));
        // Larger than one read, so that the reader streams past it instead of holding it.
        let expected = write_mcap_with_attachment(
            &path,
            &McapSpec {
                compression,
                use_chunks,
                summary: true,
                messages: 90,
            },
            Some(3 << 20),
        );
        let outcome = read_all(&path);
        assert!(outcome.error.is_none(), "{name}: {:?}", outcome.error);
        assert_eq!(outcome.messages, expected, "{name}");
        let mut source = open(&path).unwrap();
        while source.next_message().is_some() {}
        assert_eq!(
            source.content_hash().unwrap(),
            crate::pipeline::content_hash(&path).unwrap(),
            "{name}"
        );
        // Cut inside the attachment: the messages before it, and a warning.
        let bytes = std::fs::read(&path).unwrap();
        let attachment = bytes
            .windows(7)
            .position(|w| w == b"map.bin")
            .expect("the attachment's name");
        let cut = dir.path().join(format!("attached-{name}-cut.mcap"));
        std::fs::write(&cut, &bytes[..attachment + (1 << 20)]).unwrap();
        let outcome = read_all(&cut);
        assert!(outcome.error.is_none(), "{name}: {:?}", outcome.error);
        assert!(
            outcome.messages.len() >= 40 && is_prefix(&outcome.messages, &expected),
            "{name}: {} messages",
            outcome.messages.len()
        );
        assert!(
            outcome.warnings.iter().any(|w| w.contains("cut off")),
            "{name}: {:?}",
            outcome.warnings
        );
    }
}

#[test]
fn format_is_sniffed_from_magic_bytes_not_the_extension() {
    let dir = temp_dir();
    let mcap_named_bag = dir.path().join("really_mcap.bag");
    write_mcap(
        &mcap_named_bag,
        &McapSpec {
            compression: None,
            use_chunks: false,
            summary: false,
            messages: 3,
        },
    );
    assert_eq!(file_kind(&mcap_named_bag).unwrap(), LogFormat::Mcap);
    let bag_named_mcap = dir.path().join("really_bag.mcap");
    BagWriter::new("none").finish(&bag_named_mcap, true);
    assert_eq!(file_kind(&bag_named_mcap).unwrap(), LogFormat::Bag);
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"PK\x03\x04 not a log").unwrap();
    let error = open(&junk).err().expect("unknown format").to_string();
    assert!(
        error.contains("junk.mcap") && error.contains("neither"),
        "{error}"
    );
    assert!(matches!(
        open(&dir.path().join("missing.mcap")),
        Err(SourceError::Io { .. })
    ));
}

// ---------------------------------------------------------------------------------------------
// ROS 1 bags

fn bag_field(name: &str, value: &[u8]) -> Vec<u8> {
    let mut field = ((name.len() + 1 + value.len()) as u32)
        .to_le_bytes()
        .to_vec();
    field.extend_from_slice(name.as_bytes());
    field.push(b'=');
    field.extend_from_slice(value);
    field
}

fn bag_record(fields: &[(&str, Vec<u8>)], data: &[u8]) -> Vec<u8> {
    let header: Vec<u8> = fields
        .iter()
        .flat_map(|(name, value)| bag_field(name, value))
        .collect();
    let mut record = (header.len() as u32).to_le_bytes().to_vec();
    record.extend(header);
    record.extend_from_slice(&(data.len() as u32).to_le_bytes());
    record.extend_from_slice(data);
    record
}

fn bag_time(ns: u64) -> Vec<u8> {
    let mut time = ((ns / 1_000_000_000) as u32).to_le_bytes().to_vec();
    time.extend_from_slice(&((ns % 1_000_000_000) as u32).to_le_bytes());
    time
}

/// Just enough of rosbag's writer: chunks with connection and message records, per-chunk index
/// records, and the closing index (connections + chunk infos) pointed at by the bag header.
struct BagWriter {
    compression: &'static str,
    chunks: Vec<u8>,
    pending: Vec<u8>,
    pending_counts: BTreeMap<u32, u32>,
    connections: Vec<(u32, String, String, String)>,
    connections_in_chunk: Vec<u32>,
    chunk_infos: Vec<Vec<u8>>,
    expected: Expected,
}

const BAG_HEADER_LEN: usize = 4096;

impl BagWriter {
    fn new(compression: &'static str) -> Self {
        BagWriter {
            compression,
            chunks: Vec::new(),
            pending: Vec::new(),
            pending_counts: BTreeMap::new(),
            connections: Vec::new(),
            connections_in_chunk: Vec::new(),
            chunk_infos: Vec::new(),
            expected: Vec::new(),
        }
    }

    fn connection_record(&self, conn: u32) -> Vec<u8> {
        let (_, topic, type_name, definition) = self
            .connections
            .iter()
            .find(|c| c.0 == conn)
            .expect("known connection");
        let details: Vec<u8> = [
            bag_field("topic", topic.as_bytes()),
            bag_field("type", type_name.as_bytes()),
            bag_field("md5sum", b"0123456789abcdef0123456789abcdef"),
            bag_field("message_definition", definition.as_bytes()),
        ]
        .concat();
        bag_record(
            &[
                ("op", vec![0x07]),
                ("conn", conn.to_le_bytes().to_vec()),
                ("topic", topic.as_bytes().to_vec()),
            ],
            &details,
        )
    }

    fn add_connection(&mut self, conn: u32, topic: &str, type_name: &str, definition: &str) {
        self.connections.push((
            conn,
            topic.to_string(),
            type_name.to_string(),
            definition.to_string(),
        ));
    }

    fn message(&mut self, conn: u32, time_ns: u64, data: &[u8]) {
        if !self.connections_in_chunk.contains(&conn)
            && self.connections.iter().any(|c| c.0 == conn)
        {
            self.pending.extend(self.connection_record(conn));
            self.connections_in_chunk.push(conn);
        }
        self.pending.extend(bag_record(
            &[
                ("op", vec![0x02]),
                ("conn", conn.to_le_bytes().to_vec()),
                ("time", bag_time(time_ns)),
            ],
            data,
        ));
        *self.pending_counts.entry(conn).or_default() += 1;
        let topic = self
            .connections
            .iter()
            .find(|c| c.0 == conn)
            .map(|c| c.1.clone())
            .unwrap_or_default();
        self.expected.push((topic, time_ns, data.to_vec()));
        if self.pending.len() > 1500 {
            self.flush_chunk();
        }
    }

    fn flush_chunk(&mut self) {
        if self.pending.is_empty() {
            return;
        }
        let compressed = match self.compression {
            "bz2" => {
                let mut encoder =
                    bzip2::write::BzEncoder::new(Vec::new(), bzip2::Compression::fast());
                encoder.write_all(&self.pending).unwrap();
                encoder.finish().unwrap()
            }
            "lz4" => {
                let mut encoder = lz4_flex::frame::FrameEncoder::new(Vec::new());
                encoder.write_all(&self.pending).unwrap();
                encoder.finish().unwrap()
            }
            _ => self.pending.clone(),
        };
        let chunk_pos = (BAG_MAGIC.len() + bag_header_record_len() + self.chunks.len()) as u64;
        self.chunks.extend(bag_record(
            &[
                ("op", vec![0x05]),
                ("compression", self.compression.as_bytes().to_vec()),
                ("size", (self.pending.len() as u32).to_le_bytes().to_vec()),
            ],
            &compressed,
        ));
        for (&conn, &count) in &self.pending_counts {
            // Index data records follow each chunk; readers skip them.
            self.chunks.extend(bag_record(
                &[
                    ("op", vec![0x04]),
                    ("ver", 1u32.to_le_bytes().to_vec()),
                    ("conn", conn.to_le_bytes().to_vec()),
                    ("count", count.to_le_bytes().to_vec()),
                ],
                &vec![0u8; 12 * count as usize],
            ));
        }
        let mut info_data = Vec::new();
        for (&conn, &count) in &self.pending_counts {
            info_data.extend_from_slice(&conn.to_le_bytes());
            info_data.extend_from_slice(&count.to_le_bytes());
        }
        self.chunk_infos.push(bag_record(
            &[
                ("op", vec![0x06]),
                ("ver", 1u32.to_le_bytes().to_vec()),
                ("chunk_pos", chunk_pos.to_le_bytes().to_vec()),
                ("start_time", bag_time(0)),
                ("end_time", bag_time(0)),
                (
                    "count",
                    (self.pending_counts.len() as u32).to_le_bytes().to_vec(),
                ),
            ],
            &info_data,
        ));
        self.pending.clear();
        self.pending_counts.clear();
        self.connections_in_chunk.clear();
    }

    /// Writes the bag; `indexed` false leaves index_pos 0 as an unclosed recorder does.
    fn finish(mut self, path: &Path, indexed: bool) -> Expected {
        self.flush_chunk();
        let index_pos = (BAG_MAGIC.len() + bag_header_record_len() + self.chunks.len()) as u64;
        let mut bytes = BAG_MAGIC.to_vec();
        bytes.extend(bag_header_record(
            if indexed { index_pos } else { 0 },
            self.connections.len() as u32,
            self.chunk_infos.len() as u32,
        ));
        bytes.extend(&self.chunks);
        if indexed {
            for conn in self.connections.iter().map(|c| c.0).collect::<Vec<_>>() {
                bytes.extend(self.connection_record(conn));
            }
            for info in &self.chunk_infos {
                bytes.extend(info);
            }
        }
        std::fs::write(path, bytes).unwrap();
        self.expected
    }
}

fn bag_header_record(index_pos: u64, conn_count: u32, chunk_count: u32) -> Vec<u8> {
    let fields = [
        ("op", vec![0x03]),
        ("index_pos", index_pos.to_le_bytes().to_vec()),
        ("conn_count", conn_count.to_le_bytes().to_vec()),
        ("chunk_count", chunk_count.to_le_bytes().to_vec()),
    ];
    let header_len: usize = fields.iter().map(|(n, v)| 4 + n.len() + 1 + v.len()).sum();
    // rosbag pads the bag header record to 4096 bytes with spaces.
    let padding = vec![b' '; BAG_HEADER_LEN - 4 - header_len - 4];
    bag_record(&fields, &padding)
}

fn bag_header_record_len() -> usize {
    BAG_HEADER_LEN
}

const SHOCK_DEF: &str = "Header header\nfloat32 front_left\nfloat32 front_right\nfloat32 rear_left\nfloat32 rear_right\n================================================================================\nMSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id\n";

fn shock_message(index: u32) -> Vec<u8> {
    let mut bytes = Vec::new();
    for word in [index, 50 + index, index * 1000, 0] {
        bytes.extend_from_slice(&word.to_le_bytes());
    }
    for value in [1.0f32, 2.0, 3.0, index as f32] {
        bytes.extend_from_slice(&value.to_le_bytes());
    }
    bytes
}

fn write_test_bag(
    path: &Path,
    compression: &'static str,
    indexed: bool,
    messages: u32,
) -> Expected {
    let mut writer = BagWriter::new(compression);
    writer.add_connection(0, "/shock_pos", "racepak/rp_shock_sensors", SHOCK_DEF);
    writer.add_connection(1, "/imu", "pkg/Imu", IMU_DEF);
    for index in 0..messages {
        if index % 4 == 0 {
            writer.message(
                0,
                1_600_000_000_000_000_000 + u64::from(index) * 20_000_000,
                &shock_message(index),
            );
        } else {
            writer.message(
                1,
                1_600_000_000_000_000_000 + u64::from(index) * 2_500_000 + 7,
                &ros1_message(u64::from(index)),
            );
        }
    }
    writer.finish(path, indexed)
}

#[test]
fn bags_read_every_compression_in_order() {
    let dir = temp_dir();
    for compression in ["none", "bz2", "lz4"] {
        let path: PathBuf = dir.path().join(format!("{compression}.bag"));
        let expected = write_test_bag(&path, compression, true, 200);
        let outcome = read_all(&path);
        assert!(
            outcome.error.is_none(),
            "{compression}: {:?}",
            outcome.error
        );
        assert_eq!(outcome.messages, expected, "{compression}");
        assert!(outcome.warnings.is_empty(), "{:?}", outcome.warnings);
        let shock = outcome
            .topics
            .iter()
            .find(|t| t.topic == "/shock_pos")
            .expect("topic");
        assert_eq!(
            (shock.type_name.as_str(), shock.message_count),
            ("racepak/rp_shock_sensors", Some(50))
        );
    }
}

#[test]
fn bag_messages_decode_with_the_definition_from_the_connection() {
    let dir = temp_dir();
    let path = dir.path().join("decode.bag");
    write_test_bag(&path, "lz4", true, 8);
    let mut source = open(&path).unwrap();
    let message = source.next_message().unwrap().unwrap();
    assert_eq!(
        (&*message.topic, message.encoding),
        ("/shock_pos", MessageEncoding::Ros1)
    );
    assert_eq!(message.schema.encoding, "ros1msg");
    let layout = MessageLayout::parse(&message.schema).unwrap();
    let extractor = layout.compile_paths(&["front_left", "rear_left"]).unwrap();
    let mut out = Vec::new();
    extractor
        .extract(&message.data, message.encoding, &mut out)
        .unwrap();
    assert_eq!(out, vec![1.0, 3.0]);
}

#[test]
fn unindexed_bag_reads_and_warns() {
    let dir = temp_dir();
    let path = dir.path().join("unindexed.bag");
    let expected = write_test_bag(&path, "bz2", false, 60);
    let outcome = read_all(&path);
    assert_eq!(outcome.messages, expected);
    assert!(
        outcome.warnings.iter().any(|w| w.contains("no index")),
        "{:?}",
        outcome.warnings
    );
    assert_eq!(outcome.topics.len(), 2);
    assert!(outcome.topics.iter().all(|t| t.message_count.is_none()));
}

#[test]
fn truncated_bag_yields_messages_before_the_cut_and_warns() {
    let dir = temp_dir();
    let full = dir.path().join("full.bag");
    let expected = write_test_bag(&full, "lz4", true, 300);
    let bytes = std::fs::read(&full).unwrap();
    let cut_path = dir.path().join("cut.bag");
    for cut in (BAG_MAGIC.len() + 1..bytes.len()).step_by(211) {
        std::fs::write(&cut_path, &bytes[..cut]).unwrap();
        let outcome = read_all(&cut_path);
        assert!(outcome.error.is_none(), "cut at {cut}: {:?}", outcome.error);
        assert!(is_prefix(&outcome.messages, &expected), "cut at {cut}");
        if cut < bytes.len() - 2000 {
            assert!(
                outcome.warnings.iter().any(|w| w.contains("byte offset")),
                "cut at {cut}: {:?}",
                outcome.warnings
            );
        }
    }
}

#[test]
fn bag_message_on_an_unknown_connection_is_an_error() {
    let dir = temp_dir();
    let path = dir.path().join("orphan.bag");
    let mut writer = BagWriter::new("none");
    writer.message(9, 1, b"x");
    writer.finish(&path, false);
    let error = read_all(&path).error.expect("an error").to_string();
    assert!(
        error.contains("connection 9") && error.contains("byte offset 4109"),
        "{error}"
    );
}

#[test]
fn bag_unknown_compression_is_named_in_the_error() {
    let dir = temp_dir();
    let path = dir.path().join("zip.bag");
    let mut writer = BagWriter::new("zip");
    writer.add_connection(0, "/a", "pkg/A", "int32 x\n");
    writer.message(0, 1, &[1, 2, 3, 4]);
    writer.finish(&path, true);
    let error = read_all(&path).error.expect("an error").to_string();
    assert!(
        error.contains("\"zip\"") && error.contains("byte offset 4109"),
        "{error}"
    );
}

#[test]
fn random_damage_never_panics() {
    let dir = temp_dir();
    let mut rng = XorShift(0x2545_F491_4F6C_DD1D);
    let mut inputs = Vec::new();
    for (index, compression) in [
        Some(::mcap::Compression::Zstd),
        Some(::mcap::Compression::Lz4),
        None,
    ]
    .into_iter()
    .enumerate()
    {
        let path = dir.path().join(format!("fuzz{index}.mcap"));
        write_mcap(
            &path,
            &McapSpec {
                compression,
                use_chunks: index != 2,
                summary: true,
                messages: 60,
            },
        );
        inputs.push(std::fs::read(&path).unwrap());
    }
    for compression in ["none", "bz2", "lz4"] {
        let path = dir.path().join(format!("fuzz-{compression}.bag"));
        write_test_bag(&path, compression, true, 60);
        inputs.push(std::fs::read(&path).unwrap());
    }
    let damaged_path = dir.path().join("damaged");
    for original in &inputs {
        for round in 0..60 {
            let mut bytes = original.clone();
            if round % 3 == 0 {
                bytes.truncate(rng.below(bytes.len()));
            }
            for _ in 0..1 + rng.below(6) {
                if bytes.len() > 16 {
                    // Keep the magic so the reader under test is the one that runs.
                    let at = 16 + rng.below(bytes.len() - 16);
                    bytes[at] = rng.next() as u8;
                }
            }
            std::fs::write(&damaged_path, &bytes).unwrap();
            let outcome = read_all(&damaged_path);
            // Whatever happened, decoding what came out must not panic either.
            for (_, _, data) in outcome.messages.iter().take(5) {
                if let Ok(layout) = MessageLayout::parse(&SchemaDef {
                    name: "pkg/Imu".into(),
                    encoding: "ros1msg".into(),
                    text: IMU_DEF.into(),
                }) {
                    let _ = decode(&layout, data, MessageEncoding::Ros1);
                }
            }
        }
    }
}

#[test]
fn reading_inside_a_busy_rayon_pool_does_not_deadlock() {
    // The pipeline reads logs from rayon workers; with every worker reading, queued chunk jobs
    // have no free thread, so the reader must decompress them itself.
    let dir = temp_dir();
    let path = dir.path().join("pool.mcap");
    let expected = write_mcap(
        &path,
        &McapSpec {
            compression: Some(::mcap::Compression::Zstd),
            use_chunks: true,
            summary: true,
            messages: 400,
        },
    );
    let bag = dir.path().join("pool.bag");
    let expected_bag = write_test_bag(&bag, "bz2", true, 200);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let (mcap_outcome, bag_outcome) =
        pool.install(|| rayon::join(|| read_all(&path), || read_all(&bag)));
    assert_eq!(mcap_outcome.messages, expected);
    assert_eq!(bag_outcome.messages, expected_bag);
}

/// Rough throughput check (run with `--ignored --nocapture`): reads a zstd MCAP of 200k ROS 1
/// IMU messages and extracts six fields from each.
#[test]
#[ignore]
fn throughput_of_reading_and_extracting_imu() {
    let dir = temp_dir();
    let path = dir.path().join("imu.mcap");
    let imu_text = crate::ros::tests::ros1_imu_text();
    let file = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
    let mut writer = ::mcap::WriteOptions::new()
        .compression(Some(::mcap::Compression::Zstd))
        .create(file)
        .unwrap();
    let schema = writer
        .add_schema("sensor_msgs/Imu", "ros1msg", imu_text.as_bytes())
        .unwrap();
    let channel = writer
        .add_channel(schema, "/imu", "ros1", &BTreeMap::new())
        .unwrap();
    let count = 200_000u64;
    for index in 0..count {
        let data = crate::ros::tests::encode_ros1_imu(index);
        let header = ::mcap::records::MessageHeader {
            channel_id: channel,
            sequence: 0,
            log_time: index,
            publish_time: 0,
        };
        writer.write_to_known_channel(&header, &data).unwrap();
    }
    writer.finish().unwrap();
    drop(writer);
    let read_only = std::time::Instant::now();
    let mut source = open(&path).unwrap();
    while let Some(message) = source.next_message() {
        message.unwrap();
    }
    println!("reading alone: {:.3} s", read_only.elapsed().as_secs_f64());
    let started = std::time::Instant::now();
    let mut source = open(&path).unwrap();
    let mut extractor = None;
    let mut out = Vec::new();
    let mut sum = 0.0;
    let mut bytes = 0usize;
    while let Some(message) = source.next_message() {
        let message = message.unwrap();
        bytes += message.data.len();
        let extractor = extractor.get_or_insert_with(|| {
            MessageLayout::parse(&message.schema)
                .unwrap()
                .compile_paths(&[
                    "header.stamp",
                    "angular_velocity.x",
                    "angular_velocity.y",
                    "angular_velocity.z",
                    "linear_acceleration.x",
                    "linear_acceleration.z",
                ])
                .unwrap()
        });
        extractor
            .extract(&message.data, message.encoding, &mut out)
            .unwrap();
        sum += out[5];
    }
    let seconds = started.elapsed().as_secs_f64();
    println!(
        "{count} messages ({:.1} MB) in {seconds:.3} s: {:.0} messages/s, {:.0} MB/s (checksum {sum})",
        bytes as f64 / 1e6,
        count as f64 / seconds,
        bytes as f64 / 1e6 / seconds
    );
}

#[test]
fn a_chunk_cut_off_by_the_end_of_the_file_still_gives_its_complete_messages() {
    let dir = temp_dir();
    // MCAP: one big uncompressed chunk, cut in its middle.
    let full = dir.path().join("one-chunk.mcap");
    let mut writer = ::mcap::WriteOptions::new()
        .compression(None)
        .chunk_size(Some(1 << 20))
        .create(std::io::BufWriter::new(
            std::fs::File::create(&full).unwrap(),
        ))
        .unwrap();
    let schema = writer
        .add_schema("pkg/Imu", "ros1msg", IMU_DEF.as_bytes())
        .unwrap();
    let channel = writer
        .add_channel(schema, "/imu", "ros1", &BTreeMap::new())
        .unwrap();
    for index in 0..400u64 {
        let header = ::mcap::records::MessageHeader {
            channel_id: channel,
            sequence: 0,
            log_time: index,
            publish_time: 0,
        };
        writer
            .write_to_known_channel(&header, &ros1_message(index))
            .unwrap();
    }
    writer.finish().unwrap();
    drop(writer);
    let bytes = std::fs::read(&full).unwrap();
    assert_eq!(chunk_offsets(&bytes).len(), 1);
    let cut = dir.path().join("one-chunk-cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let outcome = read_all(&cut);
    assert!(outcome.error.is_none(), "{:?}", outcome.error);
    assert!(
        outcome.messages.len() > 100,
        "salvaged only {}",
        outcome.messages.len()
    );
    assert!(
        outcome.warnings.iter().any(|w| w.contains("cut off")),
        "{:?}",
        outcome.warnings
    );

    // Bag: one uncompressed chunk (the writer flushes at 1500 bytes, so use few messages).
    let full = dir.path().join("one-chunk.bag");
    let expected = write_test_bag(&full, "none", true, 12);
    let bytes = std::fs::read(&full).unwrap();
    let cut = dir.path().join("one-chunk-cut.bag");
    std::fs::write(&cut, &bytes[..BAG_MAGIC.len() + BAG_HEADER_LEN + 700]).unwrap();
    let outcome = read_all(&cut);
    assert!(outcome.error.is_none(), "{:?}", outcome.error);
    assert!(!outcome.messages.is_empty() && is_prefix(&outcome.messages, &expected));
    assert!(
        outcome.warnings.iter().any(|w| w.contains("byte offset")),
        "{:?}",
        outcome.warnings
    );
}

#[test]
fn topics_come_from_the_summary_or_index_before_any_message_is_read() {
    let dir = temp_dir();
    let bag = dir.path().join("topics.bag");
    write_test_bag(&bag, "none", true, 40);
    let mcap_path = dir.path().join("topics.mcap");
    write_mcap(
        &mcap_path,
        &McapSpec {
            compression: Some(::mcap::Compression::Zstd),
            use_chunks: true,
            summary: true,
            messages: 30,
        },
    );
    let bag_topics = open(&bag).unwrap().topics();
    let shock = bag_topics
        .iter()
        .find(|t| t.topic == "/shock_pos")
        .expect("shock topic");
    assert_eq!(shock.message_count, Some(10));
    let mcap_topics = open(&mcap_path).unwrap().topics();
    let blob = mcap_topics
        .iter()
        .find(|t| t.topic == "/blob")
        .expect("blob topic");
    assert_eq!(
        (blob.type_name.as_str(), blob.message_count),
        ("pkg/msg/Blob", Some(10))
    );
}

/// The hash the reader computes on the way equals a separate pass over the file: whole files
/// with and without summaries, bags, files cut anywhere, and a source dropped half-way.
#[test]
fn the_hash_from_the_decoding_read_equals_the_hash_of_the_file() {
    let dir = temp_dir();
    let mut files = Vec::new();
    for (name, compression, summary) in [
        ("zstd", Some(::mcap::Compression::Zstd), true),
        ("lz4-no-summary", Some(::mcap::Compression::Lz4), false),
        ("plain", None, true),
    ] {
        let path = dir.path().join(format!("{name}.mcap"));
        write_mcap(
            &path,
            &McapSpec {
                compression,
                use_chunks: compression.is_some(),
                summary,
                messages: 120,
            },
        );
        let bytes = std::fs::read(&path).unwrap();
        let cut = dir.path().join(format!("{name}-cut.mcap"));
        std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
        files.push(path);
        files.push(cut);
    }
    for compression in ["none", "bz2", "lz4"] {
        let path = dir.path().join(format!("{compression}.bag"));
        write_test_bag(&path, compression, true, 100);
        files.push(path);
    }
    for path in &files {
        let expected = crate::pipeline::content_hash(path).unwrap();
        let mut source = open(path).unwrap();
        while let Some(message) = source.next_message() {
            if message.is_err() {
                break;
            }
        }
        assert_eq!(
            source.content_hash().unwrap(),
            expected,
            "{}",
            path.display()
        );
        // Stopping early (a failed log) still hashes the whole file.
        let mut source = open(path).unwrap();
        let _ = source.next_message();
        assert_eq!(
            source.content_hash().unwrap(),
            expected,
            "{}",
            path.display()
        );
    }
}
