//! Rust servers: any core [`Env`] or [`Generalist`] behind the bridge protocol.
//!
//! They are the loopback peers of the clients' tests and benchmarks (the embedded pick-place env served over
//! gRPC exercises exactly the path a remote LIBERO takes), and they let a non-Rust client drive the embedded
//! benchmark. One client at a time: the env is behind a mutex and holds one episode.
//!
//! A server binds loopback unless told otherwise, and refuses a non-loopback address without a token
//! ([`crate::auth`]); with a token every call is checked before it reaches the env, with [`ServeOptions::tls`] the
//! connection is TLS (rustls).

use crate::auth::{TOKEN_HEADER, TlsIdentity, Token, check_bind};
use crate::convert;
use crate::pb;
use crate::pb::env_service_server::{EnvService, EnvServiceServer};
use crate::pb::generalist_service_server::{GeneralistService, GeneralistServiceServer};
use crate::{PROTOCOL_VERSION, WireError};
use routerlt_core::{ActionChunk, CameraSpec, Encoding, Env, EnvError, Generalist, Observation};
use std::net::SocketAddr;
use std::sync::Mutex;
use tonic::service::interceptor::InterceptedService;
use tonic::{Request, Response, Status};

/// Options shared by both servers.
#[derive(Clone, Debug)]
pub struct ServeOptions {
    /// Bind address; port 0 picks a free port ([`ServerHandle::addr`] tells which).
    pub addr: SocketAddr,
    /// The protocol version the server speaks (tests set another one to check the handshake refusal).
    pub protocol_version: u32,
    /// Largest message in either direction.
    pub max_message_bytes: usize,
    /// Self-description sent at the handshake.
    pub description: String,
    /// The shared secret every call must carry (required off loopback); `None`: calls are not checked.
    pub token: Option<Token>,
    /// Serve TLS with this certificate and key; `None`: plain HTTP/2.
    pub tls: Option<TlsIdentity>,
}

impl Default for ServeOptions {
    fn default() -> Self {
        Self {
            addr: SocketAddr::from(([127, 0, 0, 1], 0)),
            protocol_version: PROTOCOL_VERSION,
            max_message_bytes: 16 << 20,
            description: format!("routerlt-bridge {} (Rust)", env!("CARGO_PKG_VERSION")),
            token: None,
            tls: None,
        }
    }
}

fn check_client_version(server: u32, req: &pb::SpecRequest) -> Result<(), Status> {
    if req.protocol_version != server {
        return Err(Status::failed_precondition(format!(
            "client speaks routerlt bridge protocol v{}, this server speaks v{server}",
            req.protocol_version
        )));
    }
    Ok(())
}

fn env_status(e: EnvError) -> Status {
    match e {
        EnvError::BadOption(s) => Status::invalid_argument(format!("bad reset option: {s}")),
        EnvError::NotRunning => Status::failed_precondition(e.to_string()),
        e @ (EnvError::ActionLength { .. } | EnvError::NonFiniteAction { .. }) => {
            Status::invalid_argument(e.to_string())
        }
        EnvError::Backend(s) => Status::internal(s),
    }
}

fn wire_status(e: WireError) -> Status {
    Status::invalid_argument(e.to_string())
}

/// An env whose server answers `EnvService.Expert` with a privileged scripted expert (`routerlt demos --env`
/// records from it). The bridge knows no simulator, so the embedded env's expert comes in through this trait.
pub trait ExpertEnv: Env + Send {
    /// The scripted expert's action for the current state; `None`: this env has no expert.
    fn scripted_action(&mut self) -> Option<Vec<f32>>;
}

/// Refuse a call for `episode_id` unless it is the episode this server is running (`running`).
fn running(running: Option<u64>, episode_id: u64) -> Result<(), Status> {
    if running == Some(episode_id) {
        return Ok(());
    }
    Err(Status::failed_precondition(format!(
        "episode {episode_id} is not running on this server (it ended, or the server restarted); reset first"
    )))
}

