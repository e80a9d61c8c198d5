//! Phase-entry states that a generalist's own rollouts produce, for isolated evaluations.
//!
//! An isolated evaluation starts every controller from a standardized phase-entry state with the router
//! bypassed (paper Fig. 6). An entry the scripted expert produces (its pre-grasp pose ± a few mm) is one the
//! generalist nearly always solves, so it measures nothing; the failures come from the states the generalist
//! itself hands over. So the entries are measured: VLA@10 runs on training-entry reset seeds
//! ([`ENTRY_SEED_BASE`] + i, disjoint from online, validation and held-out seeds), and at the first step of the
//! phase `collect` records the episode's reset seed and options, the step T of that first observation, and the
//! TCP's offset from its target item (`info.state`: item xyz, yaw, TCP xyz, yaw; on cable-insertion the connector is
//! the item).
//!
//! Two ways to start isolated episode j from that list (`routerlt eval --entry-state pickup --entry-offsets FILE
//! [--entry-mode replay|offset]`), the same list for every controller:
//!
//! - **replay** (the default): [`ReplayEnv`] resets the embedded env with entry j's seed and options, runs the
//!   source controller (the run's own VLA@10) for exactly T steps and hands the live state over — TCP velocity,
//!   finger opening, contacts and item pose as the generalist left them. Everything is bitwise deterministic per
//!   seed, so the replay reproduces the recorded entry exactly; the handover checks that it does (phase entered
//!   at T and not before, the recorded offset bit for bit) and refuses a file recorded with another generalist,
//!   camera size or benchmark revision. The evaluated runtime starts fresh at the handover (empty queue, its own
//!   t = 0; the oracle routes to π₁ at its first decision), and gets [`MAX_STEPS`] steps from there, as from a
//!   teleported entry: the prefix does not count against its horizon. Episodes run on the entry seeds' scenes.
//! - **offset** (pick-place only): held-out episode j (seed 10¹² + j) starts with the arm at rest at offset j (mod the count, from
//!   its own item) and its yaw, fingers open (`routerlt_sim::pick_place::ENTRY_OFFSET`). Files recorded before
//!   replayable entries (no `seeds`, `steps`, `reset_options`) still load for this mode; replay refuses them,
//!   naming the file and the missing field.
//!
//! In both modes the episode is scored as every isolated pickup is: picked at any step within its horizon, the
//! episode ending early on task success or a fallen item.

use super::components::{HELD_OUT_SEED_BASE, PICK_PLACE_EVAL_ITEMS, Protocol, build};
use super::evaluate::Components;
use super::method::Method;
use anyhow::Context;
use routerlt_core::{
    Env, EnvError, EnvSpec, Observation, ResetOptions, RolloutError, Runtime, RuntimeConfig, StepInfo,
};
use routerlt_sim::manip::TIME_LIMIT;
use routerlt_sim::pick_place::MAX_STEPS;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// First reset seed of the episodes whose phase entries are recorded.
pub const ENTRY_SEED_BASE: u64 = 600_000_000_000;

/// How an isolated episode is started from a recorded entry (`routerlt eval --entry-mode`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum EntryMode {
    /// Replay the source's rollout on the entry's seed up to its entry step and hand the live state over.
    #[default]
    Replay,
    /// Teleport the resting arm to the recorded TCP offset and yaw on a held-out scene, fingers open.
    Offset,
}

impl EntryMode {
    /// The name in `report.json` (`entry_mode`) and on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Replay => "replay",
            Self::Offset => "offset",
        }
    }
}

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
    /// Reset seed of each entry's episode (replay). Empty in files recorded before replayable entries.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub seeds: Vec<u64>,
    /// T of each entry: the env steps the source executed before the first observation of the phase, so
    /// replaying T steps hands over o_T, the entry observation.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub steps: Vec<u32>,
    /// Reset options of each entry's episode (the item; never an entry state).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub reset_options: Vec<ResetOptions>,
    /// Camera size the source ran at: its observations, hence its actions, depend on it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_size: Option<u32>,
}

impl EntryStates {
    /// Read and check a file written by [`collect`].
    pub fn read(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let e: Self = serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        e.check().map_err(|m| anyhow::anyhow!("{}: {m}", path.display()))?;
        Ok(e)
    }

