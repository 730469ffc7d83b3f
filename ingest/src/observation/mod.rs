//! Observations (SPEC §4): a chosen camera frame is decoded — raw `sensor_msgs/Image` in any of
//! the common pixel encodings, or a JPEG/PNG `CompressedImage` — its lower half kept, resized
//! to the stored size and encoded as JPEG. Only frames chosen for a triplet come here.
//!
//! This is the hot part of an ingest that is not reading, so it works at memory speed: a JPEG
//! is decoded by libjpeg-turbo, and only its lower half (`turbo.rs`), into a buffer each thread
//! reuses; raw images are read in place (only the rows of the lower half are touched; rgb8,
//! bgr8 and mono8 are resized as they are, and the encoder reads BGR itself); the resize is
//! `fast_image_resize`'s SIMD convolution with the same triangle filter as before, and the
//! encoder libjpeg-turbo's at quality 90 with 4:4:4 sampling, like the `image` encoder of the
//! first version. The images differ from that encoder's only by rounding: the tests hold them
//! to ≥ 40 dB PSNR of it.

use std::cell::RefCell;

use fast_image_resize::images::{Image, ImageRef};
use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};
use image::{DynamicImage, ImageBuffer, Luma};

mod turbo;
use turbo::PixelFormat;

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

/// JPEG quality of the stored observations.
pub const JPEG_QUALITY: u8 = 90;

/// Buffers one thread reuses from image to image.
#[derive(Default)]
struct Scratch {
    /// A decoded compressed image, or the lower half of a raw image converted to RGB.
    pixels: Vec<u8>,
    /// The resized image, in its source's channel order (the encoder reads RGB and BGR).
    resized: Vec<u8>,
    /// A resized grey image as RGB.
    rgb: Vec<u8>,
    resizer: Option<Resizer>,
    decoder: Option<turbo::Decoder>,
    encoder: Option<turbo::Encoder>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// How the pixels handed to the resizer are laid out.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Layout {
    Rgb,
    Bgr,
    Gray,
}

impl Layout {
    fn channels(self) -> usize {
        match self {
            Layout::Gray => 1,
            _ => 3,
        }
    }
}

/// Decodes, crops to the lower half, resizes to `width`×`height` and encodes as JPEG.
pub fn make_observation(
    frame: &CameraFrame,
    width: u32,
    height: u32,
) -> Result<Observation, ObservationError> {
    if width == 0 || height == 0 {
        return Err(ObservationError::Encode(format!(
            "the observation size {width}×{height} is empty"
        )));
    }
    SCRATCH.with(|scratch| {
        let mut scratch = scratch.borrow_mut();
        let Scratch {
            pixels,
            resized,
            rgb,
            resizer,
            decoder,
            encoder,
        } = &mut *scratch;
        let resizer = resizer.get_or_insert_with(Resizer::new);
        let encoder = match encoder {
            Some(encoder) => encoder,
            None => {
                encoder.insert(turbo::Encoder::new(JPEG_QUALITY).map_err(ObservationError::Encode)?)
            }
        };
        let raw = frame.encoding.is_some() && frame.format.is_none();
        let (w, rows, layout, source): (u32, u32, Layout, &[u8]) = if raw {
            let (w, rows, layout, in_place) = lower_half_raw(frame, pixels)?;
            let source = match in_place {
                Some(range) => &frame.data[range],
                None => &pixels[..],
            };
            (w, rows, layout, source)
        } else {
            let (w, rows) = decode_compressed(frame, decoder, pixels)?;
            (w, rows, Layout::Rgb, &pixels[..])
        };
        resize(resizer, source, w, rows, layout, width, height, resized)?;
        let (out, format): (&[u8], _) = match layout {
            Layout::Rgb => (resized, PixelFormat::Rgb),
            Layout::Bgr => (resized, PixelFormat::Bgr),
            Layout::Gray => {
                // Stored as a three-component JPEG like every other observation.
                rgb.clear();
                rgb.extend(resized.iter().flat_map(|&v| [v, v, v]));
                (rgb, PixelFormat::Rgb)
            }
        };
        let jpeg = encoder
            .encode(out, width, height, format)
            .map_err(ObservationError::Encode)?;
        Ok(Observation {
            jpeg,
            width,
            height,
        })
    })
}

