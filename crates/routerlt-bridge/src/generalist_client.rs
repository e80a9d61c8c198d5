//! [`RemoteGeneralist`]: core's [`Generalist`] over `GeneralistService` (LeRobot SmolVLA in Python).
//!
//! The server owns the VLA; z_t is computed here from the prefix tokens it returns, by a [`PrefixEncoder`] (the
//! frozen RL-token encoder of a run, or [`MeanPool`] where nothing reads z_t). `encode` is one `Encode` call (the
//! prefix pass only); `propose` names the server's cache key of that pass, so a router decision and a refill on
//! one observation cost one prefix forward on the server too.
//!
//! Every failure — the server down, a call past its deadline, a malformed or non-finite answer — comes back as a
//! [`ControllerError`]; the runtime turns it into a recorded fault (`encode_failed`, `bad_proposal`, then a hold
//! action), so nothing stale or non-finite is ever executed. No call is retried inside the deadline: a late chunk
//! is a stale chunk.

use crate::client::{BridgeError, ClientConfig, Conn, check_version, spec_request};
use crate::convert;
use crate::pb;
use crate::pb::generalist_service_client::GeneralistServiceClient;
use routerlt_core::{
    ActionChunk, ControllerError, Encoding, EnvSpec, Generalist, GeneralistSpec, Observation, PrefixTokens,
};
use tonic::transport::Channel;

/// E_φ on the client: prefix tokens (+ the observation, for encoders that read proprio) ↦ z_t.
pub trait PrefixEncoder {
    /// d_z.
    fn latent_dim(&self) -> usize;
    /// Write z_t (`latent_dim` values) into `z`.
    fn encode(&mut self, prefix: &PrefixTokens, obs: &Observation, z: &mut Vec<f32>)
    -> Result<(), ControllerError>;
}

/// z_t = the mean prefix token (d_z = d). For methods whose selector and specialists never read z_t (`vla@K`,
/// `oracle-self-route`) and for smoke tests; a learned router needs the trained RL-token encoder instead.
#[derive(Clone, Copy, Debug)]
pub struct MeanPool {
    /// d.
    pub dim: usize,
}

impl PrefixEncoder for MeanPool {
    fn latent_dim(&self) -> usize {
        self.dim
    }

    fn encode(&mut self, p: &PrefixTokens, _obs: &Observation, z: &mut Vec<f32>) -> Result<(), ControllerError> {
        if p.dim != self.dim || p.len == 0 {
            return Err(ControllerError::Shape {
                what: "mean-pool encoder prefix",
                expected: format!("L × {} (L ≥ 1)", self.dim),
                got: format!("{} × {}", p.len, p.dim),
            });
        }
        z.clear();
        z.resize(self.dim, 0.0);
        for row in p.data.chunks_exact(p.dim) {
            for (a, v) in z.iter_mut().zip(row) {
                *a += v;
            }
        }
        let n = p.len as f32;
        z.iter_mut().for_each(|a| *a /= n);
        Ok(())
    }
}

/// Check a generalist against the env it will drive: action and state dims, and every camera the model reads
/// present in the env at the same size. The error lists every mismatch.
pub fn check_compatible(g: &pb::GeneralistSpec, env: &EnvSpec) -> Result<(), BridgeError> {
    let mut diffs = Vec::new();
    if g.action_dim as usize != env.action_dim {
        diffs.push(format!("action_dim {} vs the env's {}", g.action_dim, env.action_dim));
    }
    if g.state_dim as usize != env.proprio_dim {
        diffs.push(format!("state_dim {} vs the env's proprio_dim {}", g.state_dim, env.proprio_dim));
    }
    for c in &g.cameras {
        match env.cameras.iter().find(|e| e.name == c.name) {
            None => diffs.push(format!(
                "camera {:?} is not among the env's cameras [{}]",
                c.name,
                env.cameras.iter().map(|e| e.name.as_str()).collect::<Vec<_>>().join(", ")
            )),
            Some(e) if (e.width, e.height) != (c.width, c.height) => diffs.push(format!(
                "camera {:?} is {}×{} in the model, {}×{} in the env",
                c.name, c.width, c.height, e.width, e.height
            )),
            Some(_) => {}
        }
    }
    if diffs.is_empty() {
        Ok(())
    } else {
        Err(BridgeError::Handshake(format!(
            "generalist {:?} does not fit env {:?}: {}",
            g.name,
            env.name,
            diffs.join("; ")
        )))
    }
}