/// A plain env has no expert: its server refuses `Expert` calls.
impl ExpertEnv for Box<dyn Env + Send> {
    fn scripted_action(&mut self) -> Option<Vec<f32>> {
        None
    }
}

struct EnvState {
    env: Box<dyn ExpertEnv>,
    /// The live episode (`None` once it ended).
    episode: Option<u64>,
    next_id: u64,
}

/// `EnvService` over a core env.
pub struct EnvServer {
    state: Mutex<EnvState>,
    spec: pb::EnvSpec,
    version: u32,
    description: String,
}

impl EnvServer {
    /// Wrap `env`. Episode ids start from the clock, so a restarted server never accepts a previous process's id.
    pub fn new(env: Box<dyn Env + Send>, version: u32, description: String) -> Self {
        Self::with_expert(Box::new(env), version, description)
    }

    /// [`Self::new`] for an env with a scripted expert, which `Expert` calls answer.
    pub fn with_expert(env: Box<dyn ExpertEnv>, version: u32, description: String) -> Self {
        let spec = convert::env_spec_to_pb(env.spec());
        let next_id = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(1)
            | 1;
        Self { state: Mutex::new(EnvState { env, episode: None, next_id }), spec, version, description }
    }

    fn lock(&self) -> Result<std::sync::MutexGuard<'_, EnvState>, Status> {
        self.state.lock().map_err(|_| Status::internal("env state poisoned by an earlier panic"))
    }
}

#[tonic::async_trait]
impl EnvService for EnvServer {
    async fn spec(&self, req: Request<pb::SpecRequest>) -> Result<Response<pb::EnvSpecResponse>, Status> {
        check_client_version(self.version, req.get_ref())?;
        Ok(Response::new(pb::EnvSpecResponse {
            protocol_version: self.version,
            spec: Some(self.spec.clone()),
            server: self.description.clone(),
        }))
    }

    async fn reset(&self, req: Request<pb::ResetRequest>) -> Result<Response<pb::ResetResponse>, Status> {
        let req = req.into_inner();
        let opts = convert::reset_options_from_pb(req.options);
        let mut st = self.lock()?;
        st.episode = None;
        let (obs, info) = st.env.reset(req.seed, &opts).map_err(env_status)?;
        let id = st.next_id;
        st.next_id = st.next_id.wrapping_add(2);
        st.episode = Some(id);
        Ok(Response::new(pb::ResetResponse {
            observation: Some(convert::observation_to_pb(&obs)),
            info: Some(convert::info_to_pb(&info)),
            episode_id: id,
        }))
    }

    async fn step(&self, req: Request<pb::StepRequest>) -> Result<Response<pb::StepResponse>, Status> {
        let req = req.into_inner();
        let mut st = self.lock()?;
        running(st.episode, req.episode_id)?;
        let step = st.env.step(&req.action).map_err(env_status)?;
        if step.terminated || step.truncated {
            st.episode = None;
        }
        Ok(Response::new(convert::step_to_pb(&step)))
    }

    async fn expert(&self, req: Request<pb::ExpertRequest>) -> Result<Response<pb::ExpertResponse>, Status> {
        let req = req.into_inner();
        let mut st = self.lock()?;
        running(st.episode, req.episode_id)?;
        match st.env.scripted_action() {
            Some(action) => Ok(Response::new(pb::ExpertResponse { action })),
            None => Err(Status::unimplemented("this env server has no scripted expert")),
        }
    }
}

struct GenState {
    g: Box<dyn Generalist + Send>,
    enc: Encoding,
    key: u64,
    chunk: ActionChunk,
}

/// `GeneralistService` over a core generalist; the prefix of the last `Encode` is kept for one `Propose`.
pub struct GeneralistServer {
    state: Mutex<GenState>,
    spec: pb::GeneralistSpec,
    cameras: Vec<CameraSpec>,
    version: u32,
    description: String,
}

