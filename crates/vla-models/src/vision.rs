//! Vision encoders: one timm-named ViT (DINOv2 with registers, SigLIP) and Prismatic's fused
//! DINOv2 + SigLIP backbone on top of it (OpenVLA-OFT, CogACT).
//!
//! Follows timm's `VisionTransformer` (1.0.x): pre-norm blocks, LayerNorm eps 1e-6, exact erf GELU,
//! optional LayerScale, prefix tokens (cls + registers) and `no_embed_class` pos_embed semantics.
//! Prismatic reads the output of the second-to-last block with prefix tokens dropped
//! (`get_intermediate_layers(n={len(blocks) - 2})`), so later blocks, the final `norm` and
//! SigLIP's `attn_pool` are never loaded.

use crate::checkpoint::{get_checked, missing_layer};
use crate::nn::Linear;
use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// SigLIP on Hugging Face tensor names (LLaVA's tower).
pub mod siglip_hf;

/// timm's LayerNorm eps for these ViTs (`partial(nn.LayerNorm, eps=1e-6)`).
const LN_EPS: f32 = 1e-6;

/// A ViT's architecture with timm's own keyword names (`timm_model_args` in `config.json`).
/// Field defaults are those of timm's `VisionTransformer.__init__`; unknown keys are rejected
/// so that an unsupported option never silently changes the math.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ViTConfig {
    pub img_size: usize,
    pub patch_size: usize,
    pub embed_dim: usize,
    pub depth: usize,
    pub num_heads: usize,
    /// MLP width = int(embed_dim * mlp_ratio), truncated as timm does.
    pub mlp_ratio: f64,
    /// LayerScale present when set (its value is only timm's init; the checkpoint holds the scales).
    pub init_values: Option<f64>,
    pub reg_tokens: usize,
    pub class_token: bool,
    /// true: pos_embed covers only the patches and prefix tokens are prepended after adding it.
    pub no_embed_class: bool,
    /// Read-out pooling of the full model; Prismatic never uses it (kept for config fidelity).
    pub global_pool: String,
    pub qkv_bias: bool,
}

impl Default for ViTConfig {
    fn default() -> Self {
        Self {
            img_size: 224,
            patch_size: 16,
            embed_dim: 768,
            depth: 12,
            num_heads: 12,
            mlp_ratio: 4.0,
            init_values: None,
            reg_tokens: 0,
            class_token: true,
            no_embed_class: false,
            global_pool: "token".to_string(),
            qkv_bias: true,
        }
    }
}

impl ViTConfig {
    /// Sizes of the official timm ids (pretrained tag after `.` ignored, as `timm.create_model` does).
    pub fn from_timm_id(id: &str) -> Result<Self> {
        let arch = id.split('.').next().unwrap_or(id);
        match arch {
            "vit_large_patch14_reg4_dinov2" => Ok(Self {
                patch_size: 14,
                embed_dim: 1024,
                depth: 24,
                num_heads: 16,
                init_values: Some(1e-5),
                reg_tokens: 4,
                no_embed_class: true,
                ..Self::default()
            }),
            "vit_so400m_patch14_siglip_224" => Ok(Self {
                patch_size: 14,
                embed_dim: 1152,
                depth: 27,
                num_heads: 16,
                mlp_ratio: 3.7362,
                class_token: false,
                global_pool: "map".to_string(),
                ..Self::default()
            }),
            _ => Err(Error::Config(format!("unknown timm model id `{id}`"))),
        }
    }

