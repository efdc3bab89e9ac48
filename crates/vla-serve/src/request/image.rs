//! Image decoding under bounds: the pixel count is checked from the header (or a raw image's
//! shape) before anything is decoded, PNG/JPEG decodes run under a process-wide concurrency
//! bound, and a JPEG's entropy-coded data must be whole (see [`jpeg`]) before it is decoded.

mod jpeg;

use std::io::Cursor;
use std::num::{NonZeroU64, NonZeroUsize};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Condvar, Mutex, MutexGuard};

use ::image::{DynamicImage, ImageDecoder, ImageError, ImageReader};
use vla_models::image::RgbImage;

use super::{ImageFormat, ImageInput};
use crate::error::{ServeError, ServeResult};

/// Largest image side accepted, whatever the pixel limit.
pub const MAX_IMAGE_SIDE: u32 = 4096;

static MAX_PIXELS: AtomicU64 = AtomicU64::new(0);
static MAX_DECODES: AtomicUsize = AtomicUsize::new(0);

/// `[limits] max_image_pixels` when the config sets none.
pub const DEFAULT_MAX_IMAGE_PIXELS: NonZeroU64 = NonZeroU64::MIN.saturating_add(1280 * 1024 - 1);
/// `[limits] max_concurrent_decodes` when the config sets none.
pub const DEFAULT_MAX_CONCURRENT_DECODES: NonZeroUsize = NonZeroUsize::MIN.saturating_add(3);

/// Applies `[limits]` `max_image_pixels` and `max_concurrent_decodes` to every later decode
/// in this process (until called, the defaults hold).
pub fn configure(max_image_pixels: NonZeroU64, max_concurrent_decodes: NonZeroUsize) {
    MAX_PIXELS.store(max_image_pixels.get(), Ordering::Relaxed);
    MAX_DECODES.store(max_concurrent_decodes.get(), Ordering::Relaxed);
    GATE.freed.notify_all();
}

/// 0 = not configured: the default.
fn max_pixels() -> u64 {
    NonZeroU64::new(MAX_PIXELS.load(Ordering::Relaxed)).unwrap_or(DEFAULT_MAX_IMAGE_PIXELS).get()
}

fn max_decodes() -> usize {
    NonZeroUsize::new(MAX_DECODES.load(Ordering::Relaxed)).unwrap_or(DEFAULT_MAX_CONCURRENT_DECODES).get()
}

/// A counting semaphore for the blocking threads that decode.
struct Gate {
    busy: Mutex<usize>,
    freed: Condvar,
}

static GATE: Gate = Gate { busy: Mutex::new(0), freed: Condvar::new() };

/// One decode slot; freed on drop.
struct Permit;

impl Gate {
    fn lock(&self) -> MutexGuard<'_, usize> {
        self.busy.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn enter(&self) -> Permit {
        let mut busy = self.lock();
        while *busy >= max_decodes() {
            busy = self.freed.wait(busy).unwrap_or_else(|e| e.into_inner());
        }
        *busy += 1;
        Permit
    }
}

impl Drop for Permit {
    fn drop(&mut self) {
        *GATE.lock() -= 1;
        GATE.freed.notify_one();
    }
}

pub fn decode_image(im: &ImageInput, field: &str) -> ServeResult<RgbImage> {
    match im {
        ImageInput::Encoded { format, data } => decode_encoded(data, *format, field),
        ImageInput::Raw { data, height, width, channels } => decode_raw(data, *height, *width, *channels, field),
    }
}

/// PNG or JPEG bytes of a file (format from the bytes), under the same checks as a request's.
pub fn decode_image_bytes(data: &[u8], field: &str) -> ServeResult<RgbImage> {
    decode_encoded(data, None, field)
}

/// `w`×`h` against the side and pixel limits; `None` when it fits.
fn too_large(w: u64, h: u64) -> Option<String> {
    let (side, max) = (MAX_IMAGE_SIDE as u64, max_pixels());
    match (w, h) {
        _ if w > side || h > side => Some(format!("{w}x{h} exceeds the limit of {side} pixels per side")),
        _ if w * h > max => Some(format!("{w}x{h} = {} pixels exceeds the limit of {max} (max_image_pixels)", w * h)),
        _ => None,
    }
}

