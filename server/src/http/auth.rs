//! The access token and the WebSocket Origin check.
//!
//! Every route but `/healthz` needs the token: `Authorization: Bearer T`, `?token=T` (how a
//! browser opens the page and the WebSocket), or the `stageact_token` cookie, which a request
//! authenticated by the query parameter gets set (HttpOnly, SameSite=Strict, Secure over TLS) so
//! the page's later requests carry it. The page itself, opened with `?token=`, is answered with a
//! redirect to the same address without the token (the cookie set), so the token does not stay in
//! the address bar, the history or a screenshot. Comparison is constant-time.
//!
//! Cross-site requests are refused before the token is even looked at ([`cross_site`]): a request
//! that changes state (anything but GET, HEAD and OPTIONS) must not come from another origin (its
//! `Origin` and `Sec-Fetch-Site`, where sent), must carry its body as `application/json` (what an
//! HTML form cannot send without a CORS preflight), and may rely on the cookie only when the
//! browser says it comes from this server's own page; scripts without an `Origin` send the token
//! in `Authorization`. Other ports of the same host are other origins (a form on a notebook or a
//! dev server on the lab PC must not start the robot), so `SameSite` alone would not do.

use std::sync::Arc;
use std::sync::atomic::Ordering;

use axum::extract::{Request, State};
use axum::http::{HeaderMap, HeaderValue, Method, StatusCode, header};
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

/// Why a state-changing request is refused as cross-site (`None`: it may go on to the token
/// check). `by_cookie_only`: the cookie is the only credential it carries.
pub fn cross_site(method: &Method, headers: &HeaderMap, by_cookie_only: bool) -> Option<String> {
    if matches!(*method, Method::GET | Method::HEAD | Method::OPTIONS) {
        return None;
    }
    let same_origin = match headers.get(header::ORIGIN) {
        Some(_) => match origin_allowed(headers) {
            Ok(()) => true,
            Err(e) => return Some(e.replace("cross-site WebSocket refused", "cross-site request refused")),
        },
        None => false,
    };
    if let Some(site) = headers.get("sec-fetch-site").and_then(|v| v.to_str().ok())
        && !matches!(site, "same-origin" | "none")
    {
        return Some(format!("Sec-Fetch-Site {site:?}: a request from another site is refused"));
    }
    let content_type = headers.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok());
    let empty = content_type.is_none()
        && headers.get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).is_none_or(|n| n.trim() == "0");
    let json = content_type
        .is_some_and(|t| t.split(';').next().is_some_and(|m| m.trim().eq_ignore_ascii_case("application/json")));
    if !json && !empty {
        return Some(format!(
            "Content-Type {:?}: a request that changes state must send its body as application/json",
            content_type.unwrap_or("(none)")
        ));
    }
    if by_cookie_only && !same_origin {
        return Some(
            "the cookie alone authorises only this console's own page (Origin must be this server); scripts send \
             Authorization: Bearer …"
                .into(),
        );
    }
    None
}

/// Middleware: 403 for a cross-site request that would change state ([`cross_site`]), 401
/// without a valid token.
pub async fn require_token(State(state): State<Arc<AppState>>, request: Request, next: Next) -> Response {
    let expected = state.token.as_bytes();
    let from_query = query_token(request.uri().query()).is_some_and(|t| constant_time_eq(t.as_bytes(), expected));
    let from_header = header_token(request.headers()).is_some_and(|t| constant_time_eq(t.as_bytes(), expected));
    let from_cookie = cookie_token(request.headers()).is_some_and(|t| constant_time_eq(t.as_bytes(), expected));
    if let Some(why) = cross_site(request.method(), request.headers(), from_cookie && !from_header && !from_query) {
        state.stats.unauthorized.fetch_add(1, Ordering::Relaxed);
        return (StatusCode::FORBIDDEN, format!("403: {why}\n")).into_response();
    }
    let ok = from_query || from_header || from_cookie;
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
    // The page opened with `?token=`: set the cookie and send the browser to the same page without
    // the token, so it stays out of the history, the address bar and screenshots.
    let page = from_query && request.method() == Method::GET && request.uri().path() == "/";
    let mut response = if page {
        let rest = without_token(request.uri().query());
        let location = if rest.is_empty() { "/".to_owned() } else { format!("/?{rest}") };
        (StatusCode::SEE_OTHER, [(header::LOCATION, location)]).into_response()
    } else {
        next.run(request).await
    };
    let secure = if state.tls { "; Secure" } else { "" };
    if from_query
        && let Ok(v) =
            HeaderValue::from_str(&format!("{COOKIE}={}; HttpOnly; SameSite=Strict; Path=/{secure}", state.token))
    {
        response.headers_mut().append(header::SET_COOKIE, v);
    }
    response
}

/// A query string without its `token=` pairs.
fn without_token(query: Option<&str>) -> String {
    query
        .unwrap_or("")
        .split('&')
        .filter(|kv| !kv.is_empty() && !kv.starts_with("token="))
        .collect::<Vec<_>>()
        .join("&")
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
        assert_eq!(without_token(Some("token=abc&name=alice")), "name=alice");
        assert_eq!(without_token(Some("name=a&token=abc&x=1")), "name=a&x=1");
        assert_eq!(without_token(Some("token=abc")), "");
        assert_eq!(without_token(None), "");
        let t = generate_token().unwrap();
        assert_eq!(t.len(), 32);
        assert_ne!(t, generate_token().unwrap());
    }

    /// What an HTML form on another local page submits (text/plain, the cookie, a foreign Origin),
    /// and its variants, are refused; the console's own page and scripts are not.
    #[test]
    fn cross_site_requests_that_change_state_are_refused() {
        let post = Method::POST;
        let own = |extra: &[(&'static str, &'static str)]| {
            let mut h = HeaderMap::new();
            h.insert(header::HOST, HeaderValue::from_static("127.0.0.1:18081"));
            for (k, v) in extra {
                h.insert(*k, HeaderValue::from_static(v));
            }
            h
        };
        let form = own(&[("origin", "http://127.0.0.1:3000"), ("content-type", "text/plain")]);
        assert!(cross_site(&post, &form, true).unwrap().contains("http://127.0.0.1:3000"));
        let foreign_json = own(&[("origin", "http://127.0.0.1:3000"), ("content-type", "application/json")]);
        assert!(cross_site(&post, &foreign_json, false).is_some(), "a foreign Origin even with the token");
        let same_text = own(&[("origin", "http://127.0.0.1:18081"), ("content-type", "text/plain;charset=UTF-8")]);
        assert!(cross_site(&post, &same_text, true).unwrap().contains("application/json"));
        let site = own(&[("sec-fetch-site", "same-site"), ("content-type", "application/json")]);
        assert!(cross_site(&post, &site, false).unwrap().contains("same-site"));
        let cookie_no_origin = own(&[("content-type", "application/json")]);
        assert!(cross_site(&post, &cookie_no_origin, true).unwrap().contains("cookie alone"));
        // Allowed: the page's own fetch, a script with the token in Authorization, reads.
        let page = own(&[
            ("origin", "http://127.0.0.1:18081"),
            ("sec-fetch-site", "same-origin"),
            ("content-type", "application/json"),
        ]);
        assert_eq!(cross_site(&post, &page, true), None);
        assert_eq!(cross_site(&Method::PATCH, &page, true), None);
        assert_eq!(cross_site(&post, &cookie_no_origin, false), None, "curl with Authorization");
        assert_eq!(cross_site(&Method::GET, &form, true), None, "reads change nothing");
        assert!(cross_site(&Method::DELETE, &form, true).is_some());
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
