//! Phase-entry states that a generalist's own rollouts produce, for isolated evaluations.
//!
//! An isolated evaluation starts every controller from a standardized phase-entry state with the router
//! bypassed (paper Fig. 6). An entry the scripted expert produces (its pre-grasp pose ± a few mm) is one the
//! generalist nearly always solves, so it measures nothing; the failures come from the states the generalist
//! itself hands over. So the entries are measured: VLA@10 runs on training-entry reset seeds
//! ([`ENTRY_SEED_BASE`] + i, disjoint from online, validation and held-out seeds), and at the first step of the
//! phase the TCP's offset from its target item is recorded (`info.state`: item xyz, yaw, TCP xyz, yaw). Held-out
//! isolated episode j then starts at offset j (mod the count) from its own item, the same list for every
//! controller (`routerlt eval --entry-state pickup --entry-offsets FILE`).

use super::components::{PICK_PLACE_EVAL_ITEMS, Protocol, build};
use super::method::Method;
use anyhow::Context;
use routerlt_core::{Controllers, ResetOptions, Runtime, Specialist, run_episode};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// First reset seed of the episodes whose phase entries are recorded.
pub const ENTRY_SEED_BASE: u64 = 600_000_000_000;

/// Recorded phase entries (`RUN/entries-<phase>.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EntryStates {
    /// The controller whose rollouts produced them (`vla@10`).
    pub source: String,
    /// Embedded task.
    pub task: String,
    /// The phase entered.
    pub phase: String,
    /// Reset seeds `first_seed .. first_seed + episodes` were run.
    pub first_seed: u64,
    /// Episodes run.
    pub episodes: u32,
    /// TCP − target item at the first step of the phase, in the item's frame (x, y along the item's axes, z up,
    /// metres) and the yaw difference in radians (wrapped to (−π/2, π/2]: a parallel gripper grasps the same at
    /// yaw and yaw + π), one per episode that entered it.
    pub offsets: Vec<[f32; 4]>,
    /// The target item of each offset (an offset measured on a tall item would put the TCP into a short one).
    pub items: Vec<String>,
}

impl EntryStates {
    /// Read and check a file written by [`collect`].
    pub fn read(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let e: Self = serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        if e.items.len() != e.offsets.len() {
            anyhow::bail!("{}: {} items for {} offsets", path.display(), e.items.len(), e.offsets.len());
        }
        if e.offsets.is_empty() {
            anyhow::bail!("{}: no entry offsets (the source never entered {})", path.display(), e.phase);
        }
        if let Some(o) = e.offsets.iter().find(|o| {
            o[..3].iter().any(|v| !v.is_finite() || v.abs() > 0.1) || !o[3].is_finite() || o[3].abs() > 1.6
        }) {
            anyhow::bail!("{}: offset {o:?} is not finite, exceeds 10 cm or π/2", path.display());
        }
        Ok(e)
    }

    /// Reset options of isolated episode `j`: `base` with the entry state and an offset recorded on `base`'s item
    /// (the (j / 3)-th of them, cyclically, as held-out episodes cycle the three items; any item's when none was
    /// recorded on it).
    pub fn apply(&self, j: usize, base: &mut ResetOptions) {
        let same: Vec<usize> =
            (0..self.offsets.len()).filter(|&i| base.task.as_ref() == Some(&self.items[i])).collect();
        let o = if same.is_empty() {
            self.offsets[j % self.offsets.len()]
        } else {
            self.offsets[same[(j / PICK_PLACE_EVAL_ITEMS.len()) % same.len()]]
        };
        base.entry_state = Some(self.phase.clone());
        base.extra
            .insert(routerlt_sim::pick_place::ENTRY_OFFSET.into(), format!("{},{},{},{}", o[0], o[1], o[2], o[3]));
    }
}

