//! Per-step overhead of `Runtime::step` with trivial controllers: stabilizer + window + queue only.
//!
//! `cargo bench -p routerlt-core --bench runtime_step`

use routerlt_core::*;

fn main() {
    divan::main();
}

struct Trivial {
    chunk: Vec<f32>,
}

impl Generalist for Trivial {
    fn spec(&self) -> GeneralistSpec {
        GeneralistSpec { horizon: 50, action_dim: 7, latent_dim: 64 }
    }
    fn encode(&mut self, obs: &Observation, out: &mut Encoding) -> Result<(), ControllerError> {
        out.z.resize(64, 0.0);
        out.z[0] = obs.t as f32;
        Ok(())
    }
    fn propose(&mut self, _o: &Observation, _e: &Encoding, out: &mut ActionChunk) -> Result<(), ControllerError> {
        if out.len() != 50 {
            *out = ActionChunk::new(7, self.chunk.clone()).unwrap();
        }
        Ok(())
    }
}

struct TrivialSpecialist;

impl Specialist for TrivialSpecialist {
    fn chunk_len(&self) -> usize {
        5
    }
    fn act(
        &mut self,
        _z: &[f32],
        _q: &[f32],
        r: &ActionChunk,
        out: &mut ActionChunk,
    ) -> Result<(), ControllerError> {
        out.set_rows(r.as_slice());
        Ok(())
    }
}

/// Alternates ownership every 37 decisions so clears, refills of both kinds and holds are all exercised.
struct Toggle;

impl PhaseSelector for Toggle {
    fn num_controllers(&self) -> usize {
        2
    }
    fn posterior(&mut self, input: &SelectorInput<'_>, out: &mut [f32]) {
        let t = input.window[input.window.len() - 64] as u64;
        let p = if (t / 37) % 2 == 1 { 0.9 } else { 0.1 };
        out[0] = 1.0 - p;
        out[1] = p;
    }
}

#[divan::bench(args = [1, 5])]
fn runtime_step(bencher: divan::Bencher, delta_r: usize) {
    let cfg = RuntimeConfig {
        delta_r,
        c_vla: 10,
        c_spec: 5,
        window: 2,
        stride: 10,
        latent_dim: 64,
        eta: StabilizerParams { tau_enter: 0.5, tau_exit: 0.5, d_enter: 2, d_exit: 2, d_occ: 3 },
        num_specialists: 1,
        action_low: vec![-1.0; 7],
        action_high: vec![1.0; 7],
        hold_action: None,
    };
    let mut rt = Runtime::new(cfg).unwrap();
    let mut g = Trivial { chunk: vec![0.1; 50 * 7] };
    let mut s = TrivialSpecialist;
    let mut sel = Toggle;
    let mut obs = Observation::default();
    bencher.bench_local(|| {
        let mut specs: [&mut dyn Specialist; 1] = [&mut s];
        let mut ctl = Controllers { generalist: &mut g, specialists: &mut specs, selector: &mut sel };
        obs.t = rt.t();
        let out = rt.step(&mut ctl, divan::black_box(&obs), None).unwrap();
        if rt.t() >= 300 {
            rt.reset();
        }
        divan::black_box(out);
    });
}
