//! Reading a dataset in ORFD's layout, as OFF-Net's `ORFD_dataset.py` does:
//! `training|validation|testing/<sequence>/image_data/<name>.png` (RGB), the label
//! `gt_image/<name>_fillcolor.png` (a pixel is traversable when its blue channel is above 200,
//! i.e. white), and where present `dense_depth/<name>.png` (16-bit, metres × 256) with
//! `calib/<name>.txt` (`cam_K: fx 0 cx 0 fy cy 0 0 1`), from which the surface normals come.

use std::path::{Path, PathBuf};

use crate::error::SegError;

/// ORFD's three splits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Split {
    Training,
    Validation,
    Testing,
}

impl Split {
    pub fn folder(self) -> &'static str {
        match self {
            Split::Training => "training",
            Split::Validation => "validation",
            Split::Testing => "testing",
        }
    }
}

/// One labelled image of the dataset.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    pub sequence: String,
    /// The image's file stem (ORFD: a millisecond timestamp).
    pub name: String,
    pub image: PathBuf,
    pub label: PathBuf,
    /// Dense depth and intrinsics, when both exist.
    pub depth: Option<(PathBuf, PathBuf)>,
}

fn sorted_entries(dir: &Path) -> Result<Vec<PathBuf>, SegError> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(SegError::read(dir))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    out.sort();
    Ok(out)
}

