//! Observations (SPEC §4): a chosen camera frame is decoded — raw `sensor_msgs/Image` in any of
//! the common pixel encodings, or a JPEG/PNG `CompressedImage` — its lower half kept, resized
//! to the stored size and encoded as JPEG. Only frames chosen for a triplet come here.

use image::{imageops::FilterType, DynamicImage, ImageBuffer, Luma, Rgb, RgbImage};

/// A camera frame as read from the log, kept undecoded until a window chooses it.
#[derive(Clone, Debug)]
pub struct CameraFrame {
    pub stamp_ns: i64,
    pub offset: u64,
    pub width: Option<u32>,
    pub height: Option<u32>,
    pub step: Option<u32>,
    /// Raw pixel encoding (`bgr8`, ...) or None for compressed images.
    pub encoding: Option<String>,
    /// Compressed format (`jpeg`, `png`, `bgr8; jpeg compressed bgr8`) or None for raw images.
    pub format: Option<String>,
    pub data: bytes::Bytes,
}

#[derive(Debug, thiserror::Error)]
pub enum ObservationError {
    #[error("camera frame at byte offset {offset}: unsupported pixel encoding {encoding:?} (supported: rgb8, bgr8, rgba8, bgra8, mono8, mono16)")]
    Encoding { offset: u64, encoding: String },
    #[error("camera frame at byte offset {offset}: {reason}")]
    Shape { offset: u64, reason: String },
    #[error("camera frame at byte offset {offset}: cannot decode the compressed image: {reason}")]
    Decode { offset: u64, reason: String },
    #[error("cannot encode the observation as JPEG: {0}")]
    Encode(String),
}

/// The stored observation.
#[derive(Debug)]
pub struct Observation {
    pub jpeg: Vec<u8>,
    pub width: u32,
    pub height: u32,
}

/// Decodes, crops to the lower half, resizes to `width`×`height` and encodes as JPEG.
pub fn make_observation(
    frame: &CameraFrame,
    width: u32,
    height: u32,
) -> Result<Observation, ObservationError> {
    let lower = match &frame.encoding {
        Some(encoding) if frame.format.is_none() => lower_half_raw(frame, encoding)?,
        _ => lower_half_compressed(frame)?,
    };
    let resized = image::imageops::resize(&lower, width, height, FilterType::Triangle);
    let mut jpeg = Vec::with_capacity((width * height) as usize / 4);
    let mut encoder = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90);
    encoder
        .encode_image(&resized)
        .map_err(|e| ObservationError::Encode(e.to_string()))?;
    Ok(Observation {
        jpeg,
        width,
        height,
    })
}

fn lower_half_compressed(frame: &CameraFrame) -> Result<RgbImage, ObservationError> {
    let decoded = image::load_from_memory(&frame.data).map_err(|e| ObservationError::Decode {
        offset: frame.offset,
        reason: e.to_string(),
    })?;
    let (w, h) = (decoded.width(), decoded.height());
    if h < 2 {
        return Err(ObservationError::Shape {
            offset: frame.offset,
            reason: format!("image of {w}×{h} pixels is too small"),
        });
    }
    Ok(decoded.crop_imm(0, h / 2, w, h - h / 2).to_rgb8())
}

fn lower_half_raw(frame: &CameraFrame, encoding: &str) -> Result<RgbImage, ObservationError> {
    let shape_err = |reason: String| ObservationError::Shape {
        offset: frame.offset,
        reason,
    };
    let (Some(w), Some(h)) = (frame.width, frame.height) else {
        return Err(shape_err("raw image without width/height".into()));
    };
    let bytes_per_pixel: u32 = match encoding {
        "rgb8" | "bgr8" | "8UC3" => 3,
        "rgba8" | "bgra8" | "8UC4" => 4,
        "mono8" | "8UC1" => 1,
        "mono16" | "16UC1" => 2,
        other => {
            return Err(ObservationError::Encoding {
                offset: frame.offset,
                encoding: other.to_string(),
            })
        }
    };
    if w == 0 || h < 2 {
        return Err(shape_err(format!("image of {w}×{h} pixels is too small")));
    }
    let step = frame.step.unwrap_or(w * bytes_per_pixel) as usize;
    if step < (w * bytes_per_pixel) as usize {
        return Err(shape_err(format!(
            "row step {step} is shorter than {w} pixels of {encoding}"
        )));
    }
    let needed = step
        .checked_mul(h as usize)
        .ok_or_else(|| shape_err("image dimensions overflow".into()))?;
    if frame.data.len() < needed {
        return Err(shape_err(format!(
            "{w}×{h} {encoding} with step {step} needs {needed} bytes, the message has {}",
            frame.data.len()
        )));
    }
    let top = h / 2;
    let rows = h - top;
    let mut out: RgbImage = ImageBuffer::new(w, rows);
    for (y, out_row) in out.rows_mut().enumerate() {
        let start = (top as usize + y) * step;
        let row = &frame.data[start..start + (w * bytes_per_pixel) as usize];
        for (x, px) in out_row.enumerate() {
            let p = &row[x * bytes_per_pixel as usize..][..bytes_per_pixel as usize];
            *px = match encoding {
                "rgb8" | "8UC3" | "rgba8" | "8UC4" => Rgb([p[0], p[1], p[2]]),
                "bgr8" | "bgra8" => Rgb([p[2], p[1], p[0]]),
                "mono8" | "8UC1" => Rgb([p[0]; 3]),
                _ => {
                    // mono16, little-endian as ROS writes it on x86; keep the high byte.
                    let v = (u16::from_le_bytes([p[0], p[1]]) >> 8) as u8;
                    Rgb([v; 3])
                }
            };
        }
    }
    Ok(out)
}

