//! Checkpoint loading: safetensors (single, sharded, corrupt), torch pickles (flat f32/bf16,
//! views, nested CogACT layout) against safetensors truths written by
//! `tools/reference/pt_fixtures.py`, OFT head discovery, statistics, tokenizer, hf:// cache.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use vla_models::checkpoint::{self, DatasetStatistics, HubOptions, TorchArchive, Weights};
use vla_models::Error;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/checkpoint").join(name)
}

/// A fresh, unique directory under the system temp dir.
fn tmpdir(tag: &str) -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    let dir = std::env::temp_dir().join(format!("vla-ckpt-{tag}-{}-{}-{nanos}", std::process::id(), N.fetch_add(1, Ordering::Relaxed)));
    std::fs::create_dir_all(&dir).expect("create temp dir");
    dir
}

/// Same dtype, shape and values (bit-exact for the fixture's dtypes via f64).
fn assert_same(name: &str, got: &Tensor, want: &Tensor) -> Result<()> {
    assert_eq!(got.dtype(), want.dtype(), "{name}: dtype");
    assert_eq!(got.dims(), want.dims(), "{name}: shape");
    let g = got.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
    let w = want.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
    assert_eq!(g, w, "{name}: values");
    Ok(())
}

fn expected(stem: &str) -> Result<HashMap<String, Tensor>> {
    Ok(candle_core::safetensors::load(fixture(&format!("{stem}.expected.safetensors")), &Device::Cpu)?)
}

fn sample_tensors() -> Result<HashMap<String, Tensor>> {
    let dev = Device::Cpu;
    let mut m = HashMap::new();
    m.insert("model.embed.weight".to_string(), Tensor::arange(0f32, 6., &dev)?.reshape((2, 3))?);
    m.insert("model.norm.weight".to_string(), Tensor::new(&[1.5f32, -2., 0.25, 4.], &dev)?.to_dtype(DType::BF16)?);
    m.insert("head.bias".to_string(), Tensor::new(&[7f32, 8.], &dev)?);
    Ok(m)
}

fn checkpoint_err(e: Error) -> (PathBuf, String) {
    match e {
        Error::Checkpoint { path, message } => (path, message),
        other => panic!("expected Error::Checkpoint, got {other:?}"),
    }
}

// ---------------------------------------------------------------- safetensors

#[test]
fn single_safetensors_load_and_var_builder() -> Result<()> {
    let dir = tmpdir("single");
    let tensors = sample_tensors()?;
    candle_core::safetensors::save(&tensors, dir.join("model.safetensors"))?;

    let w = Weights::open(&dir)?;
    assert_eq!(w.files(), &[dir.join("model.safetensors")]);
    assert_eq!(w.keys().collect::<Vec<_>>(), ["head.bias", "model.embed.weight", "model.norm.weight"]);
    assert!(w.has_prefix("model."));
    assert!(w.has_prefix("model.norm"));
    assert!(!w.has_prefix("model.paligemma_with_expert."));
    assert!(!w.has_prefix("zzz"));
    assert_eq!(w.keys_with_prefix("model.").collect::<Vec<_>>(), ["model.embed.weight", "model.norm.weight"]);
    assert_eq!(w.first_present(&["lm_head.weight", "head.bias"]), Some("head.bias"));
    assert_eq!(w.shape("model.embed.weight"), Some(&[2usize, 3][..]));
    assert_eq!(w.stored_dtype("model.norm.weight"), Some("BF16"));

    let t = w.get("model.embed.weight", &[2, 3], DType::F32, &Device::Cpu)?;
    assert_same("embed", &t, &tensors["model.embed.weight"])?;
    let n = w.get("model.norm.weight", &[4], DType::F32, &Device::Cpu)?;
    assert_eq!(n.to_vec1::<f32>()?, [1.5, -2., 0.25, 4.]);

    for dtype in [DType::F32, DType::BF16, DType::F16] {
        let vb = w.var_builder(dtype, &Device::Cpu)?;
        let t = checkpoint::get_checked(&vb.pp("model").pp("embed"), (2, 3), "weight")?;
        assert_eq!(t.dtype(), dtype);
        assert_eq!(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?, [0., 1., 2., 3., 4., 5.]);
    }
    let stored = w.load_all_stored(&Device::Cpu)?;
    for (k, v) in &tensors {
        assert_same(k, &stored[k], v)?;
    }
    Ok(())
}