/// A remote generalist plus a local prefix encoder.
pub struct RemoteGeneralist {
    conn: Conn,
    client: GeneralistServiceClient<Channel>,
    spec: pb::GeneralistSpec,
    server: String,
    encoder: Box<dyn PrefixEncoder + Send>,
    /// Server cache key of the last `Encode`, with the observation it was for (step index and proprio: enough
    /// to tell the runtime's decision-then-refill on one observation from anything else).
    last: Option<(u64, u64, Vec<f32>)>,
    /// A `Reset` that failed: reported by the next `encode`, since `Generalist::reset` cannot return an error.
    pending: Option<String>,
    /// Calls made (encode, propose), for tests and benchmarks.
    calls: (u64, u64),
    /// Proposals for which the server reused the cached prefix.
    reused: u64,
}

impl std::fmt::Debug for RemoteGeneralist {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RemoteGeneralist").field("addr", &self.conn.cfg.addr).field("spec", &self.spec).finish()
    }
}

impl RemoteGeneralist {
    /// Connect, run the handshake, and attach `encoder` (its d must fit the server's prefix width only when it
    /// says so: a trained encoder checks shapes itself on every call).
    pub fn connect(cfg: ClientConfig, encoder: Box<dyn PrefixEncoder + Send>) -> Result<Self, BridgeError> {
        let conn = Conn::new(cfg)?;
        let mut client = GeneralistServiceClient::new(conn.channel.clone())
            .max_decoding_message_size(conn.cfg.max_message_bytes)
            .max_encoding_message_size(conn.cfg.max_message_bytes);
        let deadline = conn.cfg.reset_timeout;
        let r = conn.call("generalist Spec", deadline, client.spec(conn.request(spec_request(), deadline)))?;
        check_version("generalist", &conn.cfg.addr, r.protocol_version)?;
        let spec = r.spec.ok_or_else(|| BridgeError::Handshake("generalist Spec answer has no spec".into()))?;
        if spec.horizon == 0 || spec.action_dim == 0 || spec.prefix_dim == 0 || spec.max_prefix_len == 0 {
            return Err(BridgeError::Handshake(format!(
                "generalist spec has a zero size: horizon {}, action_dim {}, prefix_dim {}, max_prefix_len {}",
                spec.horizon, spec.action_dim, spec.prefix_dim, spec.max_prefix_len
            )));
        }
        Ok(Self {
            conn,
            client,
            spec,
            server: r.server,
            encoder,
            last: None,
            pending: None,
            calls: (0, 0),
            reused: 0,
        })
    }

    /// Replace the prefix encoder (e.g. once the handshake told the prefix width).
    pub fn with_encoder(mut self, encoder: Box<dyn PrefixEncoder + Send>) -> Self {
        self.encoder = encoder;
        self
    }

    /// The server's generalist spec (cameras, state dim, prefix width).
    pub fn remote_spec(&self) -> &pb::GeneralistSpec {
        &self.spec
    }

    /// The server's self-description.
    pub fn server_description(&self) -> &str {
        &self.server
    }

    /// (encode calls, propose calls, proposals that reused the encode's prefix pass).
    pub fn call_counts(&self) -> (u64, u64, u64) {
        (self.calls.0, self.calls.1, self.reused)
    }

    fn fault(&self, call: &'static str, e: impl std::fmt::Display) -> ControllerError {
        ControllerError::Remote { call, message: e.to_string() }
    }
}

impl Generalist for RemoteGeneralist {
    fn spec(&self) -> GeneralistSpec {
        GeneralistSpec {
            horizon: self.spec.horizon as usize,
            action_dim: self.spec.action_dim as usize,
            latent_dim: self.encoder.latent_dim(),
        }
    }

    fn reset(&mut self, seed: u64) {
        self.last = None;
        let deadline = self.conn.cfg.reset_timeout;
        let req = self.conn.request(pb::GeneralistResetRequest { seed }, deadline);
        if let Err(e) = self.conn.call("generalist Reset", deadline, self.client.reset(req)) {
            self.pending = Some(e.to_string());
        }
    }