/// Every image of `split` under `root`, sorted by sequence then name. A split folder that does
/// not exist has no images; an image without its label is an error naming both files.
pub fn list(root: &Path, split: Split) -> Result<Vec<Sample>, SegError> {
    let split_dir = root.join(split.folder());
    if !split_dir.is_dir() {
        return Ok(Vec::new());
    }
    let mut samples = Vec::new();
    for seq_dir in sorted_entries(&split_dir)? {
        let images = seq_dir.join("image_data");
        if !images.is_dir() {
            continue;
        }
        let sequence = file_name(&seq_dir);
        for image in sorted_entries(&images)? {
            if image.extension().and_then(|e| e.to_str()) != Some("png") {
                continue;
            }
            let name = image
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or_default()
                .to_string();
            let label = seq_dir
                .join("gt_image")
                .join(format!("{name}_fillcolor.png"));
            if !label.is_file() {
                return Err(SegError::Layout {
                    path: root.to_path_buf(),
                    reason: format!("{} has no label {}", image.display(), label.display()),
                });
            }
            let depth_file = seq_dir.join("dense_depth").join(format!("{name}.png"));
            let calib_file = seq_dir.join("calib").join(format!("{name}.txt"));
            let depth =
                (depth_file.is_file() && calib_file.is_file()).then_some((depth_file, calib_file));
            samples.push(Sample {
                sequence: sequence.clone(),
                name,
                image,
                label,
                depth,
            });
        }
    }
    Ok(samples)
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn open(path: &Path) -> Result<image::DynamicImage, SegError> {
    image::open(path).map_err(|e| SegError::Read {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

/// An RGB image as (width, height, packed RGB8).
pub fn read_rgb(path: &Path) -> Result<image::RgbImage, SegError> {
    Ok(open(path)?.to_rgb8())
}

/// A label image as (width, height, traversable per pixel): blue above 200, as OFF-Net reads it.
pub fn read_label(path: &Path) -> Result<(u32, u32, Vec<bool>), SegError> {
    let img = open(path)?.to_rgb8();
    let (w, h) = img.dimensions();
    Ok((w, h, img.pixels().map(|p| p.0[2] > 200).collect()))
}

/// A dense depth image in metres (16-bit PNG / 256; 0 = not measured).
pub fn read_depth(path: &Path) -> Result<(u32, u32, Vec<f32>), SegError> {
    let img = open(path)?.to_luma16();
    let (w, h) = img.dimensions();
    Ok((w, h, img.pixels().map(|p| p.0[0] as f32 / 256.0).collect()))
}

/// The intrinsic matrix (row-major 3×3) of a calib file's `cam_K` line.
pub fn read_intrinsics(path: &Path) -> Result<[f64; 9], SegError> {
    let text = std::fs::read_to_string(path).map_err(SegError::read(path))?;
    let bad = |reason: String| SegError::Read {
        path: path.to_path_buf(),
        reason,
    };
    let line = text
        .lines()
        .find_map(|l| l.trim().strip_prefix("cam_K:"))
        .ok_or_else(|| bad("it has no `cam_K:` line".into()))?;
    let values: Vec<f64> = line
        .split_whitespace()
        .map(str::parse)
        .collect::<Result<_, _>>()
        .map_err(|e| bad(format!("`cam_K:` has a value that is not a number ({e})")))?;
    values
        .try_into()
        .map_err(|v: Vec<f64>| bad(format!("`cam_K:` has {} values, not 9", v.len())))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two sequences laid out by hand as ORFD is: one with depth and calib, one without.
    fn fixture(root: &Path) {
        for (seq, depth) in [("y0613_1242", true), ("x2021_0222", false)] {
            let d = root.join("testing").join(seq);
            for sub in ["image_data", "gt_image", "dense_depth", "calib"] {
                std::fs::create_dir_all(d.join(sub)).expect("mkdir");
            }
            for name in ["1623721491991", "1623721491895"] {
                image::RgbImage::from_pixel(4, 2, image::Rgb([10, 20, 30]))
                    .save(d.join("image_data").join(format!("{name}.png")))
                    .expect("rgb");
                // Left column white (traversable), a blue-ish 201 pixel too, the rest black.
                let mut gt = image::RgbImage::new(4, 2);
                gt.put_pixel(0, 0, image::Rgb([255, 255, 255]));
                gt.put_pixel(0, 1, image::Rgb([255, 255, 255]));
                gt.put_pixel(3, 1, image::Rgb([0, 0, 201]));
                gt.put_pixel(2, 1, image::Rgb([255, 255, 200]));
                gt.save(d.join("gt_image").join(format!("{name}_fillcolor.png")))
                    .expect("gt");
                if depth {
                    image::ImageBuffer::<image::Luma<u16>, _>::from_pixel(
                        4,
                        2,
                        image::Luma([2560]),
                    )
                    .save(d.join("dense_depth").join(format!("{name}.png")))
                    .expect("depth");
                    std::fs::write(
                        d.join("calib").join(format!("{name}.txt")),
                        "cam_K: 1487.75 0.0 625.01 0.0 1471.06 376.48 0.0 0.0 1.0 \ncam_RT: 1 0 0 0\n",
                    )
                    .expect("calib");
                }
            }
        }
    }

    #[test]
    fn reads_a_small_fixture_in_orfds_layout() {
        let dir = tempfile::tempdir().expect("tempdir");
        fixture(dir.path());
        assert!(list(dir.path(), Split::Training).expect("list").is_empty());
        let s = list(dir.path(), Split::Testing).expect("list");
        let names: Vec<(&str, &str)> = s
            .iter()
            .map(|s| (s.sequence.as_str(), s.name.as_str()))
            .collect();
        assert_eq!(
            names,
            [
                ("x2021_0222", "1623721491895"),
                ("x2021_0222", "1623721491991"),
                ("y0613_1242", "1623721491895"),
                ("y0613_1242", "1623721491991")
            ]
        );
        assert!(s[0].depth.is_none() && s[2].depth.is_some());
        let (w, h, label) = read_label(&s[2].label).expect("label");
        assert_eq!((w, h), (4, 2));
        assert_eq!(label, [true, false, false, false, true, false, false, true]);
        let (dw, dh, depth) = read_depth(&s[2].depth.as_ref().expect("depth").0).expect("depth");
        assert_eq!((dw, dh), (4, 2));
        assert!(depth.iter().all(|&z| z == 10.0));
        let k = read_intrinsics(&s[2].depth.as_ref().expect("calib").1).expect("calib");
        assert_eq!(
            (k[0], k[2], k[4], k[5], k[8]),
            (1487.75, 625.01, 1471.06, 376.48, 1.0)
        );
        assert_eq!(
            read_rgb(&s[0].image).expect("rgb").get_pixel(1, 1).0,
            [10, 20, 30]
        );
    }

    #[test]
    fn an_image_without_its_label_is_named() {
        let dir = tempfile::tempdir().expect("tempdir");
        fixture(dir.path());
        let gone = dir
            .path()
            .join("testing/y0613_1242/gt_image/1623721491895_fillcolor.png");
        std::fs::remove_file(&gone).expect("rm");
        let e = list(dir.path(), Split::Testing).expect_err("missing label");
        assert!(e.to_string().contains("1623721491895_fillcolor.png"), "{e}");
    }
}
