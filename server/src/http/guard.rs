//! What every request and response passes through before the token check: the `Host` check
//! against DNS rebinding, and the security headers on every answer.
//!
//! **DNS rebinding**: a page on `evil.example` whose name is made to resolve to `127.0.0.1`
//! reaches this port as a same-origin page of `evil.example`, so neither the Origin check nor
//! `SameSite` stops it. Its requests carry `Host: evil.example`, though, so the server answers only
//! requests whose `Host` names this server: the bound address (any address literal when bound to
//! `0.0.0.0`/`[::]`), `localhost`, or a name given with `--allowed-host` (as Jupyter does). The
//! port is not compared: a reverse proxy may forward from another one.
//!
//! **Headers**: a Content-Security-Policy that lets the page load only its own scripts, styles,
//! images (and the `blob:` URLs it makes from camera frames) and talk only to its own origin (the
//! WebSocket included), with no inline script and no framing (`frame-ancestors 'none'`, and
//! `X-Frame-Options` for older browsers); `nosniff`; `Referrer-Policy: no-referrer`, so no URL of
//! the console leaks to another site; and `Cross-Origin-Resource-Policy: same-origin`, so no other
//! page can embed its frames or downloads.

use std::net::IpAddr;
use std::sync::Arc;
use std::sync::atomic::Ordering;

