//! ORFD samples as the network takes them, as OFF-Net's dataloader prepares them: RGB resized
//! to the input size in [0, 1], the label resized (nearest) to a quarter of it, and surface
//! normals from the depth resized (nearest, intrinsics scaled to match) to the input size.

use tch::{Device, Kind, Tensor};

use crate::error::SegError;
use crate::normal::surface_normals;
use crate::orfd::{read_depth, read_intrinsics, read_label, read_rgb, Sample};

/// A batch on a device.
pub struct Batch {
    /// (B, 3, H, W) float in [0, 1].
    pub rgb: Tensor,
    /// (B, 3, H, W) unit normals (zero where depth is missing), when asked for.
    pub normal: Option<Tensor>,
    /// (B, H/4, W/4) int64: 1 traversable, 0 not.
    pub label: Tensor,
}

/// Nearest-neighbour resampling of a row-major `sw`×`sh` grid to `tw`×`th` (OpenCV's
/// INTER_NEAREST: source index ⌊t · s / t_size⌋).
pub fn resize_nearest<T: Copy>(src: &[T], sw: usize, sh: usize, tw: usize, th: usize) -> Vec<T> {
    let mut out = Vec::with_capacity(tw * th);
    for y in 0..th {
        let sy = (y * sh / th).min(sh - 1);
        for x in 0..tw {
            let sx = (x * sw / tw).min(sw - 1);
            out.push(src[sy * sw + sx]);
        }
    }
    out
}

fn rgb_tensor(sample: &Sample, width: i64, height: i64) -> Result<Tensor, SegError> {
    let img = read_rgb(&sample.image)?;
    let img = if img.dimensions() == (width as u32, height as u32) {
        img
    } else {
        image::imageops::resize(
            &img,
            width as u32,
            height as u32,
            image::imageops::FilterType::Triangle,
        )
    };
    Ok(Tensor::from_slice(img.as_raw())
        .view([height, width, 3])
        .permute([2, 0, 1])
        .to_kind(Kind::Float)
        / 255.0)
}

fn normal_tensor(sample: &Sample, width: i64, height: i64) -> Result<Tensor, SegError> {
    let (depth_file, calib_file) = sample.depth.as_ref().ok_or_else(|| {
        SegError::Input(format!(
            "{} has no dense_depth/ and calib/ files, so it has no surface normals (train with --normal off)",
            sample.image.display()
        ))
    })?;
    let (dw, dh, depth) = read_depth(depth_file)?;
    let mut k = read_intrinsics(calib_file)?;
    let (tw, th) = (width as usize, height as usize);
    let depth = resize_nearest(&depth, dw as usize, dh as usize, tw, th);
    let (sx, sy) = (width as f64 / dw as f64, height as f64 / dh as f64);
    k[0] *= sx;
    k[2] *= sx;
    k[4] *= sy;
    k[5] *= sy;
    let n = surface_normals(&depth, tw, th, &k);
    Ok(Tensor::from_slice(&n).view([3, height, width]))
}

fn label_tensor(sample: &Sample, width: i64, height: i64) -> Result<Tensor, SegError> {
    let (lw, lh, label) = read_label(&sample.label)?;
    let (tw, th) = ((width / 4) as usize, (height / 4) as usize);
    let small: Vec<i64> = resize_nearest(&label, lw as usize, lh as usize, tw, th)
        .into_iter()
        .map(i64::from)
        .collect();
    Ok(Tensor::from_slice(&small).view([th as i64, tw as i64]))
}

/// Reads `samples` into one batch of `width`×`height` inputs on `device`.
pub fn load_batch(
    samples: &[&Sample],
    width: i64,
    height: i64,
    with_normal: bool,
    device: Device,
) -> Result<Batch, SegError> {
    let mut rgb = Vec::with_capacity(samples.len());
    let mut normal = Vec::new();
    let mut label = Vec::with_capacity(samples.len());
    for s in samples {
        rgb.push(rgb_tensor(s, width, height)?);
        label.push(label_tensor(s, width, height)?);
        if with_normal {
            normal.push(normal_tensor(s, width, height)?);
        }
    }
    Ok(Batch {
        rgb: Tensor::stack(&rgb, 0).to_device(device),
        normal: with_normal.then(|| Tensor::stack(&normal, 0).to_device(device)),
        label: Tensor::stack(&label, 0).to_device(device),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_resize_matches_opencv_indices() {
        let src: Vec<u8> = (0..8).collect(); // 4×2
        assert_eq!(resize_nearest(&src, 4, 2, 2, 1), vec![0, 2]);
        assert_eq!(
            resize_nearest(&src, 4, 2, 8, 2),
            vec![0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6, 7, 7]
        );
    }
}
