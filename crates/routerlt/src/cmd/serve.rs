//! `routerlt serve env --task pick-place|cable-insertion --addr HOST:PORT`: the embedded benchmark behind the
//! bridge's `EnvService` (the proto the LIBERO server speaks), so `--env libero:HOST:PORT` can evaluate, record and
//! collect on it from another process or machine, and a test can kill an endpoint.
//!
//! It binds loopback by default. A non-loopback `--addr` needs `--token-file` (every call must then carry the
//! token, UNAUTHENTICATED otherwise); `--tls-cert`/`--tls-key` serve TLS. It runs until killed, after printing one
//! line with the bound address (port 0 picks a free one).

use routerlt_bridge::{ServeOptions, TlsIdentity};
use std::io::Write as _;
use std::net::SocketAddr;
use std::path::PathBuf;

/// `routerlt serve` subcommands.
#[derive(clap::Subcommand, Debug)]
pub enum Cmd {
    /// Serve an embedded env over the bridge protocol (EnvService), in the foreground.
    Env(EnvArgs),
}

/// Arguments of `serve env`.
#[derive(clap::Args, Debug)]
pub struct EnvArgs {
    /// Embedded task: pick-place or cable-insertion.
    #[arg(long)]
    pub task: routerlt_sim::Task,
    /// Address to bind (port 0: a free port, printed at start). Loopback unless --token-file is given.
    #[arg(long, default_value = routerlt_bridge::DEFAULT_ENV_ADDR)]
    pub addr: String,
    /// Camera width and height in pixels.
    #[arg(long, value_parser = super::bounded::<u32>(8, super::MAX_IMAGE_SIZE), default_value_t = 64)]
    pub image_size: u32,
    /// File holding the shared token every call must carry (required for a non-loopback --addr).
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// TLS certificate chain (PEM); with --tls-key the server speaks TLS.
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// TLS private key (PEM) of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
}

/// Run the command.
pub fn run(cmd: Cmd) -> anyhow::Result<()> {
    match cmd {
        Cmd::Env(a) => env(&a),
    }
}

/// The options `serve env` serves with; every refusal names its flag.
pub fn env_options(a: &EnvArgs) -> anyhow::Result<ServeOptions> {
    if !a.task.is_manipulation() {
        routerlt::usage_bail!("--task {}: expected pick-place or cable-insertion", a.task);
    }
    let addr: SocketAddr = match a.addr.parse() {
        Ok(x) => x,
        Err(_) => routerlt::usage_bail!("--addr {:?}: expected IP:PORT (127.0.0.1:50061, [::1]:50061)", a.addr),
    };
    let token = match &a.token_file {
        Some(p) => match routerlt_bridge::read_token_file(p) {
            Ok(t) => Some(t),
            Err(e) => routerlt::usage_bail!("--token-file: {e}"),
        },
        None => None,
    };
    if routerlt_bridge::check_bind(addr, token.as_ref()).is_err() {
        routerlt::usage_bail!(
            "--addr {addr} is not a loopback address: anyone who reaches it could drive the simulator; give \
             --token-file (a shared secret every call must carry; add --tls-cert/--tls-key off a trusted network), \
             or bind 127.0.0.1 / ::1"
        );
    }
    let tls = match (&a.tls_cert, &a.tls_key) {
        (Some(c), Some(k)) => match TlsIdentity::read(c, k) {
            Ok(t) => Some(t),
            Err(e) => routerlt::usage_bail!("--tls-cert/--tls-key: {e}"),
        },
        _ => None,
    };
    Ok(ServeOptions {
        addr,
        token,
        tls,
        description: format!(
            "routerlt serve env {} ({} px; routerlt {})",
            a.task,
            a.image_size,
            env!("CARGO_PKG_VERSION")
        ),
        ..Default::default()
    })
}

