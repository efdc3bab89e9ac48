//! Strict weights: the config and the tensors must describe the same model.
//!
//! A `config.json` with fewer layers than its checkpoint used to load silently and serve a
//! different, truncated model. Now each var builder a family loads from logs the tensors it
//! serves, and once the model is built [`WeightUse::check`] refuses the tensors nobody read,
//! naming them by layer ("weights hold layers 0–3 of `…layers`, config.json says 2"). Official
//! layouts do hold tensors that inference never needs (a ViT's last block behind Prismatic's
//! read-out, pooling heads, tied copies): each family lists those patterns with the reason.
//! `allow_unused_weights` turns the refusal into a warning, for deliberate truncation. The
//! other direction, a layer the config needs but the weights lack, is [`missing_layer`].

use std::collections::{BTreeSet, HashSet};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, PoisonError};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;

use crate::{Error, Result};

/// Unread names listed one by one in a message before the rest are only counted.
const LISTED: usize = 6;

/// The names a set of var builders served (shared: clones of a var builder log to one set).
type ReadLog = Arc<Mutex<HashSet<String>>>;

/// The tensors of one checkpoint source (a directory's safetensors, a `.pt`, a head file) and
/// which of them the model read while it was built.
#[derive(Debug)]
pub struct WeightUse {
    source: PathBuf,
    names: Vec<String>,
    read: ReadLog,
}

/// A backend that logs the name of every tensor it serves.
struct Logged<B> {
    inner: B,
    read: ReadLog,
}

impl<B> Logged<B> {
    fn note(&self, name: &str, t: candle_core::Result<Tensor>) -> candle_core::Result<Tensor> {
        if t.is_ok() {
            // A poisoned log still holds every name inserted before the panic.
            self.read.lock().unwrap_or_else(PoisonError::into_inner).insert(name.to_string());
        }
        t
    }
}

impl<B: SimpleBackend> SimpleBackend for Logged<B> {
    fn get(&self, s: Shape, name: &str, h: candle_nn::Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.note(name, self.inner.get(s, name, h, dtype, dev))
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.note(name, self.inner.get_unchecked(name, dtype, dev))
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.inner.contains_tensor(name)
    }
}

impl WeightUse {
    /// A var builder over `backend`, which holds `names` (read from `source`), that logs each
    /// tensor it serves; and the record to [`check`](Self::check) once the model is built.
    pub fn logged(backend: impl SimpleBackend + 'static, names: Vec<String>, source: &Path, dtype: DType, device: &Device) -> (VarBuilder<'static>, Self) {
        let read = ReadLog::default();
        let vb = VarBuilder::from_backend(Box::new(Logged { inner: backend, read: read.clone() }), dtype, device.clone());
        (vb, Self { source: source.to_path_buf(), names, read })
    }

    /// [`logged`](Self::logged) over tensors already in memory (OpenVLA-OFT's head files).
    pub fn logged_tensors(tensors: std::collections::HashMap<String, Tensor>, source: &Path, dtype: DType, device: &Device) -> (VarBuilder<'static>, Self) {
        let names = tensors.keys().cloned().collect();
        Self::logged(tensors, names, source, dtype, device)
    }

    /// The names never read, sorted.
    pub fn unread(&self) -> Vec<&str> {
        let read = self.read.lock().unwrap_or_else(PoisonError::into_inner);
        let mut names: Vec<&str> = self.names.iter().filter(|n| !read.contains(*n)).map(String::as_str).collect();
        names.sort_unstable();
        names
    }

    /// Ok when every tensor was read or matches one of `allowed` (patterns where `*` stands
    /// for any run of characters: the family's legitimately unused names). Otherwise
    /// [`Error::UnusedTensors`] naming the rest by layer, or with `allow_unused` a warning.
    pub fn check(&self, allowed: &[String], allow_unused: bool) -> Result<()> {
        let unread = self.unread();
        let (expected, unused): (Vec<&str>, Vec<&str>) = unread.into_iter().partition(|n| allowed.iter().any(|p| glob(p, n)));
        if !expected.is_empty() {
            tracing::debug!(source = %self.source.display(), tensors = expected.len(), "checkpoint tensors this family's inference never reads (allowed)");
        }
        if unused.is_empty() {
            return Ok(());
        }
        let summary = self.summary(&unused, allowed);
        if allow_unused {
            tracing::warn!(source = %self.source.display(), tensors = unused.len(), "{summary}; loading anyway (allow_unused_weights = true)");
            return Ok(());
        }
        Err(Error::UnusedTensors { path: self.source.clone(), summary })
    }