/// Run VLA@10 of `run` on `episodes` entry seeds of `task` and record where it enters `phase`.
pub fn collect(run: &Path, task: &str, phase: &str, episodes: u32, image_size: u32) -> anyhow::Result<EntryStates> {
    if task != "pick-place" {
        anyhow::bail!("recorded entry offsets are implemented for pick-place, not {task}");
    }
    let mut env = routerlt_sim::make_env(task, &routerlt_sim::SimConfig { image_size, ..Default::default() })?;
    let spec = env.spec().clone();
    let k = spec.phase_index(phase).with_context(|| format!("{task} has no phase {phase:?}"))?;
    let proto = Protocol::for_task(task, spec.control_hz);
    let method = Method::Vla(10);
    let (mut comps, cfg) = build(method, run, task, &spec, &proto)?;
    let mut rt = Runtime::new(cfg)?;
    let mut offsets = Vec::new();
    let mut items = Vec::new();
    for i in 0..episodes {
        let opts = ResetOptions {
            task: Some(PICK_PLACE_EVAL_ITEMS[i as usize % PICK_PLACE_EVAL_ITEMS.len()].to_string()),
            ..ResetOptions::default()
        };
        let mut specs: Vec<&mut dyn Specialist> = comps.specialists.iter_mut().map(|b| b.as_mut() as _).collect();
        let mut ctl = Controllers {
            generalist: comps.generalist.as_mut(),
            specialists: &mut specs,
            selector: comps.selector.as_mut(),
        };
        let mut entry = None;
        run_episode(env.as_mut(), &mut rt, &mut ctl, ENTRY_SEED_BASE + u64::from(i), &opts, &mut |ctx| {
            if ctx.info.privileged_phase == Some(k)
                && let Some(s) = &ctx.info.state
                && s.len() >= 8
            {
                let half = std::f64::consts::FRAC_PI_2;
                let dyaw = (s[7] - s[3] + half).rem_euclid(std::f64::consts::PI) - half;
                // Into the item's frame: rotate the world offset by −item yaw.
                let (dx, dy) = (s[4] - s[0], s[5] - s[1]);
                let (sin, cos) = s[3].sin_cos();
                let (x, y) = (cos * dx + sin * dy, -sin * dx + cos * dy);
                entry = Some([x as f32, y as f32, (s[6] - s[2]) as f32, dyaw as f32]);
                return false;
            }
            true
        })?;
        if let Some(e) = entry {
            offsets.push(e);
            items.push(opts.task.clone().unwrap_or_default());
        }
    }
    Ok(EntryStates {
        source: method.to_string(),
        task: task.into(),
        phase: phase.into(),
        first_seed: ENTRY_SEED_BASE,
        episodes,
        offsets,
        items,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entries_cycle_over_episodes_and_bad_files_are_named() {
        let e = EntryStates {
            source: "vla@10".into(),
            task: "pick-place".into(),
            phase: "pickup".into(),
            first_seed: ENTRY_SEED_BASE,
            episodes: 3,
            offsets: vec![[0.01, 0.0, 0.02, 0.1], [-0.02, 0.005, 0.03, -0.2], [0.0, 0.01, 0.04, 0.0]],
            items: vec!["butter".into(), "tomato sauce".into(), "butter".into()],
        };
        let key = routerlt_sim::pick_place::ENTRY_OFFSET;
        // Episodes take offsets recorded on their own item: butter's are 0 and 2.
        let butter = |j| {
            let mut o = ResetOptions { task: Some("butter".into()), ..ResetOptions::default() };
            e.apply(j, &mut o);
            assert_eq!(o.entry_state.as_deref(), Some("pickup"));
            o.extra[key].clone()
        };
        assert_eq!(butter(1), "0.01,0,0.02,0.1");
        assert_eq!(butter(4), "0,0.01,0.04,0");
        let mut o = ResetOptions { task: Some("tomato sauce".into()), ..ResetOptions::default() };
        e.apply(0, &mut o);
        assert_eq!(o.extra[key], "-0.02,0.005,0.03,-0.2");
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("entries-pickup.json");
        std::fs::write(&p, serde_json::to_string(&e).unwrap()).unwrap();
        assert_eq!(EntryStates::read(&p).unwrap(), e);
        let mut bad = e.clone();
        bad.offsets[1][2] = 0.5;
        std::fs::write(&p, serde_json::to_string(&bad).unwrap()).unwrap();
        assert!(EntryStates::read(&p).unwrap_err().to_string().contains("entries-pickup.json"));
    }
}