/// An embedded env served with its scripted expert, so `routerlt demos --env` can record from `serve env`. A
/// newtype because the orphan rule allows `impl ExpertEnv for Box<dyn SimEnv>` in neither the bridge (which knows
/// no simulator) nor here (neither the trait nor the type is this crate's).
pub struct SimExpert(pub Box<dyn routerlt_sim::SimEnv>);

impl routerlt_core::Env for SimExpert {
    fn spec(&self) -> &routerlt_core::EnvSpec {
        self.0.spec()
    }
    fn reset(
        &mut self,
        seed: u64,
        options: &routerlt_core::ResetOptions,
    ) -> Result<(routerlt_core::Observation, routerlt_core::StepInfo), routerlt_core::EnvError> {
        self.0.reset(seed, options)
    }
    fn step(&mut self, action: &[f32]) -> Result<routerlt_core::Step, routerlt_core::EnvError> {
        self.0.step(action)
    }
}

impl routerlt_bridge::ExpertEnv for SimExpert {
    fn scripted_action(&mut self) -> Option<Vec<f32>> {
        Some(self.0.expert_action())
    }
}

fn env(a: &EnvArgs) -> anyhow::Result<()> {
    let opts = env_options(a)?;
    let sim = routerlt_sim::SimConfig { image_size: a.image_size, ..Default::default() };
    let env = a.task.make_env(&sim)?;
    let server = match routerlt_bridge::serve_expert_env(Box::new(SimExpert(env)), &opts) {
        Ok(s) => s,
        Err(e) if e.kind() == std::io::ErrorKind::InvalidInput => {
            routerlt::usage_bail!("--tls-cert/--tls-key: {e}")
        }
        Err(e) => anyhow::bail!("binding {}: {e}", opts.addr),
    };
    let tls = if opts.tls.is_some() { ", TLS" } else { "" };
    let auth = if opts.token.is_some() { ", token required" } else { "" };
    println!("routerlt serve env: {} on {}{tls}{auth}", a.task, server.addr());
    std::io::stdout().flush()?;
    // The server runs on its own thread until the process is killed.
    loop {
        std::thread::park();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(addr: &str) -> EnvArgs {
        EnvArgs {
            task: routerlt_sim::Task::PickPlace,
            addr: addr.into(),
            image_size: 16,
            token_file: None,
            tls_cert: None,
            tls_key: None,
        }
    }

    fn usage(a: &EnvArgs) -> String {
        let e = env_options(a).unwrap_err();
        assert!(e.downcast_ref::<crate::cmd::UsageError>().is_some(), "{e}");
        e.to_string()
    }

    #[test]
    fn serve_env_binds_loopback_freely_and_elsewhere_only_with_a_token_file() {
        assert!(env_options(&args("127.0.0.1:0")).unwrap().token.is_none());
        assert!(env_options(&args("[::1]:0")).is_ok());
        assert!(usage(&args("0.0.0.0:0")).contains("--token-file"));
        let dir = tempfile::tempdir().unwrap();
        let tok = dir.path().join("token");
        std::fs::write(&tok, "abc123\n").unwrap();
        let o = env_options(&EnvArgs { token_file: Some(tok), ..args("0.0.0.0:0") }).unwrap();
        assert!(o.token.is_some());
        let empty = dir.path().join("empty");
        std::fs::write(&empty, "\n").unwrap();
        let e = usage(&EnvArgs { token_file: Some(empty.clone()), ..args("127.0.0.1:0") });
        assert!(
            e.contains("--token-file") && e.contains(&empty.display().to_string()) && e.contains("empty"),
            "{e}"
        );
        assert!(usage(&EnvArgs { task: routerlt_sim::Task::Pendulum, ..args("127.0.0.1:0") }).contains("--task"));
        assert!(usage(&args("localhost:0")).contains("--addr"));
        let e = usage(&EnvArgs {
            tls_cert: Some(dir.path().join("no.pem")),
            tls_key: Some(dir.path().join("no.key")),
            ..args("127.0.0.1:0")
        });
        assert!(e.contains("no.pem"), "{e}");
    }
}