fn write_sharded(dir: &Path) -> Result<HashMap<String, Tensor>> {
    let all = sample_tensors()?;
    let shard1: HashMap<_, _> = all.iter().filter(|(k, _)| k.starts_with("model.embed")).map(|(k, v)| (k.clone(), v.clone())).collect();
    let shard2: HashMap<_, _> = all.iter().filter(|(k, _)| !k.starts_with("model.embed")).map(|(k, v)| (k.clone(), v.clone())).collect();
    let (n1, n2) = ("model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors");
    candle_core::safetensors::save(&shard1, dir.join(n1))?;
    candle_core::safetensors::save(&shard2, dir.join(n2))?;
    let mut map = serde_json::Map::new();
    for k in shard1.keys() {
        map.insert(k.clone(), n1.into());
    }
    for k in shard2.keys() {
        map.insert(k.clone(), n2.into());
    }
    let index = serde_json::json!({"metadata": {"total_size": 0}, "weight_map": map});
    std::fs::write(dir.join("model.safetensors.index.json"), index.to_string())?;
    Ok(all)
}

#[test]
fn sharded_safetensors_load() -> Result<()> {
    let dir = tmpdir("sharded");
    let all = write_sharded(&dir)?;
    let w = Weights::open(&dir)?;
    assert_eq!(w.files().len(), 2);
    assert_eq!(w.len(), 3);
    assert_eq!(w.file_of("model.embed.weight"), Some(dir.join("model-00001-of-00002.safetensors").as_path()));
    assert_eq!(w.file_of("head.bias"), Some(dir.join("model-00002-of-00002.safetensors").as_path()));
    let vb = w.var_builder(DType::F32, &Device::Cpu)?;
    for (k, v) in &all {
        let got = checkpoint::get_checked(&vb, v.shape().clone(), k)?;
        assert_same(k, &got, &v.to_dtype(DType::F32)?)?;
    }
    Ok(())
}

#[test]
fn missing_shard_is_named() -> Result<()> {
    let dir = tmpdir("missing-shard");
    write_sharded(&dir)?;
    std::fs::remove_file(dir.join("model-00002-of-00002.safetensors"))?;
    let (path, message) = checkpoint_err(Weights::open(&dir).unwrap_err());
    assert_eq!(path, dir.join("model-00002-of-00002.safetensors"));
    assert!(message.contains("missing"), "{message}");
    Ok(())
}

#[test]
fn index_entry_not_in_its_shard_is_reported() -> Result<()> {
    let dir = tmpdir("bad-index");
    write_sharded(&dir)?;
    let index_path = dir.join("model.safetensors.index.json");
    let mut index: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&index_path)?)?;
    index["weight_map"]["head.bias"] = "model-00001-of-00002.safetensors".into();
    std::fs::write(&index_path, index.to_string())?;
    let (path, message) = checkpoint_err(Weights::open(&dir).unwrap_err());
    assert_eq!(path, dir.join("model-00001-of-00002.safetensors"));
    assert!(message.contains("head.bias"), "{message}");
    Ok(())
}

/// An index may name only files inside its checkpoint: a `..`, an absolute path or a symlink
/// leading out is refused naming the entry, and nothing of the outside file is read or quoted.
#[test]
fn index_entries_outside_the_checkpoint_are_refused() -> Result<()> {
    let outside = tmpdir("outside");
    std::fs::write(outside.join("secret.safetensors"), "SECRET-CONTENT-0123456789")?;
    let escape = format!("../{}/secret.safetensors", outside.file_name().and_then(|n| n.to_str()).unwrap_or_default());
    let absolute = outside.join("secret.safetensors").display().to_string();
    for (tag, entry) in [("dotdot", escape.as_str()), ("absolute", absolute.as_str()), ("symlink", "link.safetensors")] {
        let dir = tmpdir(&format!("escape-{tag}"));
        write_sharded(&dir)?;
        #[cfg(unix)]
        std::os::unix::fs::symlink(outside.join("secret.safetensors"), dir.join("link.safetensors"))?;
        let index_path = dir.join("model.safetensors.index.json");
        let mut index: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&index_path)?)?;
        index["weight_map"]["head.bias"] = entry.into();
        std::fs::write(&index_path, index.to_string())?;
        let (path, message) = checkpoint_err(Weights::open(&dir).unwrap_err());
        assert_eq!(path, dir, "{tag}");
        assert!(message.contains(&format!("`{entry}`")), "{tag}: {message}");
        assert!(!message.contains("SECRET") && !message.contains("header"), "{tag}: {message}");
    }
    Ok(())
}

