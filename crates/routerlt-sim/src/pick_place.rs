//! `pick-place`, the LIBERO-Object analogue: pick up the named grocery item and place it in the basket.
//!
//! The gripper opens to 70 mm and every item is 56–62 mm across its grasp axis, so a grasp tolerates only 4–7 mm
//! of lateral error (and a few degrees of yaw for boxes): a finger that lands on the item cannot close around it.
//! Approach and transport, by contrast, tolerate centimetres. That asymmetry is physical, not scripted.
//!
//! Scenes follow LIBERO-Object's init-state distribution: each of the ten tasks (target items) has one fixed
//! layout — which distractors, where, the basket — and an episode seed perturbs it by ±2.5 cm and ±0.3 rad per
//! item ([`INIT_JITTER_POS`], [`INIT_JITTER_YAW`]). Reset option `extra.layout = "random"` draws a fresh layout
//! every episode instead (items anywhere in a 34 × 24 cm region, any yaw), a much harder generalization test.

use crate::gripper::{Gripper, GripperParams};
use crate::manip::{self, add_noise, hdist, move_to};
use crate::render::Renderer;
use crate::world::{OBJECTS, Shape, World, nearest_mod, yaw_of};
use crate::{SimConfig, SimEnv};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;
use routerlt_core::{Env, EnvError, EnvSpec, Observation, ResetOptions, StageFlags, Step, StepInfo};

/// A grocery item of the LIBERO-Object list.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Item {
    /// Name as in the instruction.
    pub name: &'static str,
    /// Shape (boxes are oriented so local x is the grasp axis, the narrower side).
    pub shape: Shape,
    /// Colour.
    pub color: [f32; 3],
}

impl Item {
    /// Half-height (m).
    pub fn half_height(&self) -> f32 {
        match self.shape {
            Shape::Cuboid(h) => h.z,
            Shape::Cylinder(_, hh) => hh,
        }
    }
    /// Half-width across the grasp axis (m).
    pub fn grasp_half_width(&self) -> f32 {
        match self.shape {
            Shape::Cuboid(h) => h.x,
            Shape::Cylinder(r, _) => r,
        }
    }
    /// Yaw symmetry period of the grasp (π for boxes, π/2 for square cartons, 0 = any for cylinders).
    pub fn yaw_period(&self) -> f32 {
        match self.shape {
            Shape::Cuboid(h) if (h.x - h.y).abs() < 1e-6 => std::f32::consts::FRAC_PI_2,
            Shape::Cuboid(_) => std::f32::consts::PI,
            Shape::Cylinder(..) => 0.0,
        }
    }
}

const fn cyl(name: &'static str, r: f32, hh: f32, color: [f32; 3]) -> Item {
    Item { name, shape: Shape::Cylinder(r, hh), color }
}
const fn cuboid(name: &'static str, hx: f32, hy: f32, hz: f32, color: [f32; 3]) -> Item {
    Item { name, shape: Shape::Cuboid(Vector::new(hx, hy, hz)), color }
}

/// The LIBERO-Object items, with sizes chosen so each is 56–62 mm across its grasp axis.
pub const ITEMS: [Item; 10] = [
    cyl("alphabet soup", 0.031, 0.045, [0.78, 0.12, 0.1]),
    cuboid("cream cheese", 0.029, 0.045, 0.022, [0.25, 0.45, 0.9]),
    cyl("salad dressing", 0.028, 0.065, [0.3, 0.7, 0.25]),
    cyl("bbq sauce", 0.03, 0.06, [0.35, 0.18, 0.08]),
    cyl("ketchup", 0.029, 0.06, [0.95, 0.25, 0.2]),
    cyl("tomato sauce", 0.03, 0.04, [0.9, 0.45, 0.1]),
    cuboid("butter", 0.028, 0.055, 0.02, [0.98, 0.88, 0.3]),
    cuboid("milk", 0.031, 0.031, 0.07, [0.95, 0.95, 0.95]),
    cuboid("chocolate pudding", 0.03, 0.042, 0.028, [0.45, 0.28, 0.15]),
    cuboid("orange juice", 0.031, 0.031, 0.07, [1.0, 0.6, 0.05]),
];

