//! A synthetic freespace-segmentation dataset in ORFD's layout (the paper's Task 3 data, which
//! cannot be downloaded here), rendered from the terrain map of [`crate::terrain`]:
//!
//! ```text
//! <dir>/training|validation|testing/<sequence>/image_data/<name>.png        RGB
//!                                             /gt_image/<name>_fillcolor.png   traversable white, else black
//!                                             /dense_depth/<name>.png          16-bit, metres × 256
//!                                             /calib/<name>.txt                `cam_K: fx 0 cx 0 fy cy 0 0 1`
//! ```
//!
//! This is what OFF-Net's `ORFD_dataset.py` reads (blue > 200 is traversable, depth / 256 is
//! metres, `cam_K` is the intrinsic matrix). Each sequence is one terrain map seen from a few
//! poses along a drive; sequences, not images, are split into training/validation/testing, so
//! no test image shares a map with a training image.
//!
//! The mask is exact: a ground pixel is traversable when its terrain class is ([`traversable`]);
//! sky and tree line never are. Rocks and a look-alike of dirt are not traversable: the
//! "soft mud" renders with packed dirt's mean colour but a rippled, high-contrast texture, so a
//! model must read texture, not colour, to tell the two apart.

use std::path::{Path, PathBuf};

use image::{ImageBuffer, Luma, Rgb};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::terrain::{vnoise, CellCache, Terrain, TerrainMap};
use crate::SynthError;

/// Camera height above the ground (m), as on the ORFD vehicle's roof.
const CAMERA_HEIGHT: f64 = 1.6;
/// Horizontal field of view (rad).
const HFOV: f64 = 75.0 * std::f64::consts::PI / 180.0;
/// Packed dirt's mean colour, which the look-alike mud shares.
const DIRT_MEAN: [f32; 3] = [152.0, 117.0, 80.0];
/// Depth beyond this many metres is not measured (written as 0, as missing lidar returns are).
const MAX_DEPTH_M: f64 = 250.0;
/// Terrain patches are this many times smaller than in the drive logs, so that one image
/// shows several classes.
const MAP_SCALE: f64 = 6.0;

/// What to write.
#[derive(Debug, Clone)]
pub struct OrfdConfig {
    /// Images over the three splits.
    pub images: usize,
    pub width: u32,
    pub height: u32,
    /// Images per sequence (one terrain map each).
    pub images_per_sequence: usize,
    pub seed: u64,
}

impl Default for OrfdConfig {
    fn default() -> Self {
        Self {
            images: 300,
            width: 640,
            height: 360,
            images_per_sequence: 10,
            seed: 0,
        }
    }
}

/// What was written.
#[derive(Debug, Clone, Default)]
pub struct OrfdReport {
    /// Images per split: training, validation, testing.
    pub images: [usize; 3],
    pub sequences: usize,
    /// Fraction of all pixels that are traversable.
    pub traversable_fraction: f64,
}

/// ORFD's split folders, in order.
pub const SPLITS: [&str; 3] = ["training", "validation", "testing"];

/// Whether a vehicle may drive on terrain `t` (the mask's white pixels).
pub fn traversable(t: Terrain) -> bool {
    !matches!(t, Terrain::Rocks | Terrain::Mud)
}

/// The colour of terrain `t` in this dataset: the drive logs' colours, except mud, which looks
/// like packed dirt on average (see the module doc).
fn ground_colour(map: &TerrainMap, seed: u64, t: Terrain, x: f64, y: f64, dist: f64) -> [f32; 3] {
    if t != Terrain::Mud {
        return map.colour(t, x, y, dist);
    }
    let fine = (1.0 / (1.0 + dist / 12.0)) as f32;
    // Tyre ruts and ripples across the direction of travel: strong, narrow, zero-mean.
    let ripple = vnoise(seed ^ 0x3d, x * 9.0, y * 1.5) as f32 - 0.5;
    let sheen = vnoise(seed ^ 0x3e, x * 2.0, y * 2.0) as f32 - 0.5;
    let k = 1.0 + (0.9 * ripple + 0.3 * sheen) * fine;
    [DIRT_MEAN[0] * k, DIRT_MEAN[1] * k, DIRT_MEAN[2] * k]
}

/// A camera pose: position on the ground plane, heading, downward tilt and roll (rad).
#[derive(Debug, Clone, Copy)]
struct View {
    x: f64,
    y: f64,
    yaw: f64,
    tilt: f64,
    roll: f64,
}

