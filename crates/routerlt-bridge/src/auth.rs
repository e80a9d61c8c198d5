//! Who may talk to a bridge server: a shared secret in gRPC metadata on every call, optionally over TLS.
//!
//! A server bound to a loopback address needs neither. One bound anywhere else must have a token
//! ([`check_bind`]): every call then carries `authorization: Bearer <token>`, and a call without it or with another
//! token is answered UNAUTHENTICATED before it reaches the env. The token travels in clear text unless TLS is on,
//! so off a trusted network serve with a certificate ([`TlsIdentity`]) and give clients its CA ([`ClientTls`]).
//!
//! The token is read from a file or an environment variable ([`read_token_file`], [`TOKEN_ENV`]), never from a
//! command line, where any local user could read it in the process list.

use crate::client::BridgeError;
use std::fmt;
use std::net::SocketAddr;
use std::path::Path;

/// The metadata key of the token.
pub const TOKEN_HEADER: &str = "authorization";

/// The environment variable a client reads its token from when no token file is given.
pub const TOKEN_ENV: &str = "ROUTERLT_BRIDGE_TOKEN";

/// Longest token accepted (a token file is a secret of a few dozen bytes; anything large is the wrong file).
pub const MAX_TOKEN_BYTES: usize = 4096;

/// A shared secret; its `Debug` never shows it.
#[derive(Clone, PartialEq, Eq)]
pub struct Token(String);

impl fmt::Debug for Token {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Token(…)")
    }
}

impl Token {
    /// A token from its text (surrounding whitespace dropped). `what` names where it came from in the error.
    pub fn new(text: &str, what: &str) -> Result<Self, BridgeError> {
        let t = text.trim();
        if t.is_empty() {
            return Err(BridgeError::Config(format!("{what}: the token is empty")));
        }
        if t.len() > MAX_TOKEN_BYTES {
            return Err(BridgeError::Config(format!(
                "{what}: the token is {} bytes, at most {MAX_TOKEN_BYTES} are accepted",
                t.len()
            )));
        }
        // A gRPC metadata value is visible ASCII; spaces inside would be ambiguous after `Bearer `.
        if let Some(c) = t.chars().find(|c| !c.is_ascii_graphic()) {
            return Err(BridgeError::Config(format!(
                "{what}: the token holds {c:?}; use printable ASCII without spaces (e.g. `openssl rand -hex 32`)"
            )));
        }
        Ok(Self(t.to_string()))
    }

    /// The metadata value a client sends.
    pub(crate) fn header_value(&self) -> String {
        format!("Bearer {}", self.0)
    }

    /// Whether a received metadata value carries this token (compared in time independent of where they differ).
    pub(crate) fn accepts(&self, value: &[u8]) -> bool {
        let Some(got) = value.strip_prefix(b"Bearer ") else { return false };
        let want = self.0.as_bytes();
        got.len() == want.len() && got.iter().zip(want).fold(0u8, |acc, (a, b)| acc | (a ^ b)) == 0
    }
}

/// Read a token file.
pub fn read_token_file(path: &Path) -> Result<Token, BridgeError> {
    let what = format!("token file {}", path.display());
    let meta = std::fs::metadata(path).map_err(|e| BridgeError::Config(format!("{what}: {e}")))?;
    if !meta.is_file() || meta.len() > MAX_TOKEN_BYTES as u64 + 64 {
        return Err(BridgeError::Config(format!("{what}: not a file of at most {MAX_TOKEN_BYTES} bytes")));
    }
    let text = std::fs::read_to_string(path).map_err(|e| BridgeError::Config(format!("{what}: {e}")))?;
    Token::new(&text, &what)
}

/// A client's token: from `file` if given, else from [`TOKEN_ENV`] if set, else none.
pub fn client_token(file: Option<&Path>) -> Result<Option<Token>, BridgeError> {
    match file {
        Some(p) => read_token_file(p).map(Some),
        None => match std::env::var(TOKEN_ENV) {
            Ok(v) => Token::new(&v, &format!("${TOKEN_ENV}")).map(Some),
            Err(std::env::VarError::NotPresent) => Ok(None),
            Err(e) => Err(BridgeError::Config(format!("${TOKEN_ENV}: {e}"))),
        },
    }
}