/// Privileged phases, in order.
pub const PHASES: [&str; 4] = ["approach", "pickup", "transport", "place"];
/// Horizon in control steps.
pub const MAX_STEPS: u32 = 300;
/// Number of items on the table each episode.
pub const NUM_ITEMS: usize = 3;
/// Lift (m) above rest that, while pinched, counts as "picked".
pub const PICK_LIFT: f32 = 0.05;

/// Seed base of the per-task nominal layouts (`layout=libero`).
const LAYOUT_SEED: u64 = 0x11be_7000;
/// The nominal layout of each task (index into the layout generator; `extra.layout_seed` overrides it). Chosen
/// as LIBERO's scenes are designed: the first layout, per task, on which the scripted expert succeeds in ≥ 18 of 20
/// perturbed init states (`cargo run --release -p routerlt-sim --example layout_scan`).
const TASK_LAYOUTS: [u64; 10] = [1, 0, 1, 0, 0, 0, 0, 0, 0, 0];
/// Init-state perturbation of item positions around the task's layout (m, uniform per axis). LIBERO's init states
/// move objects by a few centimetres: enough that a policy must look, little enough that reaching the item is
/// the easy part and the 4–7 mm grasp is the hard one.
pub const INIT_JITTER_POS: f32 = 0.025;
/// Init-state perturbation of item yaw (rad, uniform).
pub const INIT_JITTER_YAW: f32 = 0.3;

/// Control steps without a two-finger contact after which the item no longer counts as held.
const HOLD_GAP: u32 = 3;

const BASKET_INNER: f32 = 0.085;
const BASKET_WALL_H: f32 = 0.06;
const BASKET_FLOOR: f32 = 0.006;
const WALL_T: f32 = 0.008;