/// One rendered image with its exact labels.
struct Frame {
    rgb: Vec<u8>,
    traversable: Vec<bool>,
    /// Optical-axis depth in metres, 0 where nothing is measured.
    depth: Vec<f32>,
}

/// World direction of the ray through pixel (u, v): body axes x forward, y left, z up.
fn ray(view: &View, f: f64, cx: f64, cy: f64, u: f64, v: f64) -> [f64; 3] {
    let d = [f, -(u - cx), -(v - cy)];
    let (sr, cr) = view.roll.sin_cos();
    let d = [d[0], cr * d[1] - sr * d[2], sr * d[1] + cr * d[2]];
    let (st, ct) = view.tilt.sin_cos();
    let d = [ct * d[0] + st * d[2], d[1], -st * d[0] + ct * d[2]];
    let (sy, cy_) = view.yaw.sin_cos();
    [cy_ * d[0] - sy * d[1], sy * d[0] + cy_ * d[1], d[2]]
}

/// Sky and tree line above the horizon (never traversable).
fn sky_colour(seed: u64, dir: [f64; 3]) -> [f32; 3] {
    let horiz = (dir[0] * dir[0] + dir[1] * dir[1]).sqrt().max(1e-9);
    let elev = dir[2] / horiz;
    let (hx, hy) = (dir[0] / horiz, dir[1] / horiz);
    let tree = 0.02 + 0.05 * vnoise(seed ^ 0x7e, hx * 9.0 + 5.0, hy * 9.0 + 5.0);
    if elev < tree {
        let n = vnoise(seed ^ 0x7f, hx * 70.0, hy * 70.0 + elev * 140.0) as f32;
        [38.0 + 28.0 * n, 60.0 + 34.0 * n, 36.0 + 16.0 * n]
    } else {
        let e = elev.min(1.0) as f32;
        [200.0 - 90.0 * e, 215.0 - 65.0 * e, 235.0 - 25.0 * e]
    }
}

fn render(map: &TerrainMap, seed: u64, view: &View, width: u32, height: u32) -> Frame {
    let (w, h) = (width as usize, height as usize);
    let f = (w as f64 / 2.0) / (HFOV / 2.0).tan();
    let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
    let rows: Vec<(Vec<u8>, Vec<bool>, Vec<f32>)> = (0..h)
        .into_par_iter()
        .map(|v| {
            let mut cache = CellCache::default();
            let mut rgb = Vec::with_capacity(w * 3);
            let mut trav = Vec::with_capacity(w);
            let mut depth = Vec::with_capacity(w);
            for u in 0..w {
                let d = ray(view, f, cx, cy, u as f64 + 0.5, v as f64 + 0.5);
                let (c, t, z) = if d[2] < -1e-6 {
                    let t = CAMERA_HEIGHT / -d[2];
                    let (gx, gy) = (view.x + t * d[0], view.y + t * d[1]);
                    let dist = t * (d[0] * d[0] + d[1] * d[1]).sqrt();
                    let class = map.class_at_cached(gx * MAP_SCALE, gy * MAP_SCALE, &mut cache);
                    let c = ground_colour(map, seed, class, gx, gy, dist);
                    let haze = (1.0 - (-dist / 90.0).exp()) as f32;
                    let c = [
                        c[0] + (190.0 - c[0]) * haze,
                        c[1] + (198.0 - c[1]) * haze,
                        c[2] + (205.0 - c[2]) * haze,
                    ];
                    // The camera frame's depth is the ray parameter times the forward component.
                    let z = t * f;
                    (
                        c,
                        traversable(class),
                        if z <= MAX_DEPTH_M { z } else { 0.0 },
                    )
                } else {
                    (sky_colour(seed, d), false, 0.0)
                };
                rgb.extend(c.map(|x| x.clamp(0.0, 255.0) as u8));
                trav.push(t);
                depth.push(z as f32);
            }
            (rgb, trav, depth)
        })
        .collect();
    let mut frame = Frame {
        rgb: Vec::with_capacity(w * h * 3),
        traversable: Vec::with_capacity(w * h),
        depth: Vec::with_capacity(w * h),
    };
    for (rgb, trav, depth) in rows {
        frame.rgb.extend(rgb);
        frame.traversable.extend(trav);
        frame.depth.extend(depth);
    }
    frame
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> SynthError + '_ {
    move |source| SynthError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn save<P: image::Pixel<Subpixel = S> + image::PixelWithColorType, S: image::Primitive>(
    img: &ImageBuffer<P, Vec<S>>,
    path: &Path,
) -> Result<(), SynthError>
where
    [S]: image::EncodableLayout,
{
    img.save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| SynthError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::other(e),
        })
}

