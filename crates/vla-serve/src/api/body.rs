//! What every HTTP front end shares: the body read under the size limit, JSON with errors
//! that name the field, the client's deadline header, and base64 fields.

use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::http::{header, HeaderMap};
use base64::Engine as _;

use crate::engine::service::App;
use crate::error::{Code, ServeError, ServeResult};

/// Client deadline header for REST (gRPC uses `grpc-timeout`).
pub const DEADLINE_HEADER: &str = "x-deadline-ms";

/// The body, refused with 413 past the configured limit.
pub async fn read_body(app: &App, headers: &HeaderMap, body: Body) -> ServeResult<Bytes> {
    let limit = app.limits.max_request_bytes;
    let too_large = || ServeError::new(Code::PayloadTooLarge, format!("request body exceeds {limit} bytes"));
    let declared = headers.get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()?.parse::<usize>().ok());
    if let Some(n) = declared.filter(|n| *n > limit) {
        // Read what the client is still sending (up to 4× the limit) so it reads the 413
        // rather than a reset; a larger claim is refused outright.
        if n <= limit.saturating_mul(4) {
            crate::api::transport::discard_body(body, n).await;
        }
        return Err(too_large());
    }
    match tokio::time::timeout(app.body_read_timeout, axum::body::to_bytes(body, limit)).await {
        Ok(read) => read.map_err(|_| too_large()),
        Err(_) => Err(ServeError::new(Code::RequestTimeout, format!("the request body did not arrive within {} ms", app.body_read_timeout.as_millis()))),
    }
}

/// JSON into `T`; errors name the offending field's path.
pub fn parse_json<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> ServeResult<T> {
    // serde's derived structs also accept a positional array: a request body is an object.
    if bytes.iter().find(|b| !b.is_ascii_whitespace()) != Some(&b'{') {
        return Err(ServeError::invalid("body", "invalid JSON: expected an object"));
    }
    let mut de = serde_json::Deserializer::from_slice(bytes);
    serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        let msg = inner.to_string();
        let named = ["missing field `", "unknown field `"].iter().find_map(|p| msg.strip_prefix(p)?.split('`').next().map(str::to_string));
        let field = match (path.as_str(), named) {
            (".", Some(n)) => n,
            // Unknown fields are already the path's last segment; missing ones are not.
            (p, Some(n)) if p == n || p.ends_with(&format!(".{n}")) => p.to_string(),
            (p, Some(n)) => format!("{p}.{n}"),
            // A syntax error has no path (`?`): the body itself is at fault.
            (".", None) | ("?", None) => "body".into(),
            (p, None) => p.to_string(),
        };
        ServeError::invalid(field, format!("invalid JSON: {msg}"))
    })
}

pub fn client_deadline(headers: &HeaderMap) -> ServeResult<Option<Duration>> {
    let Some(v) = headers.get(DEADLINE_HEADER) else { return Ok(None) };
    let ms: u64 = v.to_str().ok().and_then(|s| s.trim().parse().ok()).ok_or_else(|| ServeError::invalid(DEADLINE_HEADER, "expected milliseconds"))?;
    Ok(Some(Duration::from_millis(ms)))
}

pub fn base64_field(s: &str, field: &str) -> ServeResult<Vec<u8>> {
    base64::engine::general_purpose::STANDARD.decode(s.trim()).map_err(|e| ServeError::invalid(field, format!("invalid base64: {e}")))
}