/// The gripper of pick-place: 70 mm maximum opening.
pub fn gripper_params() -> GripperParams {
    GripperParams {
        max_half_open: 0.035,
        finger_thickness: 0.008,
        finger_width: 0.02,
        finger_length: 0.05,
        tcp_above_tips: 0.01,
        max_force: 15.0,
        arm_max_force: 30.0,
        dpos_scale: 0.01,
        drot_scale: 0.1,
        ws_low: Vector::new(-0.35, -0.35, 0.0115),
        ws_high: Vector::new(0.35, 0.4, 0.35),
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Mode {
    Approach,
    Descend,
    Close(u8),
    Lift,
    Transport,
    Lower,
    Release(u8),
    Retreat,
}

struct Scene {
    world: World,
    gripper: Gripper,
    /// Bodies and colliders of the items; index 0 is the target.
    items: Vec<(Item, RigidBodyHandle, ColliderHandle)>,
    basket: Vector,
    rest_z: f32,
    /// The expert's grasp-yaw branch, fixed at reset: the target's nominal (unperturbed) yaw taken modulo its
    /// symmetry period nearest the gripper's start yaw. The expert tracks the item's yaw nearest this branch, not
    /// nearest the gripper's current yaw, so every demonstration of a task turns the same way. A nominal yaw near
    /// half a period (chocolate pudding's is ≈ π/2) otherwise splits the demonstrations between two turns ≈ 2.8 rad
    /// apart, and a regression policy averages them into a gripper square to neither (1–2 of 20 picked).
    grasp_yaw: f32,
}

/// The pick-place env.
pub struct PickPlace {
    cfg: SimConfig,
    spec: EnvSpec,
    scene: Option<Scene>,
    renderer: Renderer,
    instruction: String,
    t: u32,
    /// Steps after which the episode is truncated: [`MAX_STEPS`], or the reset option [`TIME_LIMIT`].
    time_limit: u32,
    running: bool,
    noise_rng: ChaCha8Rng,
    mode: Mode,
    /// Control steps since both fingers last touched the target: contact manifolds flicker for a substep now and
    /// then under a steady squeeze, so "held" tolerates a short gap.
    since_pinch: u32,
    /// Target height relative to the TCP when the expert started lifting (detects a dropped item).
    grasp_offset: f32,
}

/// Width of [`pose_error`].
pub const POSE_ERROR_DIM: usize = 4;

/// The target item's pose relative to the TCP, from pick-place's `info.state` (target x, y, z, yaw, then TCP x, y,
/// z, yaw): the offset target − TCP in cm (cm, not m, so the values are O(1) beside z_t and q_t at the learner's
/// input) and the yaw difference modulo a half turn (rad, in (−π/2, π/2]: the two-finger grasp is symmetric under
/// a half turn). Privileged: only the upper-bound learner of the specialist design table reads it; `None` when
/// `state` is not that layout.
pub fn pose_error(state: &[f64]) -> Option<[f32; POSE_ERROR_DIM]> {
    let &[tx, ty, tz, tyaw, px, py, pz, pyaw] = state else { return None };
    let cm = |a: f64, b: f64| ((a - b) * 100.0) as f32;
    let dyaw = crate::world::wrap_pi(2.0 * (tyaw - pyaw) as f32) / 2.0;
    let out = [cm(tx, px), cm(ty, py), cm(tz, pz), dyaw];
    out.iter().all(|v| v.is_finite()).then_some(out)
}

impl PickPlace {
    /// A pick-place env (call `reset` before `step`).
    pub fn new(cfg: &SimConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            spec: manip::manip_spec("pick-place", cfg, &PHASES, &["pickup"], MAX_STEPS),
            scene: None,
            renderer: Renderer::default(),
            instruction: String::new(),
            t: 0,
            time_limit: MAX_STEPS,
            running: false,
            noise_rng: ChaCha8Rng::seed_from_u64(0),
            mode: Mode::Approach,
            since_pinch: u32::MAX,
            grasp_offset: 0.0,
        }
    }

    /// The target item of the current episode.
    pub fn target(&self) -> Option<Item> {
        self.scene.as_ref().map(|s| s.items[0].0)
    }

    /// Pose of the target item (privileged).
    pub fn target_pose(&self) -> Option<Pose> {
        self.scene.as_ref().map(|s| s.world.pose(s.items[0].1))
    }

    /// Place the open gripper above the target at grasp height offset by `offset` (m, in the palm frame: x is the
    /// closing axis), aligned with the target's grasp axis. For precision tests and isolated evaluation.
    pub fn place_gripper_at_grasp(&mut self, offset: [f32; 2], height_above_grasp: f32) -> Result<(), EnvError> {
        let s = self.scene.as_mut().ok_or(EnvError::NotRunning)?;
        let (item, h, _) = s.items[0];
        let p = s.world.pose(h);
        let yaw = yaw_of(p.rotation);
        let rot = Rotation::from_rotation_z(yaw);
        let grasp = grasp_z(&item, s.rest_z);
        let off = rot * Vector::new(offset[0], offset[1], 0.0);
        let tcp =
            Pose::from_parts(Vector::new(p.translation.x, p.translation.y, grasp + height_above_grasp) + off, rot);
        s.gripper.teleport(&mut s.world, tcp, &[]);
        self.mode = Mode::Descend;
        Ok(())
    }

    fn build(&mut self, seed: u64, options: &ResetOptions) -> Result<(), EnvError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let random_layout = manip::random_layout(options)?;
        let target = match &options.task {
            Some(name) => ITEMS.iter().position(|i| i.name == name).ok_or_else(|| {
                let known: Vec<_> = ITEMS.iter().map(|i| i.name).collect();
                EnvError::BadOption(format!(
                    "task {name:?} is not a LIBERO-Object item; known: {}",
                    known.join(", ")
                ))
            })?,
            None => rng.random_range(0..ITEMS.len()),
        };
        // The nominal scene: LIBERO fixes one layout per task and its init states only perturb it, so the scene
        // generator is seeded by the task; `layout=random` draws a new one every episode instead.
        let layout = match options.extra.get("layout_seed") {
            Some(v) => v.parse::<u64>().map_err(|e| EnvError::BadOption(format!("layout_seed {v:?}: {e}")))?,
            None => TASK_LAYOUTS[target],
        };
        // A random layout gets its own stream: a clone of `rng` would replay the layout's draws as the gripper's
        // start pose below.
        let mut lay = if random_layout {
            ChaCha8Rng::seed_from_u64(seed ^ 0x7a4d_0e1a_4017)
        } else {
            ChaCha8Rng::seed_from_u64(LAYOUT_SEED + 1000 * target as u64 + layout)
        };
        let mut chosen = vec![target];
        while chosen.len() < NUM_ITEMS {
            let k = lay.random_range(0..ITEMS.len());
            if !chosen.contains(&k) {
                chosen.push(k);
            }
        }
        let jitter =
            |rng: &mut ChaCha8Rng, r: f32| if random_layout || r <= 0.0 { 0.0 } else { rng.random_range(-r..r) };
        let mut w = World::new();
        // A light grey table: a brown one ([0.62, 0.46, 0.3]) is nearly the hue of chocolate pudding and tomato
        // sauce, whose flat-shaded boxes lack the printed labels that make LIBERO's objects stand out, and a
        // generalist trained on it places the pudding 1–3 cm off (5 of 20 picked, against 9 and 15 of 20 on grey at
        // VLA@10 and VLA@5).
        w.fixed_box(Vector::new(0.0, 0.0, -0.02), Vector::new(0.45, 0.45, 0.02), 0.6, [0.74, 0.72, 0.68]);
        let basket = Vector::new(lay.random_range(-0.08..0.08) + jitter(&mut rng, INIT_JITTER_POS / 2.0), 0.2, 0.0);
        let wall_c = [0.55, 0.35, 0.65];
        w.fixed_box(
            basket + Vector::new(0.0, 0.0, BASKET_FLOOR / 2.0),
            Vector::new(BASKET_INNER + WALL_T, BASKET_INNER + WALL_T, BASKET_FLOOR / 2.0),
            0.6,
            [0.42, 0.26, 0.5],
        );
        let off = BASKET_INNER + WALL_T / 2.0;
        let hz = BASKET_WALL_H / 2.0;
        for (dx, dy, hx, hy) in [
            (off, 0.0, WALL_T / 2.0, BASKET_INNER + WALL_T),
            (-off, 0.0, WALL_T / 2.0, BASKET_INNER + WALL_T),
            (0.0, off, BASKET_INNER, WALL_T / 2.0),
            (0.0, -off, BASKET_INNER, WALL_T / 2.0),
        ] {
            w.fixed_box(basket + Vector::new(dx, dy, hz), Vector::new(hx, hy, hz), 0.6, wall_c);
        }
        // Nominal spacing leaves room for both items' jitter.
        let spacing = if random_layout { 0.135 } else { 0.135 + 2.0 * INIT_JITTER_POS };
        let mut placed: Vec<Vector> = Vec::new();
        let mut items = Vec::new();
        let mut target_nominal_yaw = 0.0;
        for &k in &chosen {
            let item = ITEMS[k];
            let mut pos;
            let mut tries = 0;
            loop {
                pos = Vector::new(lay.random_range(-0.17..0.17), lay.random_range(-0.2..0.04), 0.0);
                tries += 1;
                if placed.iter().all(|p| hdist(*p, pos) > spacing) || tries > 200 {
                    break;
                }
            }
            placed.push(pos);
            let nominal = lay.random_range(-std::f32::consts::PI..std::f32::consts::PI);
            if k == target {
                target_nominal_yaw = nominal;
            }
            let yaw = nominal + jitter(&mut rng, INIT_JITTER_YAW);
            let pos = pos + Vector::new(jitter(&mut rng, INIT_JITTER_POS), jitter(&mut rng, INIT_JITTER_POS), 0.0);
            let body = RigidBodyBuilder::dynamic()
                .pose(Pose::from_parts(
                    Vector::new(pos.x, pos.y, item.half_height()),
                    Rotation::from_rotation_z(yaw),
                ))
                // Rolling resistance: without it a can lying in the basket rocks between the walls for seconds.
                .angular_damping(3.0);
            let (h, c) = w.add(body, item.shape, Pose::IDENTITY, OBJECTS, 0.9, 500.0, item.color);
            items.push((item, h, c));
        }
        let tcp0 = Vector::new(rng.random_range(-0.03..0.03), rng.random_range(-0.08..-0.02), 0.24);
        let gripper = Gripper::new(&mut w, gripper_params(), Pose::from_translation(tcp0));
        // Let contacts settle before the episode starts.
        for _ in 0..12 {
            w.substep();
        }
        let rest_z = w.pose(items[0].1).translation.z - items[0].0.half_height();
        self.instruction = format!("pick up the {} and place it in the basket", items[0].0.name);
        // The gripper starts at yaw 0.
        let grasp_yaw = match items[0].0.yaw_period() {
            0.0 => 0.0,
            per => nearest_mod(target_nominal_yaw, 0.0, per),
        };
        self.scene = Some(Scene { world: w, gripper, items, basket, rest_z, grasp_yaw });
        self.mode = Mode::Approach;
        self.since_pinch = u32::MAX;
        self.t = 0;
        self.running = true;
        Ok(())
    }

    fn update_pinch(&mut self) {
        let s = self.scene.as_ref().expect("scene built by reset");
        if s.gripper.pinches(&s.world, s.items[0].2) {
            self.since_pinch = 0;
        } else {
            self.since_pinch = self.since_pinch.saturating_add(1);
        }
    }

    fn flags_and_phase(&self) -> (StageFlags, u32, bool) {
        let s = self.scene.as_ref().expect("scene built by reset");
        let (item, h, c) = s.items[0];
        let p = s.world.pose(h).translation;
        let bottom_now = p.z - item.half_height();
        let lifted = bottom_now - s.rest_z;
        let held = self.since_pinch <= HOLD_GAP;
        let _ = c;
        let picked = held && lifted >= PICK_LIFT;
        let inside =
            (p.x - s.basket.x).abs() < BASKET_INNER - 0.005 && (p.y - s.basket.y).abs() < BASKET_INNER - 0.005;
        let speed = s.world.phys.bodies[h].linvel().length();
        let success = inside && bottom_now < BASKET_FLOOR + 0.03 && !s.gripper.touches(&s.world, c) && speed < 0.05;
        let tcp = s.gripper.tcp(&s.world).translation;
        let over_basket =
            (p.x - s.basket.x).abs() < BASKET_INNER + 0.04 && (p.y - s.basket.y).abs() < BASKET_INNER + 0.04;
        // Inside the basket is the place phase, held or not: a held item lowered into the basket is not "picked"
        // (it is < PICK_LIFT above its rest height), and the pickup test below would claim it, handing the place
        // phase's last steps to the pickup specialist under privileged routing.
        let phase = if success || inside {
            3
        } else if picked {
            if over_basket { 3 } else { 2 }
        } else if hdist(tcp, p) < 0.03 && tcp.z < p.z + item.half_height() + 0.04 {
            1
        } else {
            0
        };
        let fell = p.z < -0.05;
        (StageFlags { picked, at_fixture: false, inserted: false, success }, phase, fell)
    }

    fn info(&self, clamped: bool) -> StepInfo {
        let (stages, phase, _) = self.flags_and_phase();
        self.step_info(stages, phase, clamped)
    }

    fn step_info(&self, stages: StageFlags, phase: u32, clamped: bool) -> StepInfo {
        StepInfo {
            privileged_phase: Some(phase),
            stages,
            state: Some(self.target_state()),
            action_clamped: clamped,
        }
    }

    /// `info.state`: the target item's position (m) and yaw (rad), then the TCP position and yaw — what an analysis of
    /// *where* a policy missed needs (closest approach, lateral grasp error), never an input of a policy.
    fn target_state(&self) -> Vec<f64> {
        let s = self.scene.as_ref().expect("scene built by reset");
        let p = self.target_pose().expect("scene built by reset");
        let tcp = s.gripper.tcp(&s.world).translation;
        let t = p.translation;
        let tcp_yaw = s.gripper.yaw(&s.world);
        [t.x, t.y, t.z, yaw_of(p.rotation), tcp.x, tcp.y, tcp.z, tcp_yaw].iter().map(|&v| f64::from(v)).collect()
    }

    fn observation(&mut self) -> Observation {
        let s = self.scene.as_ref().expect("scene built by reset");
        manip::observe(
            &self.cfg,
            &mut self.renderer,
            &manip::agentview(),
            &s.world,
            &s.gripper,
            self.t,
            &self.instruction,
        )
    }

    /// The noise-free expert action (advances the expert's mode machine).
    fn expert_clean(&mut self) -> [f32; 7] {
        let Some(s) = self.scene.as_ref() else { return [0.0; 7] };
        let (w, g) = (&s.world, &s.gripper);
        let (item, h, c) = s.items[0];
        let p = w.pose(h);
        let tcp = g.tcp(w).translation;
        let yaw_now = g.yaw(w);
        let yaw_t = match item.yaw_period() {
            0.0 => yaw_now,
            per => nearest_mod(yaw_of(p.rotation), s.grasp_yaw, per),
        };
        let grasp = grasp_z(&item, s.rest_z);
        let top = s.rest_z + 2.0 * item.half_height();
        let above = Vector::new(p.translation.x, p.translation.y, (grasp + 0.05).max(top + 0.025));
        let carry_z = 0.11 + grasp - s.rest_z;
        let rel = p.translation.z - tcp.z;
        let held = g.pinches(w, c) || (hdist(tcp, p.translation) < 0.03 && (rel - self.grasp_offset).abs() < 0.015);
        let basket_above = Vector::new(s.basket.x, s.basket.y, carry_z);
        let lost = !held && matches!(self.mode, Mode::Lift | Mode::Transport | Mode::Lower);
        if lost {
            self.mode = Mode::Approach;
        }
        // Labelling another policy's states (DAgger): an item gripped while the expert still thinks it is
        // approaching was grasped by that policy, so the expert carries on from the lift. (Its own approach keeps
        // the fingers fully open, so its own demonstrations never take this branch.)
        if matches!(self.mode, Mode::Approach | Mode::Descend) && g.closed_on(w, c) {
            self.grasp_offset = rel;
            self.mode = Mode::Lift;
        }
        let (a, next) = match self.mode {
            Mode::Approach => {
                // Climb first when low, so the fingers never sweep through other items.
                let target = if hdist(tcp, above) > 0.02 && tcp.z < above.z - 0.01 {
                    Vector::new(tcp.x, tcp.y, above.z + 0.03)
                } else {
                    above
                };
                let a = move_to(w, g, target, yaw_t, -1.0, 0.7);
                let ok =
                    hdist(tcp, above) < 0.0015 && (tcp.z - above.z).abs() < 0.01 && (yaw_t - yaw_now).abs() < 0.02;
                (a, if ok { Mode::Descend } else { Mode::Approach })
            }
            Mode::Descend => {
                let target = Vector::new(p.translation.x, p.translation.y, grasp);
                let a = move_to(w, g, target, yaw_t, -1.0, 0.6);
                (a, if (tcp.z - grasp).abs() < 0.002 { Mode::Close(0) } else { Mode::Descend })
            }
            Mode::Close(n) => {
                let a = move_to(w, g, tcp, yaw_now, 1.0, 0.6);
                self.grasp_offset = p.translation.z - tcp.z;
                (a, if n >= 5 { Mode::Lift } else { Mode::Close(n + 1) })
            }
            Mode::Lift => {
                let a = move_to(w, g, Vector::new(tcp.x, tcp.y, carry_z), yaw_now, 1.0, 0.7);
                (a, if (tcp.z - carry_z).abs() < 0.01 { Mode::Transport } else { Mode::Lift })
            }
            Mode::Transport => {
                let a = move_to(w, g, basket_above, yaw_now, 1.0, 0.7);
                (a, if hdist(tcp, basket_above) < 0.008 { Mode::Lower } else { Mode::Transport })
            }
            Mode::Lower => {
                let z = BASKET_FLOOR + 0.012 + grasp - s.rest_z;
                let a = move_to(w, g, Vector::new(s.basket.x, s.basket.y, z), yaw_now, 1.0, 0.6);
                (a, if (tcp.z - z).abs() < 0.004 { Mode::Release(0) } else { Mode::Lower })
            }
            Mode::Release(n) => {
                let a = move_to(w, g, tcp, yaw_now, -1.0, 0.6);
                (a, if n >= 5 { Mode::Retreat } else { Mode::Release(n + 1) })
            }
            Mode::Retreat => (move_to(w, g, Vector::new(tcp.x, tcp.y, 0.25), yaw_now, -1.0, 0.7), Mode::Retreat),
        };
        self.mode = next;
        a
    }

    fn run_expert_until_phase(&mut self, phase: u32) -> Result<(), EnvError> {
        let render = std::mem::replace(&mut self.cfg.render, false);
        let mut out =
            Err(EnvError::Backend(format!("the scripted expert did not reach phase {:?}", PHASES[phase as usize])));
        for _ in 0..MAX_STEPS {
            if self.flags_and_phase().1 == phase {
                out = Ok(());
                break;
            }
            let a = self.expert_clean();
            let s = self.scene.as_mut().expect("scene built by reset");
            manip::apply_action(&self.spec, &mut s.world, &mut s.gripper, &a)?;
            self.update_pinch();
        }
        self.cfg.render = render;
        out
    }
}

