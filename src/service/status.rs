//! Every [`SessionError`] as the gRPC status code and the HTTP status it becomes at the two
//! edges: one table, so gRPC and REST cannot disagree about a cause.

use axum::http::StatusCode;
use tonic::Code;

use super::session::SessionError;

/// The gRPC code and HTTP status of `e`.
pub fn classify(e: &SessionError) -> (Code, StatusCode) {
    use SessionError as E;
    match e {
        E::NotFound(_) => (Code::NotFound, StatusCode::NOT_FOUND),
        E::MissingToken | E::ApiKeyRequired { .. } => {
            (Code::Unauthenticated, StatusCode::UNAUTHORIZED)
        }
        E::WrongToken => (Code::PermissionDenied, StatusCode::FORBIDDEN),
        E::Closed(_) | E::FailedPrecondition(_) => (Code::FailedPrecondition, StatusCode::CONFLICT),
        E::AlreadyExists(_) => (Code::AlreadyExists, StatusCode::CONFLICT),
        E::InvalidArgument(_) => (Code::InvalidArgument, StatusCode::BAD_REQUEST),
        E::ResourceExhausted(_) => (Code::ResourceExhausted, StatusCode::TOO_MANY_REQUESTS),
        E::Draining => (Code::Unavailable, StatusCode::SERVICE_UNAVAILABLE),
        E::Failed(_) => (Code::Internal, StatusCode::INTERNAL_SERVER_ERROR),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::problem::Problem;

    /// One value of every variant; the match fails to compile when a variant is added
    /// without a row here.
    fn every_variant() -> Vec<SessionError> {
        use SessionError as E;
        let all = vec![
            E::NotFound("s".into()),
            E::MissingToken,
            E::WrongToken,
            E::ApiKeyRequired { given: false },
            E::ApiKeyRequired { given: true },
            E::Closed("s".into()),
            E::InvalidArgument("bad".into()),
            E::ResourceExhausted("full".into()),
            E::Draining,
            E::Failed("gpu".into()),
            E::AlreadyExists("other".into()),
            E::FailedPrecondition("no model".into()),
        ];
        for e in &all {
            match e {
                E::NotFound(_)
                | E::MissingToken
                | E::WrongToken
                | E::ApiKeyRequired { .. }
                | E::Closed(_)
                | E::InvalidArgument(_)
                | E::ResourceExhausted(_)
                | E::Draining
                | E::Failed(_)
                | E::AlreadyExists(_)
                | E::FailedPrecondition(_) => {}
            }
        }
        all
    }

    /// Both edges answer every variant as the table says, with the error's text, and the
    /// codes agree in kind (a client error over gRPC is a 4xx over REST, a server one 5xx).
    #[test]
    fn every_error_maps_to_one_grpc_code_and_one_http_status() {
        use SessionError as E;
        let expected = |e: &SessionError| match e {
            E::NotFound(_) => (Code::NotFound, 404),
            E::MissingToken | E::ApiKeyRequired { .. } => (Code::Unauthenticated, 401),
            E::WrongToken => (Code::PermissionDenied, 403),
            E::Closed(_) | E::FailedPrecondition(_) => (Code::FailedPrecondition, 409),
            E::AlreadyExists(_) => (Code::AlreadyExists, 409),
            E::InvalidArgument(_) => (Code::InvalidArgument, 400),
            E::ResourceExhausted(_) => (Code::ResourceExhausted, 429),
            E::Draining => (Code::Unavailable, 503),
            E::Failed(_) => (Code::Internal, 500),
        };
        for e in every_variant() {
            let (code, http) = expected(&e);
            let status = tonic::Status::from(e.clone());
            assert_eq!(status.code(), code, "{e:?}");
            assert_eq!(status.message(), e.to_string(), "{e:?}");
            let problem = Problem::from(e.clone());
            assert_eq!(problem.status.as_u16(), http, "{e:?}");
            let server_side = matches!(code, Code::Internal | Code::Unavailable);
            assert_eq!(problem.status.is_server_error(), server_side, "{e:?}");
            let retry = matches!(http, 429 | 503);
            assert_eq!(problem.retry_after.is_some(), retry, "{e:?}");
        }
    }
}
