//! Output that must not change when ingest gets faster: frames bit-identical, triplets
//! bit-identical but for their image (which the image tests in `ingest/src/observation.rs`
//! hold to ≥ 40 dB PSNR of the previous encoder). A checked-in log (`golden/golden_10s.mcap`,
//! written by `mcrl synth --seconds 10 --width 64 --height 32 --seed 11`) is ingested, and
//! digests of every row are compared with `golden/digests.txt`, which the mcrl before the
//! speed-ups (commit f693348) wrote through this same test: `MCRL_WRITE_GOLDEN=1
//! MCRL_GOLDEN_MCRL=path/to/that/mcrl cargo test --test e2e golden`.

use std::path::Path;

use arrow::array::{Array, AsArray, RecordBatch};
use arrow::datatypes::{DataType, Float32Type, Int32Type, Int64Type};

use crate::common::*;

/// FNV-1a, 64 bits: stable across Rust versions and platforms, unlike std's hashers.
fn fnv(hash: &mut u64, bytes: &[u8]) {
    for &b in bytes {
        *hash ^= u64::from(b);
        *hash = hash.wrapping_mul(0x0100_0000_01b3);
    }
}

/// Every row's bytes (column by column, skipping `skip`), rows sorted by `key`.
fn rows(batches: &[RecordBatch], key: &str, skip: &[&str]) -> Vec<(String, Vec<u8>)> {
    let mut rows = Vec::new();
    for batch in batches {
        for row in 0..batch.num_rows() {
            let mut bytes = Vec::new();
            let mut key_value = String::new();
            for (field, column) in batch.schema().fields().iter().zip(batch.columns()) {
                if skip.contains(&field.name().as_str()) {
                    continue;
                }
                bytes.extend_from_slice(field.name().as_bytes());
                if column.is_null(row) {
                    bytes.push(0xFF);
                    continue;
                }
                match column.data_type() {
                    DataType::Utf8 => {
                        let v = column.as_string::<i32>().value(row);
                        if field.name() == key {
                            key_value = v.to_string();
                        }
                        bytes.extend_from_slice(v.as_bytes());
                    }
                    DataType::Int64 => {
                        let v = column.as_primitive::<Int64Type>().value(row);
                        if field.name() == key {
                            key_value = format!("{v:020}");
                        }
                        bytes.extend_from_slice(&v.to_le_bytes());
                    }
                    DataType::Int32 => bytes.extend_from_slice(
                        &column.as_primitive::<Int32Type>().value(row).to_le_bytes(),
                    ),
                    DataType::Float32 => bytes.extend_from_slice(
                        &column
                            .as_primitive::<Float32Type>()
                            .value(row)
                            .to_bits()
                            .to_le_bytes(),
                    ),
                    DataType::FixedSizeList(_, _) => {
                        let list = column.as_fixed_size_list().value(row);
                        for v in list.as_primitive::<Float32Type>().values() {
                            bytes.extend_from_slice(&v.to_bits().to_le_bytes());
                        }
                    }
                    other => panic!("column {} has an unexpected type {other}", field.name()),
                }
            }
            rows.push((key_value, bytes));
        }
    }
    rows.sort();
    rows
}

fn digest(rows: &[(String, Vec<u8>)]) -> String {
    let mut hash = 0xcbf2_9ce4_8422_2325u64;
    for (_, bytes) in rows {
        fnv(&mut hash, bytes);
    }
    format!("{} rows {hash:016x}", rows.len())
}

#[test]
fn frames_and_triplets_are_bit_identical_to_before_the_speed_ups() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/e2e/golden");
    let log = dir.join("golden_10s.mcap");
    let store = scratch("store-golden");
    let write = std::env::var_os("MCRL_WRITE_GOLDEN").is_some();
    let mut mcrl = match std::env::var_os("MCRL_GOLDEN_MCRL") {
        Some(other) if write => std::process::Command::new(other),
        _ => mcrl(),
    };
    let out = mcrl
        .args([
            "ingest",
            log.to_str().unwrap(),
            "--store",
            store.to_str().unwrap(),
            "-q",
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    let frames = rows(&read_parquet_dir(&store.join("frames")), "t_ns", &[]);
    let triplets = rows(
        &read_parquet_dir(&store.join("triplets")),
        "triplet_id",
        &["image"],
    );
    assert!(!frames.is_empty() && !triplets.is_empty());
    let got = format!(
        "frames: {}\ntriplets without image: {}\n",
        digest(&frames),
        digest(&triplets)
    );
    let golden = dir.join("digests.txt");
    if write {
        std::fs::write(&golden, &got).unwrap();
    }
    let want = std::fs::read_to_string(&golden).unwrap();
    assert_eq!(got, want, "ingest output changed from the golden");
}