/// Reset option (`ResetOptions::extra`) of the `pickup` entry state: `"dx,dy,dz[,dyaw]"`, the TCP's offset from
/// the target item's position in the item's frame (x, y along its axes, z up) in metres and, optionally, its yaw
/// relative to the item's in radians (what `info.state` gives at a rollout's phase entry: TCP − item, rotated by
/// −item yaw). Offsets must be finite and within 10 cm, dyaw
/// within π.
pub const ENTRY_OFFSET: &str = "entry_offset";

pub use crate::manip::TIME_LIMIT;

fn parse_entry_offset(text: &str) -> Result<(Vector, Option<f32>), EnvError> {
    let bad = || {
        EnvError::BadOption(format!(
            "{ENTRY_OFFSET} {text:?}: expected \"dx,dy,dz[,dyaw]\" (metres, each |·| ≤ 0.1; radians, |dyaw| ≤ π)"
        ))
    };
    let v: Vec<f32> =
        text.split(',').map(|p| p.trim().parse::<f32>()).collect::<Result<_, _>>().map_err(|_| bad())?;
    if !(3..=4).contains(&v.len())
        || v[..3].iter().any(|x| !x.is_finite() || x.abs() > 0.1)
        || v.get(3).is_some_and(|y| !y.is_finite() || y.abs() > std::f32::consts::PI)
    {
        return Err(bad());
    }
    Ok((Vector::new(v[0], v[1], v[2]), v.get(3).copied()))
}