/// Writes one image's four files into `seq_dir` under `name`.
fn write_frame(
    seq_dir: &Path,
    name: &str,
    frame: Frame,
    cfg: &OrfdConfig,
) -> Result<(), SynthError> {
    let (w, h) = (cfg.width, cfg.height);
    let too_small = || SynthError::Config(format!("{w}×{h} is not an image size"));
    let rgb = ImageBuffer::<Rgb<u8>, _>::from_raw(w, h, frame.rgb).ok_or_else(too_small)?;
    save(
        &rgb,
        &seq_dir.join("image_data").join(format!("{name}.png")),
    )?;
    let mask: Vec<u8> = frame
        .traversable
        .iter()
        .flat_map(|&t| if t { [255u8; 3] } else { [0u8; 3] })
        .collect();
    let mask = ImageBuffer::<Rgb<u8>, _>::from_raw(w, h, mask).ok_or_else(too_small)?;
    save(
        &mask,
        &seq_dir
            .join("gt_image")
            .join(format!("{name}_fillcolor.png")),
    )?;
    let depth: Vec<u16> = frame
        .depth
        .iter()
        .map(|&z| (z as f64 * 256.0).round().clamp(0.0, 65535.0) as u16)
        .collect();
    let depth = ImageBuffer::<Luma<u16>, _>::from_raw(w, h, depth).ok_or_else(too_small)?;
    save(
        &depth,
        &seq_dir.join("dense_depth").join(format!("{name}.png")),
    )?;
    let f = (w as f64 / 2.0) / (HFOV / 2.0).tan();
    let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
    let calib = format!("cam_K: {f:.6} 0.0 {cx:.6} 0.0 {f:.6} {cy:.6} 0.0 0.0 1.0 \n");
    let path = seq_dir.join("calib").join(format!("{name}.txt"));
    std::fs::write(&path, calib).map_err(io_error(&path))
}

/// The split of sequence `i` of `n`: about 70 % training, 15 % validation, 15 % testing, and
/// at least one sequence in each when there are three or more.
fn split_of(i: usize, n: usize) -> usize {
    let test = (n * 15).div_ceil(100).max(1);
    let val = (n * 15).div_ceil(100).max(1);
    if i + test >= n {
        2
    } else if i + test + val >= n {
        1
    } else {
        0
    }
}

