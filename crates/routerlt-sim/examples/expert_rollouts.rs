//! Roll out the scripted expert on an env over many seeds and print success and stage rates.
//! `cargo run --release -p routerlt-sim --example expert_rollouts -- pick-place 100 [noise] [protocol]`

use routerlt_core::ResetOptions;
use routerlt_sim::{SimConfig, make_env};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let task = args.get(1).map(String::as_str).unwrap_or("pick-place");
    let n: u64 = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(20);
    let noise: f32 = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(0.0);
    let protocol = args.get(4).cloned();
    let verbose = std::env::var("VERBOSE").is_ok();
    let cfg = SimConfig { expert_noise: noise, render: false, ..Default::default() };
    let mut env = make_env(task, &cfg)?;
    let (mut succ, mut picked, mut steps) = (0, 0, 0u64);
    let t0 = std::time::Instant::now();
    for seed in 0..n {
        let opts = ResetOptions { protocol: protocol.clone(), ..Default::default() };
        env.reset(seed, &opts)?;
        let mut any_pick = false;
        let ok;
        let mut phases = Vec::new();
        loop {
            let a = env.expert_action();
            let s = env.step(&a)?;
            steps += 1;
            any_pick |= s.info.stages.picked;
            if let Some(p) = s.info.privileged_phase
                && phases.last() != Some(&p)
            {
                phases.push(p);
            }
            if s.terminated || s.truncated {
                ok = s.info.stages.success;
                if verbose {
                    println!(
                        "seed {seed}: success {ok} t {} phases {phases:?} proprio {:?}",
                        s.observation.t, s.observation.proprio
                    );
                }
                break;
            }
        }
        succ += ok as u32;
        picked += any_pick as u32;
    }
    let dt = t0.elapsed().as_secs_f64();
    println!("{task}: success {succ}/{n}, picked {picked}/{n}, {steps} steps, {:.0} steps/s", steps as f64 / dt);
    Ok(())
}