impl GeneralistServer {
    /// Wrap `g`, announcing `spec` (which must describe `g`: cameras, state dim, prefix width).
    pub fn new(g: Box<dyn Generalist + Send>, spec: pb::GeneralistSpec, version: u32, description: String) -> Self {
        let cameras = spec
            .cameras
            .iter()
            .map(|c| CameraSpec { name: c.name.clone(), width: c.width, height: c.height })
            .collect();
        let chunk = ActionChunk::empty(spec.action_dim.max(1) as usize);
        Self {
            state: Mutex::new(GenState { g, enc: Encoding::default(), key: 0, chunk }),
            spec,
            cameras,
            version,
            description,
        }
    }

    fn observation(&self, o: Option<pb::Observation>) -> Result<Observation, Status> {
        let o = o.ok_or_else(|| Status::invalid_argument("request has no observation"))?;
        convert::observation_from_pb(o, &self.cameras, self.spec.state_dim as usize).map_err(wire_status)
    }

    fn lock(&self) -> Result<std::sync::MutexGuard<'_, GenState>, Status> {
        self.state.lock().map_err(|_| Status::internal("generalist state poisoned by an earlier panic"))
    }
}

#[tonic::async_trait]
impl GeneralistService for GeneralistServer {
    async fn spec(&self, req: Request<pb::SpecRequest>) -> Result<Response<pb::GeneralistSpecResponse>, Status> {
        check_client_version(self.version, req.get_ref())?;
        Ok(Response::new(pb::GeneralistSpecResponse {
            protocol_version: self.version,
            spec: Some(self.spec.clone()),
            server: self.description.clone(),
        }))
    }

    async fn reset(
        &self,
        req: Request<pb::GeneralistResetRequest>,
    ) -> Result<Response<pb::GeneralistResetResponse>, Status> {
        let mut st = self.lock()?;
        st.g.reset(req.get_ref().seed);
        st.key = 0;
        Ok(Response::new(pb::GeneralistResetResponse {}))
    }

    async fn encode(&self, req: Request<pb::EncodeRequest>) -> Result<Response<pb::EncodeResponse>, Status> {
        let obs = self.observation(req.into_inner().observation)?;
        let mut st = self.lock()?;
        let st = &mut *st;
        st.key = 0;
        st.g.encode(&obs, &mut st.enc).map_err(|e| Status::internal(format!("encode: {e}")))?;
        st.key = obs.t.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        Ok(Response::new(pb::EncodeResponse {
            prefix: Some(convert::prefix_to_pb(&st.enc.prefix)),
            cache_key: st.key,
        }))
    }

    async fn propose(&self, req: Request<pb::ProposeRequest>) -> Result<Response<pb::ProposeResponse>, Status> {
        let req = req.into_inner();
        let obs = self.observation(req.observation)?;
        let mut st = self.lock()?;
        let st = &mut *st;
        let reused = req.cache_key != 0 && req.cache_key == st.key;
        if !reused {
            st.g.encode(&obs, &mut st.enc).map_err(|e| Status::internal(format!("encode: {e}")))?;
        }
        st.key = 0;
        st.g.propose(&obs, &st.enc, &mut st.chunk).map_err(|e| Status::internal(format!("propose: {e}")))?;
        Ok(Response::new(pb::ProposeResponse {
            prefix: req.return_prefix.then(|| convert::prefix_to_pb(&st.enc.prefix)),
            horizon: st.chunk.len() as u32,
            action_dim: st.chunk.action_dim() as u32,
            actions: st.chunk.as_slice().to_vec(),
            prefix_reused: reused,
        }))
    }
}

