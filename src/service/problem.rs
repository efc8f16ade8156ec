//! HTTP errors as `application/problem+json` (RFC 9457), mapped once from [`SessionError`].

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};

use super::session::SessionError;

/// The media type of every REST error body.
pub const PROBLEM_JSON: &str = "application/problem+json";

/// An RFC 9457 problem: `type` is `about:blank`, so `title` is the status's reason phrase and
/// `detail` says what was wrong with this request.
#[derive(Debug, Clone)]
pub struct Problem {
    pub status: StatusCode,
    pub detail: String,
    /// Seconds for a `Retry-After` header (429, 503).
    pub retry_after: Option<u32>,
}

impl Problem {
    pub fn new(status: StatusCode, detail: impl Into<String>) -> Self {
        Self {
            status,
            detail: detail.into(),
            retry_after: None,
        }
    }

    pub fn bad_request(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, detail)
    }

    pub fn retry_after(mut self, seconds: u32) -> Self {
        self.retry_after = Some(seconds);
        self
    }
}

impl From<SessionError> for Problem {
    fn from(e: SessionError) -> Self {
        use SessionError as E;
        let status = super::status::classify(&e).1;
        let detail = match &e {
            E::MissingToken => "a session token or the server's API key is required \
                                (`Authorization: Bearer ...`)"
                .to_string(),
            E::WrongToken => "this token does not open this session".to_string(),
            e => e.to_string(),
        };
        let p = Problem::new(status, detail);
        match status {
            StatusCode::TOO_MANY_REQUESTS | StatusCode::SERVICE_UNAVAILABLE => p.retry_after(1),
            _ => p,
        }
    }
}

impl Problem {
    /// The problem's JSON document.
    pub fn body_json(&self) -> String {
        serde_json::json!({
            "type": "about:blank",
            "title": self.status.canonical_reason().unwrap_or("Error"),
            "status": self.status.as_u16(),
            "detail": self.detail,
        })
        .to_string()
    }
}

impl IntoResponse for Problem {
    fn into_response(self) -> Response {
        let body = self.body_json();
        let mut r = (self.status, body).into_response();
        let h = r.headers_mut();
        h.insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
        if self.status == StatusCode::UNAUTHORIZED {
            h.insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        if let Some(s) = self.retry_after {
            h.insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        r
    }
}
