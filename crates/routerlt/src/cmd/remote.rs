//! What the commands that drive a remote env share: the endpoint list of `--env libero:…`, and how a client
//! authenticates (`--token-file` or `$ROUTERLT_BRIDGE_TOKEN`, never the token itself on the command line) and
//! trusts a TLS server (`--tls-ca`).

use anyhow::Context;
use routerlt_bridge::{ClientConfig, ClientTls, RemoteEnv};
use routerlt_core::Env as _;
use std::path::{Path, PathBuf};

/// How a command's bridge clients reach their servers.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct BridgeAuthArgs {
    /// File holding the token the bridge servers require (default: the environment variable
    /// ROUTERLT_BRIDGE_TOKEN, if set). The token itself is never taken from the command line.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// Dial the bridge servers over TLS, trusting this CA (or self-signed server) certificate, PEM.
    #[arg(long)]
    pub tls_ca: Option<PathBuf>,
}

impl BridgeAuthArgs {
    /// Put the token and the TLS trust into `cfg`; a bad file is a usage error naming its flag.
    pub fn apply(&self, cfg: &mut ClientConfig) -> anyhow::Result<()> {
        cfg.token = match routerlt_bridge::client_token(self.token_file.as_deref()) {
            Ok(t) => t,
            Err(e) => routerlt::usage_bail!("--token-file: {e}"),
        };
        cfg.tls = match &self.tls_ca {
            Some(p) => match ClientTls::read(p) {
                Ok(t) => Some(t),
                Err(e) => routerlt::usage_bail!("--tls-ca: {e}"),
            },
            None => None,
        };
        Ok(())
    }
}

/// Longest endpoints file read (a list of `HOST:PORT` lines).
const MAX_ENDPOINTS_FILE: u64 = 1 << 20;

/// Most endpoints in one `--env` (one worker thread each).
pub const MAX_ENDPOINTS: usize = 1024;

/// The addresses of `--env libero:H1:P1,H2:P2`, `--env libero:@FILE` (one `HOST:PORT` a line; `#` comments and
/// blank lines skipped) or `--env libero:` (the loopback default). A duplicate address is refused: two workers on
/// one server would share its single episode.
pub fn env_endpoints(endpoint: &str) -> anyhow::Result<Vec<String>> {
    flag_endpoints("--env", endpoint)
}

/// [`env_endpoints`] of another flag (`collect routing --remote-env`), which its usage errors name.
pub fn flag_endpoints(flag: &str, endpoint: &str) -> anyhow::Result<Vec<String>> {
    let rest = match routerlt_bridge::parse_endpoint(endpoint, "libero") {
        Ok(a) => a,
        Err(e) => routerlt::usage_bail!("{flag}: {e} (several: libero:H1:P1,H2:P2 or libero:@endpoints.txt)"),
    };
    let (list, from): (Vec<String>, String) = match rest.strip_prefix('@') {
        Some(file) => (read_endpoints_file(flag, Path::new(file))?, file.to_string()),
        None if rest.is_empty() => (vec![String::new()], String::new()),
        None => (rest.split(',').map(|s| s.trim().to_string()).collect(), String::new()),
    };
    let what = if from.is_empty() { flag.to_string() } else { format!("{flag}: {from}") };
    if list.is_empty() {
        routerlt::usage_bail!("{what}: no endpoint listed");
    }
    if list.len() > MAX_ENDPOINTS {
        routerlt::usage_bail!("{what}: {} endpoints, at most {MAX_ENDPOINTS}", list.len());
    }
    for (i, a) in list.iter().enumerate() {
        if a.is_empty() && list.len() > 1 {
            routerlt::usage_bail!("{what}: endpoint {} is empty", i + 1);
        }
        if list[..i].contains(a) {
            routerlt::usage_bail!("{what}: endpoint {a} is listed twice (each server holds one episode at a time)");
        }
    }
    Ok(list)
}

fn read_endpoints_file(flag: &str, path: &Path) -> anyhow::Result<Vec<String>> {
    let meta = match std::fs::metadata(path) {
        Ok(m) => m,
        Err(e) => routerlt::usage_bail!("{flag}: endpoints file {}: {e}", path.display()),
    };
    if !meta.is_file() || meta.len() > MAX_ENDPOINTS_FILE {
        routerlt::usage_bail!("{flag}: endpoints file {}: not a file of at most 1 MiB", path.display());
    }
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let l = line.split('#').next().unwrap_or("").trim();
        if l.is_empty() {
            continue;
        }
        if l.contains(char::is_whitespace) || l.contains(',') {
            routerlt::usage_bail!(
                "{flag}: endpoints file {} line {}: {l:?} is not one HOST:PORT",
                path.display(),
                n + 1
            );
        }
        out.push(l.to_string());
    }
    Ok(out)
}

