//! https: the roots a client trusts (the system's CA bundle or the
//! compiled-in webpki roots, plus `MAGMA_CA_FILE`) and the HTTP agent over
//! rustls with the ring provider.

use super::*;

/// The PEM certificates of `path`, for a one-line error naming `what`.
pub(super) fn pem_certs(path: &std::path::Path, what: &str) -> Result<Vec<ureq::tls::Certificate<'static>>> {
    let bad = |m: String| Error::Usage(format!("{what} {}: {m}", path.display()));
    let bytes = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
    let mut certs = Vec::new();
    for item in ureq::tls::parse_pem(&bytes) {
        if let ureq::tls::PemItem::Certificate(c) = item.map_err(|e| bad(format!("not PEM: {e}")))? {
            certs.push(c);
        }
    }
    if certs.is_empty() {
        return Err(bad("no certificate in it".into()));
    }
    Ok(certs)
}

/// The roots https trusts: the system's bundle (`SSL_CERT_FILE` or the
/// first of `SYSTEM_CA_FILES`), else the webpki roots; plus `ca_file`'s.
pub fn root_certs(ca_file: Option<&std::path::Path>) -> Result<Vec<ureq::tls::Certificate<'static>>> {
    let system = std::env::var_os("SSL_CERT_FILE")
        .filter(|v| !v.is_empty())
        .map(std::path::PathBuf::from)
        .or_else(|| SYSTEM_CA_FILES.iter().map(std::path::PathBuf::from).find(|p| p.is_file()));
    let mut certs = match system {
        Some(p) => pem_certs(&p, "the system CA bundle")?,
        None => webpki_root_certs::TLS_SERVER_ROOT_CERTS
            .iter()
            .map(|c| ureq::tls::Certificate::from_der(c.as_ref()).to_owned())
            .collect(),
    };
    if let Some(p) = ca_file {
        certs.extend(pem_certs(p, CA_FILE_ENV)?);
    }
    Ok(certs)
}

/// An agent for `settings`: ring as rustls's provider, `roots` trusted.
pub(super) fn agent(settings: &Settings, roots: Option<Vec<ureq::tls::Certificate<'static>>>) -> ureq::Agent {
    let mut config = ureq::Agent::config_builder()
        .timeout_global(Some(settings.timeout))
        .timeout_connect(Some(settings.timeout.min(Duration::from_secs_f64(CONNECT_TIMEOUT_S_MAX))))
        .http_status_as_error(false)
        // Keep a connection per request in flight (the default keeps 3).
        .max_idle_connections_per_host(crate::pool::CONCURRENCY_MAX)
        .max_idle_connections(4 * crate::pool::CONCURRENCY_MAX);
    if let Some(roots) = roots {
        // Deprecated for its lack of post-quantum key exchange; aws-lc-rs
        // has it but needs cmake, which this machine lacks.
        #[allow(deprecated)]
        let ring = rustls::crypto::ring::default_provider();
        let tls = ureq::tls::TlsConfig::builder()
            .provider(ureq::tls::TlsProvider::Rustls)
            .unversioned_rustls_crypto_provider(std::sync::Arc::new(ring))
            .root_certs(ureq::tls::RootCerts::Specific(std::sync::Arc::new(roots)))
            .build();
        config = config.tls_config(tls);
    }
    config.build().into()
}
