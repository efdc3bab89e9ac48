//! Recorded observations: the folder format `calibrate` and `trace` read and
//! `predict --record` writes.
//!
//! ```text
//! DIR/
//!   000000/
//!     observation.json   {"instruction": "...", "proprio": [0.1, ...], "images": ["image0.png", "image1.png"]}
//!     image0.png         camera images in the model's camera order (primary first), PNG or JPEG
//!     image1.png
//!   000001/
//!     ...
//! ```
//! One subfolder per step, read in name order; `proprio` may be omitted (models without
//! proprio); image names are relative to the step folder.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use serde::{Deserialize, Serialize};
use vla_models::policies::Observation;

/// The step file inside each step folder.
pub const STEP_FILE: &str = "observation.json";

/// `observation.json`.
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepFile {
    pub instruction: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub proprio: Option<Vec<f32>>,
    pub images: Vec<String>,
}

/// `predict --record DIR`.
#[derive(Args, Clone, Debug, Default)]
pub struct RecordArgs {
    /// Also append the observation sent as the next step of this folder (the format
    /// `calibrate --observations` and `trace --observations` read).
    #[arg(long, value_name = "DIR")]
    pub record: Option<PathBuf>,
}

/// Appends one step (images as their files' bytes, extensions kept); returns its folder.
pub fn append(dir: &Path, instruction: &str, proprio: Option<&[f32]>, images: &[PathBuf]) -> anyhow::Result<PathBuf> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let step = dir.join(format!("{:06}", next_index(dir)?));
    std::fs::create_dir(&step).with_context(|| format!("creating {}", step.display()))?;
    let mut names = Vec::new();
    for (i, src) in images.iter().enumerate() {
        let ext = src.extension().and_then(|e| e.to_str()).unwrap_or("png").to_ascii_lowercase();
        let name = format!("image{i}.{ext}");
        std::fs::copy(src, step.join(&name)).with_context(|| format!("copying {} into {}", src.display(), step.display()))?;
        names.push(name);
    }
    let file = StepFile { instruction: instruction.to_string(), proprio: proprio.map(<[f32]>::to_vec), images: names };
    std::fs::write(step.join(STEP_FILE), serde_json::to_string_pretty(&file)?).with_context(|| format!("writing {}", step.display()))?;
    Ok(step)
}

/// One past the largest numeric step folder name.
fn next_index(dir: &Path) -> anyhow::Result<u64> {
    let mut next = 0;
    for entry in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let name = entry?.file_name();
        if let Some(n) = name.to_str().and_then(|s| s.parse::<u64>().ok()) {
            next = next.max(n + 1);
        }
    }
    Ok(next)
}

/// The step folders of `dir` (those holding `observation.json`), in name order.
pub fn step_dirs(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut steps: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("--observations {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join(STEP_FILE).is_file())
        .collect();
    steps.sort();
    anyhow::ensure!(!steps.is_empty(), "--observations {}: no step folders with an {STEP_FILE}", dir.display());
    Ok(steps)
}

/// Reads one step folder into an observation.
pub fn read_step(step: &Path) -> anyhow::Result<Observation> {
    let path = step.join(STEP_FILE);
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let file: StepFile = serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let images = file
        .images
        .iter()
        .map(|name| {
            let p = step.join(name);
            let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
            Ok(crate::request::decode_image_bytes(&bytes, &p.display().to_string())?)
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    Ok(Observation { images, proprio: file.proprio, instruction: file.instruction })
}

/// Every step of `dir`, in order.
pub fn read_all(dir: &Path) -> anyhow::Result<Vec<Observation>> {
    step_dirs(dir)?.iter().map(|s| read_step(s)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn append_then_read_round_trips() -> anyhow::Result<()> {
        let tmp = tempfile::tempdir()?;
        let img = tmp.path().join("cam.png");
        image::RgbImage::from_pixel(4, 3, image::Rgb([9, 8, 7])).save(&img)?;
        let dir = tmp.path().join("obs");
        append(&dir, "open the drawer", Some(&[0.5, -1.0]), &[img.clone(), img.clone()])?;
        append(&dir, "close it", None, std::slice::from_ref(&img))?;
        let steps = read_all(&dir)?;
        assert_eq!(steps.len(), 2);
        assert_eq!(steps[0].instruction, "open the drawer");
        assert_eq!(steps[0].proprio.as_deref(), Some(&[0.5, -1.0][..]));
        assert_eq!(steps[0].images.len(), 2);
        assert_eq!((steps[1].images[0].width, steps[1].images[0].height), (4, 3));
        assert!(steps[1].proprio.is_none());
        assert!(step_dirs(&dir)?[1].ends_with("000001"));
        Ok(())
    }
}
