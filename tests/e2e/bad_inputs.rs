//! Every bad input of the ingest issue: a clear error naming the file (and topic or offset),
//! the other logs of the batch still land, nothing in the store is lost, and the exit code says
//! that something failed.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use crate::common::*;

fn bad_logs() -> &'static serde_json::Value {
    static MADE: OnceLock<serde_json::Value> = OnceLock::new();
    MADE.get_or_init(|| {
        let out = scratch("bad");
        let o = std::process::Command::new(python())
            .arg(fixture_script("make_bad_logs.py"))
            .arg(&out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice(&o.stdout).unwrap()
    })
}

fn bad(name: &str) -> PathBuf {
    PathBuf::from(bad_logs()[name].as_str().unwrap())
}

/// Ingests `broken` together with a good log into a store that already holds a log; checks the
/// failure names what it should, the good log lands and the earlier one is untouched.
fn fails_cleanly(broken: &Path, needles: &[&str]) -> serde_json::Value {
    let name = broken.file_stem().unwrap().to_string_lossy().to_string();
    let store = scratch(&format!("store-bad-{name}"));
    let first = synth_logs().join(
        std::fs::read_dir(synth_logs())
            .unwrap()
            .next()
            .unwrap()
            .unwrap()
            .file_name(),
    );
    let (s, out) = ingest_json(&[&first], &store, &[]);
    assert!(out.status.success(), "{s}");
    let before = read_parquet_dir(&store.join("triplets"))
        .iter()
        .map(|b| b.num_rows())
        .sum::<usize>();
    let (summary, out) = ingest_json(&[broken, &bad("good")], &store, &[]);
    assert_eq!(
        out.status.code(),
        Some(1),
        "exit code for {name}: {summary}"
    );
    let logs = summary["logs"].as_array().unwrap();
    let failed: Vec<_> = logs.iter().filter(|l| l["status"] == "failed").collect();
    assert_eq!(failed.len(), 1, "{summary}");
    let error = failed[0]["error"].as_str().unwrap();
    assert!(
        error.contains(&broken.display().to_string()),
        "the error names the file: {error}"
    );
    for n in needles {
        assert!(
            error.contains(n),
            "the error for {name} mentions {n:?}: {error}"
        );
    }
    assert!(
        logs.iter()
            .any(|l| l["log_id"] == "good" && l["status"] == "ingested"),
        "{summary}"
    );
    let after = read_parquet_dir(&store.join("triplets"))
        .iter()
        .map(|b| b.num_rows())
        .sum::<usize>();
    assert!(after > before, "the good log landed beside the earlier one");
    assert!(
        !mcrl_store::Store::at(store).frames_dir(&name).exists(),
        "nothing of the bad log is published"
    );
    summary
}

#[test]
fn non_finite_values_name_topic_channel_and_offset() {
    fails_cleanly(
        &bad("nan_imu"),
        &["/multisense/imu/imu_data", "accel_z", "offset", "NaN"],
    );
}

#[test]
fn duplicate_and_out_of_order_stamps_are_refused() {
    fails_cleanly(&bad("duplicate_stamp"), &["/wheel_rpm", "repeats"]);
    fails_cleanly(&bad("out_of_order_stamp"), &["/wheel_rpm", "earlier"]);
}

#[test]
fn lenient_mode_drops_bad_samples_with_a_warning() {
    let store = scratch("store-lenient");
    let (s, out) = ingest_json(
        &[&bad("nan_imu"), &bad("duplicate_stamp")],
        &store,
        &["--lenient"],
    );
    assert!(out.status.success(), "{s}");
    for log in s["logs"].as_array().unwrap() {
        assert_eq!(log["status"], "ingested");
        assert!(log["dropped_samples"].as_u64().unwrap() >= 1);
        assert!(!log["warnings"].as_array().unwrap().is_empty());
    }
}

#[test]
fn a_schema_that_does_not_parse_names_the_type() {
    fails_cleanly(&bad("bad_schema"), &["racepak/rp_controls"]);
}

#[test]
fn a_missing_topic_lists_the_topics_present() {
    fails_cleanly(
        &bad("missing_topic"),
        &["/shock_pos", "/wheel_rpm", "/controls"],
    );
}

#[test]
fn a_type_without_the_mapped_field_names_topic_type_and_field() {
    fails_cleanly(
        &bad("missing_field"),
        &["/controls", "racepak/rp_controls", "brake", "throttle"],
    );
}

#[test]
fn a_log_shorter_than_one_window_is_refused() {
    fails_cleanly(&bad("short"), &["shorter than one"]);
}

#[test]
fn garbage_and_empty_files_are_refused() {
    let dir = scratch("garbage");
    let garbage = dir.join("garbage.mcap");
    std::fs::write(&garbage, b"this is not a log at all, just text").unwrap();
    fails_cleanly(&garbage, &["neither"]);
    let empty = dir.join("empty.bag");
    std::fs::write(&empty, b"").unwrap();
    fails_cleanly(&empty, &[]);
}

fn synth_file() -> PathBuf {
    let mut files: Vec<PathBuf> = std::fs::read_dir(synth_logs())
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    files[0].clone()
}

#[test]
fn a_truncated_file_is_read_up_to_the_cut_with_a_warning() {
    let bytes = std::fs::read(synth_file()).unwrap();
    let dir = scratch("truncated");
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 3 / 4]).unwrap();
    let store = scratch("store-truncated");
    let (s, out) = ingest_json(&[&cut], &store, &[]);
    assert!(out.status.success(), "{s}");
    let log = &s["logs"][0];
    assert_eq!(log["status"], "ingested");
    let warnings = log["warnings"].to_string();
    assert!(
        warnings.contains("offset"),
        "the warning names the offset: {warnings}"
    );
    assert!(log["triplets"].as_u64().unwrap() >= 1);
}

#[test]
fn a_bad_chunk_crc_and_an_unknown_compression_are_errors_with_offsets() {
    let bytes = std::fs::read(bad("good")).unwrap();
    let dir = scratch("corrupt");
    // The first chunk record: opcode 0x06 after the 8-byte magic and the header record.
    let chunk = find_record(&bytes, 0x06).expect("a chunk record");
    // Chunk: opcode(1) len(8) start(8) end(8) uncompressed_size(8) crc(4) compression(str) ...
    let crc_at = chunk + 1 + 8 + 24;
    let mut flipped = bytes.clone();
    flipped[crc_at] ^= 0xff;
    let crc = dir.join("badcrc.mcap");
    std::fs::write(&crc, &flipped).unwrap();
    fails_cleanly(&crc, &["CRC", "offset"]);

    let comp_len_at = crc_at + 4;
    let len = u32::from_le_bytes(bytes[comp_len_at..comp_len_at + 4].try_into().unwrap()) as usize;
    assert_eq!(&bytes[comp_len_at + 4..comp_len_at + 4 + len], b"zstd");
    let mut renamed = bytes.clone();
    renamed[comp_len_at + 4..comp_len_at + 8].copy_from_slice(b"zzzz");
    let comp = dir.join("badcomp.mcap");
    std::fs::write(&comp, &renamed).unwrap();
    fails_cleanly(&comp, &["zzzz", "offset"]);
}

/// Offset of the first record with `opcode`, walking the record stream of an MCAP file.
fn find_record(bytes: &[u8], opcode: u8) -> Option<usize> {
    let mut pos = 8;
    while pos + 9 <= bytes.len() {
        let op = bytes[pos];
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().ok()?) as usize;
        if op == opcode {
            return Some(pos);
        }
        pos += 9 + len;
    }
    None
}
