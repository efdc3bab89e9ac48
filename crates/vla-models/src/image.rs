//! Images as policies take them, and the OpenVLA-style pixel preprocessing: TensorFlow's
//! antialiased Lanczos-3 resize and the 90 %-area centre crop (`crop_and_resize`, bilinear);
//! Pillow's resampling, bit-exact: bicubic for the torchvision/timm pipelines (CogACT),
//! Lanczos and bicubic for LLaVA-VLA's canvas, bilinear with openpi's resize-with-pad (π0).

use crate::{Error, Result};

/// A decoded RGB image, rows top to bottom, `data.len() == width * height * 3`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl RgbImage {
    pub fn new(width: usize, height: usize, data: Vec<u8>) -> Result<Self> {
        if width == 0 || height == 0 || data.len() != width * height * 3 {
            return Err(Error::InvalidInput { field: "image".into(), message: format!("{} bytes is not {width}x{height}x3", data.len()) });
        }
        Ok(Self { width, height, data })
    }
}

fn lanczos3(x: f64) -> f64 {
    let sinc = |x: f64| if x == 0.0 { 1.0 } else { (std::f64::consts::PI * x).sin() / (std::f64::consts::PI * x) };
    if x.abs() < 3.0 {
        sinc(x) * sinc(x / 3.0)
    } else {
        0.0
    }
}

/// Per output index: first input index and normalized weights (TF `ScaleAndTranslate`
/// with antialias: the kernel widens by 1/scale when shrinking; out-of-range taps drop out).
fn lanczos_taps(input: usize, output: usize) -> Vec<(usize, Vec<f64>)> {
    let scale = output as f64 / input as f64;
    let kscale = if scale < 1.0 { 1.0 / scale } else { 1.0 };
    let radius = 3.0 * kscale;
    (0..output)
        .map(|i| {
            let center = (i as f64 + 0.5) / scale;
            let lo = ((center - radius).floor().max(0.0)) as usize;
            let hi = ((center + radius).ceil() as usize).min(input);
            let w: Vec<f64> = (lo..hi).map(|j| lanczos3((j as f64 + 0.5 - center) / kscale)).collect();
            let sum: f64 = w.iter().sum();
            (lo, w.into_iter().map(|v| if sum != 0.0 { v / sum } else { 0.0 }).collect())
        })
        .collect()
}

