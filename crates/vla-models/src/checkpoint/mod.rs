//! Checkpoints: where one lives, how its files are read, and how the converted form is written.
//!
//! - [`resolve`]: a local directory or `hf://org/repo[@revision]` (through the Hugging Face
//!   cache; downloads only when online).
//! - [`Weights`]: the model safetensors of a checkpoint directory (single or sharded, read per tensor,
//!   validated on open) → candle [`VarBuilder`](candle_nn::VarBuilder), tensors by name with
//!   an expected shape, key listing and layout probes.
//! - [`TorchArchive`], [`load_state_dict`], [`read_nested_state_dict`]: PyTorch zip-pickle
//!   state dicts (`torch.save`), flat (OpenVLA-OFT heads) or nested (CogACT), f32/bf16/f16/i64;
//!   [`find_oft_head`] / [`find_single_file`] locate them.
//! - [`DatasetStatistics`] (OFT/CogACT `dataset_statistics.json`) and
//!   [`load_openpi_norm_stats`] (π0 `assets/<id>/norm_stats.json`), [`RobotObsStats`] (CALVIN
//!   `statistics.yaml`, LLaVA-VLA): normalization statistics.
//! - [`WeightUse`], [`missing_layer`]: strict weights (every tensor read by the model its
//!   config describes, apart from each family's documented exceptions; every layer it builds
//!   present), with errors that say which layers the weights hold.
//! - [`load_tokenizer`] / [`token_id`]: `tokenizer.json`.
//! - [`convert_checkpoint`]: a torch `.pt` checkpoint's inference tensors as safetensors
//!   shards ([`ShardWriter`], which `synth` writes with too).
//!
//! Every failure is a typed [`crate::Error`] naming the file, tensor, key or token at fault.

mod resolve;
mod stats;
mod strict;
mod tokenizer;
mod torch;
mod weights;
mod write;

pub use resolve::{cache_repo_dir, parse_hf_spec, resolve, resolve_with, HfSpec, HubOptions};
pub use stats::{load_openpi_norm_stats, openpi_norm_stats_path, DatasetStatistics, DatasetStats, NormStats, RobotObsStats};
pub use strict::{missing_layer, WeightUse};
pub use tokenizer::{load_tokenizer, token_id, Tokenizer};
pub use torch::{find_oft_head, find_single_file, load_state_dict, read_nested_state_dict, strip_prefix, HeadFile, TorchArchive, TorchTensorInfo};
pub(crate) use weights::zeroed_f32;
pub use weights::{convert, get_checked, Weights, INDEX_FILE, SINGLE_FILE};
pub use write::{convert_checkpoint, write_json, ShardWriter, TorchLayout};