fn decode_encoded(data: &[u8], format: Option<ImageFormat>, field: &str) -> ServeResult<RgbImage> {
    let bad = |e: ImageError| ServeError::invalid(field, format!("cannot decode image: {e}"));
    let mut reader = ImageReader::new(Cursor::new(data));
    match format {
        Some(ImageFormat::Png) => reader.set_format(::image::ImageFormat::Png),
        Some(ImageFormat::Jpeg) => reader.set_format(::image::ImageFormat::Jpeg),
        None => reader = reader.with_guessed_format().map_err(|e| ServeError::invalid(field, format!("cannot read image: {e}")))?,
    }
    let is_jpeg = reader.format() == Some(::image::ImageFormat::Jpeg);
    // Header only: no pixel buffer exists yet.
    reader.limits(decode_limits(None));
    let mut decoder = reader.into_decoder().map_err(bad)?;
    let (w, h) = decoder.dimensions();
    if let Some(msg) = too_large(w as u64, h as u64) {
        return Err(ServeError::invalid(field, msg));
    }
    decoder.set_limits(decode_limits(Some(w.max(h)))).map_err(bad)?;
    let _slot = GATE.enter();
    if is_jpeg {
        jpeg::check(data).map_err(|e| ServeError::invalid(field, format!("cannot decode image: {e}")))?;
    }
    let rgb = DynamicImage::from_decoder(decoder).map_err(bad)?.into_rgb8();
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    RgbImage::new(w, h, rgb.into_raw()).map_err(|e| ServeError::invalid(field, e.to_string()))
}

/// The decoder's own limits: the largest allocation a 16-bit RGBA frame of the allowed
/// pixels needs, and (once the header is read) its sides.
fn decode_limits(side: Option<u32>) -> ::image::Limits {
    let mut limits = ::image::Limits::default();
    limits.max_image_width = side;
    limits.max_image_height = side;
    limits.max_alloc = Some(max_pixels().saturating_mul(8));
    limits
}

fn decode_raw(data: &[u8], height: usize, width: usize, channels: usize, field: &str) -> ServeResult<RgbImage> {
    if height == 0 || width == 0 {
        return Err(ServeError::invalid(format!("{field}.height"), format!("{height}x{width} must be at least 1x1")));
    }
    if let Some(msg) = too_large(width as u64, height as u64) {
        return Err(ServeError::invalid(format!("{field}.height"), msg));
    }
    if channels != 3 && channels != 1 {
        return Err(ServeError::invalid(format!("{field}.channels"), format!("must be 3 (RGB) or 1 (gray), got {channels}")));
    }
    let want = height * width * channels;
    if data.len() != want {
        return Err(ServeError::invalid(format!("{field}.raw"), format!("{} bytes is not {height}x{width}x{channels} = {want}", data.len())));
    }
    let rgb = if channels == 3 { data.to_vec() } else { data.iter().flat_map(|&g| [g, g, g]).collect() };
    RgbImage::new(width, height, rgb).map_err(|e| ServeError::invalid(field, e.to_string()))
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Arc;

    use super::*;

    #[test]
    fn the_gate_admits_at_most_the_configured_decodes() {
        configure(DEFAULT_MAX_IMAGE_PIXELS, NonZeroUsize::MIN.saturating_add(1));
        let (now, peak) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
        let threads: Vec<_> = (0..8)
            .map(|_| {
                let (now, peak) = (now.clone(), peak.clone());
                std::thread::spawn(move || {
                    let _slot = GATE.enter();
                    peak.fetch_max(now.fetch_add(1, Ordering::SeqCst) + 1, Ordering::SeqCst);
                    std::thread::sleep(std::time::Duration::from_millis(20));
                    now.fetch_sub(1, Ordering::SeqCst);
                })
            })
            .collect();
        for t in threads {
            assert!(t.join().is_ok());
        }
        configure(DEFAULT_MAX_IMAGE_PIXELS, DEFAULT_MAX_CONCURRENT_DECODES);
        assert_eq!(peak.load(Ordering::SeqCst), 2);
    }

    #[test]
    fn the_pixel_limit_is_read_from_the_header() {
        // A 4096x4096 RGBA header and a few bytes of image data: refused before any decode.
        let mut png = vec![0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A];
        let ihdr = [&4096u32.to_be_bytes()[..], &4096u32.to_be_bytes(), &[8, 6, 0, 0, 0]].concat();
        for (kind, data) in [(b"IHDR", &ihdr[..]), (b"IDAT", &[0x78, 0x9C, 0x03, 0x00][..]), (b"IEND", &[][..])] {
            png.extend((data.len() as u32).to_be_bytes());
            let body = [&kind[..], data].concat();
            png.extend(&body);
            png.extend(vla_testkit::crc32(&body).to_be_bytes());
        }
        let e = decode_image_bytes(&png, "images[0]").err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("images[0]") && e.contains("max_image_pixels"), "{e}");
    }
}
