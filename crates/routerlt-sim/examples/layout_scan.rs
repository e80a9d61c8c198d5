//! Scripted-expert success per pick-place task on candidate nominal layouts: how `TASK_LAYOUTS` was chosen.
//!
//! `cargo run --release -p routerlt-sim --example layout_scan -- [episodes] [max_layout]` prints, per task, the
//! first layout seed on which the expert succeeds in ≥ 90 % of `episodes` perturbed init states.
use routerlt_core::ResetOptions;
use routerlt_sim::pick_place::ITEMS;
use routerlt_sim::{SimConfig, make_env};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let episodes: u64 = args.get(1).map(|s| s.parse()).transpose()?.unwrap_or(20);
    let max_layout: u64 = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(200);
    let cfg = SimConfig { expert_noise: 0.03, render: false, ..SimConfig::default() };
    let mut env = make_env("pick-place", &cfg)?;
    let mut chosen = Vec::new();
    for item in ITEMS.iter() {
        let mut found = None;
        for layout in 0..max_layout {
            let mut opts = ResetOptions { task: Some(item.name.into()), ..Default::default() };
            opts.extra.insert("layout_seed".into(), layout.to_string());
            let mut ok = 0;
            for seed in 0..episodes {
                env.reset(seed, &opts)?;
                loop {
                    let a = env.expert_action();
                    let st = env.step(&a)?;
                    ok += u64::from(st.info.stages.success);
                    if st.terminated || st.truncated {
                        break;
                    }
                }
            }
            if ok * 10 >= 9 * episodes {
                println!("{:20} layout {layout}: expert {ok}/{episodes}", item.name);
                found = Some(layout);
                break;
            }
        }
        chosen.push(found.map_or("none".to_string(), |l| l.to_string()));
    }
    println!("TASK_LAYOUTS = [{}]", chosen.join(", "));
    Ok(())
}
