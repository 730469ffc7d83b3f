//! `mcrl segment eval`: Table 3 on the testing split. Each test image's logits are upsampled
//! (bilinear) to the image's own size, and the mask is compared pixel by pixel with the
//! full-resolution label; the confusion matrix is summed over every pixel of every image.
//! Each mask is written as `predictions/<sequence>/<name>.png` in gt_image's convention
//! (traversable white, else black), with the metrics in `metrics.json` beside `config.json`.
//! The first test images and their true masks are copied into `examples/`, so that the server,
//! which knows only the store, can show an image with its true and predicted mask.
//!
//! OFF-Net's `test.py` compares at the label's quarter resolution, nearest-upsampled; here
//! the label keeps its own resolution, so thin borders count as they are drawn.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use tch::nn;

use crate::data::load_batch;
use crate::error::SegError;
use crate::folder::{read_json, SegFolder};
use crate::metrics::{Confusion, Metrics};
use crate::model::{predict_masks, SegNet, SegNetConfig};
use crate::orfd::{list, read_label, Sample, Split};
use crate::train::{bools, progress_bar, StoredConfig};

#[derive(Clone, Debug)]
pub struct SegEvalConfig {
    pub data: PathBuf,
    pub store: PathBuf,
    pub model_id: String,
    pub device: String,
    pub progress: bool,
}

/// `metrics.json`: Table 3's row of the model, and of "every pixel traversable" beside it.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SegEvalReport {
    pub model_id: String,
    pub split: String,
    pub images: usize,
    pub pixels: u64,
    #[serde(flatten)]
    pub metrics: Metrics,
    pub confusion: Confusion,
    /// The same metrics for a prediction of every pixel traversable.
    pub all_traversable: Metrics,
    pub network: SegNetConfig,
    pub seconds: f64,
}

/// Loads a trained network from the store.
pub fn load_network(
    store: &Path,
    model_id: &str,
    device: tch::Device,
) -> Result<(nn::VarStore, SegNet, StoredConfig), SegError> {
    let folder = SegFolder::new(store, model_id)?;
    if !folder.weights_file().is_file() {
        return Err(SegError::NoModel {
            model_id: model_id.to_string(),
            dir: folder.dir().to_path_buf(),
        });
    }
    let stored: StoredConfig = read_json(&folder.config_file())?;
    let mut vs = nn::VarStore::new(device);
    let net = SegNet::new(&vs.root(), &stored.network);
    vs.load(folder.weights_file()).map_err(|e| SegError::Read {
        path: folder.weights_file(),
        reason: format!("it does not fit the network of config.json ({e})"),
    })?;
    Ok((vs, net, stored))
}

fn write_mask(path: &Path, width: u32, height: u32, mask: &[bool]) -> Result<(), SegError> {
    let pixels: Vec<u8> = mask
        .iter()
        .flat_map(|&t| if t { [255u8; 3] } else { [0u8; 3] })
        .collect();
    let img = image::RgbImage::from_raw(width, height, pixels).ok_or_else(|| SegError::Write {
        path: path.to_path_buf(),
        reason: format!(
            "a {width}×{height} mask needs {} pixels, not {}",
            width * height,
            mask.len()
        ),
    })?;
    img.save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| SegError::Write {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })
}

/// Predicts one test image, adds it to the confusion matrices and writes its mask.
fn predict_one(
    net: &SegNet,
    network: &SegNetConfig,
    sample: &Sample,
    staging: &Path,
    device: tch::Device,
    model: &mut Confusion,
    all: &mut Confusion,
) -> Result<(), SegError> {
    let (w, h, truth) = read_label(&sample.label)?;
    let b = load_batch(
        &[sample],
        network.input_width,
        network.input_height,
        network.use_normal,
        device,
    )?;
    let logits = net.forward_t(&b.rgb, b.normal.as_ref(), false);
    let mask = bools(&predict_masks(&logits, h as i64, w as i64));
    model.add(&truth, &mask);
    all.add(&truth, &vec![true; truth.len()]);
    let dir = staging.join(&sample.sequence);
    std::fs::create_dir_all(&dir).map_err(SegError::write(&dir))?;
    write_mask(&dir.join(format!("{}.png", sample.name)), w, h, &mask)
}

