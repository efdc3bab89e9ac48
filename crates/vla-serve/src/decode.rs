//! Decoding client images into typed RGB frames.

use vla_models::image::RgbImage;

/// PNG or JPEG bytes → RGB8. `field` names the request field in errors.
pub fn decode_image(bytes: &[u8], field: &str) -> anyhow::Result<RgbImage> {
    let img = image::load_from_memory(bytes).map_err(|e| anyhow::anyhow!("{field}: cannot decode image: {e}"))?;
    let rgb = img.to_rgb8();
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    Ok(RgbImage::new(w, h, rgb.into_raw())?)
}