    /// Overrides fields with timm keyword arguments, like `create_model(id, **kwargs)`.
    pub fn with_timm_args(&self, args: &serde_json::Value) -> Result<Self> {
        let overrides = args.as_object().ok_or_else(|| Error::Config(format!("timm_model_args entry is not an object: {args}")))?;
        let mut merged = serde_json::to_value(self).map_err(|e| Error::Config(format!("timm_model_args: {e}")))?;
        if let Some(base) = merged.as_object_mut() {
            base.extend(overrides.iter().map(|(k, v)| (k.clone(), v.clone())));
        }
        let cfg: Self = serde_json::from_value(merged).map_err(|e| Error::Config(format!("timm_model_args: {e}")))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks the sizes that tensor shapes cannot (head split, patch grid).
    // `usize::is_multiple_of` needs Rust 1.87; the workspace MSRV is 1.85.
    #[allow(clippy::manual_is_multiple_of)]
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(m));
        if self.patch_size == 0 || self.img_size % self.patch_size != 0 {
            return bad(format!("img_size {} is not a multiple of patch_size {}", self.img_size, self.patch_size));
        }
        if self.num_heads == 0 || self.embed_dim % self.num_heads != 0 {
            return bad(format!("embed_dim {} is not divisible by num_heads {}", self.embed_dim, self.num_heads));
        }
        if self.depth == 0 || self.mlp_hidden() == 0 {
            return bad(format!("depth {} / MLP width {} must be positive", self.depth, self.mlp_hidden()));
        }
        Ok(())
    }

    /// timm: `int(embed_dim * mlp_ratio)` (1152 × 3.7362 → 4304).
    pub fn mlp_hidden(&self) -> usize {
        (self.embed_dim as f64 * self.mlp_ratio) as usize
    }

    pub fn head_dim(&self) -> usize {
        self.embed_dim / self.num_heads.max(1)
    }

    /// Patches per side (square images only, as Prismatic uses).
    pub fn grid_size(&self) -> usize {
        self.img_size / self.patch_size.max(1)
    }

    pub fn num_patches(&self) -> usize {
        self.grid_size() * self.grid_size()
    }

    /// cls (if any) + registers.
    pub fn num_prefix_tokens(&self) -> usize {
        usize::from(self.class_token) + self.reg_tokens
    }

    /// Prismatic's read-out block, `len(blocks) - 2`.
    pub fn penultimate_block(&self) -> Result<usize> {
        self.depth.checked_sub(2).ok_or_else(|| Error::Config(format!("depth {} has no second-to-last block", self.depth)))
    }
}

/// The vision fields of a Prismatic / OpenVLA `config.json` (other fields are ignored).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct PrismaticVisionConfig {
    pub timm_model_ids: Vec<String>,
    /// Parallel to `timm_model_ids`; Prismatic passes each as timm's `img_size`.
    #[serde(default)]
    pub image_sizes: Vec<usize>,
    pub use_fused_vision_backbone: bool,
    /// Project convention for small checkpoints (checkpoint-extensions.md): overrides the id table.
    #[serde(default)]
    pub timm_model_args: Option<Vec<serde_json::Value>>,
}

impl PrismaticVisionConfig {
    /// Configs of the backbones used: `[featurizer]` or `[featurizer, fused_featurizer]`.
    /// Precedence, lowest first: id table, `image_sizes`, `timm_model_args`.
    pub fn vit_configs(&self) -> Result<Vec<ViTConfig>> {
        let n = if self.use_fused_vision_backbone { 2 } else { 1 };
        let ids = &self.timm_model_ids;
        if ids.len() != n {
            return Err(Error::Config(format!("use_fused_vision_backbone={} needs {n} timm_model_ids, found {}", self.use_fused_vision_backbone, ids.len())));
        }
        let args = self.timm_model_args.as_deref().unwrap_or(&[]);
        parallel_len("image_sizes", self.image_sizes.len(), n)?;
        parallel_len("timm_model_args", args.len(), n)?;
        (0..n).map(|i| self.vit_config(i, args.get(i))).collect()
    }

    fn vit_config(&self, i: usize, args: Option<&serde_json::Value>) -> Result<ViTConfig> {
        let mut cfg = ViTConfig::from_timm_id(&self.timm_model_ids[i])?;
        if let Some(&size) = self.image_sizes.get(i) {
            cfg.img_size = size;
        }
        match args {
            Some(args) => cfg.with_timm_args(args),
            None => cfg.validate().map(|()| cfg),
        }
    }
}

/// Optional lists must be absent (empty) or parallel to `timm_model_ids`.
fn parallel_len(field: &str, len: usize, n: usize) -> Result<()> {
    if len == 0 || len == n {
        return Ok(());
    }
    Err(Error::Config(format!("{field} has {len} entries, timm_model_ids needs {n}")))
}

fn linear(vb: VarBuilder, in_dim: usize, out_dim: usize, bias: bool) -> Result<Linear> {
    crate::nn::linear_b(in_dim, out_dim, bias, vb)
}