/// Copies the first [`SegFolder::EXAMPLE_COUNT`] test images and their true masks, byte for
/// byte, into a new `examples/` and publishes it.
fn publish_examples(folder: &SegFolder, test: &[Sample]) -> Result<(), SegError> {
    let staging = folder.begin_examples()?;
    for sample in test.iter().take(SegFolder::EXAMPLE_COUNT) {
        let dir = staging.join(&sample.sequence);
        std::fs::create_dir_all(&dir).map_err(SegError::write(&dir))?;
        for (from, name) in [
            (&sample.image, format!("{}.png", sample.name)),
            (&sample.label, format!("{}_fillcolor.png", sample.name)),
        ] {
            let to = dir.join(name);
            std::fs::copy(from, &to).map_err(|e| SegError::Write {
                path: to.clone(),
                reason: format!("copying {} failed: {e}", from.display()),
            })?;
        }
    }
    folder.publish_examples()
}

/// Evaluates a trained network on the testing split and writes its predictions and metrics.
pub fn evaluate(cfg: &SegEvalConfig) -> Result<SegEvalReport, SegError> {
    let started = Instant::now();
    let device = mcrl_trainer::parse_device(&cfg.device)?;
    let (_vs, net, stored) = load_network(&cfg.store, &cfg.model_id, device)?;
    let folder = SegFolder::new(&cfg.store, &cfg.model_id)?;
    let test = list(&cfg.data, Split::Testing)?;
    if test.is_empty() {
        return Err(SegError::Layout {
            path: cfg.data.clone(),
            reason: "it has no testing/<sequence>/image_data/*.png".into(),
        });
    }
    let staging = folder.begin_predictions()?;
    let _g = tch::no_grad_guard();
    let (mut model, mut all) = (Confusion::default(), Confusion::default());
    let bar = progress_bar(test.len() as u64, cfg.progress, "segment eval");
    for sample in &test {
        predict_one(
            &net,
            &stored.network,
            sample,
            &staging,
            device,
            &mut model,
            &mut all,
        )?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    folder.publish_predictions()?;
    publish_examples(&folder, &test)?;
    let report = SegEvalReport {
        model_id: cfg.model_id.clone(),
        split: Split::Testing.folder().to_string(),
        images: test.len(),
        pixels: model.pixels(),
        metrics: model.metrics(),
        confusion: model,
        all_traversable: all.metrics(),
        network: stored.network,
        seconds: started.elapsed().as_secs_f64(),
    };
    folder.write_json(SegFolder::METRICS, &report)?;
    Ok(report)
}

/// Table 3: one row per report, in percent, with "every pixel traversable" (of the first
/// report's test set) under them.
pub fn table(reports: &[SegEvalReport]) -> String {
    let mut out = format!(
        "{:<26} {:>8} {:>9} {:>8} {:>8} {:>8}\n",
        "model", "accuracy", "precision", "recall", "F-score", "IoU"
    );
    let row = |name: &str, m: &Metrics| {
        format!(
            "{:<26} {:>8.2} {:>9.2} {:>8.2} {:>8.2} {:>8.2}\n",
            name,
            100.0 * m.accuracy,
            100.0 * m.precision,
            100.0 * m.recall,
            100.0 * m.f_score,
            100.0 * m.iou
        )
    };
    for r in reports {
        out += &row(&r.model_id, &r.metrics);
    }
    if let Some(first) = reports.first() {
        out += &row("(every pixel traversable)", &first.all_traversable);
        out += &format!("{} test images, {} pixels", first.images, first.pixels);
    }
    out
}

impl std::fmt::Display for SegEvalReport {
    /// Table 3's row, in percent, with "every pixel traversable" under it.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&table(std::slice::from_ref(self)))
    }
}
