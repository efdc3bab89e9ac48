//! The checkpoint's `tokenizer.json` (Hugging Face `tokenizers` format).

use std::path::Path;

pub use tokenizers::Tokenizer;

use crate::{Error, Result};

const TOKENIZER_JSON: &str = "tokenizer.json";

/// Load `dir/tokenizer.json` (or `dir` itself when it is a file).
pub fn load_tokenizer(dir: impl AsRef<Path>) -> Result<Tokenizer> {
    let dir = dir.as_ref();
    let path = if dir.is_dir() { dir.join(TOKENIZER_JSON) } else { dir.to_path_buf() };
    if !path.is_file() {
        let has_spm = dir.join("tokenizer.model").is_file();
        return Err(Error::Checkpoint {
            path,
            message: if has_spm {
                "missing; only a SentencePiece tokenizer.model is present — convert it to \
                 tokenizer.json (transformers' AutoTokenizer(...).save_pretrained)"
                    .into()
            } else {
                "missing".into()
            },
        });
    }
    Tokenizer::from_file(&path).map_err(|e| Error::Checkpoint { path, message: format!("cannot load tokenizer: {e}") })
}

/// The id of `token` (added/special tokens included); [`Error::MissingToken`] when absent.
pub fn token_id(tokenizer: &Tokenizer, token: &str) -> Result<u32> {
    tokenizer.token_to_id(token).ok_or_else(|| Error::MissingToken { token: token.to_string() })
}
