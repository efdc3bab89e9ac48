//! Request-size limits as the transports enforce them, answered with the codes the API
//! promises.

use tonic::codegen::http;

/// tonic refuses a gRPC message over `max_decoding_message_size` with OUT_OF_RANGE; the API
/// answers an over-limit request with RESOURCE_EXHAUSTED (REST: 413), so rewrite that one
/// status. Such a refusal is always trailers-only (the body was never decoded), so the status
/// is in the response headers.
pub fn oversized_is_resource_exhausted<B>(mut resp: http::Response<B>) -> http::Response<B> {
    const OUT_OF_RANGE: &str = "11";
    const RESOURCE_EXHAUSTED: &str = "8";
    let h = resp.headers();
    let too_large = h.get("grpc-status").is_some_and(|v| v == OUT_OF_RANGE)
        && h.get("grpc-message").and_then(|m| m.to_str().ok()).is_some_and(|m| m.replace("%20", " ").contains("message length too large"));
    if too_large {
        resp.headers_mut().insert("grpc-status", http::HeaderValue::from_static(RESOURCE_EXHAUSTED));
    }
    resp
}

/// Reads and drops a refused request's body: at most `limit` bytes, for at most 5 s, never
/// holding more than one frame.
pub async fn discard_body(body: axum::body::Body, limit: usize) {
    use tokio_stream::StreamExt;
    let mut frames = body.into_data_stream();
    let mut seen = 0usize;
    let drain = async {
        while let Some(Ok(frame)) = frames.next().await {
            seen += frame.len();
            if seen > limit {
                break;
            }
        }
    };
    let _ = tokio::time::timeout(std::time::Duration::from_secs(5), drain).await;
}

#[cfg(test)]
mod tests {
    use super::*;

    fn response(status: &'static str, message: &'static str) -> http::Response<()> {
        let mut r = http::Response::new(());
        r.headers_mut().insert("grpc-status", http::HeaderValue::from_static(status));
        r.headers_mut().insert("grpc-message", http::HeaderValue::from_static(message));
        r
    }

    #[test]
    fn only_the_size_refusal_is_rewritten() {
        let r = oversized_is_resource_exhausted(response("11", "Error,%20decoded%20message%20length%20too%20large:%20found%209%20bytes"));
        assert_eq!(r.headers()["grpc-status"], "8");
        let r = oversized_is_resource_exhausted(response("11", "index out of range"));
        assert_eq!(r.headers()["grpc-status"], "11");
        let r = oversized_is_resource_exhausted(response("3", "message length too large"));
        assert_eq!(r.headers()["grpc-status"], "3");
    }
}
