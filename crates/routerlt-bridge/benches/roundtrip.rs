//! Loopback round-trip latency of the bridge: `Step` with two 128×128 RGB frames, and `Encode` / `Propose` with a
//! SmolVLA-shaped prefix (177 × 960) and a 50 × 7 chunk. The servers do no work, so this is the bridge's own
//! cost (serialization, HTTP/2, two runtimes, validation).
//!
//! `cargo bench -p routerlt-bridge --bench roundtrip`

use divan::Bencher;
use routerlt_bridge::pb;
use routerlt_bridge::{
    ClientConfig, MeanPool, RemoteEnv, RemoteGeneralist, ServeOptions, serve_env, serve_generalist,
};
use routerlt_core::*;

fn main() {
    divan::main();
}

const SIDE: u32 = 128;
const L: usize = 177;
const D: usize = 960;

/// An env whose observations are two fixed 128×128 frames and an 8-D state.
struct Echo {
    spec: EnvSpec,
    obs: Observation,
}

impl Echo {
    fn new() -> Self {
        let cams = ["agentview", "eye_in_hand"];
        let spec = EnvSpec {
            name: "echo".into(),
            action_dim: 7,
            action_low: vec![-1.0; 7],
            action_high: vec![1.0; 7],
            proprio_dim: 8,
            cameras: cams.iter().map(|n| CameraSpec { name: (*n).into(), width: SIDE, height: SIDE }).collect(),
            phase_names: vec![],
            critical_phases: vec![],
            control_hz: 20.0,
            max_steps: u32::MAX,
        };
        let images = cams
            .iter()
            .map(|n| Image {
                name: (*n).into(),
                width: SIDE,
                height: SIDE,
                rgb: (0..SIDE * SIDE * 3).map(|i| i as u8).collect(),
            })
            .collect();
        let obs = Observation { t: 0, images, proprio: vec![0.5; 8], instruction: "pick up the butter".into() };
        Self { spec, obs }
    }
}

impl Env for Echo {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&mut self, _seed: u64, _o: &ResetOptions) -> Result<(Observation, StepInfo), EnvError> {
        self.obs.t = 0;
        Ok((self.obs.clone(), StepInfo::default()))
    }
    fn step(&mut self, _a: &[f32]) -> Result<Step, EnvError> {
        self.obs.t += 1;
        Ok(Step {
            observation: self.obs.clone(),
            reward: 0.0,
            terminated: false,
            truncated: false,
            info: StepInfo::default(),
        })
    }
}

/// A generalist returning a fixed 177 × 960 prefix and a fixed 50 × 7 chunk.
struct Fixed {
    prefix: PrefixTokens,
    chunk: ActionChunk,
}

impl Generalist for Fixed {
    fn spec(&self) -> GeneralistSpec {
        GeneralistSpec { horizon: 50, action_dim: 7, latent_dim: D }
    }
    fn encode(&mut self, _o: &Observation, out: &mut Encoding) -> Result<(), ControllerError> {
        out.prefix.clone_from(&self.prefix);
        Ok(())
    }
    fn propose(&mut self, _o: &Observation, _e: &Encoding, out: &mut ActionChunk) -> Result<(), ControllerError> {
        out.clone_from(&self.chunk);
        Ok(())
    }
}

#[divan::bench(sample_count = 200)]
fn step_two_128px_frames(bencher: Bencher) {
    let server = serve_env(Box::new(Echo::new()), &ServeOptions::default()).unwrap();
    let mut env = RemoteEnv::connect(ClientConfig::env(&server.addr().to_string())).unwrap();
    env.reset(0, &ResetOptions::default()).unwrap();
    let a = [0.0f32; 7];
    bencher.bench_local(|| env.step(&a).unwrap());
}

fn generalist() -> (routerlt_bridge::ServerHandle, RemoteGeneralist, Observation) {
    let g = Fixed {
        prefix: PrefixTokens { len: L, dim: D, data: (0..L * D).map(|i| (i % 97) as f32 * 0.01).collect() },
        chunk: ActionChunk::new(7, vec![0.1; 50 * 7]).unwrap(),
    };
    let echo = Echo::new();
    let spec = pb::GeneralistSpec {
        name: "fixed".into(),
        horizon: 50,
        action_dim: 7,
        prefix_dim: D as u32,
        max_prefix_len: 256,
        cameras: echo
            .spec
            .cameras
            .iter()
            .map(|c| pb::CameraSpec { name: c.name.clone(), width: SIDE, height: SIDE })
            .collect(),
        state_dim: 8,
    };
    let server = serve_generalist(Box::new(g), spec, &ServeOptions::default()).unwrap();
    let client = RemoteGeneralist::connect(
        ClientConfig::generalist(&server.addr().to_string()),
        Box::new(MeanPool { dim: D }),
    )
    .unwrap();
    (server, client, echo.obs)
}

/// Encode: observation (two frames) up, 177 × 960 prefix down, mean-pooled locally.
#[divan::bench(sample_count = 200)]
fn encode_prefix_177x960(bencher: Bencher) {
    let (_server, mut g, obs) = generalist();
    let mut enc = Encoding::default();
    bencher.bench_local(|| g.encode(&obs, &mut enc).unwrap());
}

/// Propose after an Encode of the same observation (the refill path): observation up, 50 × 7 chunk down.
#[divan::bench(sample_count = 200)]
fn propose_chunk_50x7(bencher: Bencher) {
    let (_server, mut g, obs) = generalist();
    let mut enc = Encoding::default();
    let mut chunk = ActionChunk::empty(7);
    g.encode(&obs, &mut enc).unwrap();
    bencher.bench_local(|| g.propose(&obs, &enc, &mut chunk).unwrap());
}
