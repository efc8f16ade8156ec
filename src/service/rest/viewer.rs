//! The browser viewer at `/viewer/`: the static page that `scripts/build_viewer.sh` builds from
//! `viewer/` into `viewer/dist` (committed, so a Rust build needs no Node), embedded in the
//! binary. It talks to the REST API with `Authorization: Bearer` like any client; these routes
//! need no secret (the page holds none) and send a Content-Security-Policy that lets the page
//! run only its own script.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::get;
use axum::Router;

const INDEX: &str = include_str!("../../../viewer/dist/index.html");
const SCRIPT: &[u8] = include_bytes!("../../../viewer/dist/viewer.js");
const STYLE: &str = include_str!("../../../viewer/dist/viewer.css");
const LICENSES: &str = include_str!("../../../viewer/dist/LICENSES.txt");

/// Only the page's own script, style and requests. `wasm-unsafe-eval`: Spark sorts and decodes
/// splats in WebAssembly; `blob:` workers: it starts its workers from blobs; `blob:` images:
/// the thumbnail, fetched with the bearer header, is shown from a blob.
pub const CSP: &str = "default-src 'none'; script-src 'self' 'wasm-unsafe-eval'; \
     worker-src 'self' blob:; connect-src 'self' blob: data:; img-src 'self' blob: data:; \
     style-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

/// The viewer's routes (to merge into the REST router).
pub fn routes<S: Clone + Send + Sync + 'static>() -> Router<S> {
    Router::new()
        // Relative asset URLs need the trailing slash; the fragment (`#session=…`) survives.
        .route("/viewer", get(|| async { Redirect::permanent("/viewer/") }))
        .route(
            "/viewer/",
            get(|| async { asset(INDEX.as_bytes(), "text/html; charset=utf-8") }),
        )
        .route(
            "/viewer/index.html",
            get(|| async { asset(INDEX.as_bytes(), "text/html; charset=utf-8") }),
        )
        .route(
            "/viewer/viewer.js",
            get(|| async { asset(SCRIPT, "text/javascript; charset=utf-8") }),
        )
        .route(
            "/viewer/viewer.css",
            get(|| async { asset(STYLE.as_bytes(), "text/css; charset=utf-8") }),
        )
        .route(
            "/viewer/LICENSES.txt",
            get(|| async { asset(LICENSES.as_bytes(), "text/plain; charset=utf-8") }),
        )
}

fn asset(body: &'static [u8], mime: &'static str) -> Response {
    let mut r = (StatusCode::OK, body).into_response();
    let h = r.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(mime));
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(CSP),
    );
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    // Embedded in the binary: a new build may change it, so browsers ask again.
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    r
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::body::Body;
    use axum::http::Request;
    use tower::ServiceExt;

    async fn get(path: &str) -> Response {
        routes::<()>()
            .oneshot(Request::get(path).body(Body::empty()).unwrap())
            .await
            .unwrap()
    }

    /// Every file comes with its type and the policy; `/viewer` sends the browser to
    /// `/viewer/`, where the page's relative URLs resolve.
    #[tokio::test]
    async fn the_page_and_its_files_are_served_under_the_policy() {
        for (path, mime) in [
            ("/viewer/", "text/html; charset=utf-8"),
            ("/viewer/viewer.js", "text/javascript; charset=utf-8"),
            ("/viewer/viewer.css", "text/css; charset=utf-8"),
            ("/viewer/LICENSES.txt", "text/plain; charset=utf-8"),
        ] {
            let r = get(path).await;
            assert_eq!(r.status(), StatusCode::OK, "{path}");
            let h = r.headers();
            assert_eq!(h[header::CONTENT_TYPE], mime, "{path}");
            assert_eq!(h[header::CONTENT_SECURITY_POLICY], CSP, "{path}");
            assert_eq!(h[header::X_CONTENT_TYPE_OPTIONS], "nosniff");
        }
        let r = get("/viewer").await;
        assert_eq!(r.status(), StatusCode::PERMANENT_REDIRECT);
        assert_eq!(r.headers()[header::LOCATION], "/viewer/");
        // The page loads only its own script and style, by relative URL.
        assert!(INDEX.contains(r#"<script type="module" src="viewer.js"></script>"#));
        assert!(INDEX.contains(r#"href="viewer.css""#));
        assert!(!INDEX.contains("http://") && !INDEX.contains("https://"));
    }

    /// Scripts only from the server itself: no inline script, no eval, no other origin.
    #[test]
    fn the_policy_allows_only_the_pages_own_script() {
        let script = CSP
            .split(';')
            .map(str::trim)
            .find(|d| d.starts_with("script-src"))
            .unwrap();
        assert_eq!(script, "script-src 'self' 'wasm-unsafe-eval'");
        assert!(CSP.starts_with("default-src 'none'"));
        assert!(!CSP.contains("unsafe-inline") && !CSP.contains("'unsafe-eval'"));
    }
}