/// Resizes to `out_w x out_h` with antialiased Lanczos-3 (rows, then columns, in f64), then
/// rounds and clips to u8 as OpenVLA's `tf.image.resize(..., "lanczos3", antialias=True)`.
pub fn resize_lanczos3(img: &RgbImage, out_w: usize, out_h: usize) -> RgbImage {
    let (w, h) = (img.width, img.height);
    let xt = lanczos_taps(w, out_w);
    let yt = lanczos_taps(h, out_h);
    let mut tmp = vec![0f64; out_w * h * 3];
    for y in 0..h {
        for (ox, (lo, ws)) in xt.iter().enumerate() {
            for c in 0..3 {
                let s: f64 = ws.iter().enumerate().map(|(k, wt)| wt * img.data[(y * w + lo + k) * 3 + c] as f64).sum();
                tmp[(y * out_w + ox) * 3 + c] = s;
            }
        }
    }
    let mut data = vec![0u8; out_w * out_h * 3];
    for (oy, (lo, ws)) in yt.iter().enumerate() {
        for x in 0..out_w {
            for c in 0..3 {
                let s: f64 = ws.iter().enumerate().map(|(k, wt)| wt * tmp[((lo + k) * out_w + x) * 3 + c]).sum();
                data[(oy * out_w + x) * 3 + c] = s.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    RgbImage { width: out_w, height: out_h, data }
}

/// OpenVLA-OFT's evaluation centre crop: a box of `crop_scale` area (side √scale), bilinear
/// `crop_and_resize` back to the same size on [0, 1] floats, then TF's float→u8
/// conversion (×255.5, truncated).
pub fn center_crop(img: &RgbImage, crop_scale: f64) -> RgbImage {
    let side = crop_scale.sqrt();
    let start = (1.0 - side) / 2.0;
    let (w, h) = (img.width, img.height);
    let px = |x: usize, y: usize, c: usize| img.data[(y * w + x) * 3 + c] as f64 / 255.0;
    let coord = |i: usize, n: usize| {
        let step = if n > 1 { side * (n - 1) as f64 / (n - 1) as f64 } else { 0.0 };
        start * (n - 1) as f64 + i as f64 * step
    };
    let mut data = vec![0u8; w * h * 3];
    for oy in 0..h {
        let sy = coord(oy, h);
        let (y0, fy) = (sy.floor() as usize, sy - sy.floor());
        let y1 = (y0 + 1).min(h - 1);
        for ox in 0..w {
            let sx = coord(ox, w);
            let (x0, fx) = (sx.floor() as usize, sx - sx.floor());
            let x1 = (x0 + 1).min(w - 1);
            for c in 0..3 {
                let top = px(x0, y0, c) + (px(x1, y0, c) - px(x0, y0, c)) * fx;
                let bottom = px(x0, y1, c) + (px(x1, y1, c) - px(x0, y1, c)) * fx;
                let v = (top + (bottom - top) * fy).clamp(0.0, 1.0);
                data[(oy * w + ox) * 3 + c] = (v * 255.5).min(255.0) as u8;
            }
        }
    }
    RgbImage { width: w, height: h, data }
}

/// Fixed-point bits of Pillow's 8-bit resampling coefficients (`32 - 8 - 2`).
const PIL_PRECISION_BITS: u32 = 22;

/// Pillow's resampling filters.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PilFilter {
    Bilinear,
    Bicubic,
    Lanczos,
}

impl PilFilter {
    fn support(self) -> f64 {
        match self {
            Self::Bilinear => 1.0,
            Self::Bicubic => 2.0,
            Self::Lanczos => 3.0,
        }
    }

    /// Pillow's kernels: the triangle, the bicubic with `a = -0.5`, and Lanczos-3 on
    /// `[-3, 3)` (Pillow's bounds, unlike TensorFlow's symmetric ones in [`resize_lanczos3`]).
    fn eval(self, x: f64) -> f64 {
        let sinc = |x: f64| if x == 0.0 { 1.0 } else { (x * std::f64::consts::PI).sin() / (x * std::f64::consts::PI) };
        match self {
            Self::Bilinear => {
                let x = x.abs();
                if x < 1.0 {
                    1.0 - x
                } else {
                    0.0
                }
            }
            Self::Bicubic => {
                const A: f64 = -0.5;
                let x = x.abs();
                if x < 1.0 {
                    ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
                } else if x < 2.0 {
                    (((x - 5.0) * x + 8.0) * x - 4.0) * A
                } else {
                    0.0
                }
            }
            Self::Lanczos if (-3.0..3.0).contains(&x) => sinc(x) * sinc(x / 3.0),
            Self::Lanczos => 0.0,
        }
    }
}

/// Per output index: first input index and fixed-point weights, as Pillow's
/// `precompute_coeffs` + `normalize_coeffs_8bpc` (the support widens by the scale when shrinking).
fn pil_taps(input: usize, output: usize, filter: PilFilter) -> Vec<(usize, Vec<i64>)> {
    let scale = input as f64 / output as f64;
    let filterscale = scale.max(1.0);
    let support = filter.support() * filterscale;
    // Pillow multiplies by the reciprocal; dividing rounds differently.
    let ss = 1.0 / filterscale;
    let one = (1i64 << PIL_PRECISION_BITS) as f64;
    (0..output)
        .map(|i| {
            let center = (i as f64 + 0.5) * scale;
            // C casts truncate toward zero; negative starts clamp to 0 either way.
            let lo = ((center - support + 0.5) as i64).max(0) as usize;
            let hi = ((center + support + 0.5) as i64).min(input as i64) as usize;
            let w: Vec<f64> = (lo..hi).map(|j| filter.eval((j as f64 - center + 0.5) * ss)).collect();
            let sum: f64 = w.iter().sum();
            let fixed = w
                .iter()
                .map(|v| {
                    let v = if sum != 0.0 { v / sum } else { *v };
                    if v < 0.0 {
                        (-0.5 + v * one) as i64
                    } else {
                        (0.5 + v * one) as i64
                    }
                })
                .collect();
            (lo, fixed)
        })
        .collect()
}

/// Pillow's `clip8`: round (the accumulator starts at one half), shift, clamp to u8.
fn pil_clip8(acc: i64) -> u8 {
    (acc >> PIL_PRECISION_BITS).clamp(0, 255) as u8
}

/// One separable pass over `src` (`w x h`, 3 channels) along x (`horizontal`) or y.
fn pil_pass(src: &[u8], (w, h): (usize, usize), taps: &[(usize, Vec<i64>)], horizontal: bool) -> Vec<u8> {
    let (ow, oh) = if horizontal { (taps.len(), h) } else { (w, taps.len()) };
    let mut out = vec![0u8; ow * oh * 3];
    for y in 0..oh {
        for x in 0..ow {
            let (lo, ws) = &taps[if horizontal { x } else { y }];
            for c in 0..3 {
                let mut acc = 1i64 << (PIL_PRECISION_BITS - 1);
                for (k, wt) in ws.iter().enumerate() {
                    let (sx, sy) = if horizontal { (lo + k, y) } else { (x, lo + k) };
                    acc += src[(sy * w + sx) * 3 + c] as i64 * wt;
                }
                out[(y * ow + x) * 3 + c] = pil_clip8(acc);
            }
        }
    }
    out
}

/// `Image.resize((w, h), filter)` on RGB, bit-exact with Pillow 13: two separable passes, each
/// rounded to u8, the vertical one first when the width grows and the height shrinks, else the
/// horizontal one (measured: the order changes the rounding; `tools/reference/pil_fixtures.py`
/// pins both orders); a pass whose size does not change is skipped.
pub fn pil_resize(img: &RgbImage, out_w: usize, out_h: usize, filter: PilFilter) -> RgbImage {
    let (mut w, mut h) = (img.width, img.height);
    let mut data = img.data.clone();
    let vertical_first = out_w > w && out_h < h;
    let order = if vertical_first { [false, true] } else { [true, false] };
    for horizontal in order {
        match horizontal {
            true if out_w != w => {
                data = pil_pass(&data, (w, h), &pil_taps(w, out_w, filter), true);
                w = out_w;
            }
            false if out_h != h => {
                data = pil_pass(&data, (w, h), &pil_taps(h, out_h, filter), false);
                h = out_h;
            }
            _ => {}
        }
    }
    RgbImage { width: out_w, height: out_h, data }
}

/// Pillow's `Image.resize(..., BICUBIC)` on an RGB image (what torchvision's `Resize` does to
/// a PIL image: CogACT).
pub fn resize_bicubic_pil(img: &RgbImage, out_w: usize, out_h: usize) -> RgbImage {
    pil_resize(img, out_w, out_h, PilFilter::Bicubic)
}

/// Pillow's `Image.resize(..., BILINEAR)` on an RGB image (π0's resize-with-pad).
pub fn resize_bilinear_pil(img: &RgbImage, out_w: usize, out_h: usize) -> RgbImage {
    pil_resize(img, out_w, out_h, PilFilter::Bilinear)
}

/// openpi's `resize_with_pad` on uint8 images: keep the aspect ratio (sides truncated), Pillow
/// bilinear, centred on a black `size x size` canvas; an image already that size is returned as is.
pub fn resize_with_pad(img: &RgbImage, size: usize) -> RgbImage {
    let (w, h) = (img.width, img.height);
    if w == size && h == size {
        return img.clone();
    }
    let ratio = (w as f64 / size as f64).max(h as f64 / size as f64);
    // Python's int() truncation; at least one pixel so a sliver image still resizes.
    let (rw, rh) = (((w as f64 / ratio) as usize).clamp(1, size), ((h as f64 / ratio) as usize).clamp(1, size));
    let resized = resize_bilinear_pil(img, rw, rh);
    let (px, py) = ((size - rw) / 2, (size - rh) / 2);
    let mut data = vec![0u8; size * size * 3];
    for y in 0..rh {
        let src = &resized.data[y * rw * 3..(y + 1) * rw * 3];
        let at = ((py + y) * size + px) * 3;
        data[at..at + rw * 3].copy_from_slice(src);
    }
    RgbImage { width: size, height: size, data }
}

/// To `size x size` (resized only when it is not already), optionally centre-cropped.
pub fn prepare(img: &RgbImage, size: usize, crop: Option<f64>) -> RgbImage {
    let sized = if img.width == size && img.height == size { img.clone() } else { resize_lanczos3(img, size, size) };
    match crop {
        Some(scale) => center_crop(&sized, scale),
        None => sized,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(w: usize, h: usize) -> RgbImage {
        let data = (0..w * h * 3).map(|i| ((i / 3) % w * 255 / (w - 1).max(1)) as u8).collect();
        RgbImage::new(w, h, data).unwrap()
    }

    #[test]
    fn resize_keeps_constants_and_same_size_is_identity() {
        let flat = RgbImage::new(16, 12, vec![77; 16 * 12 * 3]).unwrap();
        assert!(resize_lanczos3(&flat, 7, 5).data.iter().all(|&v| v == 77));
        let g = gradient(9, 9);
        assert_eq!(resize_lanczos3(&g, 9, 9), g);
        assert_eq!(prepare(&g, 9, None), g);
    }

    #[test]
    fn lanczos_weights_sum_to_one() {
        for (lo, ws) in lanczos_taps(256, 224) {
            assert!(lo < 256);
            assert!((ws.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn center_crop_is_a_zoom_about_the_center() {
        let flat = RgbImage::new(10, 10, vec![200; 300]).unwrap();
        // 200/255*255.5 = 200.39 → 200: constant images survive the float round trip.
        assert!(center_crop(&flat, 0.9).data.iter().all(|&v| v == 200));
        // A horizontal ramp stays monotone and loses its extremes to the crop.
        let g = gradient(32, 4);
        let c = center_crop(&g, 0.9);
        let row: Vec<u8> = (0..32).map(|x| c.data[x * 3]).collect();
        assert!(row.windows(2).all(|p| p[0] <= p[1]));
        assert!(row[0] > 0 && row[31] < 255);
        // Full-area crop is the identity (up to the ×255.5 conversion, exact for u8).
        assert_eq!(center_crop(&g, 1.0), g);
    }

    #[test]
    fn wrong_byte_count_is_an_error_naming_the_field() {
        let err = RgbImage::new(4, 4, vec![0; 10]).unwrap_err();
        assert!(err.to_string().contains("`image`"), "{err}");
    }
}