    fn check(&self) -> Result<(), String> {
        let n = self.offsets.len();
        if self.items.len() != n {
            return Err(format!("{} items for {n} offsets", self.items.len()));
        }
        if n == 0 {
            return Err(format!("no entry offsets (the source never entered {})", self.phase));
        }
        if let Some(o) = self.offsets.iter().find(|o| {
            o[..3].iter().any(|v| !v.is_finite() || v.abs() > 0.1) || !o[3].is_finite() || o[3].abs() > 1.6
        }) {
            return Err(format!("offset {o:?} is not finite, exceeds 10 cm or π/2"));
        }
        let replay =
            [("seeds", self.seeds.len()), ("steps", self.steps.len()), ("reset_options", self.reset_options.len())];
        if replay.iter().any(|&(_, len)| len > 0) {
            if let Some((field, len)) = replay.iter().find(|&&(_, len)| len != n) {
                return Err(format!("`{field}` has {len} entries for {n} offsets"));
            }
            let range = ENTRY_SEED_BASE..HELD_OUT_SEED_BASE;
            if let Some(s) = self.seeds.iter().find(|s| !range.contains(s)) {
                return Err(format!(
                    "`seeds`: {s} is outside the entry seeds [{}, {}); replaying it would evaluate on validation or \
                     held-out scenes",
                    range.start, range.end
                ));
            }
            let mut sorted = self.seeds.clone();
            sorted.sort_unstable();
            if let Some(w) = sorted.windows(2).find(|w| w[0] == w[1]) {
                return Err(format!("`seeds`: {} appears twice", w[0]));
            }
            if let Some(t) = self.steps.iter().find(|&&t| t >= MAX_STEPS) {
                return Err(format!("`steps`: {t} is not below the {MAX_STEPS}-step horizon"));
            }
            if let Some((j, o)) = self.reset_options.iter().enumerate().find(|(_, o)| o.entry_state.is_some()) {
                return Err(format!(
                    "`reset_options[{j}]`: entry_state {:?}; a replayed entry starts from a full reset",
                    o.entry_state
                ));
            }
        }
        Ok(())
    }

    /// Whether the file holds what a replay needs (files recorded before replayable entries do not).
    pub fn is_replayable(&self) -> bool {
        !self.seeds.is_empty()
    }

    /// The first `n` replayed isolated episodes: entry j's reset seed and options, in recording order. `path` names
    /// the file in the errors.
    pub fn replay_episodes(&self, path: &Path, n: usize) -> anyhow::Result<Vec<(u64, ResetOptions)>> {
        if !self.is_replayable() {
            anyhow::bail!(
                "{}: no `seeds`, `steps` or `reset_options` per entry (recorded before replayable entries): \
                 re-record it with `routerlt collect entries`, or start from the recorded offsets with \
                 --entry-mode offset",
                path.display()
            );
        }
        if n > self.seeds.len() {
            anyhow::bail!(
                "{}: {} replayable entries, {n} episodes asked; pass --episodes {} or record more entries",
                path.display(),
                self.seeds.len(),
                self.seeds.len()
            );
        }
        Ok(self.seeds.iter().zip(&self.reset_options).take(n).map(|(&s, o)| (s, o.clone())).collect())
    }

