//! [`RemoteEnv`]: core's [`Env`] over `EnvService` (a real LIBERO scene in Python, or any env a Rust server wraps).
//!
//! The episode lives on the server; the client holds its id. A dropped server therefore loses the episode: the
//! failing `step` says so (which step, which episode, why) and every later `step` refuses until `reset`, which
//! re-dials, re-runs the handshake and checks that the restarted server still has the same spec. The client never
//! panics on anything the server sends: each answer is validated against the handshake's spec first.

use crate::client::{BridgeError, ClientConfig, Conn, check_version, spec_request};
use crate::convert;
use crate::pb;
use crate::pb::env_service_client::EnvServiceClient;
use routerlt_core::{Env, EnvError, EnvSpec, Observation, ResetOptions, Step, StepInfo, check_action};
use tonic::transport::Channel;

/// What the caller requires of the remote env; checked at the handshake (and again after a reconnect).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EnvExpectation {
    /// Required action dimension.
    pub action_dim: Option<usize>,
    /// Required proprio dimension.
    pub proprio_dim: Option<usize>,
    /// Required cameras (name, width, height), in order.
    pub cameras: Option<Vec<routerlt_core::CameraSpec>>,
}

impl EnvExpectation {
    /// Compare with a spec; the error lists every difference.
    pub fn check(&self, spec: &EnvSpec) -> Result<(), SpecMismatch> {
        let mut diffs = Vec::new();
        if let Some(d) = self.action_dim
            && d != spec.action_dim
        {
            diffs.push(format!("action_dim is {}, expected {d}", spec.action_dim));
        }
        if let Some(d) = self.proprio_dim
            && d != spec.proprio_dim
        {
            diffs.push(format!("proprio_dim (state) is {}, expected {d}", spec.proprio_dim));
        }
        if let Some(c) = &self.cameras
            && c != &spec.cameras
        {
            let show = |v: &[routerlt_core::CameraSpec]| -> String {
                v.iter().map(|c| format!("{} {}×{}", c.name, c.width, c.height)).collect::<Vec<_>>().join(", ")
            };
            diffs.push(format!("cameras are [{}], expected [{}]", show(&spec.cameras), show(c)));
        }
        if diffs.is_empty() { Ok(()) } else { Err(SpecMismatch { differences: diffs }) }
    }
}

/// A served env that is not the one expected ([`EnvExpectation::check`]): every difference, one sentence each.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{}", differences.join("; "))]
pub struct SpecMismatch {
    /// e.g. `action_dim is 6, expected 7`.
    pub differences: Vec<String>,
}

/// A remote env.
pub struct RemoteEnv {
    conn: Conn,
    client: EnvServiceClient<Channel>,
    spec: EnvSpec,
    server: String,
    expect: EnvExpectation,
    /// The live episode's id and its next step index; `None` before reset, after the end, or after a failure.
    episode: Option<(u64, u64)>,
    /// A transport failure happened: re-run the handshake before the next reset.
    redial: bool,
}

impl std::fmt::Debug for RemoteEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RemoteEnv").field("addr", &self.conn.cfg.addr).field("spec", &self.spec.name).finish()
    }
}

impl RemoteEnv {
    /// Connect and run the handshake (protocol version, spec sanity).
    pub fn connect(cfg: ClientConfig) -> Result<Self, BridgeError> {
        Self::connect_expecting(cfg, EnvExpectation::default())
    }

    /// Connect, run the handshake and require `expect` of the spec.
    pub fn connect_expecting(cfg: ClientConfig, expect: EnvExpectation) -> Result<Self, BridgeError> {
        let conn = Conn::new(cfg)?;
        let mut client = EnvServiceClient::new(conn.channel.clone())
            .max_decoding_message_size(conn.cfg.max_message_bytes)
            .max_encoding_message_size(conn.cfg.max_message_bytes);
        let (spec, server) = handshake(&conn, &mut client, &expect)?;
        Ok(Self { conn, client, spec, server, expect, episode: None, redial: false })
    }

    /// The server's self-description (package versions), for logs and reports.
    pub fn server_description(&self) -> &str {
        &self.server
    }

    /// The address this client dials.
    pub fn addr(&self) -> &str {
        &self.conn.cfg.addr
    }