/// Writes the dataset (see the module doc) into `dir`.
pub fn write_orfd(dir: &Path, cfg: &OrfdConfig) -> Result<OrfdReport, SynthError> {
    if cfg.images < 3 || cfg.images_per_sequence == 0 {
        return Err(SynthError::Config(format!(
            "an ORFD dataset needs at least 3 images (one per split) and 1 image per sequence, not {} and {}",
            cfg.images, cfg.images_per_sequence
        )));
    }
    if cfg.width < 16 || cfg.height < 16 {
        return Err(SynthError::Config(format!(
            "ORFD images must be at least 16×16 pixels, not {}×{}",
            cfg.width, cfg.height
        )));
    }
    let per_seq = cfg.images_per_sequence.min(cfg.images / 3).max(1);
    let sequences = cfg.images.div_ceil(per_seq);
    let mut report = OrfdReport {
        sequences,
        ..Default::default()
    };
    let mut traversable_pixels = 0usize;
    for s in 0..sequences {
        let split = split_of(s, sequences);
        let seq_name = format!("synth_{:04}", cfg.seed * 10_000 + s as u64);
        let seq_dir = dir.join(SPLITS[split]).join(&seq_name);
        for sub in ["image_data", "gt_image", "dense_depth", "calib"] {
            let d: PathBuf = seq_dir.join(sub);
            std::fs::create_dir_all(&d)
                .map_err(|source| SynthError::CreateDir { path: d, source })?;
        }
        let map_seed = cfg
            .seed
            .wrapping_mul(0x9e37_79b9)
            .wrapping_add(s as u64 + 1);
        let map = TerrainMap::new(map_seed);
        let mut rng = ChaCha8Rng::seed_from_u64(map_seed);
        let images = per_seq.min(cfg.images - s * per_seq);
        let (mut x, mut y, mut yaw) = (0.0f64, 0.0f64, rng.gen_range(0.0..std::f64::consts::TAU));
        for k in 0..images {
            // A drive: a few metres forward between frames, heading wandering.
            yaw += rng.gen_range(-0.5..0.5);
            x += 6.0 * yaw.cos();
            y += 6.0 * yaw.sin();
            let view = View {
                x,
                y,
                yaw,
                tilt: rng.gen_range(0.05..0.16),
                roll: rng.gen_range(-0.04..0.04),
            };
            let frame = render(&map, map_seed, &view, cfg.width, cfg.height);
            traversable_pixels += frame.traversable.iter().filter(|&&t| t).count();
            // ORFD names images by their millisecond timestamp.
            let name = format!(
                "{}",
                1_600_000_000_000u64 + s as u64 * 100_000 + k as u64 * 100
            );
            write_frame(&seq_dir, &name, frame, cfg)?;
            report.images[split] += 1;
        }
    }
    let total = report.images.iter().sum::<usize>() * (cfg.width * cfg.height) as usize;
    report.traversable_fraction = traversable_pixels as f64 / total.max(1) as f64;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> OrfdConfig {
        OrfdConfig {
            images: 9,
            width: 96,
            height: 48,
            images_per_sequence: 3,
            seed: 3,
        }
    }

    #[test]
    fn writes_orfd_layout_with_every_split() {
        let dir = tempfile::tempdir().expect("tempdir");
        let r = write_orfd(dir.path(), &small()).expect("write");
        assert_eq!(r.images, [3, 3, 3]);
        assert!(
            r.traversable_fraction > 0.05 && r.traversable_fraction < 0.95,
            "{r:?}"
        );
        let seq = dir.path().join("testing").join("synth_30002");
        let images: Vec<_> = std::fs::read_dir(seq.join("image_data"))
            .expect("image_data")
            .collect();
        assert_eq!(images.len(), 3);
        for entry in images {
            let path = entry.expect("entry").path();
            let stem = path
                .file_stem()
                .and_then(|s| s.to_str())
                .expect("stem")
                .to_string();
            let rgb = image::open(&path).expect("rgb").to_rgb8();
            assert_eq!(rgb.dimensions(), (96, 48));
            let gt = image::open(seq.join("gt_image").join(format!("{stem}_fillcolor.png")))
                .expect("gt")
                .to_rgb8();
            // Only white and black, and the top row (sky) is never traversable.
            assert!(gt.pixels().all(|p| p.0 == [255; 3] || p.0 == [0; 3]));
            assert!((0..96).all(|u| gt.get_pixel(u, 0).0 == [0; 3]));
            let depth = image::open(seq.join("dense_depth").join(format!("{stem}.png")))
                .expect("depth")
                .to_luma16();
            // The bottom row is ground a few metres ahead; the top row is sky (no depth).
            let near = depth.get_pixel(48, 47).0[0] as f64 / 256.0;
            assert!(near > 2.0 && near < 40.0, "{near}");
            assert_eq!(depth.get_pixel(48, 0).0[0], 0);
            let calib = std::fs::read_to_string(seq.join("calib").join(format!("{stem}.txt")))
                .expect("calib");
            assert!(calib.starts_with("cam_K: "), "{calib}");
        }
    }

    #[test]
    fn look_alike_mud_shares_dirts_mean_colour_but_not_its_texture() {
        let map = TerrainMap::new(5);
        let stats = |t: Terrain| {
            let (mut sum, mut rough, mut n) = ([0.0f64; 3], 0.0f64, 0.0f64);
            let mut prev: Option<f64> = None;
            for i in 0..4000 {
                let x = i as f64 * 0.013;
                let c = ground_colour(&map, 5, t, x, 0.37 * x, 4.0);
                for k in 0..3 {
                    sum[k] += c[k] as f64;
                }
                if let Some(p) = prev {
                    rough += (c[0] as f64 - p).abs();
                }
                prev = Some(c[0] as f64);
                n += 1.0;
            }
            (sum.map(|s| s / n), rough / (n - 1.0))
        };
        let (dirt_mean, dirt_rough) = stats(Terrain::Dirt);
        let (mud_mean, mud_rough) = stats(Terrain::Mud);
        for k in 0..3 {
            let rel = (dirt_mean[k] - mud_mean[k]).abs() / dirt_mean[k];
            assert!(
                rel < 0.1,
                "channel {k}: dirt {dirt_mean:?}, mud {mud_mean:?}"
            );
        }
        assert!(
            mud_rough > 2.0 * dirt_rough,
            "mud {mud_rough}, dirt {dirt_rough}"
        );
        assert!(traversable(Terrain::Dirt) && !traversable(Terrain::Mud));
    }
}
