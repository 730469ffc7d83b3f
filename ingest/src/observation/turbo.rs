//! The JPEG codec of the observations: libjpeg-turbo's TurboJPEG 3 API (`turbojpeg-sys`, built
//! from the source it bundles, with its SIMD code), behind a small safe interface. Every
//! `unsafe` block of the observation path is here.
//!
//! Why libjpeg-turbo and not the pure-Rust codecs it replaced (`zune-jpeg`, `jpeg-encoder`):
//! measured on the bench's 512×272 camera frames, one core, it encodes a 448×112 observation
//! in 0.32 ms against 1.03 ms, and it can decode only the lower half of a frame (its cropping
//! region: the upper half is entropy-decoded, as it must be, but neither inverse-transformed
//! nor colour-converted) in 0.54 ms against 0.89 ms for the whole frame (README, "A seventh
//! run").

use std::ffi::CStr;

use turbojpeg_sys as tj;

/// The most pixels a compressed camera frame may declare (64 MP, e.g. 8192×8192): its header
/// decides how much memory the decoder takes, and a corrupt or hostile one must not decide it.
pub const MAX_PIXELS: u64 = 1 << 26;

/// Refuses an image whose header (`what`) declares more than `MAX_PIXELS`: for this decoder and
/// for the `image` crate's, which decodes what this one refuses.
pub(super) fn within_pixel_cap(what: &str, width: u32, height: u32) -> Result<(), String> {
    if u64::from(width) * u64::from(height) > MAX_PIXELS {
        return Err(format!(
            "{what} declares {width}×{height} pixels, more than the {MAX_PIXELS} a camera frame \
             may have"
        ));
    }
    Ok(())
}

/// Packed 8-bit pixel layouts the codec reads and writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PixelFormat {
    Rgb,
    Bgr,
}

impl PixelFormat {
    fn code(self) -> libc::c_int {
        match self {
            PixelFormat::Rgb => tj::TJPF_TJPF_RGB,
            PixelFormat::Bgr => tj::TJPF_TJPF_BGR,
        }
    }
}

/// One TurboJPEG instance (compressor or decompressor). Not `Send`: each thread keeps its own.
struct Handle(tj::tjhandle);

impl Handle {
    fn new(kind: tj::TJINIT) -> Result<Self, String> {
        // SAFETY: tj3Init has no preconditions; it returns null on failure.
        let handle = unsafe { tj::tj3Init(kind as libc::c_int) };
        if handle.is_null() {
            return Err("cannot initialise libjpeg-turbo".into());
        }
        Ok(Self(handle))
    }

    /// The message of the last error on this instance.
    fn error(&self) -> String {
        // SAFETY: the handle is valid; tj3GetErrorStr returns a NUL-terminated string that
        // lives in the instance until its next call, and it is copied at once.
        unsafe { CStr::from_ptr(tj::tj3GetErrorStr(self.0)) }
            .to_string_lossy()
            .into_owned()
    }

    /// Whether the last error was only a warning (a recoverable defect of the data).
    fn last_error_was_warning(&self) -> bool {
        // SAFETY: the handle is valid.
        unsafe { tj::tj3GetErrorCode(self.0) == tj::TJERR_TJERR_WARNING as libc::c_int }
    }

    fn set(&mut self, param: tj::TJPARAM, value: libc::c_int) -> Result<(), String> {
        // SAFETY: the handle is valid; an unknown parameter or value is an error return.
        if unsafe { tj::tj3Set(self.0, param as libc::c_int, value) } != 0 {
            return Err(self.error());
        }
        Ok(())
    }

    fn get(&self, param: tj::TJPARAM) -> libc::c_int {
        // SAFETY: the handle is valid; an unknown parameter returns -1.
        unsafe { tj::tj3Get(self.0, param as libc::c_int) }
    }
}

impl Drop for Handle {
    fn drop(&mut self) {
        // SAFETY: the handle came from tj3Init and is destroyed once.
        unsafe { tj::tj3Destroy(self.0) }
    }
}

/// The size of a decoded band.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Band {
    /// Width of the whole image.
    pub width: u32,
    /// Height of the whole image.
    pub height: u32,
    /// Rows decoded: the lower `rows` rows of the image.
    pub rows: u32,
}

/// A JPEG decoder that decodes the lower half of an image.
pub struct Decoder(Handle);