/// A server running on its own thread; dropping the handle stops it.
pub struct ServerHandle {
    addr: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl ServerHandle {
    /// The bound address.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Stop at once: the listener and every open connection are closed, in-flight calls fail (what a client
    /// sees when the server process is killed).
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for ServerHandle {
    fn drop(&mut self) {
        self.shutdown();
    }
}

enum Svc {
    Env(EnvServer),
    Generalist(GeneralistServer),
}

/// The interceptor of every call: with a token, a call that does not carry it is UNAUTHENTICATED.
#[derive(Clone)]
struct CheckToken(Option<Token>);

impl tonic::service::Interceptor for CheckToken {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(t) = &self.0 else { return Ok(req) };
        match req.metadata().get(TOKEN_HEADER) {
            Some(v) if t.accepts(v.as_bytes()) => Ok(req),
            Some(_) => Err(Status::unauthenticated("the call's token is not this server's")),
            None => Err(Status::unauthenticated(format!(
                "this server requires a token (metadata `{TOKEN_HEADER}: Bearer <token>`)"
            ))),
        }
    }
}

fn spawn(svc: Svc, opts: &ServeOptions) -> std::io::Result<ServerHandle> {
    check_bind(opts.addr, opts.token.as_ref())
        .map_err(|m| std::io::Error::new(std::io::ErrorKind::PermissionDenied, m))?;
    let mut b = tonic::transport::Server::builder();
    if let Some(tls) = &opts.tls {
        let identity = tonic::transport::Identity::from_pem(&tls.cert_pem, &tls.key_pem);
        b = b.tls_config(tonic::transport::ServerTlsConfig::new().identity(identity)).map_err(|e| {
            std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("TLS certificate or key: {e}"))
        })?;
    }
    let check = CheckToken(opts.token.clone());
    let listener = std::net::TcpListener::bind(opts.addr)?;
    listener.set_nonblocking(true)?;
    let addr = listener.local_addr()?;
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let max = opts.max_message_bytes;
    let thread = std::thread::Builder::new().name(format!("routerlt-bridge-server-{addr}")).spawn(move || {
        rt.block_on(async move {
            let Ok(listener) = tokio::net::TcpListener::from_std(listener) else { return };
            let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
            let serve = async move {
                let r = match svc {
                    Svc::Env(s) => {
                        let s =
                            EnvServiceServer::new(s).max_decoding_message_size(max).max_encoding_message_size(max);
                        b.serve_with_incoming(InterceptedService::new(s, check), incoming).await
                    }
                    Svc::Generalist(s) => {
                        let s = GeneralistServiceServer::new(s)
                            .max_decoding_message_size(max)
                            .max_encoding_message_size(max);
                        b.serve_with_incoming(InterceptedService::new(s, check), incoming).await
                    }
                };
                if let Err(e) = r {
                    eprintln!("routerlt-bridge server at {addr}: {e}");
                }
            };
            tokio::spawn(serve);
            let _ = rx.await;
        });
        // Dropping the runtime here drops the listener and every connection task: the stop is abrupt, like a
        // killed process (a graceful shutdown would wait for clients whose runtimes only run during a call).
        drop(rt);
    })?;
    Ok(ServerHandle { addr, stop: Some(tx), thread: Some(thread) })
}

/// Serve `env` on a background thread.
pub fn serve_env(env: Box<dyn Env + Send>, opts: &ServeOptions) -> std::io::Result<ServerHandle> {
    spawn(Svc::Env(EnvServer::new(env, opts.protocol_version, opts.description.clone())), opts)
}

/// [`serve_env`] for an env with a scripted expert, which answers `Expert` calls.
pub fn serve_expert_env(env: Box<dyn ExpertEnv>, opts: &ServeOptions) -> std::io::Result<ServerHandle> {
    spawn(Svc::Env(EnvServer::with_expert(env, opts.protocol_version, opts.description.clone())), opts)
}

/// Serve `g` (described by `spec`) on a background thread.
pub fn serve_generalist(
    g: Box<dyn Generalist + Send>,
    spec: pb::GeneralistSpec,
    opts: &ServeOptions,
) -> std::io::Result<ServerHandle> {
    spawn(Svc::Generalist(GeneralistServer::new(g, spec, opts.protocol_version, opts.description.clone())), opts)
}