    /// Reset options of offset-mode isolated episode `j`: `base` with the entry state and an offset recorded on
    /// `base`'s item (the (j / 3)-th of them, cyclically, as held-out episodes cycle the three items; any item's
    /// when none was recorded on it).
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

/// TCP − target item from pick-place's `info.state` (item xyz, yaw, TCP xyz, yaw), in the item's frame, with the
/// yaw difference wrapped to (−π/2, π/2]; `None` when the state is too short.
pub fn item_frame_offset(s: &[f64]) -> Option<[f32; 4]> {
    if s.len() < 8 {
        return None;
    }
    let half = std::f64::consts::FRAC_PI_2;
    let dyaw = (s[7] - s[3] + half).rem_euclid(std::f64::consts::PI) - half;
    // Into the item's frame: rotate the world offset by −item yaw.
    let (dx, dy) = (s[4] - s[0], s[5] - s[1]);
    let (sin, cos) = s[3].sin_cos();
    let (x, y) = (cos * dx + sin * dy, -sin * dx + cos * dy);
    Some([x as f32, y as f32, (s[6] - s[2]) as f32, dyaw as f32])
}

/// Run VLA@10 of `run` on up to `episodes` entry seeds of `task` (under reset option `protocol`, when given) and
/// record where it enters `phase`, stopping early once `want` entries are recorded (a phase the generalist reaches
/// in half its episodes, as cable's insertion, still gets its 60 entry states).
#[allow(clippy::too_many_arguments)]
pub fn collect(
    run: &Path,
    task: routerlt_sim::Task,
    phase: &str,
    episodes: u32,
    want: Option<u32>,
    image_size: u32,
    protocol: Option<&str>,
) -> anyhow::Result<EntryStates> {
    if !task.is_manipulation() {
        anyhow::bail!(
            "phase entries are recorded on the manipulation tasks (pick-place, cable-insertion), not {task}"
        );
    }
    let mut env = task.make_env(&routerlt_sim::SimConfig { image_size, ..Default::default() })?;
    let spec = env.spec().clone();
    let proto = Protocol::for_task(task, spec.control_hz);
    let method = Method::Vla(10);
    let (mut comps, cfg) = build(method, run, task, &spec, &proto, &routerlt_learn::default_device())?;
    let eps: Vec<(u64, ResetOptions)> = (0..episodes)
        .map(|i| {
            // Pick-place cycles the evaluated items as held-out episodes do; cable has one task.
            let item = PICK_PLACE_EVAL_ITEMS[i as usize % PICK_PLACE_EVAL_ITEMS.len()];
            let o = ResetOptions {
                task: (task == routerlt_sim::Task::PickPlace).then(|| item.to_string()),
                protocol: protocol.map(String::from),
                ..ResetOptions::default()
            };
            (ENTRY_SEED_BASE + u64::from(i), o)
        })
        .collect();
    let mut e = record(env.as_mut(), &mut comps, cfg, phase, &eps, want.map(|n| n as usize))?;
    e.source = method.to_string();
    e.image_size = Some(image_size);
    Ok(e)
}

/// Run `comps` under `cfg` on the `(seed, options)` episodes of `env` and record, for each that enters `phase`,
/// the entry's seed, options, step and TCP offset, stopping after the episode that records the `want`-th entry
/// (`episodes` of the result counts the episodes run; its `source` and `image_size` are left for the caller).
pub fn record(
    env: &mut dyn Env,
    comps: &mut Components,
    cfg: RuntimeConfig,
    phase: &str,
    episodes: &[(u64, ResetOptions)],
    want: Option<usize>,
) -> anyhow::Result<EntryStates> {
    let spec = env.spec().clone();
    let k = spec.phase_index(phase).with_context(|| format!("{} has no phase {phase:?}", spec.name))?;
    let mut rt = Runtime::new(cfg)?;
    let mut e = EntryStates {
        source: String::new(),
        task: spec.name.clone(),
        phase: phase.into(),
        first_seed: episodes.first().map_or(ENTRY_SEED_BASE, |x| x.0),
        episodes: episodes.len() as u32,
        offsets: Vec::new(),
        items: Vec::new(),
        seeds: Vec::new(),
        steps: Vec::new(),
        reset_options: Vec::new(),
        image_size: None,
    };
    for (run, (seed, opts)) in episodes.iter().enumerate() {
        if want.is_some_and(|n| e.offsets.len() >= n) {
            e.episodes = run as u32;
            break;
        }
        let mut t = 0u32;
        let mut entry = None;
        comps.run_episode(env, &mut rt, *seed, opts, &mut |ctx| {
            // ctx.info is o_t's: t env steps ran before it.
            if ctx.info.privileged_phase == Some(k)
                && let Some(o) = ctx.info.state.as_deref().and_then(item_frame_offset)
            {
                entry = Some((o, t));
                return false;
            }
            t += 1;
            true
        })?;
        if let Some((o, t)) = entry {
            e.offsets.push(o);
            e.items.push(opts.task.clone().unwrap_or_default());
            e.seeds.push(*seed);
            e.steps.push(t);
            e.reset_options.push(opts.clone());
        }
    }
    Ok(e)
}

/// An env whose `reset` replays a source controller (the run's VLA@10) on a recorded entry's seed up to its
/// entry step and returns the live state there: the handover of a replayed isolated episode (module docs).
///
/// Only seeds of the entry file can be reset. The source runs through its own runtime and components, so the
/// evaluated method's runtime, queue and controllers start fresh at the handover.
pub struct ReplayEnv {
    inner: Box<dyn Env>,
    source: Components,
    rt: Runtime,
    source_name: String,
    phase: u32,
    phase_name: String,
    /// Entry seed → (T, recorded offset).
    by_seed: BTreeMap<u64, (u32, [f32; 4])>,
    file: String,
}

impl ReplayEnv {
    /// Wrap `inner` (the embedded env the entries were recorded on); `source` and `cfg` are the components and
    /// runtime of `entries.source` on the same run. `file` names the entries in errors.
    pub fn new(
        inner: Box<dyn Env>,
        source: Components,
        cfg: RuntimeConfig,
        entries: &EntryStates,
        file: &Path,
    ) -> anyhow::Result<Self> {
        if !entries.is_replayable() {
            entries.replay_episodes(file, 0)?;
        }
        let phase = inner.spec().phase_index(&entries.phase).with_context(|| {
            format!("{}: {} has no phase {:?}", file.display(), inner.spec().name, entries.phase)
        })?;
        let by_seed = entries
            .seeds
            .iter()
            .zip(entries.steps.iter().zip(&entries.offsets))
            .map(|(&s, (&t, &o))| (s, (t, o)))
            .collect();
        Ok(Self {
            inner,
            source,
            rt: Runtime::new(cfg)?,
            source_name: entries.source.clone(),
            phase,
            phase_name: entries.phase.clone(),
            by_seed,
            file: file.display().to_string(),
        })
    }