impl Decoder {
    pub fn new() -> Result<Self, String> {
        Ok(Self(Handle::new(tj::TJINIT_TJINIT_DECOMPRESS)?))
    }

    /// Decodes rows `height / 2 ..` of `jpeg` into `out` as packed pixels of `format`, rows
    /// contiguous. A recoverable defect (data cut short, a bad restart marker) still yields an
    /// image, as it did with the decoder before; anything else is an error with libjpeg-turbo's
    /// message.
    pub fn decode_lower_half(
        &mut self,
        jpeg: &[u8],
        format: PixelFormat,
        out: &mut Vec<u8>,
    ) -> Result<Band, String> {
        self.decode_rows(jpeg, format, out, |height| height / 2)
    }

    /// Decodes rows `first_row(height) ..` of `jpeg` into `out`.
    fn decode_rows(
        &mut self,
        jpeg: &[u8],
        format: PixelFormat,
        out: &mut Vec<u8>,
        first_row: impl FnOnce(u32) -> u32,
    ) -> Result<Band, String> {
        let handle = &mut self.0;
        // SAFETY: the pointer and length describe `jpeg`, which outlives the call.
        if unsafe { tj::tj3DecompressHeader(handle.0, jpeg.as_ptr(), jpeg.len() as tj::size_t) }
            != 0
        {
            return Err(handle.error());
        }
        let width = handle.get(tj::TJPARAM_TJPARAM_JPEGWIDTH);
        let height = handle.get(tj::TJPARAM_TJPARAM_JPEGHEIGHT);
        let (Ok(width), Ok(height)) = (u32::try_from(width), u32::try_from(height)) else {
            return Err(format!("the JPEG declares a {width}×{height} image"));
        };
        super::lower_half(width, height)?;
        within_pixel_cap("the JPEG", width, height)?;
        let top = first_row(height).min(height - 1);
        let rows = height - top;
        let pitch = width as usize * 3;
        // A lossless JPEG cannot be cropped: it is decoded whole and its upper half dropped.
        let lossless = handle.get(tj::TJPARAM_TJPARAM_LOSSLESS) == 1;
        let region = if lossless {
            tj::tjregion {
                x: 0,
                y: 0,
                w: 0,
                h: 0,
            }
        } else {
            tj::tjregion {
                x: 0,
                y: top as libc::c_int,
                w: width as libc::c_int,
                h: rows as libc::c_int,
            }
        };
        // SAFETY: the handle is valid and its header was just read, as cropping requires.
        if unsafe { tj::tj3SetCroppingRegion(handle.0, region) } != 0 {
            return Err(handle.error());
        }
        let decoded_rows = if lossless { height } else { rows };
        out.clear();
        out.resize(pitch * decoded_rows as usize, 0);
        // SAFETY: `out` holds `pitch` × `decoded_rows` bytes, exactly what the cropped (or, for
        // a lossless image, the whole) decode writes at this pitch; `jpeg` outlives the call.
        let status = unsafe {
            tj::tj3Decompress8(
                handle.0,
                jpeg.as_ptr(),
                jpeg.len() as tj::size_t,
                out.as_mut_ptr(),
                pitch as libc::c_int,
                format.code(),
            )
        };
        if status != 0 && !handle.last_error_was_warning() {
            return Err(handle.error());
        }
        if lossless {
            out.drain(..pitch * top as usize);
        }
        Ok(Band {
            width,
            height,
            rows,
        })
    }
}

/// A baseline JPEG encoder at a fixed quality with 4:4:4 sampling.
pub struct Encoder {
    handle: Handle,
    /// libjpeg-turbo's worst-case output size for the last image size, reused.
    buffer: Vec<u8>,
}

impl Encoder {
    pub fn new(quality: u8) -> Result<Self, String> {
        let mut handle = Handle::new(tj::TJINIT_TJINIT_COMPRESS)?;
        handle.set(tj::TJPARAM_TJPARAM_QUALITY, libc::c_int::from(quality))?;
        handle.set(
            tj::TJPARAM_TJPARAM_SUBSAMP,
            tj::TJSAMP_TJSAMP_444 as libc::c_int,
        )?;
        // The output goes into `buffer`, sized for the worst case; libjpeg-turbo must not
        // reallocate it behind Rust's back.
        handle.set(tj::TJPARAM_TJPARAM_NOREALLOC, 1)?;
        Ok(Self {
            handle,
            buffer: Vec::new(),
        })
    }