/// LayerNorm computed in f32 (as PyTorch does for bf16 inputs), result in the input dtype.
#[derive(Debug, Clone)]
struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    fn new(vb: VarBuilder, dim: usize) -> Result<Self> {
        let weight = get_checked(&vb, &[dim], "weight")?.to_dtype(DType::F32)?;
        let bias = get_checked(&vb, &[dim], "bias")?.to_dtype(DType::F32)?;
        Ok(Self { weight, bias })
    }

    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let x32 = xs.to_dtype(DType::F32)?.contiguous()?;
        let ys = candle_nn::ops::layer_norm(&x32, &self.weight, &self.bias, LN_EPS)?;
        Ok(ys.to_dtype(xs.dtype())?)
    }
}

#[derive(Debug, Clone)]
struct Attention {
    qkv: Linear,
    proj: Linear,
    num_heads: usize,
    head_dim: usize,
}

impl Attention {
    fn new(cfg: &ViTConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.embed_dim;
        Ok(Self {
            qkv: linear(vb.pp("qkv"), d, 3 * d, cfg.qkv_bias)?,
            proj: linear(vb.pp("proj"), d, d, true)?,
            num_heads: cfg.num_heads,
            head_dim: cfg.head_dim(),
        })
    }

    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let (b, n, d) = xs.dims3()?;
        // timm: qkv.reshape(B, N, 3, heads, head_dim).permute(2, 0, 3, 1, 4)
        let qkv = self.qkv.forward(xs)?.reshape((b, n, 3, self.num_heads, self.head_dim))?;
        let qkv = qkv.permute((2, 0, 3, 1, 4))?.to_dtype(DType::F32)?;
        // The attention core's softmax runs in f32; its products in the weights' dtype where the
        // CPU has bf16 products (a bf16 model: as torch's bf16 attention rounds them).
        let (q, k, v) = (qkv.get(0)?.contiguous()?, qkv.get(1)?.contiguous()?, qkv.get(2)?.contiguous()?);
        let scale = (self.head_dim as f64).powf(-0.5);
        let out = crate::nn::attention_in(&q, &k, &v, scale, None, false, self.qkv.dtype())?.transpose(1, 2)?.reshape((b, n, d))?;
        Ok(self.proj.forward(&out.to_dtype(xs.dtype())?)?)
    }
}

/// Prismatic renames timm's LayerScale `gamma` to `scale_factor`; CogACT keeps `gamma`.
fn layer_scale(vb: VarBuilder, dim: usize) -> Result<Tensor> {
    let name = if vb.contains_tensor("scale_factor") || !vb.contains_tensor("gamma") { "scale_factor" } else { "gamma" };
    get_checked(&vb, &[dim], name)
}

fn scaled(xs: Tensor, scale: &Option<Tensor>) -> Result<Tensor> {
    match scale {
        Some(s) => Ok(xs.broadcast_mul(s)?),
        None => Ok(xs),
    }
}

#[derive(Debug, Clone)]
struct Block {
    norm1: LayerNorm,
    attn: Attention,
    ls1: Option<Tensor>,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    ls2: Option<Tensor>,
}

impl Block {
    fn new(cfg: &ViTConfig, vb: VarBuilder) -> Result<Self> {
        let (d, h) = (cfg.embed_dim, cfg.mlp_hidden());
        let ls = |name: &str| -> Result<Option<Tensor>> { cfg.init_values.map(|_| layer_scale(vb.pp(name), d)).transpose() };
        Ok(Self {
            norm1: LayerNorm::new(vb.pp("norm1"), d)?,
            attn: Attention::new(cfg, vb.pp("attn"))?,
            ls1: ls("ls1")?,
            norm2: LayerNorm::new(vb.pp("norm2"), d)?,
            fc1: linear(vb.pp("mlp.fc1"), d, h, true)?,
            fc2: linear(vb.pp("mlp.fc2"), h, d, true)?,
            ls2: ls("ls2")?,
        })
    }

    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let h = self.attn.forward(&self.norm1.forward(xs)?)?;
        let xs = (xs + scaled(h, &self.ls1)?)?;
        let h = crate::nn::fused::gelu_erf(&self.fc1.forward(&self.norm2.forward(&xs)?)?)?;
        let h = self.fc2.forward(&h)?;
        Ok((xs + scaled(h, &self.ls2)?)?)
    }
}

