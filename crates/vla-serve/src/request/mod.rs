//! One request decoder for every front end (REST, gRPC, `/act`): wire-neutral input in,
//! a validated `Observation` and `PredictOptions` out, each error naming its field.

pub mod chunking;
mod image;
pub mod overrides;

use vla_models::image::RgbImage;
use vla_models::policies::{Observation, PolicyInfo, PredictOptions};

use crate::error::{ServeError, ServeResult};
use crate::request::overrides::UaorOverrides;

pub use self::image::{
    configure as configure_images, decode_image, decode_image_bytes, DEFAULT_MAX_CONCURRENT_DECODES, DEFAULT_MAX_IMAGE_PIXELS, MAX_IMAGE_SIDE,
};

/// Longest instruction accepted, in bytes (prompts are a sentence).
pub const MAX_INSTRUCTION_BYTES: usize = 4096;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImageFormat {
    Png,
    Jpeg,
}

/// An image as the client sent it.
#[derive(Clone, Debug)]
pub enum ImageInput {
    /// `None` = detect from the bytes.
    Encoded {
        format: Option<ImageFormat>,
        data: Vec<u8>,
    },
    Raw {
        data: Vec<u8>,
        height: usize,
        width: usize,
        channels: usize,
    },
}

/// A predict request before validation.
#[derive(Clone, Debug, Default)]
pub struct RequestInput {
    pub instruction: String,
    pub images: Vec<ImageInput>,
    /// Empty = none given.
    pub proprio: Vec<f32>,
    pub uaor: UaorOverrides,
    pub trace: bool,
    pub seed: Option<u64>,
    pub center_crop: Option<bool>,
    /// Sampling heads: the initial noise, row-major; empty = none given.
    pub noise: Vec<f32>,
    pub steps: Option<u32>,
    pub guidance: Option<f32>,
    /// The action timeline: step, delay, committed actions, how to join.
    pub timeline: chunking::TimelineInput,
}

/// Decodes and checks `input` against the model's metadata.
pub fn decode(input: RequestInput, info: &PolicyInfo) -> ServeResult<(Observation, PredictOptions)> {
    check_instruction(&input.instruction)?;
    let sampling = check_sampling(&input, info)?;
    let images = decode_images(&input.images, info)?;
    let proprio = check_proprio(input.proprio, info)?;
    let uaor = input.uaor.apply(info.default_uaor.as_ref(), input.seed, Some(info.num_layers))?;
    let obs = Observation { images, proprio, instruction: input.instruction };
    Ok((obs, PredictOptions { uaor, trace: input.trace, center_crop: input.center_crop, seed: input.seed, ..sampling }))
}

/// The sampling knobs, checked against the model's `SamplingInfo` so a bad one fails
/// alone rather than inside a batch. (The policy checks what only it knows, e.g. which
/// DDIM step counts its schedule divides into.)
fn check_sampling(input: &RequestInput, info: &PolicyInfo) -> ServeResult<PredictOptions> {
    let Some(s) = &info.sampling else {
        let given = [(!input.noise.is_empty(), "noise"), (input.steps.is_some(), "steps"), (input.guidance.is_some(), "guidance")];
        return match given.iter().find(|g| g.0) {
            Some((_, field)) => Err(ServeError::invalid(*field, format!("a {} model has no sampling head", info.family))),
            None => Ok(PredictOptions::default()),
        };
    };
    let [h, d] = s.noise_shape;
    let noise = match input.noise.len() {
        0 => None,
        n if n != h * d => return Err(ServeError::invalid("noise", format!("expected {} values ([{h}, {d}]), got {n}", h * d))),
        _ => match input.noise.iter().position(|v| !v.is_finite()) {
            Some(i) => return Err(ServeError::invalid(format!("noise[{i}]"), "must be finite")),
            None => Some(input.noise.clone()),
        },
    };
    let steps = input.steps.map(|n| n as usize);
    if let Some(n) = steps.filter(|n| *n == 0 || *n > s.max_steps) {
        return Err(ServeError::invalid("steps", format!("{n} is outside 1..={}", s.max_steps)));
    }
    let guidance = match (input.guidance, s.default_guidance) {
        (Some(_), None) => return Err(ServeError::invalid("guidance", "this model's head has no classifier-free guidance")),
        (Some(g), Some(_)) if !g.is_finite() || g < 0.0 => return Err(ServeError::invalid("guidance", format!("must be finite and >= 0, got {g}"))),
        (g, _) => g,
    };
    Ok(PredictOptions { noise, steps, guidance, ..Default::default() })
}

fn check_instruction(s: &str) -> ServeResult<()> {
    if s.trim().is_empty() {
        return Err(ServeError::invalid("instruction", "must not be empty"));
    }
    if s.len() > MAX_INSTRUCTION_BYTES {
        return Err(ServeError::invalid("instruction", format!("{} bytes exceeds the limit of {MAX_INSTRUCTION_BYTES}", s.len())));
    }
    Ok(())
}

fn decode_images(images: &[ImageInput], info: &PolicyInfo) -> ServeResult<Vec<RgbImage>> {
    let want = info.cameras.len();
    let min = info.min_images.unwrap_or(want).min(want);
    if images.len() < min || images.len() > want {
        let count = if min == want { want.to_string() } else { format!("{min} to {want}") };
        let msg = format!("expected {count} images ({}), got {}", info.cameras.join(", "), images.len());
        return Err(ServeError::invalid("images", msg));
    }
    images.iter().enumerate().map(|(i, im)| decode_image(im, &format!("images[{i}]"))).collect()
}