    /// Encodes `width`×`height` packed pixels of `format` (rows contiguous).
    pub fn encode(
        &mut self,
        pixels: &[u8],
        width: u32,
        height: u32,
        format: PixelFormat,
    ) -> Result<Vec<u8>, String> {
        let (Ok(w), Ok(h)) = (libc::c_int::try_from(width), libc::c_int::try_from(height)) else {
            return Err(format!("{width}×{height} is larger than a JPEG can hold"));
        };
        if w == 0 || h == 0 || w > 65_535 || h > 65_535 {
            return Err(format!("a JPEG cannot be {width}×{height}"));
        }
        let needed = width as usize * height as usize * 3;
        if pixels.len() < needed {
            return Err(format!(
                "{width}×{height} pixels need {needed} bytes, {} given",
                pixels.len()
            ));
        }
        // SAFETY: a pure size computation; 0 means the arguments were refused.
        let capacity =
            unsafe { tj::tj3JPEGBufSize(w, h, tj::TJSAMP_TJSAMP_444 as libc::c_int) } as usize;
        if capacity == 0 {
            return Err(self.handle.error());
        }
        if self.buffer.len() < capacity {
            self.buffer.resize(capacity, 0);
        }
        let mut destination = self.buffer.as_mut_ptr();
        let mut size = self.buffer.len() as tj::size_t;
        // SAFETY: `pixels` holds `height` rows of `width` pixels at pitch width × 3 (checked
        // above); `destination` points at `size` writable bytes, at least the worst case for
        // this size, and NOREALLOC keeps libjpeg-turbo from replacing it.
        let status = unsafe {
            tj::tj3Compress8(
                self.handle.0,
                pixels.as_ptr(),
                w,
                0,
                h,
                format.code(),
                &mut destination,
                &mut size,
            )
        };
        if status != 0 {
            return Err(self.handle.error());
        }
        let size = (size as usize).min(self.buffer.len());
        Ok(self.buffer[..size].to_vec())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(width: u32, height: u32) -> Vec<u8> {
        (0..height)
            .flat_map(|y| (0..width).flat_map(move |x| [x as u8, y as u8, (x ^ y) as u8]))
            .collect()
    }

    fn gradient_jpeg(width: u32, height: u32) -> Vec<u8> {
        Encoder::new(90)
            .unwrap()
            .encode(&gradient(width, height), width, height, PixelFormat::Rgb)
            .unwrap()
    }

    #[test]
    fn the_lower_half_decodes_as_the_rows_of_the_whole_image() {
        let (w, h) = (96, 61);
        let jpeg = gradient_jpeg(w, h);
        let mut decoder = Decoder::new().unwrap();
        let mut whole = Vec::new();
        let all = decoder
            .decode_rows(&jpeg, PixelFormat::Rgb, &mut whole, |_| 0)
            .unwrap();
        assert_eq!(all.rows, h);
        let mut lower = Vec::new();
        let band = decoder
            .decode_lower_half(&jpeg, PixelFormat::Rgb, &mut lower)
            .unwrap();
        assert_eq!(
            band,
            Band {
                width: w,
                height: h,
                rows: 31
            }
        );
        // The cropped decode skips the upper rows' inverse transform, not their data: the rows
        // it yields are those of the whole image, exactly, at a row that is not a block edge.
        assert_eq!(lower, whole[30 * 96 * 3..]);
        // Another decoder (zune-jpeg, in the `image` crate) agrees but for IDCT rounding.
        let other = image::load_from_memory(&jpeg).unwrap().to_rgb8();
        let worst = whole
            .iter()
            .zip(other.as_raw())
            .map(|(&a, &b)| a.abs_diff(b))
            .max()
            .unwrap();
        assert!(worst <= 4, "differs by {worst}");
    }

    #[test]
    fn bgr_output_is_rgb_with_its_channels_swapped() {
        let (w, h) = (40, 24);
        let jpeg = gradient_jpeg(w, h);
        let mut decoder = Decoder::new().unwrap();
        let (mut rgb, mut bgr) = (Vec::new(), Vec::new());
        decoder
            .decode_lower_half(&jpeg, PixelFormat::Rgb, &mut rgb)
            .unwrap();
        decoder
            .decode_lower_half(&jpeg, PixelFormat::Bgr, &mut bgr)
            .unwrap();
        let swapped: Vec<u8> = bgr.chunks(3).flat_map(|p| [p[2], p[1], p[0]]).collect();
        assert_eq!(rgb, swapped);
    }

    #[test]
    fn corrupt_and_oversized_jpegs_are_errors() {
        let mut decoder = Decoder::new().unwrap();
        let mut out = Vec::new();
        let err = decoder
            .decode_lower_half(&[0xFF, 0xD8, 1, 2, 3], PixelFormat::Rgb, &mut out)
            .unwrap_err();
        assert!(!err.is_empty());
        // A header that declares 60000×60000 pixels is refused before anything is allocated.
        let mut jpeg = gradient_jpeg(16, 16);
        let sof = jpeg.windows(2).position(|m| m == [0xFF, 0xC0]).unwrap();
        jpeg[sof + 5..sof + 9].copy_from_slice(&[0xEA, 0x60, 0xEA, 0x60]);
        let err = decoder
            .decode_lower_half(&jpeg, PixelFormat::Rgb, &mut out)
            .unwrap_err();
        assert!(err.contains("60000×60000"), "{err}");
        assert!(out.capacity() < 1 << 20);
        // The decoder still works after the errors.
        let good = gradient_jpeg(16, 16);
        assert!(decoder
            .decode_lower_half(&good, PixelFormat::Rgb, &mut out)
            .is_ok());
    }

    #[test]
    fn a_jpeg_cut_short_still_decodes() {
        let (w, h) = (64, 64);
        let jpeg = gradient_jpeg(w, h);
        let mut out = Vec::new();
        let band = Decoder::new()
            .unwrap()
            .decode_lower_half(&jpeg[..jpeg.len() * 3 / 4], PixelFormat::Rgb, &mut out)
            .unwrap();
        assert_eq!(band.rows, 32);
        assert_eq!(out.len(), 64 * 32 * 3);
    }

    /// A JPEG of the gradient in any sampling and coding mode libjpeg-turbo writes.
    fn jpeg_with(
        width: u32,
        height: u32,
        subsampling: tj::TJSAMP,
        progressive: bool,
        arithmetic: bool,
        restart_rows: i32,
    ) -> Vec<u8> {
        let mut handle = Handle::new(tj::TJINIT_TJINIT_COMPRESS).unwrap();
        handle.set(tj::TJPARAM_TJPARAM_QUALITY, 85).unwrap();
        handle
            .set(tj::TJPARAM_TJPARAM_SUBSAMP, subsampling as libc::c_int)
            .unwrap();
        handle
            .set(tj::TJPARAM_TJPARAM_PROGRESSIVE, progressive as libc::c_int)
            .unwrap();
        handle
            .set(tj::TJPARAM_TJPARAM_ARITHMETIC, arithmetic as libc::c_int)
            .unwrap();
        handle
            .set(tj::TJPARAM_TJPARAM_RESTARTROWS, restart_rows)
            .unwrap();
        compress(&handle, &gradient(width, height), width, height)
    }

    /// `width`×`height` RGB pixels compressed by `handle` as it is set up, into a buffer
    /// libjpeg-turbo allocates (unlike [`Encoder`]'s), copied out and freed.
    fn compress(handle: &Handle, pixels: &[u8], width: u32, height: u32) -> Vec<u8> {
        assert!(pixels.len() >= width as usize * height as usize * 3);
        let mut destination: *mut u8 = std::ptr::null_mut();
        let mut size: tj::size_t = 0;
        // SAFETY: `pixels` holds `height` rows of `width` RGB pixels (asserted); the output
        // buffer is libjpeg-turbo's, read once and freed with tj3Free.
        unsafe {
            let status = tj::tj3Compress8(
                handle.0,
                pixels.as_ptr(),
                width as libc::c_int,
                0,
                height as libc::c_int,
                tj::TJPF_TJPF_RGB,
                &mut destination,
                &mut size,
            );
            assert_eq!(status, 0, "{}", handle.error());
            let jpeg = std::slice::from_raw_parts(destination, size as usize).to_vec();
            tj::tj3Free(destination.cast());
            jpeg
        }
    }

    /// Cameras write 4:2:0 and 4:2:2 JPEGs, some progressive or with restart markers. Where the
    /// crop starts inside a chroma block, the upsampling needs the rows above it: an error there
    /// would show as a first row (or more) that differs from the whole image's.
    #[test]
    fn the_cropped_decode_is_exact_in_every_sampling_and_coding_mode() {
        let mut decoder = Decoder::new().unwrap();
        let mut bad = Vec::new();
        for subsampling in [
            tj::TJSAMP_TJSAMP_444,
            tj::TJSAMP_TJSAMP_422,
            tj::TJSAMP_TJSAMP_420,
            tj::TJSAMP_TJSAMP_440,
            tj::TJSAMP_TJSAMP_411,
            tj::TJSAMP_TJSAMP_441,
            tj::TJSAMP_TJSAMP_GRAY,
        ] {
            for (progressive, arithmetic, restart_rows) in [
                (false, false, 0),
                (true, false, 0),
                (false, true, 0),
                (false, false, 1),
                (true, true, 0),
            ] {
                for (w, h) in [(97, 61), (64, 2), (9, 3), (40, 33), (130, 17)] {
                    let jpeg = jpeg_with(w, h, subsampling, progressive, arithmetic, restart_rows);
                    let (mut whole, mut lower) = (Vec::new(), Vec::new());
                    decoder
                        .decode_rows(&jpeg, PixelFormat::Rgb, &mut whole, |_| 0)
                        .unwrap();
                    let band = decoder
                        .decode_lower_half(&jpeg, PixelFormat::Rgb, &mut lower)
                        .unwrap();
                    let top = (h / 2) as usize * w as usize * 3;
                    if band.rows != h - h / 2 || lower != whole[top..] {
                        let worst = lower
                            .iter()
                            .zip(&whole[top..])
                            .map(|(a, b)| a.abs_diff(*b))
                            .max();
                        bad.push(format!(
                            "{w}x{h}, sampling {subsampling}, progressive {progressive}, \
                             arithmetic {arithmetic}, restart every {restart_rows} rows: \
                             {} rows, differing by up to {worst:?}",
                            band.rows
                        ));
                    }
                }
            }
        }
        assert!(bad.is_empty(), "{}", bad.join("\n"));
    }

    /// A lossless JPEG cannot be cropped, so it takes the other branch: decoded whole, its upper
    /// half dropped. Stored in RGB with no colour conversion, it gives back the pixels exactly.
    #[test]
    fn a_lossless_jpeg_gives_the_lower_half_of_its_pixels_exactly() {
        let (w, h) = (37, 23);
        let mut handle = Handle::new(tj::TJINIT_TJINIT_COMPRESS).unwrap();
        handle.set(tj::TJPARAM_TJPARAM_LOSSLESS, 1).unwrap();
        handle
            .set(
                tj::TJPARAM_TJPARAM_COLORSPACE,
                tj::TJCS_TJCS_RGB as libc::c_int,
            )
            .unwrap();
        let pixels = gradient(w, h);
        let jpeg = compress(&handle, &pixels, w, h);
        let mut decoder = Decoder::new().unwrap();
        let mut lower = Vec::new();
        let band = decoder
            .decode_lower_half(&jpeg, PixelFormat::Rgb, &mut lower)
            .unwrap();
        assert_eq!(band.rows, h - h / 2);
        assert_eq!(lower, pixels[(h / 2) as usize * w as usize * 3..]);
    }

    #[test]
    fn encoding_checks_its_input_size() {
        let mut encoder = Encoder::new(90).unwrap();
        assert!(encoder.encode(&[0; 10], 4, 4, PixelFormat::Rgb).is_err());
        assert!(encoder.encode(&[], 0, 4, PixelFormat::Rgb).is_err());
        let small = encoder
            .encode(&gradient(8, 8), 8, 8, PixelFormat::Rgb)
            .unwrap();
        let large = encoder
            .encode(&gradient(200, 100), 200, 100, PixelFormat::Rgb)
            .unwrap();
        let small_again = encoder
            .encode(&gradient(8, 8), 8, 8, PixelFormat::Rgb)
            .unwrap();
        assert_eq!(small, small_again);
        assert_eq!(
            image::load_from_memory(&large)
                .unwrap()
                .to_rgb8()
                .dimensions(),
            (200, 100)
        );
    }
}
