//! vla-serve: a server for vision-language-action policies with UaOR.
//!
//! A request travels down the folders: `api` (the wire formats) → `request` (one decoder into
//! typed observations and UaOR overrides) → `engine` (one thread per model, batching, the
//! safety gate, metrics) → the policies of `vla_models`. `commands` holds the CLI on top of it
//! all; `config`, `loader`, `tls` and `error` are the ground every layer stands on.

pub mod api;
pub mod commands;
pub mod config;
pub mod engine;
pub mod error;
pub mod loader;
pub mod request;
pub mod tls;