    /// The unused names, layered ones as one line per layer list, the others listed.
    fn summary(&self, unused: &[&str], allowed: &[String]) -> String {
        let lists: BTreeSet<&str> = unused.iter().filter_map(|n| layer_of(n)).map(|(list, _)| list).collect();
        let mut parts: Vec<String> = lists.iter().map(|list| self.layer_line(list, allowed)).collect();
        let plain: Vec<&str> = unused.iter().copied().filter(|n| layer_of(n).is_none()).collect();
        if !plain.is_empty() {
            parts.push(format!("{} tensors no module reads: {}", plain.len(), listed(&plain)));
        }
        parts.join("; ")
    }

    /// "weights hold layers 0–3 of `list`, config.json says 2": the layers the config built
    /// are those with a tensor that was read (or that the family expects to stay unread).
    fn layer_line(&self, list: &str, allowed: &[String]) -> String {
        let read = self.read.lock().unwrap_or_else(PoisonError::into_inner);
        let in_list = || self.names.iter().filter_map(|n| layer_of(n).filter(|(l, _)| *l == list).map(|(_, i)| (n, i)));
        let held: BTreeSet<usize> = in_list().map(|(_, i)| i).collect();
        let built: BTreeSet<usize> = in_list().filter(|(n, _)| read.contains(*n) || allowed.iter().any(|p| glob(p, n))).map(|(_, i)| i).collect();
        format!("weights hold layers {} of `{list}`, config.json says {}", ranges(&held), built.len())
    }
}

/// `e`, raised while building layer `i` of the `configured` ones under `list` (the var builder
/// at the layer list, e.g. `…layers` or `…blocks`): when the tensor is missing because the
/// weights end before layer `i`, [`Error::MissingLayers`] with the layers they hold. Other
/// errors, and a tensor missing from only some layers, pass through unchanged.
pub fn missing_layer(e: Error, list: &VarBuilder, i: usize, configured: usize) -> Error {
    let Error::MissingTensor { name, expected } = &e else { return e };
    let prefix = match list.prefix() {
        p if p.is_empty() => format!("{i}."),
        p => format!("{p}.{i}."),
    };
    let Some(suffix) = name.strip_prefix(&prefix) else { return e };
    let holds = |k: usize| list.contains_tensor(&format!("{k}.{suffix}"));
    if i == 0 || !(0..i).all(holds) || holds(i + 1) {
        return e;
    }
    let held = ranges(&(0..i).collect());
    Error::MissingLayers { name: name.clone(), expected: expected.clone(), held, configured }
}

/// The layer list and index of a layered name: the part before its first numeric component
/// (`language_model.model.layers.2.mlp.up_proj.weight` → `language_model.model.layers`, 2).
fn layer_of(name: &str) -> Option<(&str, usize)> {
    let mut start = 0;
    for part in name.split('.') {
        if start > 0 && !part.is_empty() && part.bytes().all(|b| b.is_ascii_digit()) {
            return part.parse().ok().map(|i| (&name[..start - 1], i));
        }
        start += part.len() + 1;
    }
    None
}

/// `0–3`, or `0–1, 4` with gaps.
fn ranges(indices: &BTreeSet<usize>) -> String {
    let mut runs: Vec<(usize, usize)> = Vec::new();
    for &i in indices {
        match runs.last_mut() {
            Some((_, end)) if *end + 1 == i => *end = i,
            _ => runs.push((i, i)),
        }
    }
    let run = |&(a, b): &(usize, usize)| if a == b { a.to_string() } else { format!("{a}–{b}") };
    runs.iter().map(run).collect::<Vec<_>>().join(", ")
}

/// The first few names in backticks, then how many more.
fn listed(names: &[&str]) -> String {
    let shown: Vec<String> = names.iter().take(LISTED).map(|n| format!("`{n}`")).collect();
    match names.len().saturating_sub(LISTED) {
        0 => shown.join(", "),
        more => format!("{} and {more} more", shown.join(", ")),
    }
}