    fn encode(&mut self, obs: &Observation, out: &mut Encoding) -> Result<(), ControllerError> {
        self.calls.0 += 1;
        self.last = None;
        if let Some(e) = self.pending.take() {
            return Err(self.fault("reset", e));
        }
        let req = pb::EncodeRequest { observation: Some(convert::observation_to_pb(obs)) };
        let deadline = self.conn.cfg.call_timeout;
        let r = self
            .conn
            .call("generalist Encode", deadline, self.client.encode(self.conn.request(req, deadline)))
            .map_err(|e| self.fault("encode", e))?;
        let prefix =
            convert::prefix_from_pb(r.prefix, self.spec.prefix_dim as usize, self.spec.max_prefix_len as usize)
                .map_err(|e| self.fault("encode", e))?;
        self.encoder.encode(&prefix, obs, &mut out.z)?;
        out.prefix = prefix;
        out.t = obs.t;
        if r.cache_key != 0 {
            self.last = Some((r.cache_key, obs.t, obs.proprio.clone()));
        }
        Ok(())
    }

    fn propose(
        &mut self,
        obs: &Observation,
        _enc: &Encoding,
        out: &mut ActionChunk,
    ) -> Result<(), ControllerError> {
        self.calls.1 += 1;
        let key = match &self.last {
            Some((k, t, q)) if *t == obs.t && *q == obs.proprio => *k,
            _ => 0,
        };
        let req = pb::ProposeRequest {
            observation: Some(convert::observation_to_pb(obs)),
            cache_key: key,
            return_prefix: false,
        };
        let deadline = self.conn.cfg.call_timeout;
        let r = self
            .conn
            .call("generalist Propose", deadline, self.client.propose(self.conn.request(req, deadline)))
            .map_err(|e| self.fault("propose", e))?;
        let (h, d) = (self.spec.horizon as usize, self.spec.action_dim as usize);
        if r.horizon as usize != h || r.action_dim as usize != d || r.actions.len() != h * d {
            return Err(self.fault(
                "propose",
                format!(
                    "chunk is {}×{} with {} values, the spec says {h}×{d}",
                    r.horizon,
                    r.action_dim,
                    r.actions.len()
                ),
            ));
        }
        if let Some(i) = r.actions.iter().position(|v| !v.is_finite()) {
            return Err(
                self.fault("propose", format!("actions[{i}] (step {}, dim {}) is not finite", i / d, i % d))
            );
        }
        self.reused += r.prefix_reused as u64;
        *out = ActionChunk::new(d, r.actions).ok_or_else(|| self.fault("propose", "empty action_dim"))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_pool_averages_tokens() {
        let p = PrefixTokens { len: 2, dim: 2, data: vec![1.0, 2.0, 3.0, 6.0] };
        let mut z = Vec::new();
        MeanPool { dim: 2 }.encode(&p, &Observation::default(), &mut z).unwrap();
        assert_eq!(z, vec![2.0, 4.0]);
        assert!(MeanPool { dim: 3 }.encode(&p, &Observation::default(), &mut z).is_err());
    }

    #[test]
    fn incompatible_generalist_lists_every_mismatch() {
        let env = EnvSpec {
            name: "libero".into(),
            action_dim: 7,
            action_low: vec![-1.0; 7],
            action_high: vec![1.0; 7],
            proprio_dim: 8,
            cameras: vec![routerlt_core::CameraSpec { name: "agentview".into(), width: 128, height: 128 }],
            phase_names: vec![],
            critical_phases: vec![],
            control_hz: 20.0,
            max_steps: 280,
        };
        let mut g = pb::GeneralistSpec {
            name: "smolvla".into(),
            horizon: 50,
            action_dim: 7,
            prefix_dim: 960,
            max_prefix_len: 256,
            cameras: vec![pb::CameraSpec { name: "agentview".into(), width: 128, height: 128 }],
            state_dim: 8,
        };
        assert!(check_compatible(&g, &env).is_ok());
        g.action_dim = 6;
        g.cameras.push(pb::CameraSpec { name: "wrist".into(), width: 128, height: 128 });
        g.cameras[0].width = 256;
        let e = check_compatible(&g, &env).unwrap_err().to_string();
        assert!(e.contains("action_dim 6") && e.contains("\"wrist\"") && e.contains("256×128"), "{e}");
    }
}