/// A timm `VisionTransformer` truncated after the last block a read-out needs.
#[derive(Debug, Clone)]
pub struct VisionTransformer {
    cfg: ViTConfig,
    /// The stride-p conv as a matmul over flattened (c, ky, kx) patches: identical math.
    patch_embed: Linear,
    cls_token: Option<Tensor>,
    reg_token: Option<Tensor>,
    pos_embed: Tensor,
    blocks: Vec<Block>,
}

impl VisionTransformer {
    /// Loads blocks `0..=penultimate_block()`, all that Prismatic's read-out runs.
    pub fn new(cfg: &ViTConfig, vb: VarBuilder) -> Result<Self> {
        Self::with_blocks(cfg, vb, cfg.penultimate_block()? + 1)
    }

    /// Loads only the first `num_blocks` blocks (`1..=depth`); tensors of later ones need not exist.
    pub fn with_blocks(cfg: &ViTConfig, vb: VarBuilder, num_blocks: usize) -> Result<Self> {
        cfg.validate()?;
        if num_blocks == 0 || num_blocks > cfg.depth {
            return Err(Error::Config(format!("num_blocks {num_blocks} is outside 1..={}", cfg.depth)));
        }
        let d = cfg.embed_dim;
        let p = cfg.patch_size;
        let conv = vb.pp("patch_embed.proj");
        let weight = get_checked(&conv, &[d, 3, p, p], "weight")?.reshape((d, 3 * p * p))?;
        let bias = get_checked(&conv, &[d], "bias")?;
        let pos_len = cfg.num_patches() + if cfg.no_embed_class { 0 } else { cfg.num_prefix_tokens() };
        let list = vb.pp("blocks");
        let blocks = (0..num_blocks).map(|i| Block::new(cfg, list.pp(i)).map_err(|e| missing_layer(e, &list, i, cfg.depth))).collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            patch_embed: Linear::packed(weight, Some(bias))?,
            cls_token: cfg.class_token.then(|| get_checked(&vb, &[1, 1, d], "cls_token")).transpose()?,
            reg_token: (cfg.reg_tokens > 0).then(|| get_checked(&vb, &[1, cfg.reg_tokens, d], "reg_token")).transpose()?,
            pos_embed: get_checked(&vb, &[1, pos_len, d], "pos_embed")?,
            blocks,
        })
    }

    pub fn config(&self) -> &ViTConfig {
        &self.cfg
    }

    pub fn num_loaded_blocks(&self) -> usize {
        self.blocks.len()
    }

    /// What a timm checkpoint of this ViT at `prefix` holds that the truncated model never
    /// reads (strict weights): the blocks after the read-out (Prismatic: the last one), the
    /// final `norm` that follows them, and SigLIP's MAP pooling head `attn_pool`, which pools
    /// the final features into the one vector Prismatic does not use.
    pub fn never_read(&self, prefix: &str) -> Vec<String> {
        let later = (self.blocks.len()..self.cfg.depth).map(|i| format!("{prefix}.blocks.{i}.*"));
        later.chain([format!("{prefix}.norm.*"), format!("{prefix}.attn_pool.*")]).collect()
    }

    /// Output of block `block_index` (blocks `0..=block_index` run), prefix tokens removed:
    /// `[B, 3, img, img]` → `[B, num_patches, embed_dim]` in the weights' dtype.
    pub fn forward_features_of_block(&self, pixels: &Tensor, block_index: usize) -> Result<Tensor> {
        let blocks = self.blocks.get(..=block_index).ok_or_else(|| Error::Config(format!("block {block_index} requested, {} loaded", self.blocks.len())))?;
        let mut xs = self.embed(pixels)?;
        for block in blocks {
            xs = block.forward(&xs)?;
        }
        let prefix = self.cfg.num_prefix_tokens();
        Ok(xs.narrow(1, prefix, self.cfg.num_patches())?.contiguous()?)
    }

    /// Prismatic's read-out: the second-to-last block of the configured depth.
    pub fn forward_penultimate(&self, pixels: &Tensor) -> Result<Tensor> {
        self.forward_features_of_block(pixels, self.cfg.penultimate_block()?)
    }

    /// Patch embedding, pos_embed and prefix tokens, as timm's `_pos_embed`.
    fn embed(&self, pixels: &Tensor) -> Result<Tensor> {
        let xs = self.patchify(pixels)?;
        let xs = self.patch_embed.forward(&xs)?;
        let b = xs.dim(0)?;
        let d = self.cfg.embed_dim;
        let mut parts = Vec::with_capacity(3);
        for t in [&self.cls_token, &self.reg_token].into_iter().flatten() {
            parts.push(t.broadcast_as((b, t.dim(1)?, d))?);
        }
        if self.cfg.no_embed_class {
            parts.push(xs.broadcast_add(&self.pos_embed)?);
            Ok(Tensor::cat(&parts, 1)?)
        } else {
            parts.push(xs);
            Ok(Tensor::cat(&parts, 1)?.broadcast_add(&self.pos_embed)?)
        }
    }

    /// `[B, 3, H, W]` → `[B, grid², 3·p·p]`, patches row-major, each flattened as (c, ky, kx).
    fn patchify(&self, pixels: &Tensor) -> Result<Tensor> {
        let size = self.cfg.img_size;
        let (b, c, h, w) = pixels.dims4().map_err(|_| invalid_pixels(pixels, size))?;
        if (c, h, w) != (3, size, size) {
            return Err(invalid_pixels(pixels, size));
        }
        let (g, p) = (self.cfg.grid_size(), self.cfg.patch_size);
        let xs = pixels.to_dtype(self.pos_embed.dtype())?.reshape(&[b, 3, g, p, g, p][..])?;
        let xs = xs.permute((0, 2, 4, 1, 3, 5))?.contiguous()?;
        Ok(xs.reshape((b, g * g, 3 * p * p))?)
    }
}