    fn diverged(&self, seed: u64, what: String) -> EnvError {
        EnvError::Backend(format!(
            "{}: replaying entry seed {seed}, {what}: the entries were recorded with another generalist, camera size \
             or benchmark revision; re-record them with `routerlt collect entries` on this run",
            self.file
        ))
    }
}

impl Env for ReplayEnv {
    fn spec(&self) -> &EnvSpec {
        self.inner.spec()
    }

    fn reset(&mut self, seed: u64, options: &ResetOptions) -> Result<(Observation, StepInfo), EnvError> {
        let Some(&(steps, recorded)) = self.by_seed.get(&seed) else {
            return Err(EnvError::BadOption(format!("{}: no entry was recorded on reset seed {seed}", self.file)));
        };
        if options.entry_state.is_some() {
            return Err(EnvError::BadOption(format!(
                "entry_state {:?} with a replayed entry of {}: the replay hands over the live state itself",
                options.entry_state, self.file
            )));
        }
        // The same horizon after the handover as from a teleported entry; the prefix never reaches it.
        let mut opts = options.clone();
        opts.extra.insert(TIME_LIMIT.into(), (steps + self.inner.spec().max_steps).to_string());
        let phase = self.phase;
        let (mut t, mut early, mut handover) = (0u32, None, None);
        if steps == 0 {
            handover = Some(self.inner.reset(seed, &opts)?);
        } else {
            self.source
                .run_episode(self.inner.as_mut(), &mut self.rt, seed, &opts, &mut |ctx| {
                    if ctx.info.privileged_phase == Some(phase) {
                        early = Some(t);
                        return false;
                    }
                    t += 1;
                    if t == steps {
                        if !(ctx.step.terminated || ctx.step.truncated) {
                            handover = Some((ctx.step.observation.clone(), ctx.step.info.clone()));
                        }
                        return false;
                    }
                    true
                })
                .map_err(|e| match e {
                    RolloutError::Env(e) => e,
                    RolloutError::Runtime(e) => {
                        EnvError::Backend(format!("replaying entry seed {seed}: runtime: {e}"))
                    }
                })?;
        }
        if let Some(at) = early {
            return Err(self.diverged(
                seed,
                format!(
                    "{} entered {} at step {at}, before the recorded step {steps}",
                    self.source_name, self.phase_name
                ),
            ));
        }
        let Some((obs, info)) = handover else {
            return Err(self.diverged(seed, format!("the episode ended after {t} of the recorded {steps} steps")));
        };
        if info.privileged_phase != Some(phase) {
            return Err(self.diverged(
                seed,
                format!("step {steps} is in phase {:?}, not {}", info.privileged_phase, self.phase_name),
            ));
        }
        let replayed = info.state.as_deref().and_then(item_frame_offset);
        if replayed.map(|o| o.map(f32::to_bits)) != Some(recorded.map(f32::to_bits)) {
            return Err(self.diverged(seed, format!("the entry offset is {replayed:?}, recorded {recorded:?}")));
        }
        Ok((obs, info))
    }