/// A Hugging Face cache snapshot's files are symlinks into the repo's `blobs/`: they load. A
/// symlink out of the repo folder, or a head file (found by name, not by index) leading out of
/// the checkpoint, is refused.
#[cfg(unix)]
#[test]
fn hub_snapshot_symlinks_load_and_found_files_stay_inside() -> Result<()> {
    use std::os::unix::fs::symlink;
    let repo = tmpdir("models--org--name");
    let (blobs, snap) = (repo.join("blobs"), repo.join("snapshots").join("abc123"));
    std::fs::create_dir_all(&blobs)?;
    std::fs::create_dir_all(&snap)?;
    let staged = tmpdir("staged");
    let want = write_sharded(&staged)?;
    for entry in std::fs::read_dir(&staged)? {
        let name = entry?.file_name();
        let blob = blobs.join(format!("blob-{}", name.to_string_lossy()));
        std::fs::copy(staged.join(&name), &blob)?;
        symlink(Path::new("../../blobs").join(blob.file_name().unwrap_or_default()), snap.join(&name))?;
    }
    let w = Weights::open(&snap)?;
    assert_eq!(w.len(), want.len());
    let outside = tmpdir("outside-head");
    std::fs::write(outside.join("x"), "SECRET")?;
    symlink(outside.join("x"), snap.join("action_head--100_checkpoint.pt"))?;
    let err = checkpoint::find_oft_head(&snap, "action_head").err().map(|e| e.to_string()).unwrap_or_default();
    assert!(err.contains("action_head--100_checkpoint.pt") && err.contains("leading out") && !err.contains("SECRET"), "{err}");
    Ok(())
}

#[test]
fn no_weights_in_dir() {
    let dir = tmpdir("empty");
    let (path, message) = checkpoint_err(Weights::open(&dir).unwrap_err());
    assert_eq!(path, dir);
    assert!(message.contains("model.safetensors"), "{message}");
}

#[test]
fn truncated_or_corrupt_safetensors_names_the_file() -> Result<()> {
    // Data shorter than the header says.
    let dir = tmpdir("truncated");
    write_sharded(&dir)?;
    let shard = dir.join("model-00002-of-00002.safetensors");
    let bytes = std::fs::read(&shard)?;
    std::fs::write(&shard, &bytes[..bytes.len() - 4])?;
    let err = Weights::open(&dir).unwrap_err();
    let text = err.to_string();
    let (path, message) = checkpoint_err(err);
    assert_eq!(path, shard);
    assert!(message.contains("truncated"), "{message}");
    assert!(text.contains("model-00002-of-00002.safetensors"), "{text}");

    // Header cut in the middle.
    let dir = tmpdir("cut-header");
    candle_core::safetensors::save(&sample_tensors()?, dir.join("model.safetensors"))?;
    let file = dir.join("model.safetensors");
    let bytes = std::fs::read(&file)?;
    std::fs::write(&file, &bytes[..40])?;
    let (path, message) = checkpoint_err(Weights::open(&dir).unwrap_err());
    assert_eq!(path, file);
    assert!(message.contains("header length"), "{message}");

    // Garbage header.
    let mut garbage = 16u64.to_le_bytes().to_vec();
    garbage.extend_from_slice(b"{not json at all");
    std::fs::write(&file, &garbage)?;
    let (path, message) = checkpoint_err(Weights::open(&dir).unwrap_err());
    assert_eq!(path, file);
    assert!(message.contains("corrupt safetensors header"), "{message}");

    // Too short to be safetensors.
    std::fs::write(&file, b"abc")?;
    let (path, _) = checkpoint_err(Weights::open(&dir).unwrap_err());
    assert_eq!(path, file);
    Ok(())
}

