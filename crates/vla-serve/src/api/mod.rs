//! The front ends: REST (`/v1/*`), OpenVLA-OFT's `/act`, gRPC, openpi's websocket and the
//! dashboard. Each turns its wire format into a `request::RequestInput`, hands it to the
//! engine's `App::predict`, and writes the answer back; none holds model state.

pub mod act;
pub mod body;
pub mod dashboard;
pub mod grpc;
pub mod listen;
pub mod openpi;
pub mod rest;
pub mod transport;