    fn step(&mut self, action: &[f32]) -> Result<routerlt_core::Step, EnvError> {
        self.inner.step(action)
    }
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
            seeds: vec![],
            steps: vec![],
            reset_options: vec![],
            image_size: None,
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

    use crate::pipeline::evaluate::{Components, evaluate};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use routerlt_core::{
        ActionChunk, ConstantSelector, ControllerError, ControllerId, Encoding, Generalist, GeneralistSpec,
        PrefixTokens, ReferenceSpecialist, StabilizerParams, Step,
    };

    /// A generalist that proposes seeded random chunks, reseeded per episode as the trait asks.
    struct Wander(ChaCha8Rng);

    impl Generalist for Wander {
        fn spec(&self) -> GeneralistSpec {
            GeneralistSpec { horizon: 10, action_dim: 7, latent_dim: 2 }
        }
        fn reset(&mut self, seed: u64) {
            self.0 = ChaCha8Rng::seed_from_u64(seed);
        }
        fn encode(&mut self, _o: &Observation, out: &mut Encoding) -> Result<(), ControllerError> {
            out.prefix = PrefixTokens { len: 1, dim: 2, data: vec![0.0; 2] };
            out.z = vec![0.0, 0.0];
            Ok(())
        }
        fn propose(
            &mut self,
            _o: &Observation,
            _e: &Encoding,
            out: &mut ActionChunk,
        ) -> Result<(), ControllerError> {
            let mut data: Vec<f32> = (0..10 * 7).map(|_| self.0.random_range(-1.0..1.0)).collect();
            for row in data.chunks_mut(7) {
                row[6] = if row[6] > 0.0 { 1.0 } else { -1.0 };
            }
            *out = ActionChunk::new(7, data).expect("10 rows of 7");
            Ok(())
        }
    }

    /// Pick-place whose privileged phase reads "pickup" from step `at` on: a phase entry at a known step for a
    /// generalist that never reaches the item. Everything else is the real env, state and images included.
    struct PickupAt {
        inner: Box<dyn Env>,
        at: u64,
        t: u64,
    }

    impl PickupAt {
        fn new(at: u64) -> Self {
            Self::on("pick-place", at)
        }
        /// The same on another embedded task whose phase 1 is its pickup.
        fn on(task: &str, at: u64) -> Self {
            let sim = routerlt_sim::SimConfig { image_size: 16, ..Default::default() };
            Self { inner: routerlt_sim::make_env(task, &sim).unwrap(), at, t: 0 }
        }
        fn relabel(&self, info: &mut StepInfo) {
            info.privileged_phase = Some(u32::from(self.t >= self.at));
        }
    }

    impl Env for PickupAt {
        fn spec(&self) -> &EnvSpec {
            self.inner.spec()
        }
        fn reset(&mut self, seed: u64, options: &ResetOptions) -> Result<(Observation, StepInfo), EnvError> {
            let (o, mut info) = self.inner.reset(seed, options)?;
            self.t = 0;
            self.relabel(&mut info);
            Ok((o, info))
        }
        fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
            let mut s = self.inner.step(action)?;
            self.t += 1;
            self.relabel(&mut s.info);
            Ok(s)
        }
    }

