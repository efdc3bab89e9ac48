//! The service's one error type and the one place it maps to HTTP and gRPC statuses.

use axum::http::StatusCode;
use serde_json::json;

/// What kind of failure; decides the HTTP status, the gRPC code and the JSON `code`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Code {
    InvalidArgument,
    Unauthenticated,
    NotFound,
    MethodNotAllowed,
    RequestTimeout,
    PayloadTooLarge,
    ResourceExhausted,
    Unavailable,
    DeadlineExceeded,
    Cancelled,
    Internal,
}

impl Code {
    pub fn http(self) -> StatusCode {
        match self {
            Code::InvalidArgument => StatusCode::BAD_REQUEST,
            Code::Unauthenticated => StatusCode::UNAUTHORIZED,
            Code::NotFound => StatusCode::NOT_FOUND,
            Code::MethodNotAllowed => StatusCode::METHOD_NOT_ALLOWED,
            Code::RequestTimeout => StatusCode::REQUEST_TIMEOUT,
            Code::PayloadTooLarge => StatusCode::PAYLOAD_TOO_LARGE,
            Code::ResourceExhausted => StatusCode::TOO_MANY_REQUESTS,
            Code::Unavailable => StatusCode::SERVICE_UNAVAILABLE,
            Code::DeadlineExceeded => StatusCode::GATEWAY_TIMEOUT,
            // nginx's "client closed request": nobody reads it, but logs and metrics do.
            Code::Cancelled => StatusCode::from_u16(499).unwrap_or(StatusCode::BAD_REQUEST),
            Code::Internal => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    pub fn grpc(self) -> tonic::Code {
        match self {
            Code::InvalidArgument => tonic::Code::InvalidArgument,
            Code::Unauthenticated => tonic::Code::Unauthenticated,
            Code::NotFound => tonic::Code::NotFound,
            Code::MethodNotAllowed => tonic::Code::Unimplemented,
            Code::RequestTimeout => tonic::Code::DeadlineExceeded,
            // gRPC has no "too large" code; the message limit itself answers RESOURCE_EXHAUSTED.
            Code::PayloadTooLarge | Code::ResourceExhausted => tonic::Code::ResourceExhausted,
            Code::Unavailable => tonic::Code::Unavailable,
            Code::DeadlineExceeded => tonic::Code::DeadlineExceeded,
            Code::Cancelled => tonic::Code::Cancelled,
            Code::Internal => tonic::Code::Internal,
        }
    }

    /// The snake-case name used in JSON bodies and metric labels.
    pub fn as_str(self) -> &'static str {
        match self {
            Code::InvalidArgument => "invalid_argument",
            Code::Unauthenticated => "unauthenticated",
            Code::NotFound => "not_found",
            Code::MethodNotAllowed => "method_not_allowed",
            Code::RequestTimeout => "request_timeout",
            Code::PayloadTooLarge => "payload_too_large",
            Code::ResourceExhausted => "resource_exhausted",
            Code::Unavailable => "unavailable",
            Code::DeadlineExceeded => "deadline_exceeded",
            Code::Cancelled => "cancelled",
            Code::Internal => "internal",
        }
    }
}

/// A request failure with the field it concerns, when there is one.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{}", self.describe())]
pub struct ServeError {
    pub code: Code,
    pub message: String,
    pub field: Option<String>,
}

impl ServeError {
    pub fn new(code: Code, message: impl Into<String>) -> Self {
        Self { code, message: message.into(), field: None }
    }

    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self { code: Code::InvalidArgument, message: message.into(), field: Some(field.into()) }
    }

    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(Code::Internal, message)
    }

    fn describe(&self) -> String {
        match &self.field {
            Some(f) => format!("{f}: {}", self.message),
            None => self.message.clone(),
        }
    }

    /// `{"error": {"code", "message", "field"}}`.
    pub fn json_body(&self) -> serde_json::Value {
        json!({"error": {"code": self.code.as_str(), "message": self.describe(), "field": self.field}})
    }

    pub fn to_status(&self) -> tonic::Status {
        let mut status = tonic::Status::new(self.code.grpc(), self.describe());
        if let Some(field) = self.field.as_deref().and_then(|f| f.parse().ok()) {
            status.metadata_mut().insert("vla-error-field", field);
        }
        status
    }
}

impl From<vla_models::Error> for ServeError {
    fn from(e: vla_models::Error) -> Self {
        match e {
            vla_models::Error::InvalidInput { field, message } => ServeError::invalid(field, message),
            vla_models::Error::Uaor(u) => u.into(),
            other => ServeError::internal(other.to_string()),
        }
    }
}

impl From<uaor::Error> for ServeError {
    fn from(e: uaor::Error) -> Self {
        match e {
            uaor::Error::InvalidParam { field, message } => ServeError::invalid(uaor_field(field), message),
            other => ServeError::internal(other.to_string()),
        }
    }
}

/// A `uaor::Params` field as the request spells it (`uaor.gamma`, `uaor.random_rate`).
pub fn uaor_field(field: &str) -> String {
    match field {
        "trigger.random.rate" => "uaor.random_rate".into(),
        f => format!("uaor.{f}"),
    }
}

impl axum::response::IntoResponse for ServeError {
    fn into_response(self) -> axum::response::Response {
        (self.code.http(), axum::Json(self.json_body())).into_response()
    }
}

impl From<ServeError> for tonic::Status {
    fn from(e: ServeError) -> Self {
        e.to_status()
    }
}

pub type ServeResult<T> = Result<T, ServeError>;

/// `message` with every absolute path cut to its last component (`…/config.json`): what a
/// client may see of a load error. The full text goes to the log.
pub fn without_paths(message: &str) -> String {
    let mut out = String::with_capacity(message.len());
    let mut rest = message;
    while let Some(at) = rest.find('/') {
        let starts_path = at == 0 || rest[..at].ends_with([' ', '`', '(', '"', '\'', '=']);
        if !starts_path {
            out.push_str(&rest[..=at]);
            rest = &rest[at + 1..];
            continue;
        }
        out.push_str(&rest[..at]);
        let path = &rest[at..];
        let mut end = path.find([' ', '`', ')', '"', '\'', ',', '\n']).unwrap_or(path.len());
        // A trailing `:` or `.` ends a sentence, not the path.
        while end > 1 && path[..end].ends_with([':', '.', ';']) {
            end -= 1;
        }
        let last = path[..end].trim_end_matches('/').rsplit('/').next().unwrap_or_default();
        out.push_str(if last.is_empty() { "/" } else { "…/" });
        out.push_str(last);
        rest = &path[end..];
    }
    out.push_str(rest);
    out
}

#[cfg(test)]
mod tests {
    use super::without_paths;

    #[test]
    fn absolute_paths_are_cut_to_their_file_names() {
        assert_eq!(
            without_paths("checkpoint `/tmp/x/ckpt`: /tmp/x/ckpt/config.json: expected value at line 1"),
            "checkpoint `…/ckpt`: …/config.json: expected value at line 1"
        );
        assert_eq!(without_paths("reading /data/m/model.safetensors."), "reading …/model.safetensors.");
        assert_eq!(without_paths("shape 2/3 and a/b stay; (/etc/passwd) goes"), "shape 2/3 and a/b stay; (…/passwd) goes");
        assert_eq!(without_paths("no slash here"), "no slash here");
        assert_eq!(without_paths("/"), "/");
    }
}
