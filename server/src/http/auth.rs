//! The access token and the WebSocket Origin check.
//!
//! Every route but `/healthz` needs the token: `Authorization: Bearer T`, `?token=T` (how a
//! browser opens the page and the WebSocket), or the `stageact_token` cookie, which a request
//! authenticated by the query parameter gets set (HttpOnly, SameSite=Strict) so the page's later
//! requests carry it. Comparison is constant-time.

use std::sync::Arc;
use std::sync::atomic::Ordering;

use axum::extract::{Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::AppState;

/// The cookie's name.
pub const COOKIE: &str = "stageact_token";

/// A fresh random token: 128 bits from the OS, hex.
pub fn generate_token() -> Result<String, String> {
    let mut b = [0u8; 16];
    getrandom::fill(&mut b).map_err(|e| format!("generating an access token: {e}"))?;
    Ok(b.iter().map(|x| format!("{x:02x}")).collect())
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

fn query_token(query: Option<&str>) -> Option<&str> {
    query?.split('&').find_map(|kv| kv.strip_prefix("token="))
}

fn header_token(headers: &HeaderMap) -> Option<&str> {
    headers.get(header::AUTHORIZATION)?.to_str().ok()?.strip_prefix("Bearer ").map(str::trim)
}

fn cookie_token(headers: &HeaderMap) -> Option<&str> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .find_map(|c| c.trim().strip_prefix(COOKIE).and_then(|r| r.strip_prefix('=')))
}

/// Middleware: 401 without a valid token.
pub async fn require_token(State(state): State<Arc<AppState>>, request: Request, next: Next) -> Response {
    let expected = state.token.as_bytes();
    let from_query = query_token(request.uri().query()).is_some_and(|t| constant_time_eq(t.as_bytes(), expected));
    let ok = from_query
        || header_token(request.headers()).is_some_and(|t| constant_time_eq(t.as_bytes(), expected))
        || cookie_token(request.headers()).is_some_and(|t| constant_time_eq(t.as_bytes(), expected));
    if !ok {
        state.stats.unauthorized.fetch_add(1, Ordering::Relaxed);
        return (
            StatusCode::UNAUTHORIZED,
            [(header::WWW_AUTHENTICATE, "Bearer")],
            "401: this console needs its access token (printed at start): open the URL with ?token=…, or send \
             Authorization: Bearer …\n",
        )
            .into_response();
    }
    let mut response = next.run(request).await;
    if from_query
        && let Ok(v) = HeaderValue::from_str(&format!("{COOKIE}={}; HttpOnly; SameSite=Strict; Path=/", state.token))
    {
        response.headers_mut().append(header::SET_COOKIE, v);
    }
    response
}

/// Whether a WebSocket upgrade's `Origin` (if any) is this server: same host and port as `Host`.
/// Clients that send no Origin (scripts) pass; browsers always send one.
pub fn origin_allowed(headers: &HeaderMap) -> Result<(), String> {
    let Some(origin) = headers.get(header::ORIGIN) else { return Ok(()) };
    let origin = origin.to_str().map_err(|_| "Origin: not text".to_owned())?;
    let host = headers.get(header::HOST).and_then(|h| h.to_str().ok()).unwrap_or("");
    let origin_host = origin.strip_prefix("http://").or_else(|| origin.strip_prefix("https://")).unwrap_or("");
    if !host.is_empty() && origin_host.eq_ignore_ascii_case(host) {
        Ok(())
    } else {
        Err(format!("Origin {origin:?} does not match this server ({host}); cross-site WebSocket refused"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_found_where_clients_put_them() {
        assert_eq!(query_token(Some("a=1&token=abc")), Some("abc"));
        assert_eq!(query_token(Some("tokenx=abc")), None);
        let mut h = HeaderMap::new();
        h.insert(header::AUTHORIZATION, HeaderValue::from_static("Bearer xyz"));
        h.insert(header::COOKIE, HeaderValue::from_static("a=b; stageact_token=q1"));
        assert_eq!(header_token(&h), Some("xyz"));
        assert_eq!(cookie_token(&h), Some("q1"));
        assert!(
            constant_time_eq(b"abc", b"abc") && !constant_time_eq(b"abc", b"abd") && !constant_time_eq(b"ab", b"abc")
        );
        let t = generate_token().unwrap();
        assert_eq!(t.len(), 32);
        assert_ne!(t, generate_token().unwrap());
    }

    #[test]
    fn the_origin_must_be_this_server() {
        let mut h = HeaderMap::new();
        h.insert(header::HOST, HeaderValue::from_static("127.0.0.1:8080"));
        assert!(origin_allowed(&h).is_ok(), "scripts send no Origin");
        h.insert(header::ORIGIN, HeaderValue::from_static("http://127.0.0.1:8080"));
        assert!(origin_allowed(&h).is_ok());
        h.insert(header::ORIGIN, HeaderValue::from_static("http://evil.example"));
        assert!(origin_allowed(&h).unwrap_err().contains("evil.example"));
    }
}