/// TCP height for a grasp of `item` resting at `rest_z`: low on the item, keeping the tips off the table and the
/// palm (40 mm above the TCP) clear of a tall item's top.
fn grasp_z(item: &Item, rest_z: f32) -> f32 {
    let top = rest_z + 2.0 * item.half_height();
    (rest_z + item.half_height().min(0.03)).max(0.016).max(top - 0.034)
}

impl Env for PickPlace {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, options: &ResetOptions) -> Result<(Observation, StepInfo), EnvError> {
        if let Some(p) = &options.protocol {
            return Err(EnvError::BadOption(format!("protocol {p:?}: pick-place has no protocols")));
        }
        if options.init_state.is_some() {
            return Err(EnvError::BadOption("init_state: pick-place has no low-dimensional state".into()));
        }
        let time_limit = crate::manip::parse_time_limit(options, MAX_STEPS)?;
        self.build(seed, options)?;
        self.time_limit = time_limit;
        self.noise_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_0fe4_be47);
        match options.entry_state.as_deref() {
            None => {}
            Some("pickup") => {
                let offset = match options.extra.get(ENTRY_OFFSET) {
                    None => None,
                    Some(text) => Some(parse_entry_offset(text)?),
                };
                self.run_expert_until_phase(1)?;
                let target = self.target_pose().expect("built").translation;
                let tcp = {
                    let s = self.scene.as_ref().expect("built");
                    s.gripper.tcp(&s.world)
                };
                let item_yaw = yaw_of(self.target_pose().expect("built").rotation);
                let s = self.scene.as_mut().expect("built");
                let pose = match offset {
                    // An entry a generalist's rollout produced: the TCP where that rollout entered the phase,
                    // relative to its target item, turned to that rollout's yaw relative to the item (the expert's
                    // top-down tilt is kept).
                    Some((d, dyaw)) => {
                        let turn = dyaw.map_or(0.0, |dy| item_yaw + dy - s.gripper.yaw(&s.world));
                        // The offset is in the item's frame: rotate it by the item's yaw.
                        let d = Rotation::from_rotation_z(item_yaw) * d;
                        Pose::from_parts(target + d, Rotation::from_rotation_z(turn) * tcp.rotation)
                    }
                    // Standardized pickup entry: the expert's pre-grasp pose, perturbed so the specialist must
                    // align.
                    None => {
                        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x00e4_7e55);
                        let d = Vector::new(rng.random_range(-0.004..0.004), rng.random_range(-0.004..0.004), 0.0);
                        let r = Rotation::from_rotation_z(rng.random_range(-0.05..0.05)) * tcp.rotation;
                        Pose::from_parts(tcp.translation + d, r)
                    }
                };
                s.gripper.teleport(&mut s.world, pose, &[]);
                self.t = 0;
            }
            Some(e) => {
                return Err(EnvError::BadOption(format!("entry_state {e:?}: pick-place supports \"pickup\"")));
            }
        }
        let obs = self.observation();
        Ok((obs, self.info(false)))
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        if !self.running {
            return Err(EnvError::NotRunning);
        }
        let s = self.scene.as_mut().ok_or(EnvError::NotRunning)?;
        let clamped = manip::apply_action(&self.spec, &mut s.world, &mut s.gripper, action)?;
        self.t += 1;
        self.update_pinch();
        let (stages, phase, fell) = self.flags_and_phase();
        let terminated = stages.success || fell;
        let truncated = !terminated && self.t >= self.time_limit;
        if terminated || truncated {
            self.running = false;
        }
        let observation = self.observation();
        Ok(Step {
            observation,
            reward: if stages.success { 1.0 } else { 0.0 },
            terminated,
            truncated,
            info: self.step_info(stages, phase, clamped),
        })
    }
}

