//! Attention masks and the KV cache.
//!
//! Every mask kind is one rule over per-position block ids: query `i` sees key `j` iff
//! `block[j] <= block[i]` and key `j` is real. Causal = one block per position, fully
//! bidirectional = one block, prefix-LM / π0's pattern = prefix block 0, then later blocks.

use candle_core::{Device, Tensor};

use crate::{Error, Result};

/// How positions are grouped into attention blocks.
#[derive(Clone, Debug, PartialEq)]
pub enum MaskKind {
    Causal,
    Bidirectional,
    /// Block id per key position, per sample (covering cached and new positions).
    Blocks(Vec<Vec<u32>>),
}

/// The mask of one forward: the block rule plus which key positions are real.
#[derive(Clone, Debug, PartialEq)]
pub struct AttentionMask {
    pub kind: MaskKind,
    /// Per sample, per key position (cached + new): false for padding. `None` = all real.
    pub key_valid: Option<Vec<Vec<bool>>>,
}

/// Large negative, not -inf: a query whose keys are all padding gets a uniform (ignored)
/// distribution instead of NaN.
const MASKED: f32 = f32::MIN;

impl AttentionMask {
    pub fn causal() -> Self {
        Self { kind: MaskKind::Causal, key_valid: None }
    }

    pub fn bidirectional() -> Self {
        Self { kind: MaskKind::Bidirectional, key_valid: None }
    }

    pub fn blocks(ids: Vec<Vec<u32>>) -> Self {
        Self { kind: MaskKind::Blocks(ids), key_valid: None }
    }

    /// Marks positions at or past `valid_len[b]` as padding (right padding).
    pub fn with_valid_lengths(mut self, valid_len: &[usize], total: usize) -> Self {
        self.key_valid = Some(valid_len.iter().map(|&n| (0..total).map(|j| j < n).collect()).collect());
        self
    }

    pub fn with_key_valid(mut self, key_valid: Vec<Vec<bool>>) -> Self {
        self.key_valid = Some(key_valid);
        self
    }

    /// Whether sample `b`'s key `j` is real.
    pub fn is_real(&self, b: usize, j: usize) -> bool {
        self.key_valid.as_ref().is_none_or(|v| v.get(b).and_then(|r| r.get(j)).copied().unwrap_or(false))
    }

    fn block(&self, b: usize, j: usize) -> Result<u32> {
        match &self.kind {
            MaskKind::Causal => Ok(j as u32),
            MaskKind::Bidirectional => Ok(0),
            MaskKind::Blocks(ids) => ids
                .get(b)
                .and_then(|r| r.get(j))
                .copied()
                .ok_or_else(|| Error::InvalidInput { field: "mask.block_ids".into(), message: format!("sample {b} has no block id for position {j}") }),
        }
    }

    /// Additive f32 mask `[B, 1, S, T]` for `S` new queries after `past` cached positions
    /// (`T = past + S`), or `None` when nothing is masked.
    pub fn to_tensor(&self, batch: usize, past: usize, seq: usize, dev: &Device) -> Result<Option<Tensor>> {
        if self.kind == MaskKind::Bidirectional && self.key_valid.is_none() {
            return Ok(None);
        }
        if self.kind == MaskKind::Causal && self.key_valid.is_none() && seq == 1 {
            return Ok(None);
        }
        let total = past + seq;
        let mut data = Vec::with_capacity(batch * seq * total);
        for b in 0..batch {
            let blocks = (0..total).map(|j| self.block(b, j)).collect::<Result<Vec<_>>>()?;
            for i in past..total {
                for (j, &bj) in blocks.iter().enumerate() {
                    let seen = bj <= blocks[i] && self.is_real(b, j);
                    data.push(if seen { 0.0 } else { MASKED });
                }
            }
        }
        Ok(Some(Tensor::from_vec(data, (batch, 1, seq, total), dev)?))
    }

    /// Per sample, the indices (u32) of the real rows among the `seq` new positions, or
    /// `None` when all of them are real.
    pub fn real_rows(&self, b: usize, past: usize, seq: usize, dev: &Device) -> Result<Option<Tensor>> {
        if self.key_valid.is_none() {
            return Ok(None);
        }
        let rows: Vec<u32> = (0..seq).filter(|&i| self.is_real(b, past + i)).map(|i| i as u32).collect();
        if rows.len() == seq {
            return Ok(None);
        }
        Ok(Some(Tensor::new(rows.as_slice(), dev)?))
    }
}

