//! Parity of `vla_models::vision` with timm, on the tiny fixture written by
//! `tools/reference/vision_fixtures.py` (tests/fixtures/vision/).

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use vla_models::vision::{pixels_from_rgb8, FusedBackbone, PixelNorm, PrismaticVisionConfig, ViTConfig, VisionTransformer};
use vla_models::Error;

const TOL_F32: f64 = 1e-4;
const TOL_BF16: f64 = 3e-2;
const FEAT: &str = "vision_backbone.featurizer";
const FUSED: &str = "vision_backbone.fused_featurizer";

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/vision").join(name)
}

fn config() -> Result<PrismaticVisionConfig> {
    Ok(serde_json::from_str(&std::fs::read_to_string(fixture("config.json"))?)?)
}

fn io() -> Result<HashMap<String, Tensor>> {
    Ok(candle_core::safetensors::load(fixture("io.safetensors"), &Device::Cpu)?)
}

fn weights() -> Result<HashMap<String, Tensor>> {
    Ok(candle_core::safetensors::load(fixture("model.safetensors"), &Device::Cpu)?)
}

fn mmaped(dtype: DType) -> Result<VarBuilder<'static>> {
    // SAFETY: the fixture file is not modified while the test runs.
    Ok(unsafe { VarBuilder::from_mmaped_safetensors(&[fixture("model.safetensors")], dtype, &Device::Cpu)? })
}

/// max |a - b| / max |b|, in f32.
fn rel_err(a: &Tensor, b: &Tensor) -> Result<f64> {
    assert_eq!(a.dims(), b.dims());
    let (a, b) = (a.to_dtype(DType::F32)?, b.to_dtype(DType::F32)?);
    let diff = (a - &b)?.abs()?.max_all()?.to_scalar::<f32>()?;
    let scale = b.abs()?.max_all()?.to_scalar::<f32>()?;
    Ok((diff / scale) as f64)
}

fn fused_err(vb: VarBuilder) -> Result<f64> {
    let io = io()?;
    let backbone = FusedBackbone::new(&config()?, vb.pp("vision_backbone"))?;
    let out = backbone.forward(&io["input.pixels"])?;
    rel_err(&out, &io["expected.fused"])
}

#[test]
fn fused_f32_matches_timm() -> Result<()> {
    let err = fused_err(mmaped(DType::F32)?)?;
    println!("fused f32 rel err {err:.3e}");
    assert!(err <= TOL_F32, "rel err {err}");
    Ok(())
}

#[test]
fn fused_bf16_matches_timm() -> Result<()> {
    let vb = mmaped(DType::BF16)?;
    let io = io()?;
    let backbone = FusedBackbone::new(&config()?, vb.pp("vision_backbone"))?;
    let out = backbone.forward(&io["input.pixels"].to_dtype(DType::BF16)?)?;
    assert_eq!(out.dtype(), DType::BF16);
    let err = rel_err(&out, &io["expected.fused"])?;
    println!("fused bf16 rel err {err:.3e}");
    assert!(err <= TOL_BF16, "rel err {err}");
    Ok(())
}

#[test]
fn every_block_of_each_backbone_matches_timm() -> Result<()> {
    let (cfgs, io, vb) = (config()?.vit_configs()?, io()?, mmaped(DType::F32)?);
    let pixels = &io["input.pixels"];
    for (cfg, (prefix, first_channel)) in cfgs.iter().zip([(FEAT, 0), (FUSED, 3)]) {
        let vit = VisionTransformer::with_blocks(cfg, vb.pp(prefix), cfg.depth)?;
        let x = pixels.narrow(1, first_channel, 3)?;
        let name = prefix.rsplit('.').next().unwrap_or(prefix);
        for k in [0, cfg.depth - 2, cfg.depth - 1] {
            let err = rel_err(&vit.forward_features_of_block(&x, k)?, &io[&format!("expected.{name}.block{k}")])?;
            println!("{name} block {k} rel err {err:.3e}");
            assert!(err <= TOL_F32, "{name} block {k}: rel err {err}");
        }
        let pen = vit.forward_penultimate(&x)?;
        assert!(rel_err(&pen, &io[&format!("expected.{name}.block{}", cfg.depth - 2)])? <= TOL_F32);
    }
    Ok(())
}