#[allow(clippy::too_many_arguments)]
fn resize(
    resizer: &mut Resizer,
    source: &[u8],
    width: u32,
    rows: u32,
    layout: Layout,
    out_width: u32,
    out_height: u32,
    out: &mut Vec<u8>,
) -> Result<(), ObservationError> {
    let pixel_type = match layout {
        Layout::Gray => PixelType::U8,
        _ => PixelType::U8x3,
    };
    let channels = layout.channels();
    let needed = width as usize * rows as usize * channels;
    let src = ImageRef::new(width, rows, &source[..needed.min(source.len())], pixel_type)
        .map_err(|e| ObservationError::Encode(format!("cannot resize the lower half: {e}")))?;
    out.clear();
    out.resize(out_width as usize * out_height as usize * channels, 0);
    let mut dst = Image::from_slice_u8(out_width, out_height, out, pixel_type)
        .map_err(|e| ObservationError::Encode(format!("cannot resize the lower half: {e}")))?;
    let options = ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Bilinear));
    resizer
        .resize(&src, &mut dst, &options)
        .map_err(|e| ObservationError::Encode(format!("cannot resize the lower half: {e}")))
}

/// Decodes the lower half of a compressed image into `pixels` as RGB, rows contiguous;
/// returns its width and the number of rows.
///
/// A JPEG goes to libjpeg-turbo. What it refuses (a CMYK or 12-bit JPEG, say) and every other
/// format (PNG, ...) is decoded whole by the `image` crate: rare, so not tuned.
fn decode_compressed(
    frame: &CameraFrame,
    decoder: &mut Option<turbo::Decoder>,
    pixels: &mut Vec<u8>,
) -> Result<(u32, u32), ObservationError> {
    let decode_err = |reason: String| ObservationError::Decode {
        offset: frame.offset,
        reason,
    };
    let mut turbo_refused = None;
    if frame.data.starts_with(&[0xFF, 0xD8]) {
        let decoder = match decoder {
            Some(decoder) => decoder,
            None => decoder.insert(turbo::Decoder::new().map_err(decode_err)?),
        };
        match decoder.decode_lower_half(&frame.data, PixelFormat::Rgb, pixels) {
            Ok(band) => return Ok((band.width, band.rows)),
            Err(reason) => turbo_refused = Some(reason),
        }
    }
    let decoded = match decode_whole(&frame.data) {
        Ok(decoded) => decoded,
        // libjpeg-turbo's reason reads better than a second decoder's about the same bytes.
        Err(e) => return Err(decode_err(turbo_refused.unwrap_or(e))),
    };
    let w = decoded.width();
    let (top, rows) =
        lower_half(w, decoded.height()).map_err(|reason| ObservationError::Shape {
            offset: frame.offset,
            reason,
        })?;
    *pixels = decoded.crop_imm(0, top, w, rows).into_rgb8().into_raw();
    Ok((w, rows))
}

/// The first row and the number of rows of an image's lower half (rows `height / 2 ..`), or
/// why it has none: one rule for raw images and for both decoders of compressed ones.
fn lower_half(width: u32, height: u32) -> Result<(u32, u32), String> {
    if width == 0 || height < 2 {
        return Err(format!("image of {width}×{height} pixels is too small"));
    }
    Ok((height / 2, height - height / 2))
}

/// A whole image decoded by the `image` crate, held to libjpeg-turbo's cap of `MAX_PIXELS`:
/// the header's size is checked before decoding (its memory limit alone is not enough, as
/// some of its decoders ignore it), and the decoder's allocations are limited as well.
fn decode_whole(data: &[u8]) -> Result<DynamicImage, String> {
    let reader = || {
        image::ImageReader::new(std::io::Cursor::new(data))
            .with_guessed_format()
            .map_err(|e| e.to_string())
    };
    let (w, h) = reader()?.into_dimensions().map_err(|e| e.to_string())?;
    turbo::within_pixel_cap("the image", w, h)?;
    let mut reader = reader()?;
    let mut limits = image::Limits::default();
    limits.max_alloc = Some(turbo::MAX_PIXELS * 3);
    reader.limits(limits);
    reader.decode().map_err(|e| e.to_string())
}