    fn source() -> (Components, RuntimeConfig) {
        let env = PickupAt::new(0);
        let spec = env.spec();
        let comps = Components {
            generalist: Box::new(Wander(ChaCha8Rng::seed_from_u64(0))),
            specialists: vec![Box::new(ReferenceSpecialist { chunk_len: 5 })],
            selector: Box::new(ConstantSelector { num_controllers: 2, controller: ControllerId::GENERALIST }),
            privileged_pose: None,
        };
        let cfg = RuntimeConfig {
            delta_r: 1,
            c_vla: 10,
            c_spec: 5,
            window: 2,
            stride: 10,
            latent_dim: 2,
            eta: StabilizerParams { tau_enter: 0.5, tau_exit: 0.5, d_enter: 1, d_exit: 1, d_occ: 0 },
            num_specialists: 1,
            action_low: spec.action_low.clone(),
            action_high: spec.action_high.clone(),
            hold_action: None,
        };
        (comps, cfg)
    }

    /// Entries of the source on `PickupAt(at)` for two butter episodes.
    fn recorded(at: u64) -> EntryStates {
        let (mut comps, cfg) = source();
        let opts = ResetOptions { task: Some("butter".into()), ..ResetOptions::default() };
        let eps = vec![(ENTRY_SEED_BASE + 4, opts.clone()), (ENTRY_SEED_BASE + 9, opts)];
        let mut e = record(&mut PickupAt::new(at), &mut comps, cfg, "pickup", &eps, None).unwrap();
        e.source = "vla@10".into();
        e.image_size = Some(16);
        e
    }

    fn replay_env(e: &EntryStates, at: u64) -> anyhow::Result<ReplayEnv> {
        let (comps, cfg) = source();
        ReplayEnv::new(Box::new(PickupAt::new(at)), comps, cfg, e, Path::new("RUN/entries-pickup.json"))
    }

    /// The source's straight run on `seed` to step `t`: the env (still running) and o_t.
    fn straight_run(seed: u64, t: u32) -> (PickupAt, Observation, StepInfo) {
        let (mut comps, cfg) = source();
        let mut env = PickupAt::new(u64::from(t));
        let mut rt = Runtime::new(cfg).unwrap();
        let opts = ResetOptions { task: Some("butter".into()), ..ResetOptions::default() };
        let mut last = None;
        let mut n = 0;
        comps
            .run_episode(&mut env, &mut rt, seed, &opts, &mut |ctx| {
                n += 1;
                last = Some((ctx.step.observation.clone(), ctx.step.info.clone()));
                n < t
            })
            .unwrap();
        let (o, i) = last.unwrap();
        (env, o, i)
    }

    #[test]
    fn replaying_to_the_entry_step_hands_over_the_straight_runs_live_state_bitwise() {
        let e = recorded(7);
        assert_eq!(
            (e.seeds.clone(), e.steps.clone()),
            (vec![ENTRY_SEED_BASE + 4, ENTRY_SEED_BASE + 9], vec![7, 7])
        );
        let mut replay = replay_env(&e, 7).unwrap();
        let (mut straight, o_t, info_t) = straight_run(ENTRY_SEED_BASE + 9, 7);
        let (o, info) = replay.reset(ENTRY_SEED_BASE + 9, &e.reset_options[1]).unwrap();
        assert_eq!(o, o_t, "the handover observation (images, proprio, t) is the straight run's o_7");
        assert_eq!(info, info_t);
        assert_eq!(o.t, 7, "the env's clock runs on from the prefix");
        // The live state is handed over, not a pose: the same actions continue both envs identically (a teleported
        // arm at rest would move differently while its fingers and the arm's velocity settle).
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..40 {
            let a: Vec<f32> = (0..7).map(|_| rng.random_range(-1.0..1.0)).collect();
            let (x, y) = (replay.step(&a).unwrap(), straight.step(&a).unwrap());
            assert_eq!(x, y);
        }
        // A second reset replays from scratch: the source's components and runtime keep nothing between resets.
        let (o2, _) = replay.reset(ENTRY_SEED_BASE + 9, &e.reset_options[1]).unwrap();
        assert_eq!(o2, o_t);
    }