#[test]
fn missing_tensor_and_wrong_shape_messages() -> Result<()> {
    let dir = tmpdir("shapes");
    candle_core::safetensors::save(&sample_tensors()?, dir.join("model.safetensors"))?;
    let w = Weights::open(&dir)?;

    let err = w.get("model.nope.weight", &[4, 2], DType::F32, &Device::Cpu).unwrap_err();
    assert!(matches!(&err, Error::MissingTensor { name, expected } if name == "model.nope.weight" && expected == &[4, 2]), "{err:?}");
    assert_eq!(err.to_string(), "missing tensor `model.nope.weight` (expected shape [4, 2])");

    let err = w.get("model.embed.weight", &[3, 2], DType::F32, &Device::Cpu).unwrap_err();
    assert!(matches!(&err, Error::ShapeMismatch { .. }), "{err:?}");
    assert_eq!(err.to_string(), "tensor `model.embed.weight`: expected shape [3, 2], found [2, 3]");

    // The same through a VarBuilder, with the prefix in the name.
    let vb = w.var_builder(DType::BF16, &Device::Cpu)?.pp("model");
    let err = checkpoint::get_checked(&vb.pp("nope"), (4, 2), "weight").unwrap_err();
    assert_eq!(err.to_string(), "missing tensor `model.nope.weight` (expected shape [4, 2])");
    let err = checkpoint::get_checked(&vb.pp("embed"), 6, "weight").unwrap_err();
    assert_eq!(err.to_string(), "tensor `model.embed.weight`: expected shape [6], found [2, 3]");

    // candle's own VarBuilder::get names tensor, expected and found on a shape mismatch.
    let candle_msg = vb.get((3, 2), "embed.weight").unwrap_err().to_string();
    assert!(candle_msg.contains("model.embed.weight"), "{candle_msg}");
    assert!(candle_msg.contains("[3, 2]") && candle_msg.contains("[2, 3]"), "{candle_msg}");
    Ok(())
}

// ---------------------------------------------------------------- torch pickles

#[test]
fn pt_flat_f32_and_bf16_match_safetensors_truth() -> Result<()> {
    for (stem, dtype) in [("flat_f32", DType::F32), ("flat_bf16", DType::BF16)] {
        let want = expected(stem)?;
        let got = checkpoint::load_state_dict(fixture(&format!("{stem}.pt")))?;
        assert_eq!(got.len(), want.len(), "{stem}: tensor count");
        assert_eq!(got.len(), 10, "{stem}");
        for (k, w) in &want {
            let stripped = k.strip_prefix("module.").expect("fixture keys carry module.");
            let g = got.get(stripped).unwrap_or_else(|| panic!("{stem}: `{stripped}` missing; got {:?}", got.keys()));
            assert_eq!(g.dtype(), dtype, "{stem} {k}");
            assert_same(k, g, w)?;
        }
        assert!(got.contains_key("model.mlp_resnet_blocks.0.ffn.1.weight"));

        // Cross-check with candle's own reader, which handles flat state dicts.
        let candle: HashMap<String, Tensor> = candle_core::pickle::read_all(fixture(&format!("{stem}.pt")))?.into_iter().collect();
        assert_eq!(candle.len(), want.len());
        for (k, w) in &want {
            assert_same(k, &candle[k], w)?;
        }
    }
    Ok(())
}

#[test]
fn pt_views_offsets_strides_and_dtypes() -> Result<()> {
    let archive = TorchArchive::open(fixture("views.pt"))?;
    let want = expected("views")?;
    assert_eq!(archive.keys().collect::<Vec<_>>(), ["base", "column", "half", "long", "offset", "scalar", "tied", "transposed"]);
    assert!(archive.skipped().is_empty(), "{:?}", archive.skipped());
    let infos = archive.tensor_infos();
    assert_eq!(infos["offset"].storage_offset, 6);
    assert_eq!(infos["transposed"].strides, [1, 6]);
    assert_eq!(infos["offset"].storage, infos["base"].storage);
    for (k, w) in &want {
        assert_same(k, &archive.get(k, &Device::Cpu)?, w)?;
    }
    assert_eq!(archive.get("half", &Device::Cpu)?.dtype(), DType::F16);
    assert_eq!(archive.get("long", &Device::Cpu)?.dtype(), DType::I64);
    assert_eq!(archive.get("scalar", &Device::Cpu)?.dims(), &[] as &[usize]);
    let err = archive.get("step", &Device::Cpu).unwrap_err();
    assert!(matches!(err, Error::MissingTensor { ref name, .. } if name == "step"), "{err:?}");
    Ok(())
}

