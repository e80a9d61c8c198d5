//! routerlt-bridge: the typed gRPC bridge between the Rust runtime and environments or generalists that live in
//! another process — real LIBERO (robosuite + MuJoCo) and LeRobot's SmolVLA, both Python.
//!
//! The protocol is `proto/routerlt/v1/bridge.proto` (protobuf, not pickles: any language can implement a peer).
//! [`RemoteEnv`] implements core's [`routerlt_core::Env`] and [`RemoteGeneralist`] core's
//! [`routerlt_core::Generalist`], so the runtime, the evaluators and the demo recorder drive a remote scene or
//! model exactly as they drive the embedded benchmark. Both clients
//!
//! - run a handshake on connect (protocol version, then the spec: camera names and sizes, state and action
//!   dims) and refuse a mismatch with an error naming both sides;
//! - put a deadline on every call and bound every message;
//! - validate every answer against the handshake's spec before it reaches the runtime;
//! - dial lazily and re-dial after a dropped connection (the env re-runs the handshake at the next reset; a
//!   lost episode is reported, never resumed silently).
//!
//! A failed or late generalist call is a [`routerlt_core::ControllerError`], which the runtime records as a fault
//! and never executes. [`server`] serves any core env or generalist over the same protocol (loopback tests,
//! benchmarks, and `routerlt serve env`: the embedded benchmark for other clients). Servers bind loopback by
//! default; off loopback they require a shared token on every call and can serve TLS ([`auth`]).

pub mod auth;
pub mod client;
pub mod convert;
pub mod env_client;
pub mod generalist_client;
pub mod server;

/// The generated protobuf messages and tonic stubs of `routerlt.v1`.
#[allow(missing_docs, clippy::all, clippy::pedantic)]
pub mod pb {
    tonic::include_proto!("routerlt.v1");
}

/// The bridge protocol version this crate speaks; the handshake refuses any other.
pub const PROTOCOL_VERSION: u32 = 1;

pub use auth::{BindRefused, ClientTls, TOKEN_ENV, TlsIdentity, Token, check_bind, client_token, read_token_file};
pub use client::{BridgeError, ClientConfig, DEFAULT_ENV_ADDR, DEFAULT_GENERALIST_ADDR, parse_endpoint};
pub use convert::WireError;
pub use env_client::{EnvExpectation, RemoteEnv, SpecMismatch};
pub use generalist_client::{MeanPool, PrefixEncoder, RemoteGeneralist, check_compatible};
pub use server::{ExpertEnv, ServeOptions, ServerHandle, serve_env, serve_expert_env, serve_generalist};
