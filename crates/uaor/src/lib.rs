//! UaOR (being written).
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("invalid UaOR parameter `{field}`: {message}")]
    InvalidParam { field: &'static str, message: String },
}
