//! TLS for the gRPC transport (rustls with ring, through tonic). The learner serves with a
//! certificate and its key, and with a client CA it accepts only clients holding a certificate
//! that CA signed (mTLS); a client trusts the CA file that signed the learner's certificate and
//! may present its own. Every file is PEM; a file that is missing or holds no PEM block is an
//! error naming it, before anything listens or connects.

use std::path::{Path, PathBuf};

use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity, ServerTlsConfig};

/// An endpoint for `url`, over TLS when `tls` is given.
pub fn endpoint(url: &str, tls: Option<&ClientTlsConfig>) -> Result<Endpoint, String> {
    let endpoint = Endpoint::from_shared(url.to_owned()).map_err(|e| format!("learner URL {url}: {e}"))?;
    match tls {
        Some(tls) => endpoint.tls_config(tls.clone()).map_err(|e| format!("learner URL {url}: TLS: {e}")),
        None => Ok(endpoint),
    }
}

fn read(what: &str, path: &Path) -> Result<Vec<u8>, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{what} {}: {e}", path.display()))?;
    if !String::from_utf8_lossy(&bytes).contains("-----BEGIN ") {
        return Err(format!("{what} {}: not a PEM file (no -----BEGIN line)", path.display()));
    }
    Ok(bytes)
}

/// The learner's TLS files (`learner --tls-cert --tls-key [--tls-client-ca]`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerFiles {
    pub cert: PathBuf,
    pub key: PathBuf,
    /// Clients must present a certificate this CA signed.
    pub client_ca: Option<PathBuf>,
}

impl ServerFiles {
    pub fn config(&self) -> Result<ServerTlsConfig, String> {
        let identity = Identity::from_pem(read("TLS certificate", &self.cert)?, read("TLS key", &self.key)?);
        let mut config = ServerTlsConfig::new().identity(identity);
        if let Some(ca) = &self.client_ca {
            config = config.client_ca_root(Certificate::from_pem(read("TLS client CA", ca)?));
        }
        Ok(config)
    }
}

/// What a client trusts and presents (`--tls-ca [--tls-cert --tls-key]` of the actor and
/// `awet status`).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ClientFiles {
    /// The CA that signed the learner's certificate.
    pub ca: Option<PathBuf>,
    /// This client's certificate and key, for a learner that requires them.
    pub cert: Option<PathBuf>,
    pub key: Option<PathBuf>,
}

impl ClientFiles {
    /// The TLS config for `url`: none for `http://` (where TLS files are an error), the CA's
    /// for `https://` (where the CA is required: there is no system trust store here).
    pub fn config(&self, url: &str) -> Result<Option<ClientTlsConfig>, String> {
        let any = self.ca.is_some() || self.cert.is_some() || self.key.is_some();
        if !url.starts_with("https://") {
            return if any { Err(format!("{url}: TLS files are given, but the URL is not https://")) } else { Ok(None) };
        }
        let Some(ca) = &self.ca else {
            return Err(format!("{url}: an https:// learner needs --tls-ca (the CA file that signed its certificate)"));
        };
        let mut config = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(read("TLS CA", ca)?));
        match (&self.cert, &self.key) {
            (Some(cert), Some(key)) => config = config.identity(Identity::from_pem(read("TLS client certificate", cert)?, read("TLS client key", key)?)),
            (None, None) => {}
            _ => return Err("--tls-cert and --tls-key come together".into()),
        }
        Ok(Some(config))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn files_are_checked_before_use() {
        let dir = std::env::temp_dir().join(format!("awet-tls-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let (pem, junk) = (dir.join("ca.pem"), dir.join("junk.pem"));
        std::fs::write(&pem, "-----BEGIN CERTIFICATE-----\nMA==\n-----END CERTIFICATE-----\n").expect("write");
        std::fs::write(&junk, "not a certificate").expect("write");
        let files = |ca: &Path| ClientFiles { ca: Some(ca.to_owned()), ..ClientFiles::default() };
        assert!(ClientFiles::default().config("http://127.0.0.1:1").expect("plain").is_none());
        assert!(files(&pem).config("http://127.0.0.1:1").is_err_and(|e| e.contains("not https")));
        assert!(ClientFiles::default().config("https://127.0.0.1:1").is_err_and(|e| e.contains("--tls-ca")));
        assert!(files(&junk).config("https://127.0.0.1:1").is_err_and(|e| e.contains("junk.pem") && e.contains("not a PEM")));
        assert!(files(&dir.join("missing.pem")).config("https://127.0.0.1:1").is_err_and(|e| e.contains("missing.pem")));
        assert!(files(&pem).config("https://127.0.0.1:1").expect("tls").is_some());
        let half = ClientFiles { cert: Some(pem.clone()), ..files(&pem) };
        assert!(half.config("https://127.0.0.1:1").is_err_and(|e| e.contains("together")));
        let server = ServerFiles { cert: pem.clone(), key: junk.clone(), client_ca: None };
        assert!(server.config().is_err_and(|e| e.contains("TLS key") && e.contains("junk.pem")));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