fn check_proprio(p: Vec<f32>, info: &PolicyInfo) -> ServeResult<Option<Vec<f32>>> {
    match info.proprio_dim {
        None if p.is_empty() => Ok(None),
        None => Err(ServeError::invalid("proprio", "this model takes no proprio")),
        Some(d) if p.len() != d => Err(ServeError::invalid("proprio", format!("expected {d} values, got {}", p.len()))),
        Some(_) => match p.iter().position(|v| !v.is_finite()) {
            Some(i) => Err(ServeError::invalid(format!("proprio[{i}]"), "must be finite")),
            None => Ok(Some(p)),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use vla_models::policies::SamplingInfo;

    fn info() -> PolicyInfo {
        PolicyInfo {
            family: "openvla-oft".into(),
            cameras: vec!["primary".into(), "wrist".into()],
            min_images: None,
            image_size: 224,
            proprio_dim: Some(8),
            action_dim: 7,
            horizon: 8,
            num_layers: 4,
            default_uaor: Some(uaor::Params::default()),
            action_low: vec![-1.0; 7],
            action_high: vec![1.0; 7],
            sampling: None,
        }
    }

    fn raw(h: usize, w: usize) -> ImageInput {
        ImageInput::Raw { data: vec![7; h * w * 3], height: h, width: w, channels: 3 }
    }

    fn input() -> RequestInput {
        RequestInput { instruction: "pick up the bowl".into(), images: vec![raw(4, 5), raw(4, 5)], proprio: vec![0.0; 8], ..Default::default() }
    }

    fn field(r: ServeResult<(Observation, PredictOptions)>) -> Option<String> {
        r.err().and_then(|e| e.field)
    }

    #[test]
    fn a_valid_request_decodes() -> ServeResult<()> {
        let (obs, opts) = decode(input(), &info())?;
        assert_eq!((obs.images.len(), obs.images[0].width, obs.images[0].height), (2, 5, 4));
        assert_eq!(opts.uaor, Some(uaor::Params::default()));
        Ok(())
    }

    #[test]
    fn each_bad_part_names_its_field() {
        let mut r = input();
        r.images.pop();
        assert_eq!(field(decode(r, &info())), Some("images".into()));
        let mut r = input();
        r.images[1] = ImageInput::Raw { data: vec![0; 10], height: 4, width: 5, channels: 3 };
        assert_eq!(field(decode(r, &info())), Some("images[1].raw".into()));
        let mut r = input();
        r.images[0] = ImageInput::Encoded { format: Some(ImageFormat::Png), data: b"not a png".to_vec() };
        assert_eq!(field(decode(r, &info())), Some("images[0]".into()));
        let mut r = input();
        r.proprio[3] = f32::NAN;
        assert_eq!(field(decode(r, &info())), Some("proprio[3]".into()));
        let mut r = input();
        r.proprio.pop();
        assert_eq!(field(decode(r, &info())), Some("proprio".into()));
        let mut r = input();
        r.instruction = " ".into();
        assert_eq!(field(decode(r, &info())), Some("instruction".into()));
        let mut r = input();
        r.uaor.alpha = Some(-0.1);
        assert_eq!(field(decode(r, &info())), Some("uaor.alpha".into()));
    }

    #[test]
    fn sampling_knobs_are_checked_against_the_head() -> ServeResult<()> {
        let mut r = input();
        r.steps = Some(10);
        assert_eq!(field(decode(r, &info())), Some("steps".into()), "a deterministic head takes no steps");
        let mut sampled = info();
        sampled.sampling = Some(SamplingInfo { noise_shape: [8, 7], default_steps: 10, max_steps: 100, default_guidance: Some(1.5) });
        let mut r = input();
        r.noise = vec![0.5; 56];
        r.steps = Some(5);
        r.guidance = Some(3.0);
        let (_, o) = decode(r, &sampled)?;
        assert_eq!((o.noise.map(|n| n.len()), o.steps, o.guidance), (Some(56), Some(5), Some(3.0)));
        let mut r = input();
        r.noise = vec![0.5; 55];
        assert_eq!(field(decode(r, &sampled)), Some("noise".into()));
        let mut r = input();
        r.noise = vec![0.5; 56];
        r.noise[9] = f32::INFINITY;
        assert_eq!(field(decode(r, &sampled)), Some("noise[9]".into()));
        let mut r = input();
        r.steps = Some(101);
        assert_eq!(field(decode(r, &sampled)), Some("steps".into()));
        let mut r = input();
        r.guidance = Some(f32::NAN);
        assert_eq!(field(decode(r, &sampled)), Some("guidance".into()));
        sampled.sampling = Some(SamplingInfo { noise_shape: [8, 7], default_steps: 10, max_steps: 10, default_guidance: None });
        let mut r = input();
        r.guidance = Some(1.0);
        assert_eq!(field(decode(r, &sampled)), Some("guidance".into()), "no guidance on this head");
        Ok(())
    }

    #[test]
    fn gray_raw_images_become_rgb() -> ServeResult<()> {
        let im = decode_image(&ImageInput::Raw { data: vec![1, 2], height: 1, width: 2, channels: 1 }, "images[0]")?;
        assert_eq!(im.data, vec![1, 1, 1, 2, 2, 2]);
        Ok(())
    }
}