impl SimEnv for PickPlace {
    fn expert_action(&mut self) -> Vec<f32> {
        let a = self.expert_clean();
        add_noise(a, self.cfg.expert_noise, &mut self.noise_rng)
    }

    fn expert_action_pair(&mut self) -> (Vec<f32>, Vec<f32>) {
        let a = self.expert_clean();
        (a.to_vec(), add_noise(a, self.cfg.expert_noise, &mut self.noise_rng))
    }
}

/// Read access for the renderer CLI and tests.
impl PickPlace {
    /// The world (privileged).
    pub fn world(&self) -> Option<&World> {
        self.scene.as_ref().map(|s| &s.world)
    }

    /// Whether either finger touches any item (privileged; lets a test stop a descent on contact, as a
    /// force-limited arm would).
    pub fn fingers_touch_items(&self) -> bool {
        self.scene.as_ref().is_some_and(|s| s.items.iter().any(|&(_, _, c)| s.gripper.touches(&s.world, c)))
    }

    /// TCP height of a centred grasp on the target (privileged).
    pub fn grasp_height(&self) -> Option<f32> {
        self.scene.as_ref().map(|s| grasp_z(&s.items[0].0, s.rest_z))
    }
}

#[cfg(test)]
mod pose_error_tests {
    use super::*;