/// pos_embed covering cls + registers (timm `no_embed_class=False`), LayerScale named `gamma`.
#[test]
fn embed_class_vit_with_gamma_names_matches_timm() -> Result<()> {
    let meta: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(fixture("embed_class.json"))?)?;
    let id = meta["timm_model_id"].as_str().unwrap_or_default();
    let cfg = ViTConfig::from_timm_id(id)?.with_timm_args(&meta["timm_model_args"])?;
    assert!(!cfg.no_embed_class && cfg.num_prefix_tokens() == 3);
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[fixture("embed_class.safetensors")], DType::F32, &Device::Cpu)? };
    let vit = VisionTransformer::with_blocks(&cfg, vb, cfg.depth)?;
    let io = io()?;
    let x = io["input.pixels"].narrow(1, 0, 3)?;
    for k in 0..cfg.depth {
        let err = rel_err(&vit.forward_features_of_block(&x, k)?, &io[&format!("expected.embed_class.block{k}")])?;
        println!("embed_class block {k} rel err {err:.3e}");
        assert!(err <= TOL_F32, "block {k}: rel err {err}");
    }
    Ok(())
}

#[test]
fn perturbed_weight_breaks_parity() -> Result<()> {
    for name in [format!("{FEAT}.blocks.0.attn.qkv.weight"), format!("{FUSED}.blocks.1.mlp.fc2.bias")] {
        let mut ts = weights()?;
        let t = ts.remove(&name).expect("tensor in fixture");
        ts.insert(name.clone(), (t + 1e-2)?);
        let err = fused_err(VarBuilder::from_tensors(ts, DType::F32, &Device::Cpu))?;
        println!("perturbed {name}: rel err {err:.3e}");
        assert!(err > 2.0 * TOL_F32, "perturbing {name} went unnoticed: rel err {err}");
    }
    Ok(())
}

#[test]
fn missing_tensor_is_named() -> Result<()> {
    let name = format!("{FUSED}.blocks.1.mlp.fc1.weight");
    let mut ts = weights()?;
    ts.remove(&name);
    let vb = VarBuilder::from_tensors(ts, DType::F32, &Device::Cpu);
    let err = FusedBackbone::new(&config()?, vb.pp("vision_backbone")).expect_err("must fail");
    assert!(err.to_string().contains(&name), "{err}");
    assert!(matches!(err, Error::MissingTensor { ref expected, .. } if expected == &vec![119, 32]), "{err}");
    Ok(())
}

#[test]
fn shape_mismatch_is_named() -> Result<()> {
    let name = format!("{FEAT}.pos_embed");
    let mut ts = weights()?;
    ts.insert(name.clone(), Tensor::zeros((1, 17, 24), DType::F32, &Device::Cpu)?);
    let vb = VarBuilder::from_tensors(ts, DType::F32, &Device::Cpu);
    let err = FusedBackbone::new(&config()?, vb.pp("vision_backbone")).expect_err("must fail");
    assert!(matches!(err, Error::ShapeMismatch { ref name, .. } if name.ends_with("featurizer.pos_embed")), "{err}");
    Ok(())
}

/// The read-out needs neither the last block, nor `norm.*`, nor SigLIP's `attn_pool.*`.
#[test]
fn unused_tensors_are_not_required() -> Result<()> {
    let unused = |k: &str| {
        [FEAT, FUSED].iter().any(|p| {
            let rest = k.strip_prefix(p).unwrap_or_default();
            rest.starts_with(".blocks.2.") || rest.starts_with(".norm.") || rest.starts_with(".attn_pool.")
        })
    };
    let ts: HashMap<_, _> = weights()?.into_iter().filter(|(k, _)| !unused(k)).collect();
    assert!(!ts.keys().any(|k| k.contains("attn_pool")));
    let err = fused_err(VarBuilder::from_tensors(ts, DType::F32, &Device::Cpu))?;
    assert!(err <= TOL_F32, "rel err {err}");
    Ok(())
}

/// Prismatic's `scale_factor` and timm's `gamma` are the same LayerScale.
#[test]
fn layer_scale_accepts_timm_gamma_name() -> Result<()> {
    let ts: HashMap<_, _> = weights()?.into_iter().map(|(k, v)| (k.replace(".scale_factor", ".gamma"), v)).collect();
    assert!(ts.keys().any(|k| k.ends_with("ls1.gamma")));
    let err = fused_err(VarBuilder::from_tensors(ts, DType::F32, &Device::Cpu))?;
    assert!(err <= TOL_F32, "rel err {err}");
    Ok(())
}

