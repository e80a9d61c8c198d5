//! What both clients share: the address, deadlines, message bounds, the blocking runtime and error mapping.
//!
//! Core's traits are synchronous (the runtime is a plain loop), so each client owns a single-threaded tokio
//! runtime and blocks on one call at a time. Every call carries a deadline twice: as the gRPC `grpc-timeout`
//! header (the server may stop work it can no longer deliver) and as a local timer (a hung server or a black-holed
//! connection cannot stall the control loop past it).

use crate::auth::{ClientTls, TOKEN_HEADER, Token};
use crate::{PROTOCOL_VERSION, pb};
use std::fmt;
use std::future::Future;
use std::time::Duration;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

/// Default address of an env server (loopback: the bridge is meant to run beside the simulator).
pub const DEFAULT_ENV_ADDR: &str = "127.0.0.1:50061";
/// Default address of a generalist server.
pub const DEFAULT_GENERALIST_ADDR: &str = "127.0.0.1:50062";

/// How a client reaches its server.
#[derive(Clone, Debug, PartialEq)]
pub struct ClientConfig {
    /// `host:port` or `http://host:port`; empty means the kind's loopback default.
    pub addr: String,
    /// Establishing the TCP connection.
    pub connect_timeout: Duration,
    /// Deadline of `Spec` and `Reset` (LIBERO's reset rebuilds the scene and runs the settling no-ops).
    pub reset_timeout: Duration,
    /// Deadline of every other call (`Step`, `Encode`, `Propose`). A generalist call past it is a fault.
    pub call_timeout: Duration,
    /// Largest message either side may send or receive, in bytes.
    pub max_message_bytes: usize,
    /// The shared secret sent with every call (a server off loopback requires one).
    pub token: Option<Token>,
    /// Dial with TLS, trusting this CA (the address's scheme becomes `https://`).
    pub tls: Option<ClientTls>,
}

impl ClientConfig {
    /// Defaults for an env server at `addr`: 5 s connect, 120 s reset, 30 s step (LIBERO renders at a few
    /// steps per second on a CPU), 16 MiB messages (two 512×512 frames are 1.5 MiB).
    pub fn env(addr: &str) -> Self {
        Self {
            addr: if addr.is_empty() { DEFAULT_ENV_ADDR.into() } else { addr.into() },
            connect_timeout: Duration::from_secs(5),
            reset_timeout: Duration::from_secs(120),
            call_timeout: Duration::from_secs(30),
            max_message_bytes: 16 << 20,
            token: None,
            tls: None,
        }
    }

    /// Defaults for a generalist server at `addr`: 10 s per call (SmolVLA on a CPU takes seconds per chunk; a
    /// real-time deployment sets this to its control budget), 16 MiB messages (a 177 × 960 prefix is 680 KiB).
    pub fn generalist(addr: &str) -> Self {
        Self {
            addr: if addr.is_empty() { DEFAULT_GENERALIST_ADDR.into() } else { addr.into() },
            call_timeout: Duration::from_secs(10),
            ..Self::env(addr)
        }
    }

    /// The endpoint URI (`http://`, or `https://` with TLS, added when no scheme is given).
    pub fn uri(&self) -> String {
        let scheme = if self.tls.is_some() { "https" } else { "http" };
        if self.addr.contains("://") { self.addr.clone() } else { format!("{scheme}://{}", self.addr) }
    }
}

/// Split a CLI endpoint `KIND:ADDR` (`libero:127.0.0.1:50061`, `smolvla:` or bare `smolvla` for the loopback
/// default) into the address, requiring `KIND` to be `kind`. The error names the flag's expected form.
pub fn parse_endpoint(s: &str, kind: &str) -> Result<String, BridgeError> {
    let (k, addr) = s.split_once(':').unwrap_or((s, ""));
    if k != kind {
        return Err(BridgeError::Config(format!(
            "endpoint {s:?}: expected {kind}:HOST:PORT (or {kind}: for the default)"
        )));
    }
    Ok(addr.to_string())
}