#[test]
fn pt_nested_cogact_layout() -> Result<()> {
    let want = expected("nested")?;
    // Whole tree, full dotted names.
    let all = checkpoint::read_nested_state_dict(fixture("nested.pt"), None)?;
    assert_eq!(all.len(), want.len());
    for (k, w) in &want {
        assert_same(k, &all[k], w)?;
    }
    // Under `model`, CogACT's component-prefixed names.
    let model = checkpoint::read_nested_state_dict(fixture("nested.pt"), Some("model"))?;
    assert_eq!(model.len(), want.len());
    for key in [
        "projector.0.weight",
        "projector.2.bias",
        "llm_backbone.llm.model.layers.0.self_attn.q_proj.weight",
        "llm_backbone.llm.lm_head.weight",
        "vision_backbone.dino_featurizer.blocks.0.ls1.gamma",
        "action_model.net.z_embedder.uncondition",
        "ema_diffusion.net.x_embedder.linear.weight",
    ] {
        assert_same(key, &model[key], &want[&format!("model.{key}")])?;
    }
    assert_eq!(model["vision_backbone.siglip_featurizer.pos_embed"].dtype(), DType::BF16);
    // Tied lm_head / embed_tokens come back equal.
    assert_same("tied", &model["llm_backbone.llm.lm_head.weight"], &model["llm_backbone.llm.model.embed_tokens.weight"])?;

    // Load only the needed components lazily.
    let archive = TorchArchive::open(fixture("nested.pt"))?;
    let needed = archive.load_where(&Device::Cpu, |k| !k.starts_with("model.ema_diffusion."))?;
    assert_eq!(needed.len(), want.len() - 1);

    // Unknown root lists what exists.
    let (path, message) = checkpoint_err(checkpoint::read_nested_state_dict(fixture("nested.pt"), Some("state_dict")).unwrap_err());
    assert_eq!(path, fixture("nested.pt"));
    assert!(message.contains("\"model\""), "{message}");
    Ok(())
}

/// Documents why the module walks the pickle itself: candle 0.11's reader returns no tensors
/// for nested dicts (if this starts failing, candle learnt to read them).
#[test]
fn candle_pickle_reader_misses_nested_dicts() -> Result<()> {
    let flat = candle_core::pickle::read_all(fixture("nested.pt"))?;
    assert!(flat.is_empty());
    let one_level = candle_core::pickle::read_all_with_key(fixture("nested.pt"), Some("model"))?;
    assert!(one_level.is_empty());
    Ok(())
}

#[test]
fn pt_truncated_or_not_a_zip_names_the_file() -> Result<()> {
    let dir = tmpdir("bad-pt");
    let bytes = std::fs::read(fixture("flat_bf16.pt"))?;
    let cut = dir.join("action_head--1_checkpoint.pt");
    std::fs::write(&cut, &bytes[..bytes.len() / 2])?;
    let err = checkpoint::load_state_dict(&cut).unwrap_err();
    assert!(err.to_string().contains("action_head--1_checkpoint.pt"), "{err}");
    let (path, _) = checkpoint_err(err);
    assert_eq!(path, cut);

    let text = dir.join("notes.pt");
    std::fs::write(&text, "not a zip")?;
    let (path, message) = checkpoint_err(TorchArchive::open(&text).unwrap_err());
    assert_eq!(path, text);
    assert!(message.contains("zip"), "{message}");
    Ok(())
}

#[test]
fn oft_heads_by_glob_pt_or_safetensors() -> Result<()> {
    let dir = tmpdir("oft");
    std::fs::copy(fixture("flat_f32.pt"), dir.join("action_head--50000_checkpoint.pt"))?;
    std::fs::copy(fixture("flat_bf16.pt"), dir.join("action_head--150000_checkpoint.pt"))?;
    std::fs::copy(fixture("flat_f32.expected.safetensors"), dir.join("proprio_projector--150000_checkpoint.safetensors"))?;
    std::fs::write(dir.join("action_head--latest_checkpoint.pt"), "ignored")?;
    std::fs::write(dir.join("vision_backbone--150000_checkpoint.pt"), "ignored")?;

    let head = checkpoint::find_oft_head(&dir, "action_head")?;
    assert_eq!(head.step, 150000);
    assert_eq!(head.path, dir.join("action_head--150000_checkpoint.pt"));
    let sd = checkpoint::load_state_dict(&head.path)?;
    assert_eq!(sd["model.fc2.weight"].dtype(), DType::BF16);

    // The same tensors as .safetensors (keys with `module.`), stripped the same way.
    let proprio = checkpoint::find_oft_head(&dir, "proprio_projector")?;
    assert_eq!(proprio.path, dir.join("proprio_projector--150000_checkpoint.safetensors"));
    let from_st = checkpoint::load_state_dict(&proprio.path)?;
    let from_pt = checkpoint::load_state_dict(fixture("flat_f32.pt"))?;
    assert_eq!(from_st.len(), from_pt.len());
    for (k, v) in &from_pt {
        assert_same(k, &from_st[k], v)?;
    }

    let (path, message) = checkpoint_err(checkpoint::find_oft_head(&dir, "noisy_action_projector").unwrap_err());
    assert_eq!(path, dir);
    assert!(message.contains("noisy_action_projector--<step>_checkpoint.pt"), "{message}");
    Ok(())
}

