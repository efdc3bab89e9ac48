//! Vision encoders (placeholder, being written).