fn invalid_pixels(pixels: &Tensor, size: usize) -> Error {
    Error::InvalidInput { field: "pixels".to_string(), message: format!("expected [B, 3, {size}, {size}], found {:?}", pixels.dims()) }
}

/// Prismatic's vision backbone: DINOv2 (`featurizer`) and, when fused, SigLIP (`fused_featurizer`);
/// per image their read-out features are concatenated along channels, images along tokens.
#[derive(Debug, Clone)]
pub struct FusedBackbone {
    featurizer: VisionTransformer,
    fused_featurizer: Option<VisionTransformer>,
}

impl FusedBackbone {
    /// From `config.json` with `vb` at `vision_backbone` (OpenVLA / OpenVLA-OFT tensor names).
    pub fn new(cfg: &PrismaticVisionConfig, vb: VarBuilder) -> Result<Self> {
        let cfgs = cfg.vit_configs()?;
        let featurizer = VisionTransformer::new(&cfgs[0], vb.pp("featurizer"))?;
        let fused = match cfgs.get(1) {
            Some(c) => Some(VisionTransformer::new(c, vb.pp("fused_featurizer"))?),
            None => None,
        };
        Self::from_parts(featurizer, fused)
    }

    /// From already-built ViTs, for layouts with other prefixes (CogACT: `dino_featurizer`,
    /// `siglip_featurizer`). Both must see the same image size and patch grid.
    pub fn from_parts(featurizer: VisionTransformer, fused: Option<VisionTransformer>) -> Result<Self> {
        if let Some(f) = &fused {
            let (a, b) = (featurizer.config(), f.config());
            if (a.img_size, a.num_patches()) != (b.img_size, b.num_patches()) {
                return Err(Error::Config(format!(
                    "fused backbones disagree: img {} / {} patches vs img {} / {} patches",
                    a.img_size,
                    a.num_patches(),
                    b.img_size,
                    b.num_patches()
                )));
            }
        }
        Ok(Self { featurizer, fused_featurizer: fused })
    }

    /// 6 when fused (`[DINOv2 RGB, SigLIP RGB]`), else 3.
    pub fn channels_per_image(&self) -> usize {
        if self.fused_featurizer.is_some() {
            6
        } else {
            3
        }
    }

    pub fn image_size(&self) -> usize {
        self.featurizer.config().img_size
    }

    pub fn num_patches_per_image(&self) -> usize {
        self.featurizer.config().num_patches()
    }

    /// Feature width: DINOv2 + SigLIP (2176 for the official pair).
    pub fn embed_dim(&self) -> usize {
        let fused = self.fused_featurizer.as_ref().map_or(0, |f| f.config().embed_dim);
        self.featurizer.config().embed_dim + fused
    }

