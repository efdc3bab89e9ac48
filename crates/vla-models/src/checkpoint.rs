//! Checkpoint loading (placeholder, being written).
