//! `image::pil_resize` against Pillow 13 (`tools/reference/pil_fixtures.py`), bit for bit, on
//! shapes where Pillow runs the vertical pass first (the width grows, the height shrinks) and
//! where it runs the horizontal one first.

mod common;

use std::path::PathBuf;

use anyhow::{ensure, Context, Result};
use common::load_png;
use serde::Deserialize;
use vla_models::image::{pil_resize, PilFilter};

#[derive(Deserialize)]
struct Case {
    input: String,
    filter: String,
    size: [usize; 2],
    expected: String,
}

#[derive(Deserialize)]
struct Cases {
    cases: Vec<Case>,
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/pil")
}

fn filter(name: &str) -> Result<PilFilter> {
    match name {
        "bicubic" => Ok(PilFilter::Bicubic),
        "bilinear" => Ok(PilFilter::Bilinear),
        other => anyhow::bail!("unknown filter {other}"),
    }
}

#[test]
fn resizes_match_pillow_in_either_pass_order() -> Result<()> {
    let text = std::fs::read_to_string(root().join("cases.json")).context("cases.json")?;
    let cases: Cases = serde_json::from_str(&text)?;
    ensure!(cases.cases.len() == 6);
    for c in &cases.cases {
        let src = load_png(&root().join(&c.input))?;
        let want = load_png(&root().join(&c.expected))?;
        let [w, h] = c.size;
        let f = filter(&c.filter)?;
        ensure!(pil_resize(&src, w, h, f) == want, "{} {} to {w}x{h} differs from Pillow", c.input, c.filter);
        // The fixture tells the orders apart: where Pillow goes vertical first, the other
        // order (one axis at a time, horizontal first) misses it.
        if w > src.width && h < src.height {
            let horizontal_first = pil_resize(&pil_resize(&src, w, src.height, f), w, h, f);
            ensure!(horizontal_first != want, "{}: both pass orders agree, the case tests nothing", c.expected);
        }
    }
    Ok(())
}