/// A grey test image of the given size (for tests and examples).
pub fn solid_jpeg(width: u32, height: u32, value: u8) -> Vec<u8> {
    let img = DynamicImage::ImageLuma8(ImageBuffer::<Luma<u8>, _>::from_pixel(
        width,
        height,
        Luma([value]),
    ));
    let mut out = std::io::Cursor::new(Vec::new());
    let _ = img.write_to(&mut out, image::ImageFormat::Jpeg);
    out.into_inner()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raw(
        encoding: &str,
        w: u32,
        h: u32,
        bpp: usize,
        fill: impl Fn(u32, u32) -> Vec<u8>,
    ) -> CameraFrame {
        let mut data = Vec::new();
        for y in 0..h {
            for x in 0..w {
                let px = fill(x, y);
                assert_eq!(px.len(), bpp);
                data.extend(px);
            }
        }
        CameraFrame {
            stamp_ns: 0,
            offset: 42,
            width: Some(w),
            height: Some(h),
            step: Some(w * bpp as u32),
            encoding: Some(encoding.into()),
            format: None,
            data: data.into(),
        }
    }

    #[test]
    fn keeps_the_lower_half_and_swaps_bgr() {
        // Top half blue, bottom half red, in bgr8.
        let frame = raw("bgr8", 64, 32, 3, |_, y| {
            if y < 16 {
                vec![255, 0, 0]
            } else {
                vec![0, 0, 255]
            }
        });
        let obs = make_observation(&frame, 32, 8).unwrap();
        let img = image::load_from_memory(&obs.jpeg).unwrap().to_rgb8();
        assert_eq!((img.width(), img.height()), (32, 8));
        let px = img.get_pixel(16, 4);
        assert!(px[0] > 200 && px[2] < 60, "{px:?}");
    }

    #[test]
    fn every_raw_encoding_and_compressed_formats_decode() {
        for (enc, bpp) in [
            ("rgb8", 3),
            ("rgba8", 4),
            ("bgra8", 4),
            ("mono8", 1),
            ("mono16", 2),
        ] {
            let frame = raw(enc, 16, 8, bpp, |_, _| vec![128; bpp]);
            assert!(make_observation(&frame, 8, 4).is_ok(), "{enc}");
        }
        let jpeg = solid_jpeg(40, 20, 200);
        let frame = CameraFrame {
            encoding: None,
            format: Some("jpeg".into()),
            data: jpeg.into(),
            ..raw("rgb8", 1, 2, 3, |_, _| vec![0; 3])
        };
        let obs = make_observation(&frame, 20, 10).unwrap();
        assert_eq!(obs.width, 20);
    }

    #[test]
    fn bad_frames_are_errors_not_panics() {
        let mut frame = raw("rgb8", 16, 8, 3, |_, _| vec![1; 3]);
        frame.data = frame.data.slice(0..100);
        assert!(make_observation(&frame, 8, 4)
            .unwrap_err()
            .to_string()
            .contains("offset 42"));
        let frame = raw("yuv422", 4, 4, 2, |_, _| vec![0; 2]);
        assert!(matches!(
            make_observation(&frame, 8, 4),
            Err(ObservationError::Encoding { .. })
        ));
        let frame = CameraFrame {
            format: Some("jpeg".into()),
            encoding: None,
            data: vec![1, 2, 3].into(),
            ..raw("rgb8", 1, 2, 3, |_, _| vec![0; 3])
        };
        assert!(matches!(
            make_observation(&frame, 8, 4),
            Err(ObservationError::Decode { .. })
        ));
    }
}