#[test]
fn pixels_from_rgb8_matches_torch() -> Result<()> {
    let io = io()?;
    let rgb = io["input.rgb8"].flatten_all()?.to_vec1::<u8>()?;
    let (n, h, w, _) = io["input.rgb8"].dims4()?;
    let images: Vec<&[u8]> = rgb.chunks(h * w * 3).collect();
    assert_eq!(images.len(), n);
    let out = pixels_from_rgb8(&images, (h, w), &PixelNorm::PRISMATIC_FUSED, &Device::Cpu, DType::F32)?;
    let diff = (out - &io["expected.pixels_from_rgb8"])?.abs()?.max_all()?.to_scalar::<f32>()?;
    assert_eq!(diff, 0.0, "normalization must be bit-exact with torch f32");
    assert!(pixels_from_rgb8(&[&rgb[..10]], (h, w), &[PixelNorm::SIGLIP], &Device::Cpu, DType::F32).is_err());
    Ok(())
}

#[test]
fn official_id_table() -> Result<()> {
    let dino = ViTConfig::from_timm_id("vit_large_patch14_reg4_dinov2.lvd142m")?;
    assert_eq!((dino.embed_dim, dino.depth, dino.num_heads, dino.mlp_hidden()), (1024, 24, 16, 4096));
    assert_eq!((dino.num_patches(), dino.num_prefix_tokens(), dino.penultimate_block()?), (256, 5, 22));
    assert!(dino.no_embed_class && dino.init_values == Some(1e-5) && dino.img_size == 224);
    let siglip = ViTConfig::from_timm_id("vit_so400m_patch14_siglip_224")?;
    assert_eq!((siglip.embed_dim, siglip.depth, siglip.num_heads, siglip.mlp_hidden()), (1152, 27, 16, 4304));
    assert_eq!((siglip.num_patches(), siglip.num_prefix_tokens(), siglip.penultimate_block()?), (256, 0, 25));
    assert!(siglip.init_values.is_none() && siglip.global_pool == "map" && siglip.head_dim() == 72);
    assert!(ViTConfig::from_timm_id("vit_base_patch16_224").is_err());
    // Unknown timm kwargs are refused rather than ignored.
    assert!(dino.with_timm_args(&serde_json::json!({"pre_norm": true})).is_err());
    Ok(())
}

#[test]
fn official_config_without_args() -> Result<()> {
    let cfg: PrismaticVisionConfig = serde_json::from_value(serde_json::json!({
        "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
        "image_sizes": [224, 224],
        "use_fused_vision_backbone": true,
        "text_config": {"vocab_size": 32064}
    }))?;
    let cfgs = cfg.vit_configs()?;
    assert_eq!(cfgs[0], ViTConfig::from_timm_id("vit_large_patch14_reg4_dinov2")?);
    assert_eq!(cfgs[1].embed_dim, 1152);
    let single = PrismaticVisionConfig { use_fused_vision_backbone: false, ..cfg.clone() };
    assert!(single.vit_configs().is_err(), "two ids for a single backbone");
    Ok(())
}

#[test]
fn single_backbone_mode_uses_featurizer_only() -> Result<()> {
    let mut cfg = config()?;
    cfg.use_fused_vision_backbone = false;
    cfg.timm_model_ids.truncate(1);
    cfg.image_sizes.truncate(1);
    if let Some(args) = cfg.timm_model_args.as_mut() {
        args.truncate(1);
    }
    let backbone = FusedBackbone::new(&cfg, mmaped(DType::F32)?.pp("vision_backbone"))?;
    let io = io()?;
    let pixels = &io["input.pixels"];
    // Two 3-channel images: the DINOv2 halves of the fused input.
    let x = Tensor::cat(&[pixels.narrow(1, 0, 3)?, pixels.narrow(1, 6, 3)?], 1)?;
    let out = backbone.forward(&x)?;
    let expected = io["expected.fused"].narrow(2, 0, 24)?;
    assert!(rel_err(&out, &expected)? <= TOL_F32);
    assert!(backbone.forward(&pixels.narrow(1, 0, 4)?).is_err(), "4 channels is not n × 3");
    Ok(())
}

#[test]
fn wrong_input_shape_is_rejected() -> Result<()> {
    let backbone = FusedBackbone::new(&config()?, mmaped(DType::F32)?.pp("vision_backbone"))?;
    let bad = Tensor::zeros((1, 9, 28, 28), DType::F32, &Device::Cpu)?;
    assert!(matches!(backbone.forward(&bad), Err(Error::InvalidInput { .. })));
    let bad = Tensor::zeros((1, 6, 32, 32), DType::F32, &Device::Cpu)?;
    assert!(matches!(backbone.forward(&bad), Err(Error::InvalidInput { .. })));
    Ok(())
}
