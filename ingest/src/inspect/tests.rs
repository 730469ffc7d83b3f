//! Inspect on files written here: counts from indexes agree with a scan, and the problems a
//! damaged file has are named.

use std::io::Write;

use mcrl_schemas::TopicMap;

use super::inspect_file;

/// An MCAP file with two topics written by the `mcap` crate's writer (chunked, indexed, with a
/// summary), or without chunks and summary.
fn write_mcap(path: &std::path::Path, chunked: bool) {
    let file = std::fs::File::create(path).unwrap();
    let options = mcap::WriteOptions::new()
        .use_chunks(chunked)
        .emit_summary_records(chunked)
        .emit_summary_offsets(chunked)
        .emit_statistics(chunked)
        .emit_message_indexes(chunked)
        .emit_chunk_indexes(chunked)
        .chunk_size(Some(256))
        .compression(chunked.then_some(mcap::Compression::Zstd));
    let mut writer = options.create(std::io::BufWriter::new(file)).unwrap();
    let imu = writer
        .add_schema("sensor_msgs/Imu", "ros1msg", b"float64 x")
        .unwrap();
    let imu_channel = writer
        .add_channel(imu, "/imu", "ros1", &Default::default())
        .unwrap();
    let cmd_channel = writer
        .add_channel(imu, "/cmd", "ros1", &Default::default())
        .unwrap();
    let idle = writer
        .add_channel(imu, "/idle", "ros1", &Default::default())
        .unwrap();
    let _ = idle;
    for k in 0..100u64 {
        let header = |channel_id, t| mcap::records::MessageHeader {
            channel_id,
            sequence: k as u32,
            log_time: t,
            publish_time: t,
        };
        writer
            .write_to_known_channel(&header(imu_channel, k * 10_000_000), &[0u8; 8])
            .unwrap();
        // /cmd at 25 Hz, with a 0.44 s hole from 0.48 s to 0.92 s.
        if k % 4 == 0 && !(52..=88).contains(&k) {
            let t = k * 10_000_000;
            writer
                .write_to_known_channel(&header(cmd_channel, t), &[0u8; 8])
                .unwrap();
        }
    }
    writer.finish().unwrap();
}

#[test]
fn counts_from_the_index_agree_with_a_scan() {
    let dir = tempfile::tempdir().unwrap();
    let map = TopicMap::tartandrive();
    let (indexed, plain) = (dir.path().join("a.mcap"), dir.path().join("b.mcap"));
    write_mcap(&indexed, true);
    write_mcap(&plain, false);
    let a = inspect_file(&indexed, &map, false).unwrap();
    let b = inspect_file(&plain, &map, true).unwrap();
    assert_eq!(a.counts_from, "index", "{a:?}");
    assert!(a.chunks > 1 && a.compression == ["zstd"], "{a:?}");
    assert!(a.problems.is_empty(), "{:?}", a.problems);
    assert!(
        b.problems.iter().any(|p| p.kind == "missing_summary"),
        "{:?}",
        b.problems
    );
    for report in [&a, &b] {
        let topic = |name: &str| report.topics.iter().find(|t| t.topic == name).unwrap();
        assert_eq!(topic("/imu").messages, 100);
        assert_eq!(topic("/cmd").messages, 15);
        assert_eq!(topic("/idle").messages, 0);
        assert_eq!(topic("/imu").type_name, "sensor_msgs/Imu");
        assert!((topic("/imu").rate_hz - 100.0).abs() < 1e-9);
        assert!((topic("/cmd").largest_gap_s - 0.44).abs() < 1e-9);
        assert_eq!(report.start_ns, Some(0));
        assert_eq!(report.end_ns, Some(990_000_000));
    }
}

#[test]
fn damage_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let map = TopicMap::tartandrive();
    let path = dir.path().join("a.mcap");
    write_mcap(&path, true);
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let report = inspect_file(&cut, &map, false).unwrap();
    assert!(
        report.problems.iter().any(|p| p.kind == "cut_off"),
        "{:?}",
        report.problems
    );
    assert!(
        report.messages > 0 && report.messages < 115,
        "{}",
        report.messages
    );
    // One flipped byte inside the first chunk's compressed records: its CRC fails.
    let mut flipped = bytes.clone();
    let at = bytes.windows(4).position(|w| w == b"zstd").unwrap() + 4 + 8 + 8;
    flipped[at] ^= 0x01;
    let bad = dir.path().join("flipped.mcap");
    std::fs::File::create(&bad)
        .unwrap()
        .write_all(&flipped)
        .unwrap();
    let report = inspect_file(&bad, &map, true).unwrap();
    assert!(
        report
            .problems
            .iter()
            .any(|p| p.kind == "crc" || p.kind == "corrupt"),
        "{:?}",
        report.problems
    );
    assert!(inspect_file(&bad, &map, false).unwrap().problems.is_empty());
}
