//! Generic decoder (placeholder, being written).