    #[test]
    fn recording_stops_once_the_wanted_entries_are_recorded_and_counts_the_episodes_run() {
        let (mut comps, cfg) = source();
        let opts = ResetOptions { task: Some("butter".into()), ..ResetOptions::default() };
        let eps: Vec<_> = (0..3).map(|i| (ENTRY_SEED_BASE + i, opts.clone())).collect();
        let e = record(&mut PickupAt::new(7), &mut comps, cfg.clone(), "pickup", &eps, Some(2)).unwrap();
        assert_eq!((e.seeds.clone(), e.episodes), (vec![ENTRY_SEED_BASE, ENTRY_SEED_BASE + 1], 2));
        let all = record(&mut PickupAt::new(7), &mut comps, cfg, "pickup", &eps, Some(5)).unwrap();
        assert_eq!((all.seeds.len(), all.episodes), (3, 3), "fewer entries than wanted: every episode ran");
    }

    #[test]
    fn cable_entries_are_recorded_against_the_connector_and_replayed_bitwise() {
        let cable = || PickupAt::on("cable-insertion", 6);
        assert_eq!(cable().spec().phase_index("pickup"), Some(1));
        let (mut comps, cfg) = source();
        // Cable has no task variants: its entries carry no item.
        let eps =
            vec![(ENTRY_SEED_BASE + 2, ResetOptions::default()), (ENTRY_SEED_BASE + 5, ResetOptions::default())];
        let mut e = record(&mut cable(), &mut comps, cfg, "pickup", &eps, None).unwrap();
        e.source = "vla@10".into();
        assert_eq!((e.task.as_str(), e.steps.clone()), ("cable-insertion", vec![6, 6]));
        assert_eq!(e.items, ["", ""]);
        let (comps, cfg) = source();
        let mut replay = ReplayEnv::new(Box::new(cable()), comps, cfg, &e, Path::new("f.json")).unwrap();
        let (o, info) = replay.reset(e.seeds[1], &e.reset_options[1]).unwrap();
        assert_eq!(o.t, 6);
        // The handover checked the replayed connector offset bit for bit against the recorded one.
        let offset = info.state.as_deref().and_then(item_frame_offset).unwrap();
        assert_eq!(offset.map(f32::to_bits), e.offsets[1].map(f32::to_bits));
    }

    #[test]
    fn a_replayed_episode_gets_the_full_horizon_after_the_handover() {
        let e = recorded(7);
        let (mut comps, cfg) = source();
        let mut env = replay_env(&e, 7).unwrap();
        let eps = e.replay_episodes(Path::new("f.json"), 2).unwrap();
        let out = evaluate(&mut env, &mut comps, &cfg, &eps, None, &indicatif::ProgressBar::hidden()).unwrap();
        // A wandering arm neither picks nor places: both episodes run to the time limit, MAX_STEPS after T.
        assert!(out.episodes.iter().all(|r| r.steps == u64::from(MAX_STEPS)), "{:?}", out.episodes);
        assert_eq!(out.episodes.iter().map(|r| r.seed).collect::<Vec<_>>(), e.seeds);
    }

    #[test]
    fn a_replay_that_does_not_reproduce_the_recording_is_refused_naming_the_file() {
        let e = recorded(7);
        let opts = e.reset_options[0].clone();
        let seed = e.seeds[0];
        let err = |env: &mut ReplayEnv, seed| match env.reset(seed, &opts) {
            Err(EnvError::Backend(m) | EnvError::BadOption(m)) => m,
            other => panic!("{other:?}"),
        };
        // The env enters the phase earlier than recorded (another generalist would), or later.
        let m = err(&mut replay_env(&e, 5).unwrap(), seed);
        assert!(
            m.contains("RUN/entries-pickup.json") && m.contains("at step 5, before the recorded step 7"),
            "{m}"
        );
        let m = err(&mut replay_env(&e, 9).unwrap(), seed);
        assert!(m.contains("step 7 is in phase Some(0)"), "{m}");
        // The same step but another state.
        let mut moved = e.clone();
        moved.offsets[0][0] += 1e-3;
        let m = err(&mut replay_env(&moved, 7).unwrap(), seed);
        assert!(m.contains("entry offset") && m.contains("re-record"), "{m}");
        // A seed the file does not hold, and a teleporting entry state on top of a replay.
        let m = err(&mut replay_env(&e, 7).unwrap(), 12);
        assert!(m.contains("no entry was recorded on reset seed 12"), "{m}");
        let teleport = ResetOptions { entry_state: Some("pickup".into()), ..opts.clone() };
        assert!(replay_env(&e, 7).unwrap().reset(seed, &teleport).is_err());
    }