/// Why a bridge call failed.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum BridgeError {
    /// The address or a local setting is unusable.
    Config(String),
    /// The server could not be reached, dropped the connection, or missed the deadline.
    Transport(String),
    /// The handshake failed: protocol versions or shapes do not match.
    Handshake(String),
    /// The server refused the request's arguments (status INVALID_ARGUMENT: a reset option it does not know, an
    /// action of the wrong width), so a retry with the same request fails the same way.
    InvalidArgument(String),
    /// The server answered with another error status.
    Server(String),
    /// The server's answer does not match the agreed shapes (names the field).
    Wire(String),
    /// The server refused the call's token (none given, or another one than the server's).
    Auth(String),
}

impl fmt::Display for BridgeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Config(s) => write!(f, "bridge config: {s}"),
            Self::Transport(s) => write!(f, "bridge transport: {s}"),
            Self::Handshake(s) => write!(f, "bridge handshake: {s}"),
            Self::InvalidArgument(s) | Self::Server(s) => write!(f, "bridge server error: {s}"),
            Self::Wire(s) => write!(f, "bridge message: {s}"),
            Self::Auth(s) => write!(
                f,
                "bridge authentication: {s} (give the server's token with a token file or ${})",
                crate::auth::TOKEN_ENV
            ),
        }
    }
}

impl std::error::Error for BridgeError {}

impl BridgeError {
    /// Whether the connection itself failed (the next call should re-run the handshake).
    pub fn is_transport(&self) -> bool {
        matches!(self, Self::Transport(_))
    }
}

/// A connected channel plus the runtime that drives it.
pub(crate) struct Conn {
    pub(crate) rt: tokio::runtime::Runtime,
    pub(crate) channel: Channel,
    pub(crate) cfg: ClientConfig,
}

impl Conn {
    /// A lazily connecting channel: nothing is dialled until the first call, and after a dropped connection the
    /// next call dials again — that is the reconnect.
    pub(crate) fn new(cfg: ClientConfig) -> Result<Self, BridgeError> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| BridgeError::Config(format!("cannot start the client runtime: {e}")))?;
        let mut endpoint = Endpoint::from_shared(cfg.uri())
            .map_err(|e| BridgeError::Config(format!("address {:?}: {e}", cfg.addr)))?
            .connect_timeout(cfg.connect_timeout)
            .tcp_nodelay(true);
        if let Some(tls) = &cfg.tls {
            let mut t = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(&tls.ca_pem));
            if let Some(d) = &tls.domain {
                t = t.domain_name(d.clone());
            }
            endpoint =
                endpoint.tls_config(t).map_err(|e| BridgeError::Config(format!("TLS for {:?}: {e}", cfg.addr)))?;
        } else if cfg.uri().starts_with("https://") {
            return Err(BridgeError::Config(format!(
                "address {:?}: https needs a CA certificate to trust (ClientConfig::tls)",
                cfg.addr
            )));
        }
        let channel = {
            let _guard = rt.enter();
            endpoint.connect_lazy()
        };
        Ok(Self { rt, channel, cfg })
    }

    /// Run one call under `deadline`, mapping every failure to a [`BridgeError`] that names `what` and the server.
    pub(crate) fn call<T, F>(&self, what: &str, deadline: Duration, f: F) -> Result<T, BridgeError>
    where
        F: Future<Output = Result<tonic::Response<T>, tonic::Status>>,
    {
        let addr = &self.cfg.addr;
        match self.rt.block_on(async { tokio::time::timeout(deadline, f).await }) {
            Err(_) => Err(BridgeError::Transport(format!("{what} at {addr}: no answer within {deadline:?}"))),
            Ok(Ok(r)) => Ok(r.into_inner()),
            Ok(Err(s)) => Err(status_error(what, addr, deadline, &s)),
        }
    }

    /// A request with the gRPC deadline header set, and the token if there is one.
    pub(crate) fn request<M>(&self, msg: M, deadline: Duration) -> tonic::Request<M> {
        let mut r = tonic::Request::new(msg);
        r.set_timeout(deadline);
        if let Some(t) = &self.cfg.token
            && let Ok(v) = t.header_value().parse()
        {
            r.metadata_mut().insert(TOKEN_HEADER, v);
        }
        r
    }
}

