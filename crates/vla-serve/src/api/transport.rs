//! Request-size limits as the transports enforce them, and transport-level refusals answered
//! with the codes the API promises.

use tonic::codegen::http;

/// tonic refuses a request it cannot decode before any handler runs: a message over
/// `max_decoding_message_size` as OUT_OF_RANGE, bytes that are not the request message as
/// INTERNAL. Both are the client's fault, so answer them as the API promises:
/// RESOURCE_EXHAUSTED (REST: 413) and INVALID_ARGUMENT (REST: 400). Such refusals are
/// trailers-only (nothing was decoded), so the status is in the response headers.
pub fn transport_refusals_as_client_errors<B>(mut resp: http::Response<B>) -> http::Response<B> {
    const RULES: [(&str, &str, &str); 2] = [("11", "message length too large", "8"), ("13", "failed to decode Protobuf message", "3")];
    let h = resp.headers();
    let status = h.get("grpc-status").and_then(|v| v.to_str().ok()).unwrap_or("");
    let message = h.get("grpc-message").and_then(|m| m.to_str().ok()).map(|m| m.replace("%20", " ")).unwrap_or_default();
    if let Some((_, _, to)) = RULES.iter().find(|(from, text, _)| status == *from && message.contains(text)) {
        resp.headers_mut().insert("grpc-status", http::HeaderValue::from_static(to));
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
    fn only_the_decoding_refusals_are_rewritten() {
        let r = transport_refusals_as_client_errors(response("11", "Error,%20decoded%20message%20length%20too%20large:%20found%209%20bytes"));
        assert_eq!(r.headers()["grpc-status"], "8");
        let r = transport_refusals_as_client_errors(response("13", "failed%20to%20decode%20Protobuf%20message:%20invalid%20wire%20type"));
        assert_eq!(r.headers()["grpc-status"], "3");
        let r = transport_refusals_as_client_errors(response("11", "index out of range"));
        assert_eq!(r.headers()["grpc-status"], "11");
        let r = transport_refusals_as_client_errors(response("13", "the model panicked"));
        assert_eq!(r.headers()["grpc-status"], "13");
        let r = transport_refusals_as_client_errors(response("3", "message length too large"));
        assert_eq!(r.headers()["grpc-status"], "3");
    }
}