    pub fn featurizer(&self) -> &VisionTransformer {
        &self.featurizer
    }

    pub fn fused_featurizer(&self) -> Option<&VisionTransformer> {
        self.fused_featurizer.as_ref()
    }

    /// [`VisionTransformer::never_read`] of both ViTs, at `prefixes` (featurizer, fused).
    pub fn never_read(&self, prefixes: [&str; 2]) -> Vec<String> {
        let vits = std::iter::once(&self.featurizer).chain(self.fused_featurizer.as_ref());
        vits.zip(prefixes).flat_map(|(vit, prefix)| vit.never_read(prefix)).collect()
    }

    /// `[B, channels_per_image·n, H, W]` (images primary, then wrist) →
    /// `[B, n·num_patches, embed_dim]`; all images go through each ViT as one batch.
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        let per = self.channels_per_image();
        let (b, c, h, w) = pixels.dims4().map_err(|_| self.invalid(pixels))?;
        if c == 0 || c % per != 0 {
            return Err(self.invalid(pixels));
        }
        let n = c / per;
        // Channel index i·per + j → image i, channel j: a plain reshape.
        let images = pixels.reshape((b * n, per, h, w))?;
        let mut feats = vec![self.featurizer.forward_penultimate(&images.narrow(1, 0, 3)?)?];
        if let Some(fused) = &self.fused_featurizer {
            feats.push(fused.forward_penultimate(&images.narrow(1, 3, 3)?)?);
        }
        let feats = Tensor::cat(&feats, D::Minus1)?;
        Ok(feats.reshape((b, n * self.num_patches_per_image(), self.embed_dim()))?)
    }

    fn invalid(&self, pixels: &Tensor) -> Error {
        let (per, s) = (self.channels_per_image(), self.image_size());
        Error::InvalidInput { field: "pixels".to_string(), message: format!("expected [B, {per}·n_images, {s}, {s}], found {:?}", pixels.dims()) }
    }
}

/// Per-channel normalization after /255: `(x / 255 - mean) / std`, in f32 like torchvision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelNorm {
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl PixelNorm {
    /// OpenVLA / OpenVLA-OFT's DINOv2 values: ImageNet mean/std rounded through bf16
    /// (written as the exact decimals of those bf16 numbers, hence the allow).
    #[allow(clippy::excessive_precision)]
    pub const DINOV2_BF16_IMAGENET: Self = Self { mean: [0.484375, 0.455078125, 0.40625], std: [0.228515625, 0.2236328125, 0.224609375] };
    /// SigLIP: mean = std = 0.5.
    pub const SIGLIP: Self = Self { mean: [0.5; 3], std: [0.5; 3] };
    /// Prismatic's fused order per image: DINOv2 then SigLIP.
    pub const PRISMATIC_FUSED: [Self; 2] = [Self::DINOV2_BF16_IMAGENET, Self::SIGLIP];
}

/// uint8 HWC RGB images (already `height`×`width`) → `[1, 3·norms.len()·n, height, width]`:
/// per image one normalized RGB copy per entry of `norms`, images in the given order.
pub fn pixels_from_rgb8(images: &[&[u8]], (height, width): (usize, usize), norms: &[PixelNorm], device: &Device, dtype: DType) -> Result<Tensor> {
    let plane = height * width;
    if images.is_empty() || norms.is_empty() {
        return Err(Error::InvalidInput { field: "images".to_string(), message: "need at least one image and one normalization".to_string() });
    }
    let mut data = Vec::with_capacity(images.len() * norms.len() * 3 * plane);
    for (i, img) in images.iter().enumerate() {
        if img.len() != plane * 3 {
            return Err(Error::InvalidInput {
                field: format!("images[{i}]"),
                message: format!("expected {height}×{width}×3 = {} bytes, found {}", plane * 3, img.len()),
            });
        }
        for norm in norms {
            for c in 0..3 {
                let (m, s) = (norm.mean[c], norm.std[c]);
                data.extend(img.iter().skip(c).step_by(3).map(|&v| (v as f32 / 255.0 - m) / s));
            }
        }
    }
    let channels = data.len() / plane;
    Ok(Tensor::from_vec(data, (1, channels, height, width), device)?.to_dtype(dtype)?)
}