#[test]
fn single_pt_in_checkpoints_dir() -> Result<()> {
    let dir = tmpdir("cogact");
    let (path, message) = checkpoint_err(checkpoint::find_single_file(&dir, "pt").unwrap_err());
    assert_eq!(path, dir);
    assert!(message.contains("no `*.pt`"), "{message}");
    std::fs::copy(fixture("nested.pt"), dir.join("CogACT-Base.pt"))?;
    std::fs::write(dir.join("README.md"), "x")?;
    assert_eq!(checkpoint::find_single_file(&dir, "pt")?, dir.join("CogACT-Base.pt"));
    std::fs::copy(fixture("nested.pt"), dir.join("other.pt"))?;
    let (_, message) = checkpoint_err(checkpoint::find_single_file(&dir, "pt").unwrap_err());
    assert!(message.contains("CogACT-Base.pt") && message.contains("other.pt"), "{message}");
    Ok(())
}

// ---------------------------------------------------------------- statistics

const OFT_STATS: &str = r#"{
  "libero_spatial_no_noops": {
    "action": {"mean": [0.1, 0.2], "std": [1.0, 2.0], "max": [3.0, 4.0], "min": [-3.0, -4.0],
               "q01": [-0.9, -0.8], "q99": [0.9, 0.8], "mask": [true, false]},
    "proprio": {"mean": [0.0, 1.0, 2.0], "std": [1.0, 1.0, 1.0], "max": [1, 2, 3], "min": [0, 0, 0],
                "q01": [0.1, 0.2, 0.3], "q99": [0.7, 0.8, 0.9]},
    "num_transitions": 52970, "num_trajectories": 432
  },
  "libero_goal_no_noops": {
    "action": {"q01": [-1.0, -1.0], "q99": [1.0, 1.0]},
    "num_transitions": 100.0, "num_trajectories": [7]
  }
}"#;

#[test]
fn dataset_statistics_selection_and_errors() -> Result<()> {
    let dir = tmpdir("stats");
    std::fs::write(dir.join("dataset_statistics.json"), OFT_STATS)?;
    let stats = DatasetStatistics::load(&dir)?;
    assert_eq!(stats.keys().collect::<Vec<_>>(), ["libero_goal_no_noops", "libero_spatial_no_noops"]);

    let s = stats.select(Some("libero_spatial_no_noops"))?;
    assert_eq!(s.key, "libero_spatial_no_noops");
    assert_eq!(s.action.q01()?, [-0.9, -0.8]);
    assert_eq!(s.action.q99()?, [0.9, 0.8]);
    assert_eq!(s.action.mask_or_all(), [true, false]);
    assert_eq!(s.action.dim(), 2);
    assert_eq!(s.proprio()?.max()?, [1.0, 2.0, 3.0]);
    assert_eq!(s.proprio()?.dim(), 3);
    assert_eq!((s.num_transitions, s.num_trajectories), (Some(52970), Some(432)));

    let g = stats.select(Some("libero_goal_no_noops"))?;
    assert_eq!(g.action.mask_or_all(), [true, true]);
    assert_eq!((g.num_transitions, g.num_trajectories), (Some(100), Some(7)));
    let err = g.action.mean().unwrap_err().to_string();
    assert!(err.contains("libero_goal_no_noops.action.mean"), "{err}");
    assert!(err.contains("dataset_statistics.json"), "{err}");
    assert!(g.proprio().is_err());

    for bad in [None, Some("bridge_orig")] {
        let err = stats.select(bad).unwrap_err();
        assert!(matches!(err, Error::Config(_)), "{err:?}");
        let msg = err.to_string();
        assert!(msg.contains("libero_goal_no_noops") && msg.contains("libero_spatial_no_noops"), "{msg}");
        if let Some(k) = bad {
            assert!(msg.contains(k), "{msg}");
        }
    }

    // One key: None picks it.
    let one = DatasetStatistics::from_json("one.json", r#"{"fractal20220817_data": {"action": {"q01": [0], "q99": [1], "mask": [true]}}}"#)?;
    assert_eq!(one.select(None)?.key, "fractal20220817_data");

    // Length mismatch names the field.
    let err = DatasetStatistics::from_json("bad.json", r#"{"k": {"action": {"q01": [0, 1], "q99": [1]}}}"#).unwrap_err().to_string();
    assert!(err.contains("k.action.q99"), "{err}");
    Ok(())
}

#[test]
fn openpi_norm_stats() -> Result<()> {
    let dir = tmpdir("openpi");
    let asset = dir.join("assets").join("trossen");
    std::fs::create_dir_all(&asset)?;
    std::fs::write(
        asset.join("norm_stats.json"),
        r#"{"norm_stats": {
            "state":   {"mean": [0.5, 1.5], "std": [2.0, 3.0], "q01": [0.0, 0.1], "q99": [1.0, 1.1]},
            "actions": {"mean": [1, 2, 3], "std": [1, 1, 1], "q01": null, "q99": null}}}"#,
    )?;
    let path = checkpoint::openpi_norm_stats_path(&dir, None)?;
    assert_eq!(path, asset.join("norm_stats.json"));
    let s = checkpoint::load_openpi_norm_stats(&path)?;
    assert_eq!(s.key, "trossen");
    assert_eq!(s.action.mean()?, [1.0, 2.0, 3.0]);
    assert_eq!(s.proprio()?.std()?, [2.0, 3.0]);
    assert!(s.action.q01.is_none());

    std::fs::create_dir_all(dir.join("assets").join("droid"))?;
    std::fs::copy(asset.join("norm_stats.json"), dir.join("assets/droid/norm_stats.json"))?;
    let msg = checkpoint::openpi_norm_stats_path(&dir, None).unwrap_err().to_string();
    assert!(msg.contains("droid") && msg.contains("trossen"), "{msg}");
    let msg = checkpoint::openpi_norm_stats_path(&dir, Some("aloha")).unwrap_err().to_string();
    assert!(msg.contains("aloha") && msg.contains("droid") && msg.contains("trossen"), "{msg}");
    assert_eq!(checkpoint::openpi_norm_stats_path(&dir, Some("droid"))?, dir.join("assets/droid/norm_stats.json"));
    Ok(())
}

