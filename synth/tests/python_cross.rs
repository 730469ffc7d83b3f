//! Cross-checks against the independent Python writers/readers (tests/fixtures/make_fixtures.py).
//! They need the project venv (`make test` creates it; or set MCRL_PYTHON) and fail without it,
//! saying how to make it.

use mcrl_synth::{write_log, Compression, Encoding, Format, ImageMode, SynthConfig};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn python() -> Option<PathBuf> {
    if let Ok(p) = std::env::var("MCRL_PYTHON") {
        if PathBuf::from(&p).exists() {
            return Some(PathBuf::from(p));
        }
    }
    let p = root().join(".venv/bin/python");
    let ok = p.exists()
        && Command::new(&p)
            .args(["-c", "import mcap, mcap_ros1, mcap_ros2, rosbags, numpy"])
            .status()
            .is_ok_and(|s| s.success());
    ok.then_some(p)
}

fn script() -> PathBuf {
    root().join("tests/fixtures/make_fixtures.py")
}

#[test]
fn python_fixtures_read_back_with_the_mcap_crate() {
    let py = python().expect(
        "no Python venv with the fixture dependencies: run `make test` or `make venv` first",
    );
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(py)
        .arg(script())
        .arg(dir.path())
        .args(["--seconds", "2", "--rosbag2"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let manifest: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let files = manifest["files"].as_array().unwrap();
    assert_eq!(files.len(), 4);
    for f in files.iter().filter(|f| f["format"] == "mcap") {
        let bytes = std::fs::read(f["path"].as_str().unwrap()).unwrap();
        let mut counts: BTreeMap<String, u64> = BTreeMap::new();
        let mut jpeg = None;
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            *counts.entry(m.channel.topic.clone()).or_default() += 1;
            if m.channel.topic == "/multisense/left/image_rect_color" && jpeg.is_none() {
                jpeg = Some(m.data.to_vec());
            }
        }
        for (topic, info) in manifest["topics"].as_object().unwrap() {
            assert_eq!(
                counts[topic],
                info["count"].as_u64().unwrap(),
                "{topic} in {f}"
            );
        }
        // The hand-rolled JPEG decodes to sky over ground.
        let data = jpeg.unwrap();
        let soi = data.windows(2).position(|w| w == [0xff, 0xd8]).unwrap();
        let img = image::load_from_memory(&data[soi..]).unwrap().to_rgb8();
        let sky = manifest["image"]["sky_rgb"].as_array().unwrap();
        let ground = manifest["image"]["ground_rgb"].as_array().unwrap();
        let near = |p: &image::Rgb<u8>, want: &Vec<serde_json::Value>| {
            p.0.iter()
                .zip(want)
                .all(|(a, b)| (*a as i64 - b.as_i64().unwrap()).abs() <= 3)
        };
        assert!(near(img.get_pixel(3, 2), sky), "{:?}", img.get_pixel(3, 2));
        assert!(near(img.get_pixel(3, img.height() - 2), ground));
    }
}

#[test]
fn rust_logs_read_back_with_python_readers() {
    let py = python().expect(
        "no Python venv with the fixture dependencies: run `make test` or `make venv` first",
    );
    let dir = tempfile::tempdir().unwrap();
    let base = SynthConfig {
        seconds: 3.0,
        width: 64,
        height: 34,
        ..SynthConfig::default()
    };
    let cases = [
        (
            "a.bag",
            Format::Bag,
            Encoding::Ros1,
            ImageMode::Jpeg,
            Compression::Bz2,
        ),
        (
            "b.bag",
            Format::Bag,
            Encoding::Ros1,
            ImageMode::Raw,
            Compression::Lz4,
        ),
        (
            "c.bag",
            Format::Bag,
            Encoding::Ros1,
            ImageMode::Jpeg,
            Compression::None,
        ),
        (
            "d.mcap",
            Format::Mcap,
            Encoding::Ros1,
            ImageMode::Raw,
            Compression::Zstd,
        ),
        (
            "e.mcap",
            Format::Mcap,
            Encoding::Cdr,
            ImageMode::Jpeg,
            Compression::Lz4,
        ),
    ];
    let mut paths = Vec::new();
    for (name, format, encoding, image, compression) in cases {
        let cfg = SynthConfig {
            format,
            encoding,
            image,
            compression,
            ..base.clone()
        };
        write_log(&dir.path().join(name), &cfg, 0).unwrap();
        paths.push(dir.path().join(name));
    }
    let out = Command::new(py)
        .arg(script())
        .arg("--check")
        .args(&paths)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for (res, path) in got.as_array().unwrap().iter().zip(&paths) {
        let bytes = std::fs::read(path).unwrap();
        let topics = res["topics"].as_object().unwrap();
        assert_eq!(topics.len(), 7, "{path:?}");
        let total: u64 = topics.values().map(|t| t["count"].as_u64().unwrap()).sum();
        if path.extension().unwrap() == "mcap" {
            let n = mcap::MessageStream::new(&bytes).unwrap().count() as u64;
            assert_eq!(total, n);
        } else {
            // The md5sums rosbags reads back are the ones rosbags computes for these texts.
            assert_eq!(
                topics["/controls"]["md5sum"],
                "45e8f133283cdf2c78cc6a9000b580b9"
            );
            assert_eq!(
                topics["/shock_pos"]["md5sum"],
                "a2c91f746e5d8bec139c834f92ac7468"
            );
        }
        assert!(
            topics["/multisense/imu/imu_data"]["first_stamp_ns"]
                .as_u64()
                .unwrap()
                > 1_600_000_000_000_000_000
        );
    }
}
