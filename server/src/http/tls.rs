//! HTTPS for the lab network: the certificate chain and private key (PEM files, as `certbot`,
//! `mkcert` or a lab CA write them) loaded into a rustls server configuration, served through
//! axum-server. rustls with its `ring` provider (already in the build for Zenoh's TLS links);
//! HTTP/1.1 only, so the WebSocket upgrade works as it does over plain HTTP.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use axum_server::tls_rustls::RustlsConfig;
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};

/// The PEM files given with `--tls-cert` and `--tls-key`.
#[derive(Debug, Clone)]
pub struct TlsFiles {
    /// The certificate chain, leaf first.
    pub cert: PathBuf,
    /// The private key (PKCS#8, PKCS#1 or SEC1).
    pub key: PathBuf,
}

impl TlsFiles {
    /// The rustls configuration, or an error that names the file and what is wrong with it.
    pub fn server_config(&self) -> Result<RustlsConfig, String> {
        let certs = read_certs(&self.cert)?;
        let key = PrivateKeyDer::from_pem_file(&self.key).map_err(|e| {
            format!("--tls-key {}: expected a PEM private key (PKCS#8, PKCS#1 or SEC1): {e}", self.key.display())
        })?;
        // rustls 0.23.48 deprecates ring's provider for lacking post-quantum key exchange; the
        // one that has it (aws-lc-rs) needs a C/CMake build. X25519 and TLS 1.3 stand.
        #[allow(deprecated)]
        let provider = Arc::new(rustls::crypto::ring::default_provider());
        let mut config = rustls::ServerConfig::builder_with_provider(provider)
            .with_safe_default_protocol_versions()
            .map_err(|e| format!("TLS protocol versions: {e}"))?
            .with_no_client_auth()
            .with_single_cert(certs, key)
            .map_err(|e| format!("--tls-cert {} with --tls-key {}: {e}", self.cert.display(), self.key.display()))?;
        config.alpn_protocols = vec![b"http/1.1".to_vec()];
        Ok(RustlsConfig::from_config(Arc::new(config)))
    }
}

fn read_certs(path: &Path) -> Result<Vec<CertificateDer<'static>>, String> {
    let certs = CertificateDer::pem_file_iter(path)
        .and_then(Iterator::collect::<Result<Vec<_>, _>>)
        .map_err(|e| format!("--tls-cert {}: expected PEM certificates: {e}", path.display()))?;
    if certs.is_empty() {
        return Err(format!("--tls-cert {}: expected PEM certificates, found none", path.display()));
    }
    Ok(certs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_files_are_named_in_the_error() {
        let dir = std::env::temp_dir().join(format!("stageact-tls-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let empty = dir.join("empty.pem");
        std::fs::write(&empty, "not a certificate\n").unwrap();
        let missing = dir.join("missing.pem");
        let e = TlsFiles { cert: empty, key: missing.clone() }.server_config().unwrap_err();
        assert!(e.contains("--tls-cert") && e.contains("empty.pem") && e.contains("found none"), "{e}");
        let generated = rcgen::generate_simple_self_signed(vec!["localhost".into()]).unwrap();
        let cert = dir.join("cert.pem");
        std::fs::write(&cert, generated.cert.pem()).unwrap();
        let e = TlsFiles { cert: cert.clone(), key: missing }.server_config().unwrap_err();
        assert!(e.contains("--tls-key") && e.contains("missing.pem"), "{e}");
        let key = dir.join("key.pem");
        std::fs::write(&key, generated.signing_key.serialize_pem()).unwrap();
        TlsFiles { cert, key }.server_config().unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