// ---------------------------------------------------------------- tokenizer

#[test]
fn tokenizer_ids_match_python() -> Result<()> {
    let tok = checkpoint::load_tokenizer(fixture(""))?;
    let want: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(fixture("tokenizer.expected.json"))?)?;
    for (token, id) in want["special"].as_object().expect("special") {
        assert_eq!(checkpoint::token_id(&tok, token)? as u64, id.as_u64().expect("id"), "{token}");
    }
    assert_eq!(checkpoint::token_id(&tok, "<s>")?, 1);
    assert_eq!(checkpoint::token_id(&tok, "</s>")?, 2);
    for enc in want["encodings"].as_array().expect("encodings") {
        let text = enc["text"].as_str().expect("text");
        let ids: Vec<u32> = serde_json::from_value(enc["ids"].clone())?;
        let got = tok.encode(text, true).map_err(anyhow::Error::msg)?;
        assert_eq!(got.get_ids(), ids.as_slice(), "{text:?}");
    }
    let err = checkpoint::token_id(&tok, "<PAD>").unwrap_err();
    assert!(matches!(err, Error::MissingToken { ref token } if token == "<PAD>"), "{err:?}");
    assert!(err.to_string().contains("<PAD>"));

    let empty = tmpdir("no-tokenizer");
    let (path, _) = checkpoint_err(checkpoint::load_tokenizer(&empty).unwrap_err());
    assert_eq!(path, empty.join("tokenizer.json"));
    let broken = empty.join("tokenizer.json");
    std::fs::write(&broken, "{\"model\": 3}")?;
    let (path, _) = checkpoint_err(checkpoint::load_tokenizer(&empty).unwrap_err());
    assert_eq!(path, broken);
    Ok(())
}

// ---------------------------------------------------------------- resolve

/// `<cache>/models--org--repo/{refs/main, refs/v1, snapshots/<commit>/config.json}`.
fn fake_cache() -> Result<(PathBuf, PathBuf, PathBuf)> {
    let cache = tmpdir("hfcache");
    let repo = cache.join("models--org--repo");
    let main = repo.join("snapshots").join("0123abcd");
    let v1 = repo.join("snapshots").join("fedc9876");
    for d in [&main, &v1] {
        std::fs::create_dir_all(d)?;
        std::fs::write(d.join("config.json"), "{}")?;
    }
    std::fs::create_dir_all(repo.join("refs"))?;
    std::fs::write(repo.join("refs").join("main"), "0123abcd\n")?;
    std::fs::write(repo.join("refs").join("v1"), "fedc9876")?;
    Ok((cache, main, v1))
}