/// Right-pads per-sample sequences `[L_i, d]` with zeros into one `[B, max L, d]` batch and
/// marks the padding keys in `mask` (left as is when all lengths agree).
pub fn pad_batch(seqs: &[&Tensor], mask: AttentionMask) -> Result<(Tensor, AttentionMask)> {
    let lens = seqs.iter().map(|s| s.dim(0)).collect::<candle_core::Result<Vec<_>>>()?;
    let max = lens.iter().copied().max().unwrap_or(0);
    let padded = seqs
        .iter()
        .zip(&lens)
        .map(|(s, &n)| {
            if n == max {
                return Ok((*s).clone());
            }
            let pad = Tensor::zeros((max - n, s.dim(1)?), s.dtype(), s.device())?;
            Ok(Tensor::cat(&[*s, &pad], 0)?)
        })
        .collect::<Result<Vec<_>>>()?;
    let mask = if lens.iter().any(|&n| n != max) { mask.with_valid_lengths(&lens, max) } else { mask };
    Ok((Tensor::stack(&padded, 0)?, mask))
}

/// Keys and values of every layer, `[B, kv_heads, T, head_dim]`, for autoregressive
/// decoding and for π0's prefix reuse (another decoder may read it).
#[derive(Clone, Debug, Default)]
pub struct KvCache {
    layers: Vec<Option<(Tensor, Tensor)>>,
}

impl KvCache {
    pub fn new(num_layers: usize) -> Self {
        Self { layers: vec![None; num_layers] }
    }

    /// Cached positions (0 when empty).
    pub fn seq_len(&self) -> usize {
        self.layers.first().and_then(|l| l.as_ref()).map_or(0, |(k, _)| k.dims()[2])
    }

    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }

    pub fn get(&self, layer: usize) -> Option<&(Tensor, Tensor)> {
        self.layers.get(layer).and_then(|l| l.as_ref())
    }

    /// The cache of the samples `idx` (u32 indices into the batch), in that order.
    pub fn select(&self, idx: &Tensor) -> Result<Self> {
        let layers = self
            .layers
            .iter()
            .map(|l| match l {
                Some((k, v)) => Ok(Some((k.index_select(idx, 0)?, v.index_select(idx, 0)?))),
                None => Ok(None),
            })
            .collect::<Result<_>>()?;
        Ok(Self { layers })
    }

    pub fn set(&mut self, layer: usize, kv: (Tensor, Tensor)) -> Result<()> {
        let n = self.layers.len();
        let slot = self.layers.get_mut(layer).ok_or_else(|| Error::Config(format!("KV cache has {n} layers, layer {layer} requested")))?;
        *slot = Some(kv);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seen(m: &AttentionMask, past: usize, seq: usize) -> Vec<Vec<bool>> {
        let t = m.to_tensor(1, past, seq, &Device::Cpu).unwrap().unwrap();
        let v = t.squeeze(0).unwrap().squeeze(0).unwrap().to_vec2::<f32>().unwrap();
        v.into_iter().map(|r| r.into_iter().map(|x| x == 0.0).collect()).collect()
    }

    #[test]
    fn block_rule_gives_causal_prefix_and_padding() {
        let c = seen(&AttentionMask::causal(), 0, 3);
        assert_eq!(c, vec![vec![true, false, false], vec![true, true, false], vec![true, true, true]]);
        // π0-like: prefix [0, 0], state [1], actions [2, 2].
        let p = seen(&AttentionMask::blocks(vec![vec![0, 0, 1, 2, 2]]), 0, 5);
        assert_eq!(p[0], vec![true, true, false, false, false]);
        assert_eq!(p[2], vec![true, true, true, false, false]);
        assert_eq!(p[3], vec![true, true, true, true, true]);
        let pad = AttentionMask::bidirectional().with_valid_lengths(&[2], 3);
        assert_eq!(seen(&pad, 0, 3)[0], vec![true, true, false]);
        // With a cache: the last query row of a causal mask over 2 past + 1 new.
        let cached = AttentionMask::causal().with_valid_lengths(&[3], 3);
        assert_eq!(seen(&cached, 2, 1), vec![vec![true, true, true]]);
        assert!(AttentionMask::bidirectional().to_tensor(1, 0, 4, &Device::Cpu).unwrap().is_none());
    }
}