/// With `--env`, the cameras are the server's: an `--image-size` given on the command line that they do not have
/// is refused (the size is the server's `--image-size`). `flag` is the flag that named the server.
pub fn check_image_size(
    size: u32,
    spec: &routerlt_core::EnvSpec,
    flag: &str,
    endpoint: &str,
) -> anyhow::Result<()> {
    if let Some(c) = spec.cameras.iter().find(|c| c.width != size || c.height != size) {
        routerlt::usage_bail!(
            "--image-size {size}: the env server of {flag} {endpoint} renders {} at {}×{} px; start the server with \
             --image-size {size} (python -m routerlt_bridge libero, routerlt serve env), or drop the flag",
            c.name,
            c.width,
            c.height
        );
    }
    Ok(())
}

/// Connect to every endpoint of `list` (from [`env_endpoints`]). An endpoint that does not answer is left out
/// with a warning while another does (the run goes on with those that live); all must serve one env spec.
pub fn connect_envs(list: &[String], auth: &BridgeAuthArgs) -> anyhow::Result<Vec<RemoteEnv>> {
    let (mut envs, mut down) = (Vec::new(), Vec::new());
    for addr in list {
        match connect_env(addr, auth) {
            Ok(e) => envs.push(e),
            // A refused token, a version or spec mismatch, a bad file: the same on every endpoint, so not skipped.
            Err(e) if list.len() > 1 && is_unreachable(&e) => down.push(format!("{e:#}")),
            Err(e) => return Err(e),
        }
    }
    if envs.is_empty() {
        anyhow::bail!("no env endpoint answered: {}", down.join("; "));
    }
    for d in &down {
        eprintln!("warning: leaving out an env endpoint: {d}");
    }
    let first = envs[0].spec().clone();
    if let Some(other) = envs.iter().find(|e| e.spec() != &first) {
        anyhow::bail!(
            "the env endpoints serve different envs: {} serves {:?}, {} serves {:?} (every endpoint must run the same \
             server and options)",
            envs[0].addr(),
            first.name,
            other.addr(),
            other.spec().name
        );
    }
    Ok(envs)
}

fn is_unreachable(e: &anyhow::Error) -> bool {
    e.chain().any(|c| c.downcast_ref::<routerlt_bridge::BridgeError>().is_some_and(|b| b.is_transport()))
}

/// Connect to one env server at `addr` (empty: the loopback default) with `auth`.
pub fn connect_env(addr: &str, auth: &BridgeAuthArgs) -> anyhow::Result<RemoteEnv> {
    let mut cfg = ClientConfig::env(addr);
    auth.apply(&mut cfg)?;
    let what = cfg.addr.clone();
    RemoteEnv::connect(cfg).with_context(|| format!("connecting to the env server at {what}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn usage(s: &str) -> String {
        let e = env_endpoints(s).unwrap_err();
        assert!(e.downcast_ref::<crate::cmd::UsageError>().is_some(), "{e}");
        e.to_string()
    }

    #[test]
    fn endpoint_lists_parse_from_the_flag_or_a_file_and_refuse_duplicates_naming_the_line() {
        assert_eq!(env_endpoints("libero:").unwrap(), [""]);
        assert_eq!(env_endpoints("libero:127.0.0.1:1").unwrap(), ["127.0.0.1:1"]);
        assert_eq!(env_endpoints("libero:127.0.0.1:1, [::1]:2").unwrap(), ["127.0.0.1:1", "[::1]:2"]);
        assert!(usage("libero:a:1,a:1").contains("listed twice"));
        assert!(usage("libero:a:1,,b:2").contains("endpoint 2 is empty"));
        assert!(usage("mujoco:a:1").contains("libero:H1:P1,H2:P2"));
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("endpoints.txt");
        std::fs::write(&f, "# two servers\n127.0.0.1:5001\n\n127.0.0.1:5002  # the second\n").unwrap();
        assert_eq!(
            env_endpoints(&format!("libero:@{}", f.display())).unwrap(),
            ["127.0.0.1:5001", "127.0.0.1:5002"]
        );
        std::fs::write(&f, "127.0.0.1:5001\n127.0.0.1:5002 127.0.0.1:5003\n").unwrap();
        let e = usage(&format!("libero:@{}", f.display()));
        assert!(e.contains("endpoints.txt line 2"), "{e}");
        std::fs::write(&f, "# nothing\n").unwrap();
        assert!(usage(&format!("libero:@{}", f.display())).contains("no endpoint listed"));
        assert!(usage("libero:@/nonexistent/endpoints.txt").contains("/nonexistent/endpoints.txt"));
    }
}