use axum::extract::{Request, State};
use axum::http::{HeaderMap, HeaderName, HeaderValue, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::AppState;

/// The console page's Content-Security-Policy: its own scripts, styles and images only (camera
/// frames become `blob:` URLs), connections to its own origin only (`'self'` covers `ws:`/`wss:`
/// to the same host and port), no plugins, no `<base>`, forms only to itself, never framed.
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'none'; script-src 'self'; style-src 'self'; \
     img-src 'self' blob: data:; connect-src 'self'; font-src 'self'; manifest-src 'self'; base-uri 'none'; \
     form-action 'self'; frame-ancestors 'none'";

/// The headers every answer carries.
pub fn security_headers() -> [(HeaderName, HeaderValue); 6] {
    [
        (header::CONTENT_SECURITY_POLICY, HeaderValue::from_static(CONTENT_SECURITY_POLICY)),
        (header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff")),
        (header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY")),
        (header::REFERRER_POLICY, HeaderValue::from_static("no-referrer")),
        (HeaderName::from_static("cross-origin-resource-policy"), HeaderValue::from_static("same-origin")),
        (HeaderName::from_static("cross-origin-opener-policy"), HeaderValue::from_static("same-origin")),
    ]
}

/// The names this server answers to (its `Host` check).
#[derive(Debug, Clone)]
pub struct HostPolicy {
    bound: IpAddr,
    allowed: Vec<String>,
}

impl HostPolicy {
    /// For a server bound to `bound`, also answering to the names in `allowed` (`--allowed-host`;
    /// compared without case, with or without a port).
    pub fn new(bound: IpAddr, allowed: &[String]) -> Self {
        let allowed = allowed.iter().map(|h| split_port(h.trim()).0.to_ascii_lowercase()).collect();
        Self { bound, allowed }
    }

    /// Why a request with this `Host` is refused (`None`: it names this server).
    pub fn refusal(&self, host: Option<&str>) -> Option<String> {
        let Some(host) = host.map(str::trim).filter(|h| !h.is_empty()) else {
            return Some("no Host header: this console answers only requests that name it".into());
        };
        let (name, _port) = split_port(host);
        let name = name.to_ascii_lowercase();
        let ok = match name.trim_start_matches('[').trim_end_matches(']').parse::<IpAddr>() {
            Ok(ip) => self.bound.is_unspecified() || ip == self.bound,
            Err(_) => name == "localhost" || self.allowed.contains(&name),
        };
        (!ok).then(|| {
            let mut names = vec![if self.bound.is_unspecified() {
                "an address of this machine".to_owned()
            } else {
                self.bound.to_string()
            }];
            names.push("localhost".into());
            names.extend(self.allowed.iter().cloned());
            format!(
                "Host {host:?} is not this console ({}); a page that rebinds a DNS name to this address is refused \
                 — add the name with --allowed-host if it is really yours",
                names.join(", ")
            )
        })
    }
}

/// `name:port`, `[v6]:port`, `name` → (name, port).
fn split_port(host: &str) -> (&str, Option<&str>) {
    if let Some(rest) = host.strip_prefix('[') {
        return match rest.split_once(']') {
            Some((v6, tail)) => (&host[..v6.len() + 2], tail.strip_prefix(':')),
            None => (host, None),
        };
    }
    match host.rsplit_once(':') {
        Some((name, port)) if !name.contains(':') && port.bytes().all(|b| b.is_ascii_digit()) => (name, Some(port)),
        _ => (host, None),
    }
}

/// Middleware, outermost: 403 for a `Host` this server does not answer to; the security headers
/// on every answer (refusals included).
pub async fn check_host_and_secure(State(state): State<Arc<AppState>>, request: Request, next: Next) -> Response {
    let host = request.headers().get(header::HOST).and_then(|h| h.to_str().ok());
    let mut response = match state.hosts.refusal(host) {
        Some(why) => {
            state.stats.unauthorized.fetch_add(1, Ordering::Relaxed);
            (StatusCode::FORBIDDEN, format!("403: {why}\n")).into_response()
        }
        None => next.run(request).await,
    };
    add_security_headers(response.headers_mut());
    response
}

fn add_security_headers(headers: &mut HeaderMap) {
    for (k, v) in security_headers() {
        headers.entry(k).or_insert(v);
    }
}

#[cfg(test)]
mod tests {
    use std::net::{Ipv4Addr, Ipv6Addr};

    use super::*;

    #[test]
    fn only_names_of_this_server_are_answered() {
        let loopback = HostPolicy::new(IpAddr::V4(Ipv4Addr::LOCALHOST), &["console.lab:443".into()]);
        for ok in ["127.0.0.1:8080", "127.0.0.1", "localhost:8080", "LOCALHOST", "console.lab", "Console.Lab:8443"] {
            assert_eq!(loopback.refusal(Some(ok)), None, "{ok}");
        }
        for bad in ["evil.example:8080", "127.0.0.2:8080", "[::1]:8080", "localhost.evil.example", "192.168.1.5"] {
            let why = loopback.refusal(Some(bad)).unwrap_or_else(|| panic!("{bad} accepted"));
            assert!(why.contains(bad) && why.contains("--allowed-host"), "{why}");
        }
        assert!(loopback.refusal(None).unwrap().contains("no Host header"));
        assert!(loopback.refusal(Some(" ")).is_some());

        // Bound to every address: any address literal (a rebinding page uses a name), no other name.
        let any = HostPolicy::new(IpAddr::V6(Ipv6Addr::UNSPECIFIED), &[]);
        for ok in ["192.168.123.164:8080", "[fe80::1]:8080", "[::1]", "localhost"] {
            assert_eq!(any.refusal(Some(ok)), None, "{ok}");
        }
        assert!(any.refusal(Some("g1-console.rebind.example:8080")).unwrap().contains("an address of this machine"));
    }

    #[test]
    fn ports_split_off_names_and_bracketed_addresses() {
        assert_eq!(split_port("a.b:80"), ("a.b", Some("80")));
        assert_eq!(split_port("[::1]:80"), ("[::1]", Some("80")));
        assert_eq!(split_port("[::1]"), ("[::1]", None));
        assert_eq!(split_port("::1"), ("::1", None));
        assert_eq!(split_port("a.b"), ("a.b", None));
        assert_eq!(split_port("a.b:x"), ("a.b:x", None));
    }

    #[test]
    fn every_answer_gets_the_security_headers_without_overriding_its_own() {
        let mut h = HeaderMap::new();
        h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("SAMEORIGIN"));
        add_security_headers(&mut h);
        assert_eq!(h[header::X_FRAME_OPTIONS], "SAMEORIGIN");
        assert_eq!(h[header::X_CONTENT_TYPE_OPTIONS], "nosniff");
        assert_eq!(h[header::REFERRER_POLICY], "no-referrer");
        let csp = h[header::CONTENT_SECURITY_POLICY].to_str().unwrap();
        assert!(csp.contains("frame-ancestors 'none'") && csp.contains("script-src 'self';"), "{csp}");
        assert!(!csp.contains("unsafe-inline"), "{csp}");
    }
}
