//! Ingest as a user runs it: idempotent re-ingest, --force, split files, shards, a killed
//! ingest, SQL over the result, and the JSON summary.

use std::path::Path;
use std::time::Duration;

use crate::common::*;

fn triplet_ids(store: &Path) -> Vec<String> {
    use arrow::array::AsArray;
    let mut ids: Vec<String> = read_parquet_dir(&store.join("triplets"))
        .iter()
        .flat_map(|b| {
            b.column_by_name("triplet_id")
                .unwrap()
                .as_string::<i32>()
                .iter()
                .map(|s| s.unwrap().to_string())
                .collect::<Vec<_>>()
        })
        .collect();
    ids.sort();
    ids
}

#[test]
fn reingest_is_a_noop_and_force_redoes_without_duplicates() {
    let logs = synth_logs();
    let store = scratch("store-idempotent");
    let (first, out) = ingest_json(&[logs.as_path()], &store, &["--jobs", "2"]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(first["ingested"], 3, "{first}");
    let ids = triplet_ids(&store);
    assert!(!ids.is_empty());
    let catalog_mtime = std::fs::metadata(store.join("logs"))
        .and_then(|m| m.modified())
        .unwrap();

    let (again, out) = ingest_json(&[logs.as_path()], &store, &[]);
    assert!(out.status.success());
    assert_eq!(again["skipped"], 3, "{again}");
    assert_eq!(again["ingested"], 0);
    assert_eq!(triplet_ids(&store), ids);
    assert_eq!(
        std::fs::metadata(store.join("logs"))
            .and_then(|m| m.modified())
            .unwrap(),
        catalog_mtime
    );

    let (forced, out) = ingest_json(&[logs.as_path()], &store, &["--force"]);
    assert!(out.status.success());
    assert_eq!(forced["ingested"], 3, "{forced}");
    assert_eq!(
        triplet_ids(&store),
        ids,
        "--force replaces, never duplicates"
    );
    assert_eq!(
        std::fs::read_dir(store.join("_staging")).unwrap().count(),
        0
    );
}

/// The one log of a run's `--json` summary.
fn only_log(summary: &serde_json::Value) -> &serde_json::Value {
    let logs = summary["logs"].as_array().expect("logs");
    assert_eq!(logs.len(), 1, "{summary}");
    &logs[0]
}

#[test]
fn a_settled_unchanged_log_is_skipped_unread_and_a_touched_one_by_its_hash() {
    let sources = synth_mcap_files();
    let dir = scratch("skip-keys");
    let log = dir.join("skipkey.mcap");
    let bytes = std::fs::read(&sources[0]).unwrap();
    std::fs::write(&log, &bytes).unwrap();
    let an_hour_ago = std::time::SystemTime::now() - Duration::from_secs(3600);
    let set_mtime = |t: std::time::SystemTime| {
        std::fs::File::options()
            .write(true)
            .open(&log)
            .unwrap()
            .set_modified(t)
            .unwrap()
    };
    set_mtime(an_hour_ago);
    let store = scratch("store-skip-keys");
    let catalog_row = || {
        mcrl_store::Store::at(&store)
            .catalog_entry("skipkey")
            .unwrap()
            .unwrap()
    };
    let epoch_ns = |t: std::time::SystemTime| {
        t.duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as i64
    };
    let (first, out) = ingest_json(&[log.as_path()], &store, &[]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(only_log(&first)["status"], "ingested", "{first}");
    assert_eq!(catalog_row().source_mtime_ns, Some(epoch_ns(an_hour_ago)));

    // Same size and mtime: skipped without being read.
    let (again, _) = ingest_json(&[log.as_path()], &store, &[]);
    assert_eq!(only_log(&again)["status"], "skipped", "{again}");
    assert_eq!(only_log(&again)["skip_check"], "size_and_mtime", "{again}");
    assert_eq!(only_log(&again)["triplets"], first["logs"][0]["triplets"]);

    // A change that keeps size and mtime (one byte of the header's library name, outside
    // every CRC) passes that check; --rehash compares hashes and redoes the log.
    let mut changed = bytes.clone();
    let profile_len = u32::from_le_bytes(changed[17..21].try_into().unwrap()) as usize;
    let library_at = 21 + profile_len;
    let library_len =
        u32::from_le_bytes(changed[library_at..library_at + 4].try_into().unwrap()) as usize;
    assert!(library_len > 0, "the synth log names its library");
    let last = library_at + 4 + library_len - 1;
    changed[last] = if changed[last] == b'X' { b'Y' } else { b'X' };
    std::fs::write(&log, &changed).unwrap();
    set_mtime(an_hour_ago);
    let (kept, _) = ingest_json(&[log.as_path()], &store, &[]);
    assert_eq!(only_log(&kept)["skip_check"], "size_and_mtime", "{kept}");
    let (rehashed, out) = ingest_json(&[log.as_path()], &store, &["--rehash"]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(only_log(&rehashed)["status"], "ingested", "{rehashed}");
    assert_eq!(
        only_log(&rehashed)["triplets"],
        first["logs"][0]["triplets"]
    );

    // Rewritten with the same bytes just now: the new mtime is not trusted (too fresh to be
    // recorded, and not the recorded one), so the hash decides, and the fresh mtime is not kept.
    std::fs::write(&log, &changed).unwrap();
    let (touched, _) = ingest_json(&[log.as_path()], &store, &[]);
    assert_eq!(only_log(&touched)["status"], "skipped", "{touched}");
    assert_eq!(
        only_log(&touched)["skip_check"],
        "content_hash",
        "{touched}"
    );
    let (forced, _) = ingest_json(&[log.as_path()], &store, &["--force"]);
    assert_eq!(only_log(&forced)["status"], "ingested", "{forced}");
    let recorded = catalog_row();
    assert_eq!(
        recorded.source_mtime_ns, None,
        "a file written just now has not settled"
    );

    // Given a settled mtime that is not the recorded one (a copy that lost its mtime, say): still
    // skipped by its hash, and that mtime is recorded, so the next run skips it unread.
    let two_hours_ago = std::time::SystemTime::now() - Duration::from_secs(7200);
    set_mtime(two_hours_ago);
    let (hashed, _) = ingest_json(&[log.as_path()], &store, &[]);
    assert_eq!(only_log(&hashed)["skip_check"], "content_hash", "{hashed}");
    let refreshed = catalog_row();
    assert_eq!(refreshed.source_mtime_ns, Some(epoch_ns(two_hours_ago)));
    assert_eq!(
        mcrl_store::CatalogEntry {
            source_mtime_ns: None,
            ..refreshed
        },
        recorded,
        "only the mtime of the row changes"
    );
    let (unread, _) = ingest_json(&[log.as_path()], &store, &[]);
    assert_eq!(
        only_log(&unread)["skip_check"],
        "size_and_mtime",
        "{unread}"
    );
}

#[test]
fn split_files_place_logs_and_a_changed_split_moves_them() {
    let logs = synth_logs();
    let mut names: Vec<String> = std::fs::read_dir(logs)
        .unwrap()
        .map(|e| {
            e.unwrap()
                .path()
                .file_stem()
                .unwrap()
                .to_string_lossy()
                .to_string()
        })
        .collect();
    names.sort();
    let dir = scratch("splitfiles");
    let train = dir.join("train.csv");
    let test = dir.join("test.csv");
    std::fs::write(&train, format!("{}, {}", names[0], names[1])).unwrap();
    std::fs::write(&test, &names[2]).unwrap();
    let store = scratch("store-splits");
    let (summary, out) = ingest_json(
        &[logs.as_path()],
        &store,
        &[
            "--split-file",
            train.to_str().unwrap(),
            "--split-file",
            test.to_str().unwrap(),
        ],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    for log in summary["logs"].as_array().unwrap() {
        let want = if log["log_id"] == names[2].as_str() {
            "test"
        } else {
            "train"
        };
        assert_eq!(log["split"], want);
        assert!(mcrl_store::Store::at(&store)
            .triplets_dir(want, log["log_id"].as_str().unwrap())
            .is_dir());
    }
    // Moving a log to another split re-publishes it there and removes the old folder.
    std::fs::write(&train, &names[0]).unwrap();
    std::fs::write(&test, format!("{}, {}", names[1], names[2])).unwrap();
    let (_, out) = ingest_json(
        &[logs.as_path()],
        &store,
        &[
            "--split-file",
            train.to_str().unwrap(),
            "--split-file",
            test.to_str().unwrap(),
        ],
    );
    assert!(out.status.success());
    let s = mcrl_store::Store::at(&store);
    assert!(s.triplets_dir("test", &names[1]).is_dir());
    assert!(!s.triplets_dir("train", &names[1]).exists());
}

#[test]
fn shards_take_disjoint_shares_whose_union_is_everything() {
    let logs = synth_logs();
    let store = scratch("store-shards");
    let mut total = 0;
    for i in 0..2 {
        let (s, out) = ingest_json(&[logs.as_path()], &store, &["--shard", &format!("{i}/2")]);
        assert!(out.status.success(), "{}", stderr(&out));
        total += s["ingested"].as_u64().unwrap();
    }
    assert_eq!(total, 3);
    let out = run_mcrl(&[
        "sql",
        "SELECT count(*) AS n FROM logs",
        "--store",
        store.to_str().unwrap(),
        "--format",
        "csv",
    ]);
    assert!(stdout(&out).contains('3'), "{}", stdout(&out));
    let bad = run_mcrl(&[
        "ingest",
        logs.to_str().unwrap(),
        "--store",
        store.to_str().unwrap(),
        "--shard",
        "2/2",
    ]);
    assert!(!bad.status.success());
    assert!(stderr(&bad).contains("--shard"));
}

#[test]
fn a_killed_ingest_leaves_nothing_a_rerun_would_duplicate() {
    // A longer log so that the kill lands mid-way.
    let logs = scratch("killed-logs");
    let o = run_mcrl(&[
        "synth",
        "--out",
        logs.to_str().unwrap(),
        "--logs",
        "2",
        "--seconds",
        "90",
        "--seed",
        "11",
        "--width",
        "256",
        "--height",
        "136",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let store = scratch("store-killed");
    for delay_ms in [150u64, 600] {
        let mut child = mcrl()
            .args([
                "ingest",
                logs.to_str().unwrap(),
                "--store",
                store.to_str().unwrap(),
                "--jobs",
                "1",
                "--force",
                "-q",
            ])
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(delay_ms));
        let _ = child.kill();
        let _ = child.wait();
    }
    let (summary, out) = ingest_json(&[logs.as_path()], &store, &[]);
    assert!(out.status.success(), "{}", stderr(&out));
    let ingested_or_skipped =
        summary["ingested"].as_u64().unwrap() + summary["skipped"].as_u64().unwrap();
    assert_eq!(ingested_or_skipped, 2, "{summary}");
    let ids = triplet_ids(&store);
    let mut dedup = ids.clone();
    dedup.dedup();
    assert_eq!(ids, dedup, "no triplet appears twice");
    let expected: u64 = summary["logs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l["triplets"].as_u64().unwrap())
        .sum();
    assert_eq!(ids.len() as u64, expected);
    assert_eq!(
        std::fs::read_dir(store.join("_staging")).unwrap().count(),
        0
    );
}

#[test]
fn sql_answers_the_users_questions_in_every_format() {
    let logs = synth_logs();
    let store = scratch("store-sql");
    let (_, out) = ingest_json(&[logs.as_path()], &store, &["--split", "train"]);
    assert!(out.status.success());
    let s = store.to_str().unwrap();
    let table = run_mcrl(&[
        "sql",
        "SELECT split, avg(accel_z_std) AS roughness FROM triplets GROUP BY split",
        "--store",
        s,
    ]);
    assert!(table.status.success(), "{}", stderr(&table));
    assert!(stdout(&table).contains("train") && stdout(&table).contains("roughness"));
    let json = run_mcrl(&[
        "sql",
        "SELECT triplet_id, accel_z_std FROM triplets ORDER BY accel_z_std DESC LIMIT 10",
        "--store",
        s,
        "--format",
        "json",
    ]);
    let rows: serde_json::Value = serde_json::from_slice(&json.stdout).unwrap();
    let rows = rows.as_array().unwrap();
    assert!(!rows.is_empty() && rows.len() <= 10);
    let roughness: Vec<f64> = rows
        .iter()
        .map(|r| r["accel_z_std"].as_f64().unwrap())
        .collect();
    assert!(roughness.windows(2).all(|w| w[0] >= w[1]));
    let csv = run_mcrl(&[
        "sql",
        "SELECT log, count(*) AS n FROM frames GROUP BY log ORDER BY log",
        "--store",
        s,
        "--format",
        "csv",
    ]);
    assert_eq!(stdout(&csv).lines().count(), 4, "{}", stdout(&csv));
    let pq = scratch("sql-out").join("out.parquet");
    let o = run_mcrl(&[
        "sql",
        "SELECT * FROM logs",
        "--store",
        s,
        "--format",
        "parquet",
        "-o",
        pq.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        read_parquet_dir(pq.parent().unwrap())
            .iter()
            .map(|b| b.num_rows())
            .sum::<usize>(),
        3
    );
    let bad = run_mcrl(&["sql", "SELECT nope FROM triplets", "--store", s]);
    assert!(!bad.status.success());
    assert!(stderr(&bad).contains("nope"), "{}", stderr(&bad));
}

#[test]
fn the_json_summary_reports_counts_rates_and_drops() {
    let logs = synth_logs();
    let store = scratch("store-summary");
    let (s, out) = ingest_json(&[logs.as_path()], &store, &[]);
    assert!(out.status.success());
    for key in [
        "ingested", "skipped", "failed", "bytes", "mb_per_s", "triplets", "frames", "logs",
    ] {
        assert!(s.get(key).is_some(), "{key} missing in {s}");
    }
    let log = &s["logs"][0];
    for key in [
        "dropped_invalid_windows",
        "dropped_no_image_windows",
        "topics",
        "split",
        "frames",
        "warnings",
    ] {
        assert!(log.get(key).is_some(), "{key} missing in {log}");
    }
    assert_eq!(log["topics"].as_array().unwrap().len(), 7);
}