    #[test]
    fn the_pose_error_is_target_minus_tcp_in_cm_with_the_yaw_modulo_a_half_turn() {
        let e = pose_error(&[0.10, -0.02, 0.03, 0.5, 0.08, 0.01, 0.13, 0.2]).unwrap();
        let want = [2.0, -3.0, -10.0, 0.3];
        for (a, b) in e.iter().zip(want) {
            assert!((a - b).abs() < 1e-4, "{e:?} vs {want:?}");
        }
        // A half turn apart is the same grasp for two fingers; just under a quarter turn stays as it is.
        assert!(pose_error(&[0.0, 0.0, 0.0, std::f64::consts::PI, 0.0, 0.0, 0.0, 0.0]).unwrap()[3].abs() < 1e-5);
        assert!((pose_error(&[0.0, 0.0, 0.0, 1.5, 0.0, 0.0, 0.0, 0.0]).unwrap()[3] - 1.5).abs() < 1e-5);
        // Another layout, or a non-finite value, is no pose error.
        assert!(pose_error(&[0.0; 7]).is_none());
        assert!(pose_error(&[f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).is_none());
    }

    #[test]
    fn every_pick_place_step_reports_a_pose_error() {
        let mut env = PickPlace::new(&SimConfig { image_size: 8, ..Default::default() });
        let (_, info) = env.reset(3, &ResetOptions::default()).unwrap();
        let e = pose_error(info.state.as_deref().unwrap()).unwrap();
        // The arm starts above the item: the item is below the TCP.
        assert!(e[2] < 0.0, "{e:?}");
        let step = env.step(&[0.0; 7]).unwrap();
        assert!(pose_error(step.info.state.as_deref().unwrap()).is_some());
    }
}