fn offline(cache: &Path) -> HubOptions {
    HubOptions { cache_dir: cache.to_path_buf(), offline: true, endpoint: None, token: None }
}

#[test]
fn hf_cache_resolution_offline() -> Result<()> {
    let (cache, main, v1) = fake_cache()?;
    let opts = offline(&cache);
    assert_eq!(checkpoint::resolve_with("hf://org/repo", &opts)?, main);
    assert_eq!(checkpoint::resolve_with("hf://org/repo@main", &opts)?, main);
    assert_eq!(checkpoint::resolve_with("hf://org/repo@v1", &opts)?, v1);
    assert_eq!(checkpoint::resolve_with("hf://org/repo@fedc9876", &opts)?, v1);

    let err = checkpoint::resolve_with("hf://org/other", &opts).unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("hf://org/other@main"), "{msg}");
    assert!(msg.contains("not in the local Hugging Face cache"), "{msg}");
    assert!(msg.contains("HF_HUB_OFFLINE"), "{msg}");
    let err = checkpoint::resolve_with("hf://org/repo@v2", &opts).unwrap_err();
    assert!(err.to_string().contains("hf://org/repo@v2"), "{err}");

    for bad in ["hf://repo-only", "hf://org/repo@", "hf:///repo", "hf://a/b/c"] {
        let err = checkpoint::resolve_with(bad, &opts).unwrap_err();
        assert!(matches!(err, Error::Config(_)), "{bad}: {err:?}");
    }
    assert_eq!(checkpoint::parse_hf_spec("hf://org/repo@abc")?, checkpoint::HfSpec { repo_id: "org/repo".into(), revision: "abc".into() });

    // Local directories pass through; files and missing paths do not.
    assert_eq!(checkpoint::resolve_with(main.to_str().expect("utf8"), &opts)?, main);
    let file = main.join("config.json");
    assert!(matches!(checkpoint::resolve(file.to_str().expect("utf8")).unwrap_err(), Error::Checkpoint { .. }));
    assert!(matches!(checkpoint::resolve(cache.join("nope").to_str().expect("utf8")).unwrap_err(), Error::Io { .. }));
    Ok(())
}

#[test]
fn hf_download_failure_is_clear() -> Result<()> {
    let cache = tmpdir("hf-online");
    let opts = HubOptions {
        cache_dir: cache.clone(),
        offline: false,
        // Nothing listens there: the fetch fails at once.
        endpoint: Some("http://127.0.0.1:9".into()),
        token: None,
    };
    let err = checkpoint::resolve_with("hf://org/repo", &opts).unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("not in the local Hugging Face cache"), "{msg}");
    assert!(msg.contains("cannot be fetched"), "{msg}");
    let (path, _) = checkpoint_err(err);
    assert_eq!(path, cache.join("models--org--repo"));
    Ok(())
}

/// The only test that touches the HF_* environment variables.
#[test]
fn hub_options_from_env() -> Result<()> {
    let (cache, main, _) = fake_cache()?;
    let saved: Vec<(&str, Option<String>)> = ["HF_HUB_CACHE", "HF_HOME", "HF_HUB_OFFLINE"].into_iter().map(|k| (k, std::env::var(k).ok())).collect();

    std::env::set_var("HF_HUB_CACHE", &cache);
    std::env::set_var("HF_HOME", "/nonexistent-hf-home");
    std::env::set_var("HF_HUB_OFFLINE", "1");
    let opts = HubOptions::from_env()?;
    assert_eq!(opts.cache_dir, cache);
    assert!(opts.offline);
    let resolved = checkpoint::resolve("hf://org/repo");

    std::env::remove_var("HF_HUB_CACHE");
    std::env::set_var("HF_HOME", "/some/home");
    std::env::set_var("HF_HUB_OFFLINE", "0");
    let opts2 = HubOptions::from_env()?;

    for (k, v) in saved {
        match v {
            Some(v) => std::env::set_var(k, v),
            None => std::env::remove_var(k),
        }
    }
    assert_eq!(resolved?, main);
    assert_eq!(opts2.cache_dir, PathBuf::from("/some/home/hub"));
    assert!(!opts2.offline);
    Ok(())
}