/// A server's certificate chain and private key, PEM.
#[derive(Clone, PartialEq, Eq)]
pub struct TlsIdentity {
    /// The certificate chain, PEM.
    pub cert_pem: Vec<u8>,
    /// The private key, PEM.
    pub key_pem: Vec<u8>,
}

impl fmt::Debug for TlsIdentity {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("TlsIdentity").field("cert_pem", &self.cert_pem.len()).finish_non_exhaustive()
    }
}

impl TlsIdentity {
    /// Read `cert` and `key` (PEM files).
    pub fn read(cert: &Path, key: &Path) -> Result<Self, BridgeError> {
        let read = |p: &Path, what: &str| {
            std::fs::read(p).map_err(|e| BridgeError::Config(format!("TLS {what} {}: {e}", p.display())))
        };
        Ok(Self { cert_pem: read(cert, "certificate")?, key_pem: read(key, "key")? })
    }
}

/// What a client trusts when it dials a TLS server.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ClientTls {
    /// The CA certificate (or the server's self-signed certificate), PEM.
    pub ca_pem: Vec<u8>,
    /// The name the server's certificate must carry; `None`: the host of the address.
    pub domain: Option<String>,
}

impl ClientTls {
    /// Trust the CA certificate in `path` (PEM).
    pub fn read(path: &Path) -> Result<Self, BridgeError> {
        let ca_pem = std::fs::read(path)
            .map_err(|e| BridgeError::Config(format!("TLS CA certificate {}: {e}", path.display())))?;
        Ok(Self { ca_pem, domain: None })
    }
}

/// A server asked to bind a non-loopback address without a token ([`check_bind`]).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error(
    "refusing to serve on {addr} without a token: anyone who can reach a non-loopback address could drive the \
     simulator; bind 127.0.0.1 or ::1, or give the server a shared token"
)]
pub struct BindRefused {
    /// The address asked for.
    pub addr: SocketAddr,
}

/// Whether a server may bind `addr`: a loopback address always, any other only with a token.
pub fn check_bind(addr: SocketAddr, token: Option<&Token>) -> Result<(), BindRefused> {
    if addr.ip().is_loopback() || token.is_some() { Ok(()) } else { Err(BindRefused { addr }) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_match_only_exactly_and_never_show_in_debug() {
        let t = Token::new("  s3cret\n", "test").unwrap();
        assert!(t.accepts(b"Bearer s3cret"));
        for bad in [&b"Bearer s3cre"[..], b"Bearer s3cret2", b"s3cret", b"Bearer S3cret", b""] {
            assert!(!t.accepts(bad), "{bad:?}");
        }
        assert_eq!(format!("{t:?}"), "Token(…)");
        assert!(Token::new(" \n", "f").unwrap_err().to_string().contains("f: the token is empty"));
        assert!(Token::new("a b", "f").unwrap_err().to_string().contains("printable ASCII"));
    }

    #[test]
    fn only_loopback_binds_without_a_token() {
        let t = Token::new("x", "t").unwrap();
        for a in ["127.0.0.1:1", "[::1]:1"] {
            assert!(check_bind(a.parse().unwrap(), None).is_ok(), "{a}");
        }
        for a in ["0.0.0.0:1", "[::]:1", "10.0.0.1:1"] {
            assert!(
                check_bind(a.parse().unwrap(), None).unwrap_err().to_string().contains("without a token"),
                "{a}"
            );
            assert!(check_bind(a.parse().unwrap(), Some(&t)).is_ok(), "{a}");
        }
    }

    #[test]
    fn a_missing_token_file_is_named() {
        let e = read_token_file(Path::new("/nonexistent/tok")).unwrap_err().to_string();
        assert!(e.contains("token file /nonexistent/tok"), "{e}");
    }
}
