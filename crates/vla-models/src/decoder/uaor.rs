//! The decoder's UaOR adapter: after each layer the action rows go through the final norm and
//! LM head (the logit lens), their Action Entropy goes to the [`uaor::Controller`], and the
//! sub-layer it marks is blended with the sample's observation memory. With UaOR idle none
//! of this runs.

use std::sync::Arc;

use candle_core::{DType, Module, Tensor};
use candle_nn::VarBuilder;
use uaor::{Controller, Site};

use super::{Decoder, LayerCtx};
use crate::checkpoint::get_checked;
use crate::nn::Head;
use crate::probe::timed_uaor;
use crate::{Error, Result};

/// What the UaOR adapter needs of one sample.
#[derive(Clone, Debug)]
pub struct UaorSample {
    /// Observation memory `O` `[N_o, d]` in the decoder's dtype; `None` = nothing to inject.
    pub memory: Option<Tensor>,
    /// Positions (within this forward's input) whose logits give the Action Entropy.
    pub action_positions: Vec<usize>,
}

/// The per-forward UaOR state handed to the decoder.
pub struct Uaor<'a> {
    pub controller: &'a mut Controller,
    pub samples: &'a [UaorSample],
}

/// A sample's memory `O` with the retrieval's products on the model's kernels (the system BLAS
/// where one serves Linears). Packing `O` into panels once per forward measured no faster than
/// candle's GEMM at 702 × 1024 × 513 (4.6 vs 4.4 ms per product) and costs 1.9 ms.
struct ModelMemory<'a>(&'a Tensor);

impl uaor::Memory for ModelMemory<'_> {
    fn tensor(&self) -> &Tensor {
        self.0
    }
    fn scores(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        crate::nn::Linear::new(self.0.clone(), None).forward(x)
    }
    fn read(&self, s: &Tensor) -> candle_core::Result<Tensor> {
        crate::nn::Linear::new(self.0.t()?, None).forward(s)
    }
}

/// The builder the LM head was read from (`lm_head`, or `embed_tokens` when tied).
#[derive(Clone)]
pub(super) struct HeadSource(pub(super) VarBuilder<'static>);

impl std::fmt::Debug for HeadSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "HeadSource({})", self.0.prefix())
    }
}

impl Decoder {
    /// Layer `l`'s consultation, given its output `out`: measure the lens entropies the
    /// controller wants and, when a `current_*` decision marks this very layer, recompute it
    /// with the injection (`None` = keep `out`).
    pub(super) fn consult(&self, l: usize, x: &Tensor, out: &Tensor, past: Option<&(Tensor, Tensor)>, ctx: &LayerCtx, u: &mut Uaor) -> Result<Option<Tensor>> {
        if !u.controller.any_wants_entropy(l) {
            return Ok(None);
        }
        timed_uaor(|| -> Result<Option<Tensor>> {
            let entropies = self.lens_entropies(l, out, u)?;
            match u.controller.observe(l, &entropies).into_iter().any(|r| r) {
                true => Ok(Some(self.layer_forward(l, x, past, ctx, Some(u))?.0)),
                false => Ok(None),
            }
        })
    }

    /// Runs UaOR's logit lens through a copy of the LM head in `dtype` (e.g. BF16 to halve
    /// the bytes it reads per layer): an approximation, opt-in; the model's own dtype turns it
    /// off. The logits that pick tokens keep the full head.
    pub fn set_lens_dtype(&mut self, dtype: DType) -> Result<()> {
        if dtype == self.dtype {
            self.lens_head = None;
            return Ok(());
        }
        let (v, d) = (self.cfg.vocab_size, self.cfg.hidden_size);
        let weight = match &self.head_source {
            Some(h) => get_checked(&h.0.clone().set_dtype(dtype), &[v, d], "weight")?,
            None => return Err(Error::Config("this decoder has no lm_head for a lens copy".into())),
        };
        self.lens_head = Some(Arc::new(Head::new(weight)?));
        Ok(())
    }

    /// The lens' logits (f32 when the copy is in use).
    fn lens_logits(&self, normed: &Tensor) -> Result<Tensor> {
        if let Some(head) = self.lens_head.as_ref().or(self.lm_head.as_ref()) {
            let (v, d) = (self.cfg.vocab_size, self.cfg.hidden_size);
            crate::probe::count_lens(normed.elem_count() / d.max(1), v, d, head.dtype().size_in_bytes());
        }
        match &self.lens_head {
            Some(h) => Ok(h.forward(&normed.to_dtype(h.input_dtype(normed.dtype()))?)?.to_dtype(DType::F32)?),
            None => self.logits(normed),
        }
    }

    /// Replaces, per marked sample, the sub-layer output `f` by its UaOR blend; others keep
    /// `f` bit for bit.
    pub(super) fn inject(&self, l: usize, site: Site, x: &Tensor, f: Tensor, ctx: &LayerCtx, uaor: Option<&Uaor>) -> Result<Tensor> {
        let Some(u) = uaor else { return Ok(f) };
        if !u.controller.any_injection(l, site) {
            return Ok(f);
        }
        timed_uaor(|| self.blend(l, site, x, f, ctx, u))
    }

    fn blend(&self, l: usize, site: Site, x: &Tensor, f: Tensor, ctx: &LayerCtx, u: &Uaor) -> Result<Tensor> {
        let mut rows = Vec::with_capacity(f.dim(0)?);
        for b in 0..f.dim(0)? {
            let fb = f.get(b)?;
            let memory = u.samples.get(b).and_then(|s| s.memory.as_ref());
            rows.push(match (u.controller.injection(l, site, b), memory) {
                (Some(p), Some(m)) => uaor::reinject(&x.get(b)?, &fb, &ModelMemory(m), ctx.real_rows[b].as_ref(), p)?,
                _ => fb,
            });
        }
        // One sample (a robot's request): no copy to stack.
        match rows.len() {
            1 => Ok(rows.remove(0).unsqueeze(0)?),
            _ => Ok(Tensor::stack(&rows, 0)?),
        }
    }

    /// Action Entropy of layer `l`'s output for the samples that want it: only their action
    /// rows go through the final norm and LM head, in one projection for the batch.
    fn lens_entropies(&self, l: usize, out: &Tensor, u: &Uaor) -> Result<Vec<Option<f32>>> {
        let batch = out.dim(0)?;
        let mut picked = Vec::new();
        let mut spans = vec![None; batch];
        let mut offset = 0;
        for (b, span) in spans.iter_mut().enumerate() {
            let positions = u.samples.get(b).map_or(&[][..], |s| &s.action_positions[..]);
            if !u.controller.wants_entropy(l, b) || positions.is_empty() {
                continue;
            }
            let idx: Vec<u32> = positions.iter().map(|&p| p as u32).collect();
            picked.push(out.get(b)?.index_select(&Tensor::new(idx.as_slice(), &self.device)?, 0)?);
            *span = Some((offset, idx.len()));
            offset += idx.len();
        }
        if picked.is_empty() {
            return Ok(spans.iter().map(|_| None).collect());
        }
        let logits = self.lens_logits(&self.norm.forward(&Tensor::cat(&picked, 0)?)?)?;
        // One call for the batch: on a GPU the logits stay there and one float per sample
        // comes back.
        let wanted: Vec<(usize, usize, usize)> = spans.iter().enumerate().filter_map(|(b, s)| s.map(|(start, n)| (start, n, u.controller.top_k(b)))).collect();
        let mut entropies = uaor::action_entropies(&logits, &wanted)?.into_iter();
        Ok(spans.iter().map(|s| s.and_then(|_| entropies.next())).collect())
    }
}
