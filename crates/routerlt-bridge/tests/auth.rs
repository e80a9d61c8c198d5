//! Token and TLS on the Rust env server, on loopback: a server with a token answers UNAUTHENTICATED to a call
//! without it or with another one, and serves the right one; over TLS a client that trusts the server's
//! (self-signed, generated here) certificate is served and one that dials plain HTTP/2 is not.

use routerlt_bridge::{
    BridgeError, ClientConfig, ClientTls, RemoteEnv, ServeOptions, TlsIdentity, Token, serve_env,
};
use routerlt_core::{Env, ResetOptions};
use std::time::Duration;

fn pick_place() -> Box<dyn routerlt_sim::SimEnv> {
    let cfg = routerlt_sim::SimConfig { image_size: 16, ..Default::default() };
    routerlt_sim::make_env("pick-place", &cfg).unwrap()
}

fn cfg(addr: &str, token: Option<&str>) -> ClientConfig {
    ClientConfig {
        connect_timeout: Duration::from_secs(2),
        reset_timeout: Duration::from_secs(20),
        call_timeout: Duration::from_secs(10),
        token: token.map(|t| Token::new(t, "test").unwrap()),
        ..ClientConfig::env(addr)
    }
}

fn with_token(t: &str) -> ServeOptions {
    ServeOptions { token: Some(Token::new(t, "test").unwrap()), ..Default::default() }
}

#[test]
fn a_server_with_a_token_refuses_calls_without_it_or_with_another_and_serves_the_right_one() {
    let server = serve_env(pick_place(), &with_token("right-token")).unwrap();
    let addr = server.addr().to_string();
    for (token, why) in [(None, "requires a token"), (Some("wrong-token"), "not this server's")] {
        let e = RemoteEnv::connect(cfg(&addr, token)).unwrap_err();
        assert!(matches!(&e, BridgeError::Auth(m) if m.contains(why)), "{token:?}: {e}");
    }
    let mut env = RemoteEnv::connect(cfg(&addr, Some("right-token"))).unwrap();
    env.reset(3, &ResetOptions::default()).unwrap();
    env.step(&[0.0; 7]).unwrap();
}

#[test]
fn the_token_is_checked_on_every_call_not_only_the_handshake() {
    use routerlt_bridge::pb;
    let server = serve_env(pick_place(), &with_token("t0k")).unwrap();
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    fn with<M>(msg: M, token: Option<&str>) -> tonic::Request<M> {
        let mut r = tonic::Request::new(msg);
        if let Some(t) = token {
            r.metadata_mut().insert("authorization", format!("Bearer {t}").parse().unwrap());
        }
        r
    }
    rt.block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", server.addr()))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut c = pb::env_service_client::EnvServiceClient::new(channel);
        let spec = pb::SpecRequest { protocol_version: routerlt_bridge::PROTOCOL_VERSION };
        c.spec(with(spec, Some("t0k"))).await.unwrap();
        // After a good handshake on the same connection, each later call stands on its own token.
        let reset = pb::ResetRequest { seed: 1, options: None };
        let s = c.reset(with(reset.clone(), None)).await.unwrap_err();
        assert_eq!(s.code(), tonic::Code::Unauthenticated, "{s:?}");
        let id = c.reset(with(reset, Some("t0k"))).await.unwrap().into_inner().episode_id;
        let step = pb::StepRequest { episode_id: id, action: vec![0.0; 7] };
        let s = c.step(with(step.clone(), Some("t0K"))).await.unwrap_err();
        assert_eq!(s.code(), tonic::Code::Unauthenticated, "{s:?}");
        c.step(with(step, Some("t0k"))).await.unwrap();
    });
}

#[test]
fn a_non_loopback_bind_without_a_token_is_refused_before_binding() {
    let opts = ServeOptions { addr: "0.0.0.0:0".parse().unwrap(), ..Default::default() };
    let e = serve_env(pick_place(), &opts).err().unwrap();
    assert_eq!(e.kind(), std::io::ErrorKind::PermissionDenied);
    assert!(e.to_string().contains("without a token"), "{e}");
}

/// A self-signed certificate for 127.0.0.1 and ::1, PEM (certificate, key).
fn self_signed() -> (String, String) {
    let c = rcgen::generate_simple_self_signed(vec!["127.0.0.1".into(), "::1".into(), "localhost".into()]).unwrap();
    (c.cert.pem(), c.signing_key.serialize_pem())
}

#[test]
fn tls_with_a_token_serves_a_client_that_trusts_the_certificate_and_only_that_one() {
    let (cert, key) = self_signed();
    let opts = ServeOptions {
        tls: Some(TlsIdentity { cert_pem: cert.clone().into(), key_pem: key.into() }),
        ..with_token("tls-token")
    };
    let server = serve_env(pick_place(), &opts).unwrap();
    let addr = server.addr().to_string();
    let tls = ClientTls { ca_pem: cert.into(), domain: None };
    let mut env =
        RemoteEnv::connect(ClientConfig { tls: Some(tls.clone()), ..cfg(&addr, Some("tls-token")) }).unwrap();
    env.reset(5, &ResetOptions::default()).unwrap();
    env.step(&[0.0; 7]).unwrap();
    // Plain HTTP/2 to a TLS port, or TLS trusting another certificate: no answer, never a served call.
    let e = RemoteEnv::connect(cfg(&addr, Some("tls-token"))).unwrap_err();
    assert!(e.is_transport(), "{e}");
    let other = ClientTls { ca_pem: self_signed().0.into(), domain: None };
    let e = RemoteEnv::connect(ClientConfig { tls: Some(other), ..cfg(&addr, Some("tls-token")) }).unwrap_err();
    assert!(e.is_transport(), "{e}");
    // TLS on IPv6 loopback too.
    let (cert, key) = self_signed();
    let opts6 = ServeOptions {
        addr: "[::1]:0".parse().unwrap(),
        tls: Some(TlsIdentity { cert_pem: cert.clone().into(), key_pem: key.into() }),
        ..Default::default()
    };
    if let Ok(s6) = serve_env(pick_place(), &opts6) {
        let c = ClientConfig {
            tls: Some(ClientTls { ca_pem: cert.into(), domain: None }),
            ..cfg(&s6.addr().to_string(), None)
        };
        RemoteEnv::connect(c).unwrap().reset(5, &ResetOptions::default()).unwrap();
    }
}