    /// The server's scripted expert action for the current state of the live episode (privileged; for recording
    /// demonstrations). An env without an expert answers with a handshake-class error saying so.
    pub fn expert_action(&mut self) -> Result<Vec<f32>, EnvError> {
        let Some((id, t)) = self.episode else { return Err(EnvError::NotRunning) };
        let deadline = self.conn.cfg.call_timeout;
        let req = self.conn.request(pb::ExpertRequest { episode_id: id }, deadline);
        let r = match self.conn.call("env Expert", deadline, self.client.expert(req)) {
            Ok(r) => r,
            Err(e) if e.is_transport() => {
                self.episode = None;
                self.redial = true;
                return Err(EnvError::Backend(format!(
                    "expert action at step {t} of remote episode {id} failed, the episode is lost (reset to start \
                     another): {e}"
                )));
            }
            Err(e) => {
                return Err(EnvError::Backend(format!("expert action at step {t} of remote episode {id}: {e}")));
            }
        };
        if r.action.len() != self.spec.action_dim || r.action.iter().any(|v| !v.is_finite()) {
            return Err(EnvError::Backend(format!(
                "expert action at step {t} has {} values (or a non-finite one), action_dim is {}",
                r.action.len(),
                self.spec.action_dim
            )));
        }
        Ok(r.action)
    }

    fn backend(&self, e: BridgeError) -> EnvError {
        EnvError::Backend(e.to_string())
    }
}

fn handshake(
    conn: &Conn,
    client: &mut EnvServiceClient<Channel>,
    expect: &EnvExpectation,
) -> Result<(EnvSpec, String), BridgeError> {
    let deadline = conn.cfg.reset_timeout;
    let r = conn.call("env Spec", deadline, client.spec(conn.request(spec_request(), deadline)))?;
    check_version("env", &conn.cfg.addr, r.protocol_version)?;
    let spec = r.spec.ok_or_else(|| BridgeError::Handshake("env Spec answer has no spec".into()))?;
    let spec = convert::env_spec_from_pb(&spec).map_err(|e| BridgeError::Handshake(e.to_string()))?;
    expect
        .check(&spec)
        .map_err(|d| BridgeError::Handshake(format!("env {:?} at {}: {d}", spec.name, conn.cfg.addr)))?;
    Ok((spec, r.server))
}

impl Env for RemoteEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, options: &ResetOptions) -> Result<(Observation, StepInfo), EnvError> {
        self.episode = None;
        if self.redial {
            let (spec, server) =
                handshake(&self.conn, &mut self.client, &self.expect).map_err(|e| self.backend(e))?;
            if spec != self.spec {
                return Err(EnvError::Backend(format!(
                    "env server at {} came back with another spec ({:?}, was {:?}); reconnect explicitly",
                    self.conn.cfg.addr, spec.name, self.spec.name
                )));
            }
            self.server = server;
            self.redial = false;
        }
        let req = pb::ResetRequest { seed, options: Some(convert::reset_options_to_pb(options)) };
        let deadline = self.conn.cfg.reset_timeout;
        let r = self.conn.call("env Reset", deadline, self.client.reset(self.conn.request(req, deadline)));
        let r = match r {
            Ok(r) => r,
            Err(e) => {
                self.redial |= e.is_transport();
                return Err(match e {
                    // The server rejects an option it does not know with INVALID_ARGUMENT.
                    BridgeError::InvalidArgument(s) => EnvError::BadOption(s),
                    e => self.backend(e),
                });
            }
        };
        let o = r.observation.ok_or_else(|| EnvError::Backend("env Reset answer has no observation".into()))?;
        let obs = convert::observation_from_pb(o, &self.spec.cameras, self.spec.proprio_dim)
            .map_err(|e| EnvError::Backend(format!("env Reset answer: {e}")))?;
        let info = convert::info_from_pb(r.info, &self.spec.phase_names)
            .map_err(|e| EnvError::Backend(format!("env Reset answer: {e}")))?;
        self.episode = Some((r.episode_id, 0));
        Ok((obs, info))
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        check_action(&self.spec, action)?;
        let Some((id, t)) = self.episode else { return Err(EnvError::NotRunning) };
        let req = pb::StepRequest { episode_id: id, action: action.to_vec() };
        let deadline = self.conn.cfg.call_timeout;
        let r = self.conn.call("env Step", deadline, self.client.step(self.conn.request(req, deadline)));
        let r = match r {
            Ok(r) => r,
            Err(e) => {
                // The episode cannot be resumed on another connection: end it here, loudly.
                self.episode = None;
                self.redial |= e.is_transport() || matches!(e, BridgeError::Handshake(_));
                return Err(EnvError::Backend(format!(
                    "step {t} of remote episode {id} failed, the episode is lost (reset to start another): {e}"
                )));
            }
        };
        let step = match convert::step_from_pb(r, &self.spec) {
            Ok(s) => s,
            Err(e) => {
                self.episode = None;
                return Err(EnvError::Backend(format!("env Step answer at step {t}: {e}")));
            }
        };
        self.episode = if step.terminated || step.truncated { None } else { Some((id, t + 1)) };
        Ok(step)
    }
}