fn status_error(what: &str, addr: &str, deadline: Duration, s: &tonic::Status) -> BridgeError {
    use tonic::Code;
    let msg = s.message();
    match s.code() {
        Code::Unavailable | Code::Cancelled => {
            BridgeError::Transport(format!("{what} at {addr}: server unreachable or connection dropped ({msg})"))
        }
        Code::Unknown if is_transport_message(msg) => {
            BridgeError::Transport(format!("{what} at {addr}: connection dropped ({msg})"))
        }
        // tonic reports a connection whose HTTP/2 framing broke (e.g. plain HTTP/2 sent to a TLS port, which
        // answers with TLS records) as Internal "h2 protocol error"; which of Unknown and Internal it is depends
        // on when the bytes arrive, so both are the transport failure they are.
        Code::Internal if msg.to_ascii_lowercase().contains("h2 protocol") => {
            BridgeError::Transport(format!("{what} at {addr}: connection dropped ({msg})"))
        }
        Code::DeadlineExceeded => {
            BridgeError::Transport(format!("{what} at {addr}: deadline of {deadline:?} exceeded"))
        }
        Code::FailedPrecondition | Code::Unimplemented => {
            BridgeError::Handshake(format!("{what} at {addr}: {msg}"))
        }
        Code::Unauthenticated => BridgeError::Auth(format!("{what} at {addr}: {msg}")),
        Code::ResourceExhausted => {
            BridgeError::Wire(format!("{what} at {addr}: message over the size bound ({msg})"))
        }
        c @ Code::InvalidArgument => BridgeError::InvalidArgument(format!("{what} at {addr}: {c:?}: {msg}")),
        c => BridgeError::Server(format!("{what} at {addr}: {c:?}: {msg}")),
    }
}

/// Whether a status message is tonic's report of a broken connection: tonic gives some of those the code Unknown,
/// which a server's own failure also has, so only its text tells them apart.
fn is_transport_message(msg: &str) -> bool {
    let m = msg.to_ascii_lowercase();
    m.contains("transport") || m.contains("connection") || m.contains("broken pipe") || m.contains("h2 protocol")
}

/// Check the version a server reports in its `Spec` answer.
pub(crate) fn check_version(kind: &str, addr: &str, server_version: u32) -> Result<(), BridgeError> {
    if server_version != PROTOCOL_VERSION {
        return Err(BridgeError::Handshake(format!(
            "{kind} server at {addr} speaks routerlt bridge protocol v{server_version}, this client speaks \
             v{PROTOCOL_VERSION}; upgrade the older side"
        )));
    }
    Ok(())
}

/// The handshake request.
pub(crate) fn spec_request() -> pb::SpecRequest {
    pb::SpecRequest { protocol_version: PROTOCOL_VERSION }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_default_to_loopback() {
        assert_eq!(ClientConfig::env("").uri(), "http://127.0.0.1:50061");
        assert_eq!(ClientConfig::generalist("").uri(), "http://127.0.0.1:50062");
        assert_eq!(ClientConfig::env("10.0.0.2:7").uri(), "http://10.0.0.2:7");
        assert_eq!(ClientConfig::env("http://h:1").uri(), "http://h:1");
    }

    #[test]
    fn endpoints_parse_with_loopback_default() {
        assert_eq!(parse_endpoint("libero:10.1.1.1:9", "libero").unwrap(), "10.1.1.1:9");
        assert_eq!(parse_endpoint("libero", "libero").unwrap(), "");
        assert_eq!(parse_endpoint("smolvla:", "smolvla").unwrap(), "");
        assert!(parse_endpoint("mujoco:1:2", "libero").unwrap_err().to_string().contains("libero:HOST:PORT"));
    }

    #[test]
    fn a_bad_address_is_a_config_error() {
        let e = Conn::new(ClientConfig::env("not an address")).err().unwrap();
        assert!(matches!(e, BridgeError::Config(ref s) if s.contains("not an address")), "{e}");
    }

    #[test]
    fn version_mismatch_names_both_versions() {
        let e = check_version("env", "x:1", PROTOCOL_VERSION + 1).unwrap_err();
        assert!(e.to_string().contains(&format!("v{}", PROTOCOL_VERSION + 1)), "{e}");
        assert!(check_version("env", "x:1", PROTOCOL_VERSION).is_ok());
    }
}