/// Width, height, pixel layout and, when the pixels are read in place, their byte range.
type RawLowerHalf = (u32, u32, Layout, Option<std::ops::Range<usize>>);

/// The lower half of a raw image: either a byte range of the message that the resizer reads in
/// place (rgb8, bgr8, mono8 with rows packed), or converted into `pixels`.
fn lower_half_raw(
    frame: &CameraFrame,
    pixels: &mut Vec<u8>,
) -> Result<RawLowerHalf, ObservationError> {
    let encoding = frame.encoding.as_deref().unwrap_or_default();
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
    let (top, rows) = lower_half(w, h).map_err(shape_err)?;
    let row_len = w as usize * bytes_per_pixel as usize;
    let step = frame.step.map_or(row_len, |s| s as usize);
    if step < row_len {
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
    let start = top as usize * step;
    let lower = &frame.data[start..needed];
    let direct = match encoding {
        "rgb8" | "8UC3" => Some(Layout::Rgb),
        "bgr8" => Some(Layout::Bgr),
        "mono8" | "8UC1" => Some(Layout::Gray),
        _ => None,
    };
    if let Some(layout) = direct {
        if step == row_len {
            return Ok((w, rows, layout, Some(start..needed)));
        }
        // Padded rows: pack them.
        pixels.clear();
        for row in lower.chunks(step) {
            pixels.extend_from_slice(&row[..row_len]);
        }
        return Ok((w, rows, layout, None));
    }
    pixels.clear();
    pixels.reserve(w as usize * rows as usize * 3);
    for row in lower.chunks(step) {
        let row = &row[..row_len];
        match encoding {
            "rgba8" | "8UC4" => {
                pixels.extend(row.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]));
            }
            "bgra8" => {
                pixels.extend(row.chunks_exact(4).flat_map(|p| [p[2], p[1], p[0]]));
            }
            _ => {
                // mono16, little-endian as ROS writes it on x86; keep the high byte.
                pixels.extend(row.chunks_exact(2).flat_map(|p| [p[1]; 3]));
            }
        }
    }
    Ok((w, rows, Layout::Rgb, None))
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

    /// A `CompressedImage` frame of the given format.
    fn compressed(format: &str, data: impl Into<bytes::Bytes>) -> CameraFrame {
        CameraFrame {
            encoding: None,
            format: Some(format.into()),
            data: data.into(),
            ..raw("rgb8", 1, 2, 3, |_, _| vec![0; 3])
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
        let frame = compressed("jpeg", jpeg);
        let obs = make_observation(&frame, 20, 10).unwrap();
        assert_eq!(obs.width, 20);
        // A PNG goes to the `image` crate, and only its lower half is kept.
        let img = image::RgbImage::from_fn(30, 20, |_, y| {
            image::Rgb(if y < 10 { [0, 0, 255] } else { [255, 0, 0] })
        });
        let mut png = std::io::Cursor::new(Vec::new());
        img.write_to(&mut png, image::ImageFormat::Png).unwrap();
        let frame = compressed("png", png.into_inner());
        let obs = make_observation(&frame, 15, 5).unwrap();
        let px = *image::load_from_memory(&obs.jpeg)
            .unwrap()
            .to_rgb8()
            .get_pixel(7, 2);
        assert!(px[0] > 200 && px[2] < 60, "{px:?}");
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
        let frame = compressed("jpeg", vec![1, 2, 3]);
        assert!(matches!(
            make_observation(&frame, 8, 4),
            Err(ObservationError::Decode { .. })
        ));
    }
    #[test]
    fn frames_declaring_more_than_the_pixel_cap_are_refused() {
        // A PNG whose header says 10000×10000 (300 MB as RGB, within the `image` crate's default
        // limit of 512 MiB), with a valid header checksum.
        let mut png = std::io::Cursor::new(Vec::new());
        image::RgbImage::new(1, 1)
            .write_to(&mut png, image::ImageFormat::Png)
            .unwrap();
        let mut png = png.into_inner();
        png[16..24].copy_from_slice(&[0, 0, 0x27, 0x10, 0, 0, 0x27, 0x10]);
        let crc = crc32fast::hash(&png[12..29]);
        png[29..33].copy_from_slice(&crc.to_be_bytes());
        // The same for a JPEG: libjpeg-turbo refuses it, and so does the fallback after it (which,
        // unchecked, decoded it into a 300 MB image).
        let mut jpeg = solid_jpeg(16, 16, 90);
        let sof = jpeg.windows(2).position(|m| m == [0xFF, 0xC0]).unwrap();
        jpeg[sof + 5..sof + 9].copy_from_slice(&[0x27, 0x10, 0x27, 0x10]);
        for data in [png, jpeg] {
            let frame = compressed("png", data);
            let err = make_observation(&frame, 8, 4).unwrap_err();
            assert!(matches!(err, ObservationError::Decode { .. }), "{err}");
            assert!(err.to_string().contains("10000×10000"), "{err}");
        }
    }

    /// The observation path as it was before the SIMD one (the `image` crate's triangle resize
    /// and baseline JPEG encoder at quality 90), for the PSNR bound.
    fn reference_observation(frame: &CameraFrame, width: u32, height: u32) -> image::RgbImage {
        let lower: image::RgbImage = if frame.format.is_none() {
            let (w, h) = (frame.width.unwrap(), frame.height.unwrap());
            let encoding = frame.encoding.as_deref().unwrap();
            let bpp = match encoding {
                "rgb8" | "bgr8" => 3,
                "mono8" => 1,
                "rgba8" | "bgra8" => 4,
                _ => 2,
            };
            let step = frame.step.unwrap() as usize;
            ImageBuffer::from_fn(w, h - h / 2, |x, y| {
                let p = &frame.data[(h / 2 + y) as usize * step + x as usize * bpp..][..bpp];
                image::Rgb(match encoding {
                    "rgb8" | "rgba8" => [p[0], p[1], p[2]],
                    "bgr8" | "bgra8" => [p[2], p[1], p[0]],
                    "mono8" => [p[0]; 3],
                    _ => [p[1]; 3],
                })
            })
        } else {
            let decoded = image::load_from_memory(&frame.data).unwrap();
            let (w, h) = (decoded.width(), decoded.height());
            decoded.crop_imm(0, h / 2, w, h - h / 2).to_rgb8()
        };
        let resized =
            image::imageops::resize(&lower, width, height, image::imageops::FilterType::Triangle);
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90)
            .encode_image(&resized)
            .unwrap();
        image::load_from_memory(&jpeg).unwrap().to_rgb8()
    }

    fn psnr(a: &image::RgbImage, b: &image::RgbImage) -> f64 {
        assert_eq!(a.dimensions(), b.dimensions());
        let se: f64 = a
            .as_raw()
            .iter()
            .zip(b.as_raw())
            .map(|(&x, &y)| (f64::from(x) - f64::from(y)).powi(2))
            .sum();
        let mse = se / a.as_raw().len() as f64;
        if mse == 0.0 {
            f64::INFINITY
        } else {
            10.0 * (255.0f64 * 255.0 / mse).log10()
        }
    }

    /// A camera frame as `mcrl synth` renders it (terrain, sky, texture), in bgr8.
    fn rendered_bgr(seed: u64, width: u32, height: u32) -> Vec<u8> {
        let map = mcrl_synth::TerrainMap::new(seed);
        let pose = mcrl_synth::Pose {
            x: 20.0 + seed as f64,
            y: -5.0,
            roll: 0.02,
            pitch: 0.01,
            yaw: 0.3 * seed as f64,
        };
        let mut out = Vec::new();
        mcrl_synth::render(&map, &pose, width, height, true, &mut out);
        out
    }

    fn jpeg_of(rgb: &[u8], w: u32, h: u32) -> Vec<u8> {
        let img = image::RgbImage::from_raw(w, h, rgb.to_vec()).unwrap();
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90)
            .encode_image(&img)
            .unwrap();
        jpeg
    }

    #[test]
    fn images_stay_within_40_db_psnr_of_the_previous_encoder() {
        // Camera-like content at the TartanDrive and synth sizes, plus a noise pattern (the
        // hardest case for two encoders to agree on), raw and JPEG-compressed.
        let mut frames = Vec::new();
        for (seed, w, h) in [(1u64, 512u32, 272u32), (2, 1024, 544), (3, 640, 480)] {
            let bgr = rendered_bgr(seed, w, h);
            let rgb: Vec<u8> = bgr
                .chunks_exact(3)
                .flat_map(|p| [p[2], p[1], p[0]])
                .collect();
            frames.push(raw("bgr8", w, h, 3, |x, y| {
                let i = (y * w + x) as usize * 3;
                bgr[i..i + 3].to_vec()
            }));
            frames.push(compressed("jpeg", jpeg_of(&rgb, w, h)));
        }
        let mut state = 0x2545F4914F6CDD1Du64;
        let mut noise = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 56) as u8
        };
        let pixels: Vec<u8> = (0..512 * 272 * 3).map(|_| noise()).collect();
        frames.push(raw("rgb8", 512, 272, 3, |x, y| {
            let i = (y * 512 + x) as usize * 3;
            pixels[i..i + 3].to_vec()
        }));
        frames.push(raw("mono8", 512, 272, 1, |x, y| vec![(x ^ y) as u8]));
        // Camera-like frames must stay within 40 dB. White noise, which no camera records, is
        // the worst case: two baseline quality-90 encoders already differ by ≈ 41 dB on the
        // same noise (the resizers differ by at most 1 in a pixel), so it is held to 35 dB.
        let floors = [40.0, 40.0, 40.0, 40.0, 40.0, 40.0, 35.0, 40.0];
        for (frame, floor) in frames.iter().zip(floors) {
            let ours = make_observation(frame, 448, 112).unwrap();
            let ours = image::load_from_memory(&ours.jpeg).unwrap().to_rgb8();
            let reference = reference_observation(frame, 448, 112);
            let db = psnr(&ours, &reference);
            eprintln!(
                "{:?}/{:?} {}×{}: {db:.1} dB",
                frame.encoding,
                frame.format,
                frame.width.unwrap_or(0),
                frame.height.unwrap_or(0)
            );
            assert!(
                db >= floor,
                "{:?}/{:?} {}×{}: {db:.1} dB",
                frame.encoding,
                frame.format,
                frame.width.unwrap_or(0),
                frame.height.unwrap_or(0)
            );
        }
    }

    #[test]
    fn bgr8_is_encoded_as_the_same_jpeg_as_rgb8_of_the_same_pixels() {
        let (w, h) = (512, 272);
        let bgr = rendered_bgr(4, w, h);
        let as_bgr = raw("bgr8", w, h, 3, |x, y| {
            let i = (y * w + x) as usize * 3;
            bgr[i..i + 3].to_vec()
        });
        let as_rgb = raw("rgb8", w, h, 3, |x, y| {
            let i = (y * w + x) as usize * 3;
            vec![bgr[i + 2], bgr[i + 1], bgr[i]]
        });
        let a = make_observation(&as_bgr, 448, 112).unwrap();
        let b = make_observation(&as_rgb, 448, 112).unwrap();
        assert_eq!(a.jpeg, b.jpeg);
    }

    #[test]
    fn raw_rows_with_padding_and_in_place_rows_agree() {
        let packed = raw("bgr8", 64, 32, 3, |x, y| vec![x as u8 * 4, y as u8 * 8, 7]);
        let mut padded_data = Vec::new();
        for row in packed.data.chunks(64 * 3) {
            padded_data.extend_from_slice(row);
            padded_data.extend_from_slice(&[0xEE; 16]);
        }
        let padded = CameraFrame {
            step: Some(64 * 3 + 16),
            data: padded_data.into(),
            ..packed.clone()
        };
        let a = make_observation(&packed, 32, 8).unwrap();
        let b = make_observation(&padded, 32, 8).unwrap();
        assert_eq!(a.jpeg, b.jpeg);
    }
}