/// Whether `name` matches `pattern`, in which `*` stands for any run of characters.
fn glob(pattern: &str, name: &str) -> bool {
    let mut pieces = pattern.split('*');
    let first = pieces.next().unwrap_or_default();
    let Some(mut rest) = name.strip_prefix(first) else { return false };
    let pieces: Vec<&str> = pieces.collect();
    let Some((last, middle)) = pieces.split_last() else { return rest.is_empty() };
    for piece in middle {
        match rest.find(piece) {
            Some(at) => rest = &rest[at + piece.len()..],
            None => return false,
        }
    }
    rest.len() >= last.len() && rest.ends_with(last)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A log over tensors named `names` (all `[1]`), and the var builder that reads them.
    fn tracked(names: &[&str]) -> (VarBuilder<'static>, WeightUse) {
        let tensors = names.iter().map(|n| (n.to_string(), Tensor::zeros(1, DType::F32, &Device::Cpu).unwrap())).collect();
        WeightUse::logged_tensors(tensors, Path::new("ckpt"), DType::F32, &Device::Cpu)
    }

    fn layered(layers: usize) -> Vec<String> {
        (0..layers).flat_map(|i| ["q.weight", "k.weight"].map(|t| format!("lm.layers.{i}.{t}"))).chain(["lm.norm.weight".into()]).collect()
    }

    #[test]
    fn globs_match_any_run_of_characters() {
        assert!(glob("a.*.inv_freq", "a.layers.3.rotary_emb.inv_freq"));
        assert!(glob("v.blocks.2.*", "v.blocks.2.attn.qkv.weight"));
        assert!(!glob("v.blocks.2.*", "v.blocks.23.attn.qkv.weight"));
        assert!(glob("exact", "exact") && !glob("exact", "exactly") && !glob("*ab*ab", "ab"));
    }

    #[test]
    fn layer_lists_and_ranges() {
        assert_eq!(layer_of("lm.layers.12.mlp.weight"), Some(("lm.layers", 12)));
        assert_eq!(layer_of("lm.norm.weight"), None);
        assert_eq!(layer_of("0.weight"), None);
        assert_eq!(ranges(&[0, 1, 2, 3].into()), "0–3");
        assert_eq!(ranges(&[0, 1, 4, 6, 7].into()), "0–1, 4, 6–7");
    }

    #[test]
    fn unread_layers_are_an_error_naming_the_layers() {
        let names = layered(4);
        let (vb, used) = tracked(&names.iter().map(String::as_str).collect::<Vec<_>>());
        for i in 0..2 {
            for t in ["q", "k"] {
                vb.pp(format!("lm.layers.{i}.{t}")).get(1, "weight").unwrap();
            }
        }
        vb.pp("lm.norm").get(1, "weight").unwrap();
        let e = used.check(&[], false).unwrap_err();
        assert!(matches!(e, Error::UnusedTensors { .. }), "{e:?}");
        assert!(e.to_string().contains("weights hold layers 0–3 of `lm.layers`, config.json says 2"), "{e}");
        assert_eq!(used.unread().len(), 4);
        // Allowed by the family, or permitted: loads.
        used.check(&["lm.layers.2.*".into(), "lm.layers.3.*".into()], false).unwrap();
        used.check(&[], true).unwrap();
    }

    #[test]
    fn unread_plain_tensors_are_listed_and_none_read_says_zero() {
        let (vb, used) = tracked(&["lm.layers.0.q.weight", "extra.bias", "head.weight"]);
        vb.get(1, "head.weight").unwrap();
        let e = used.check(&[], false).unwrap_err().to_string();
        assert!(e.contains("weights hold layers 0 of `lm.layers`, config.json says 0"), "{e}");
        assert!(e.contains("1 tensors no module reads: `extra.bias`"), "{e}");
    }

    #[test]
    fn a_missing_layer_names_the_layers_the_weights_hold() {
        let names = layered(4);
        let (vb, _) = tracked(&names.iter().map(String::as_str).collect::<Vec<_>>());
        let list = vb.pp("lm.layers");
        let e = crate::checkpoint::get_checked(&list.pp(4), 1, "q.weight").unwrap_err();
        let e = missing_layer(e, &list, 4, 6);
        assert!(matches!(e, Error::MissingLayers { ref held, configured: 6, .. } if held == "0–3"), "{e:?}");
        assert_eq!(e.to_string(), "missing tensor `lm.layers.4.q.weight` (expected shape [1]): weights hold layers 0–3, config.json says 6");
        // Missing from one layer in the middle: the plain error.
        let (vb, _) = tracked(&["lm.layers.0.q.weight", "lm.layers.2.q.weight"]);
        let list = vb.pp("lm.layers");
        let e = missing_layer(crate::checkpoint::get_checked(&list.pp(1), 1, "q.weight").unwrap_err(), &list, 1, 3);
        assert!(matches!(e, Error::MissingTensor { .. }), "{e:?}");
    }
}