    #[test]
    fn recorded_entries_round_trip_and_old_files_load_for_offset_mode_only() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("entries-pickup.json");
        // What `collect` writes for two pickup entries (a wandering arm's entries are too far from the item to be
        // pickup entries, so these are written out).
        let butter = ResetOptions { task: Some("butter".into()), ..ResetOptions::default() };
        let e = EntryStates {
            source: "vla@10".into(),
            task: "pick-place".into(),
            phase: "pickup".into(),
            first_seed: ENTRY_SEED_BASE,
            episodes: 3,
            offsets: vec![[0.002, -0.007, 0.057, 0.107], [-0.001, 0.0, 0.065, -1.48]],
            items: vec!["butter".into(), "butter".into()],
            seeds: vec![ENTRY_SEED_BASE, ENTRY_SEED_BASE + 2],
            steps: vec![13, 18],
            reset_options: vec![butter.clone(), butter],
            image_size: Some(64),
        };
        std::fs::write(&p, serde_json::to_string_pretty(&e).unwrap()).unwrap();
        let back = EntryStates::read(&p).unwrap();
        assert_eq!(back, e);
        assert!(back.is_replayable());
        assert_eq!(
            back.replay_episodes(&p, 2).unwrap(),
            vec![(e.seeds[0], e.reset_options[0].clone()), (e.seeds[1], e.reset_options[1].clone())]
        );
        let m = back.replay_episodes(&p, 3).unwrap_err().to_string();
        assert!(m.contains("2 replayable entries, 3 episodes asked") && m.contains("--episodes 2"), "{m}");
        // A file recorded before replayable entries: no seeds, steps, reset options or image size.
        let mut old: serde_json::Value = serde_json::to_value(&e).unwrap();
        for k in ["seeds", "steps", "reset_options", "image_size"] {
            old.as_object_mut().unwrap().remove(k);
        }
        std::fs::write(&p, old.to_string()).unwrap();
        let old = EntryStates::read(&p).unwrap();
        assert!(!old.is_replayable());
        let mut o = ResetOptions { task: Some("butter".into()), ..ResetOptions::default() };
        old.apply(0, &mut o);
        assert_eq!(o.entry_state.as_deref(), Some("pickup"), "offset mode still works");
        let m = old.replay_episodes(&p, 1).unwrap_err().to_string();
        assert!(
            m.contains(&p.display().to_string()) && m.contains("`seeds`") && m.contains("--entry-mode offset"),
            "{m}"
        );
        let m = replay_env(&old, 7).err().unwrap().to_string();
        assert!(m.contains("`seeds`"), "{m}");
        // Half-written replay fields, seeds outside the entry range, a duplicate seed: refused naming the field.
        let bad = |f: &dyn Fn(&mut EntryStates), want: &str| {
            let mut b = e.clone();
            f(&mut b);
            std::fs::write(&p, serde_json::to_string(&b).unwrap()).unwrap();
            let m = EntryStates::read(&p).unwrap_err().to_string();
            assert!(m.contains("entries-pickup.json") && m.contains(want), "{want}: {m}");
        };
        bad(&|b| b.steps.truncate(1), "`steps` has 1 entries for 2 offsets");
        bad(&|b| b.seeds[1] = HELD_OUT_SEED_BASE + 1, "held-out");
        bad(&|b| b.seeds[1] = 12, "outside the entry seeds");
        bad(&|b| b.seeds[1] = b.seeds[0], "appears twice");
        bad(&|b| b.steps[0] = MAX_STEPS, "`steps`: 300");
        bad(&|b| b.reset_options[1].entry_state = Some("pickup".into()), "`reset_options[1]`");
        std::fs::write(&p, "{\"source\": 3}").unwrap();
        assert!(EntryStates::read(&p).unwrap_err().to_string().contains("entries-pickup.json"));
    }
}
