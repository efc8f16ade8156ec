//! The access edge: the credentials a request brings, read the same way for gRPC metadata
//! and HTTP headers, and what each gRPC method needs before its handler runs (REST's
//! counterparts are the `AuthorizedSession` and `AdminKey` extractors).

/// The secret of an `Authorization: Bearer SECRET` value. The scheme is matched without
/// regard to case (RFC 9110 §11.1: `bearer`, `BEARER` and `Bearer` are one scheme); any other
/// scheme, or none, gives `None`.
pub fn bearer(value: &str) -> Option<&str> {
    let value = value.trim_start();
    let (scheme, rest) = value.split_at(value.find([' ', '\t'])?);
    let secret = rest.trim();
    (scheme.eq_ignore_ascii_case("bearer") && !secret.is_empty()).then_some(secret)
}

/// What a call needs before its handler runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Access {
    /// Not about one session (create, list): the server's API key when it has one
    /// ([`SessionManager::admit`](super::SessionManager::admit)), checked at the edge.
    ApiKey,
    /// About one session: its token or the API key, checked against the session the message
    /// names ([`SessionManager::authorize`](super::SessionManager::authorize) is the only way
    /// to a session).
    Session,
}

/// Every method of `geogs.v1.Reconstruction` and what it needs. A method missing here is
/// refused at the edge, so a new RPC cannot be open by omission (a test compares this table
/// with the service's descriptor).
pub fn grpc_access(method: &str) -> Option<Access> {
    match method {
        "CreateSession" | "ListSessions" => Some(Access::ApiKey),
        "StreamFrames" | "GetSession" | "CloseSession" => Some(Access::Session),
        _ => None,
    }
}

/// The secrets a request brings, read once at the edge: the `authorization: Bearer` secret
/// (a session token or the API key) and the `x-session-token` metadata.
#[derive(Clone, Debug, Default)]
pub struct Credentials {
    pub bearer: String,
    pub session_token: String,
}

impl Credentials {
    pub fn from_headers(headers: &axum::http::HeaderMap) -> Self {
        let get = |k: &str| {
            headers
                .get(k)
                .and_then(|v| v.to_str().ok())
                .unwrap_or_default()
        };
        Self {
            bearer: bearer(get("authorization")).unwrap_or_default().to_string(),
            session_token: get(super::grpc::TOKEN_HEADER).trim().to_string(),
        }
    }

    /// The secret for one session: the token in the message, else `x-session-token`, else
    /// the bearer secret.
    pub fn for_session(&self, in_message: &str) -> String {
        [in_message.trim(), &self.session_token, &self.bearer]
            .into_iter()
            .find(|s| !s.is_empty())
            .unwrap_or_default()
            .to_string()
    }
}

/// The gRPC API behind its access policy: the method's [`grpc_access`] entry decides (API-key
/// calls are admitted here, unknown methods refused), and the request's [`Credentials`] go
/// to the handler in its extensions.
#[derive(Clone)]
pub struct GrpcEdge<S> {
    inner: S,
    manager: std::sync::Arc<super::SessionManager>,
}

impl<S> GrpcEdge<S> {
    pub fn new(inner: S, manager: std::sync::Arc<super::SessionManager>) -> Self {
        Self { inner, manager }
    }
}

impl<S: tonic::server::NamedService> tonic::server::NamedService for GrpcEdge<S> {
    const NAME: &'static str = S::NAME;
}

impl<S, B> tower::Service<axum::http::Request<B>> for GrpcEdge<S>
where
    S: tower::Service<
            axum::http::Request<B>,
            Response = axum::http::Response<tonic::body::Body>,
            Error = std::convert::Infallible,
        > + tonic::server::NamedService
        + Clone
        + Send
        + 'static,
    S::Future: Send + 'static,
    B: Send + 'static,
{
    type Response = axum::http::Response<tonic::body::Body>;
    type Error = std::convert::Infallible;
    type Future = std::pin::Pin<
        Box<dyn std::future::Future<Output = Result<Self::Response, Self::Error>> + Send>,
    >;

    fn poll_ready(
        &mut self,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: axum::http::Request<B>) -> Self::Future {
        let method = req.uri().path().rsplit('/').next().unwrap_or_default();
        let creds = Credentials::from_headers(req.headers());
        let refused = match grpc_access(method) {
            None => Some(tonic::Status::unimplemented(format!(
                "no method {} in {}",
                super::session::echo(method),
                S::NAME
            ))),
            Some(Access::ApiKey) => self
                .manager
                .admit(method, &creds.bearer)
                .err()
                .map(tonic::Status::from),
            Some(Access::Session) => None,
        };
        if let Some(status) = refused {
            return Box::pin(async move { Ok(status.into_http()) });
        }
        req.extensions_mut().insert(creds);
        // The clone that was polled ready serves this call (tower's rule).
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        Box::pin(async move { inner.call(req).await })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The policy names every method of the service's descriptor, and nothing else.
    #[test]
    fn every_grpc_method_has_an_access_rule() {
        use prost::Message;
        let set = prost_types::FileDescriptorSet::decode(super::super::proto::FILE_DESCRIPTOR_SET)
            .unwrap();
        let methods: Vec<String> = set
            .file
            .iter()
            .flat_map(|f| &f.service)
            .filter(|s| s.name() == "Reconstruction")
            .flat_map(|s| &s.method)
            .map(|m| m.name().to_string())
            .collect();
        assert_eq!(methods.len(), 5, "{methods:?}");
        for m in &methods {
            assert!(grpc_access(m).is_some(), "{m} has no access rule");
        }
        assert_eq!(grpc_access("DeleteEverything"), None);
        assert_eq!(grpc_access("CreateSession"), Some(Access::ApiKey));
    }

    #[test]
    fn a_session_secret_comes_from_the_message_then_the_token_header_then_the_bearer() {
        let c = Credentials {
            bearer: "key".into(),
            session_token: "tok".into(),
        };
        assert_eq!(c.for_session("msg"), "msg");
        assert_eq!(c.for_session(" "), "tok");
        let c = Credentials {
            bearer: "key".into(),
            ..Default::default()
        };
        assert_eq!(c.for_session(""), "key");
        assert_eq!(Credentials::default().for_session(""), "");
    }

    #[test]
    fn the_bearer_scheme_is_case_insensitive() {
        for v in ["Bearer abc", "bearer abc", "BEARER  abc ", "BeArEr\tabc"] {
            assert_eq!(bearer(v), Some("abc"), "{v:?}");
        }
        for v in ["Basic abc", "Bearer", "Bearer   ", "Bearerabc", "", "abc"] {
            assert_eq!(bearer(v), None, "{v:?}");
        }
    }
}
