//! The web page in real headless Chromium: the loaded DOM has the k retrieved scene cells with
//! exactly one (the true pair) framed red, and a screenshot of it is not blank and shows red;
//! with a segmentation model in the store, its section shows its row and three pictures.
//! Skips, saying so, only when no Chromium is installed (`apt-get install -y chromium`).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use crate::common::*;

fn chromium() -> Option<PathBuf> {
    for name in [
        "chromium",
        "chromium-browser",
        "google-chrome",
        "google-chrome-stable",
    ] {
        let found = std::env::var_os("PATH").and_then(|paths| {
            std::env::split_paths(&paths)
                .map(|d| d.join(name))
                .find(|p| p.is_file())
        });
        if found.is_some() {
            return found;
        }
    }
    None
}

fn run_chromium(bin: &Path, profile: &Path, extra: &[String], url: &str) -> std::process::Output {
    let mut cmd = Command::new(bin);
    cmd.args([
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--disable-dev-shm-usage",
        "--hide-scrollbars",
        "--virtual-time-budget=20000",
        "--run-all-compositor-stages-before-draw",
    ])
    .arg(format!("--user-data-dir={}", profile.display()))
    .args(extra)
    .arg(url);
    let out = cmd.output().expect("run chromium");
    assert!(
        out.status.success(),
        "chromium failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// The inner HTML of the element with `id="<id>"` up to the next `<h2` (the grids are
/// followed by a heading or the script).
fn section<'a>(dom: &'a str, id: &str) -> &'a str {
    let start = dom
        .find(&format!("id=\"{id}\""))
        .unwrap_or_else(|| panic!("#{id} not in DOM"));
    let rest = &dom[start..];
    let end = rest
        .find("<h2")
        .or_else(|| rest.find("<script"))
        .unwrap_or(rest.len());
    &rest[..end]
}

/// A segmentation model folder as `mcrl segment eval` leaves it: metrics and one example.
fn write_segmentation_model(root: &Path) {
    let m = root.join("segmentation/model=seg");
    let png = |path: PathBuf, v: u8| {
        std::fs::create_dir_all(path.parent().expect("parent")).expect("mkdir");
        image::RgbImage::from_pixel(8, 4, image::Rgb([v, v, v]))
            .save(&path)
            .expect("png");
    };
    png(m.join("examples/seq/0001.png"), 90);
    png(m.join("examples/seq/0001_fillcolor.png"), 255);
    png(m.join("predictions/seq/0001.png"), 0);
    std::fs::write(
        m.join("metrics.json"),
        r#"{"accuracy":0.9,"precision":0.8,"recall":0.7,"f_score":0.75,"iou":0.6,"images":1}"#,
    )
    .expect("metrics.json");
}

#[test]
fn page_shows_the_grid_with_the_true_pair_framed_red() {
    let Some(bin) = chromium() else {
        eprintln!("SKIPPED page test: chromium is not installed (apt-get install -y chromium)");
        return;
    };
    let (dir, fx) = store();
    write_segmentation_model(dir.path());
    let srv = TestServer::start(config(dir.path()));
    let k = 6;
    let id = &fx.triplets[PER_LOG + 2].0;
    let url = format!("http://{}/?k={k}&id={id}", srv.addr);
    let profile = tempfile::tempdir().expect("profile");

    let out = run_chromium(&bin, profile.path(), &["--dump-dom".into()], &url);
    let dom = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        dom.contains("data-ready=\"1\""),
        "page did not finish: {dom}"
    );
    let seg = section(&dom, "segrows");
    assert!(seg.contains("<td>seg</td><td>90.00</td>"), "{seg}");
    let pictures = section(&dom, "segexample");
    for kind in ["image", "truth", "prediction"] {
        assert!(
            pictures.contains(&format!("/v1/segmentation/seg/examples/seq/0001/{kind}")),
            "{pictures}"
        );
    }
    assert!(
        !dom.contains("<section id=\"segmentation\" hidden"),
        "shown"
    );
    let scenes = section(&dom, "scenes");
    assert_eq!(scenes.matches("class=\"cell").count(), k, "{scenes}");
    assert_eq!(scenes.matches("<img").count(), k);
    assert_eq!(scenes.matches("cell true-pair").count(), 1, "{scenes}");
    assert!(scenes.contains(&format!("data-id=\"{id}\"")));
    let locos = section(&dom, "locos");
    assert_eq!(locos.matches("class=\"cell").count(), k);
    assert_eq!(locos.matches("cell true-pair").count(), 1);
    assert!(locos.matches("<polyline").count() >= 3 * k);
    let plot = section(&dom, "plot");
    for ch in ["accel_x", "accel_y", "accel_z"] {
        assert!(
            plot.contains(&format!("data-channel=\"{ch}\"")),
            "{ch} not plotted"
        );
    }

    let shot = profile.path().join("shot.png");
    run_chromium(
        &bin,
        profile.path(),
        &[
            format!("--screenshot={}", shot.display()),
            "--window-size=1280,1400".into(),
        ],
        &url,
    );
    if let Some(keep) = std::env::var_os("MCRL_PAGE_SHOT") {
        let _ = std::fs::copy(&shot, keep);
    }
    let img = image::open(&shot).expect("screenshot").to_rgb8();
    assert!(img.width() >= 1000 && img.height() >= 1000);
    let px: Vec<&image::Rgb<u8>> = img.pixels().collect();
    let distinct: std::collections::HashSet<[u8; 3]> = px.iter().map(|p| p.0).collect();
    assert!(
        distinct.len() > 200,
        "screenshot looks blank ({} colours)",
        distinct.len()
    );
    let red = px
        .iter()
        .filter(|p| p.0[0] > 200 && p.0[1] < 40 && p.0[2] < 40)
        .count();
    assert!(red > 500, "no red frame visible ({red} red pixels)");
    // Something image-like (the JPEG grid) is there: many mid-tone, saturated pixels.
    let coloured = px
        .iter()
        .filter(|p| {
            let (mx, mn) = (
                p.0.iter().max().copied().unwrap_or(0),
                p.0.iter().min().copied().unwrap_or(0),
            );
            mx - mn > 60
        })
        .count();
    assert!(
        coloured > 20_000,
        "no image grid visible ({coloured} coloured pixels)"
    );
    drop(srv);
    std::thread::sleep(Duration::from_millis(10));
}
