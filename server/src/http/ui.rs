//! The browser UI: the committed `static/` build (made by `npm run build` in `web/`), embedded in
//! the binary with rust-embed so `cargo run` needs no npm. In debug builds rust-embed reads the
//! folder from disk instead, so a rebuilt UI shows on reload without recompiling.

use axum::extract::Path;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};

#[derive(rust_embed::Embed)]
#[folder = "../static/"]
struct Ui;

fn content_type(path: &str) -> &'static str {
    match path.rsplit_once('.').map(|(_, ext)| ext) {
        Some("html") => "text/html; charset=utf-8",
        Some("js") => "text/javascript; charset=utf-8",
        Some("css") => "text/css; charset=utf-8",
        Some("svg") => "image/svg+xml",
        Some("png") => "image/png",
        Some("ico") => "image/x-icon",
        Some("json") => "application/json",
        _ => "application/octet-stream",
    }
}

fn file(path: &str, cache: &'static str) -> Response {
    match Ui::get(path) {
        Some(f) => ([(header::CONTENT_TYPE, content_type(path)), (header::CACHE_CONTROL, cache)], f.data.into_owned())
            .into_response(),
        None => (StatusCode::NOT_FOUND, format!("{path}: not part of the UI build (static/)\n")).into_response(),
    }
}

/// `GET /`: the page (never cached: it names the current asset hashes).
pub async fn index() -> Response {
    file("index.html", "no-cache")
}

/// `GET /assets/{*path}`: the hashed bundles (cached for good: a new build has new names).
pub async fn asset(Path(path): Path<String>) -> Response {
    if path.contains("..") {
        return (StatusCode::BAD_REQUEST, "asset path: no `..`\n").into_response();
    }
    file(&format!("assets/{path}"), "public, max-age=31536000, immutable")
}
