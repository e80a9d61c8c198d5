//! `cable-insertion`, the Trossen analogue: pick a connector, carry it to a fixture, seat it in a port with 1 mm
//! clearance, retract.
//!
//! Connector model: one rigid body — a 12 × 12 × 16 mm square plug under a 22 × 30 × 20 mm housing the gripper
//! holds. No cable links: a chain of jointed capsules trailing from the housing would add bodies and jitter
//! without changing what the task tests (the seating). The port is a 13 × 13 mm square hole, 14 mm
//! deep, no chamfer: 0.5 mm clearance per side, and the square plug must also be within ≈ 4° of the port's yaw.
//! The gripper opens to 27.5 mm around the 22 mm housing (2.75 mm per side). A plug more than 0.5 mm off the port
//! axis lands on the rim and stays there.

use crate::gripper::{Gripper, GripperParams};
use crate::manip::{self, add_noise, hdist, move_to};
use crate::render::Renderer;
use crate::world::{OBJECTS, Shape, World, nearest_mod, wrap_pi, yaw_of};
use crate::{SimConfig, SimEnv};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rapier3d::prelude::*;
use routerlt_core::{Env, EnvError, EnvSpec, Observation, ResetOptions, StageFlags, Step, StepInfo};

/// End-effector (TCP) height (m) under which an un-held connector is in its pickup phase.
pub const PICKUP_HEIGHT: f64 = 0.06;
/// End-effector (TCP) height (m) under which a connector at the fixture is in its insertion phase.
pub const INSERTION_HEIGHT: f64 = 0.14;
/// Privileged phases, in order; pickup is π_1's, insertion π_2's.
pub const PHASES: [&str; 5] = ["approach", "pickup", "transport", "insertion", "retract"];
/// Horizon in control steps.
pub const MAX_STEPS: u32 = 300;
/// Height of the port's top face (m).
pub const PORT_TOP: f32 = 0.08;
/// Depth of the port (m).
pub const PORT_DEPTH: f32 = 0.014;
/// Half-width of the square port (m): 13 mm hole.
pub const PORT_HALF: f32 = 0.0065;
/// Half-width of the square plug (m): 12 mm plug, so 1 mm total clearance.
pub const PLUG_HALF: f32 = 0.006;
const PLUG_HZ: f32 = 0.008;
const HOUSING_HALF: Vector = Vector::new(0.011, 0.015, 0.010);
/// Height of the grasp (housing centre) above the plug bottom (m).
const GRASP_ABOVE_PLUG: f32 = 2.0 * PLUG_HZ + HOUSING_HALF.z;
/// σ of the operator-aligned handoff's position error per horizontal axis (m).
pub const HANDOFF_SIGMA_XY: f32 = 0.001;
/// σ of the operator-aligned handoff's yaw error (rad, 1.5°).
pub const HANDOFF_SIGMA_YAW: f32 = 0.026;
/// Plug-bottom height above the port top of the pre-insertion pose (m).
pub const PRE_INSERT_CLEARANCE: f32 = 0.012;
const HOLD_GAP: u32 = 3;
/// Nominal connector position (plug bottom centre, m). As in pick-place, the scene is one nominal layout whose
/// init states perturb it. `layout=random` gives the wide draw instead (anywhere in 13 × 15 cm, yaw ±0.6 rad),
/// on which a behaviour-cloned generalist reaches the fixture in only 11.7 % of held-out episodes.
pub const CONNECTOR_NOMINAL: [f32; 2] = [-0.085, -0.075];
/// Nominal port centre (m).
pub const PORT_NOMINAL: [f32; 2] = [0.10, 0.09];
/// Init-state perturbation of the connector's position (m, uniform per axis): pick-place's, so both tasks perturb
/// their nominal layouts alike.
pub const INIT_JITTER_POS: f32 = crate::pick_place::INIT_JITTER_POS;
/// Init-state perturbation of the connector's yaw (rad, uniform): pick-place's.
pub const INIT_JITTER_YAW: f32 = crate::pick_place::INIT_JITTER_YAW;
/// Init-state perturbation of the port's position (m, uniform per axis): half the connector's, as pick-place
/// perturbs its basket.
pub const INIT_JITTER_PORT: f32 = INIT_JITTER_POS / 2.0;

/// The gripper of cable-insertion: 27.5 mm maximum opening. At 25 mm (1.5 mm per side of the housing) a
/// behaviour-cloned generalist executing 10-step chunks picks the connector in 35 and 58 % of held-out episodes on
/// two training draws and reaches the fixture in 33 and 57 %, straddling the premise's 40 %; at 30 mm it reaches
/// the fixture in 83 % and pickup is no bottleneck.
pub fn gripper_params() -> GripperParams {
    GripperParams {
        max_half_open: 0.01375,
        finger_thickness: 0.006,
        finger_width: 0.012,
        finger_length: 0.04,
        tcp_above_tips: 0.008,
        max_force: 12.0,
        // A gentle arm: pushed harder, a connector resting on the rim pivots in the grasp and is forced in.
        arm_max_force: 8.0,
        dpos_scale: 0.01,
        drot_scale: 0.1,
        ws_low: Vector::new(-0.3, -0.3, 0.01),
        ws_high: Vector::new(0.3, 0.3, 0.3),
    }
}

/// Protocol of the insertion handoff.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Protocol {
    /// The paper's: when insertion begins, the gripper is placed at a noisy pre-insertion pose.
    OperatorAligned,
    /// Fully autonomous: nothing is moved for the policy.
    Autonomous,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Mode {
    Approach,
    Align,
    Descend,
    Close(u8),
    Lift,
    Transport,
    Lower,
    AlignPort,
    Insert(u8),
    Release(u8),
    Retreat,
}

struct Scene {
    world: World,
    gripper: Gripper,
    connector: RigidBodyHandle,
    housing: ColliderHandle,
    port: Vector,
    rest_z: f32,
}

/// The cable-insertion env.
pub struct CableInsertion {
    cfg: SimConfig,
    spec: EnvSpec,
    scene: Option<Scene>,
    renderer: Renderer,
    t: u32,
    running: bool,
    noise_rng: ChaCha8Rng,
    handoff_rng: ChaCha8Rng,
    protocol: Protocol,
    handoff_done: bool,
    mode: Mode,
    since_pinch: u32,
    insert_best: f32,
    /// Steps after which the episode is truncated: [`MAX_STEPS`], or the reset option [`TIME_LIMIT`].
    time_limit: u32,
}

pub use crate::manip::TIME_LIMIT;

const INSTRUCTION: &str = "pick up the connector and insert it into the port";

impl CableInsertion {
    /// A cable-insertion env (call `reset` before `step`).
    pub fn new(cfg: &SimConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            spec: manip::manip_spec("cable-insertion", cfg, &PHASES, &["pickup", "insertion"], MAX_STEPS),
            scene: None,
            renderer: Renderer::default(),
            t: 0,
            running: false,
            noise_rng: ChaCha8Rng::seed_from_u64(0),
            handoff_rng: ChaCha8Rng::seed_from_u64(0),
            protocol: Protocol::OperatorAligned,
            handoff_done: false,
            mode: Mode::Approach,
            since_pinch: u32::MAX,
            insert_best: f32::MAX,
            time_limit: MAX_STEPS,
        }
    }

    /// `info.state`: the connector's position (m, the plug's bottom centre) and yaw (rad), then the TCP position and
    /// yaw — pick-place's layout with the connector as the target item, so where a policy entered or missed the grasp
    /// is measured the same way on both tasks; never an input of a policy.
    fn connector_state(&self) -> Vec<f64> {
        let s = self.scene.as_ref().expect("scene built by reset");
        let c = s.world.pose(s.connector);
        let tcp = s.gripper.tcp(&s.world).translation;
        let (p, yaw, tcp_yaw) = (c.translation, yaw_of(c.rotation), s.gripper.yaw(&s.world));
        [p.x, p.y, p.z, yaw, tcp.x, tcp.y, tcp.z, tcp_yaw].iter().map(|&v| f64::from(v)).collect()
    }

    /// Connector pose (privileged); its origin is the plug's bottom centre.
    pub fn connector_pose(&self) -> Option<Pose> {
        self.scene.as_ref().map(|s| s.world.pose(s.connector))
    }

    /// Port centre at its top face (privileged).
    pub fn port(&self) -> Option<Vector> {
        self.scene.as_ref().map(|s| s.port)
    }

    /// Move the gripper (and the connector it holds) so the plug sits `PRE_INSERT_CLEARANCE` above the port,
    /// offset by `offset` (m) from the port axis and by `yaw` (rad) from the port's orientation. For the precision
    /// tests and isolated insertion evaluation.
    pub fn place_held_connector(&mut self, offset: [f32; 2], yaw: f32) -> Result<(), EnvError> {
        let s = self.scene.as_mut().ok_or(EnvError::NotRunning)?;
        place_plug(s, offset, yaw);
        self.mode = Mode::AlignPort;
        Ok(())
    }

    fn build(&mut self, seed: u64, random_layout: bool) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut w = World::new();
        w.fixed_box(Vector::new(0.0, 0.0, -0.02), Vector::new(0.4, 0.4, 0.02), 0.6, [0.58, 0.58, 0.62]);
        let port = if random_layout {
            Vector::new(rng.random_range(0.06..0.14), rng.random_range(0.05..0.13), PORT_TOP)
        } else {
            let j = INIT_JITTER_PORT;
            Vector::new(
                PORT_NOMINAL[0] + rng.random_range(-j..j),
                PORT_NOMINAL[1] + rng.random_range(-j..j),
                PORT_TOP,
            )
        };
        let floor = PORT_TOP - PORT_DEPTH;
        let outer = 0.03;
        let fix_c = [0.25, 0.55, 0.45];
        w.fixed_box(
            Vector::new(port.x, port.y, floor / 2.0),
            Vector::new(outer, outer, floor / 2.0),
            0.5,
            [0.12, 0.3, 0.25],
        );
        let wz = floor + PORT_DEPTH / 2.0;
        let side = (outer - PORT_HALF) / 2.0;
        for (dx, dy, hx, hy) in [
            (PORT_HALF + side, 0.0, side, outer),
            (-(PORT_HALF + side), 0.0, side, outer),
            (0.0, PORT_HALF + side, PORT_HALF, side),
            (0.0, -(PORT_HALF + side), PORT_HALF, side),
        ] {
            w.fixed_box(
                Vector::new(port.x + dx, port.y + dy, wz),
                Vector::new(hx, hy, PORT_DEPTH / 2.0),
                0.5,
                fix_c,
            );
        }
        let (pos, yaw) = if random_layout {
            (
                Vector::new(rng.random_range(-0.15..-0.02), rng.random_range(-0.15..0.0), 0.0),
                rng.random_range(-0.6..0.6),
            )
        } else {
            let (j, jy) = (INIT_JITTER_POS, INIT_JITTER_YAW);
            let c = CONNECTOR_NOMINAL;
            (
                Vector::new(c[0] + rng.random_range(-j..j), c[1] + rng.random_range(-j..j), 0.0),
                rng.random_range(-jy..jy),
            )
        };
        let body = RigidBodyBuilder::dynamic()
            .pose(Pose::from_parts(pos, Rotation::from_rotation_z(yaw)))
            .angular_damping(0.5)
            .ccd_enabled(true);
        let (connector, _) = w.add(
            body,
            Shape::Cuboid(Vector::new(PLUG_HALF, PLUG_HALF, PLUG_HZ)),
            Pose::translation(0.0, 0.0, PLUG_HZ),
            OBJECTS,
            0.4,
            4000.0,
            [0.85, 0.68, 0.25],
        );
        let housing = w.attach(
            connector,
            Shape::Cuboid(HOUSING_HALF),
            Pose::translation(0.0, 0.0, 2.0 * PLUG_HZ + HOUSING_HALF.z),
            OBJECTS,
            0.8,
            1200.0,
            [0.12, 0.14, 0.4],
        );
        let tcp0 = Vector::new(rng.random_range(-0.03..0.03), rng.random_range(-0.04..0.0), 0.2);
        let gripper = Gripper::new(&mut w, gripper_params(), Pose::from_translation(tcp0));
        for _ in 0..12 {
            w.substep();
        }
        let rest_z = w.pose(connector).translation.z;
        self.scene = Some(Scene { world: w, gripper, connector, housing, port, rest_z });
        self.mode = Mode::Approach;
        self.since_pinch = u32::MAX;
        self.handoff_done = false;
        self.insert_best = f32::MAX;
        self.t = 0;
        self.running = true;
    }

    fn update_pinch(&mut self) {
        let s = self.scene.as_ref().expect("scene built by reset");
        if s.gripper.pinches(&s.world, s.housing) {
            self.since_pinch = 0;
        } else {
            self.since_pinch = self.since_pinch.saturating_add(1);
        }
    }

    fn flags_and_phase(&self) -> (StageFlags, u32, bool) {
        let s = self.scene.as_ref().expect("scene built by reset");
        let plug = s.world.pose(s.connector).translation;
        let tcp = s.gripper.tcp(&s.world).translation;
        let held = self.since_pinch <= HOLD_GAP;
        let picked = held && plug.z - s.rest_z >= 0.02;
        let d = hdist(plug, s.port);
        let at_fixture = d < 0.015 && plug.z < PORT_TOP + 0.03;
        let inserted = d < 0.0015 && plug.z < PORT_TOP - 0.010;
        let success =
            inserted && !s.gripper.touches(&s.world, s.housing) && tcp.z > plug.z + GRASP_ABOVE_PLUG + 0.03;
        let stages = StageFlags { picked, at_fixture, inserted, success };
        let phase = phase_of(stages, tcp.z as f64);
        (stages, phase, plug.z < -0.05)
    }

    fn observation(&mut self) -> Observation {
        let s = self.scene.as_ref().expect("scene built by reset");
        manip::observe(
            &self.cfg,
            &mut self.renderer,
            &manip::agentview_close(),
            &s.world,
            &s.gripper,
            self.t,
            INSTRUCTION,
        )
    }

    /// Operator-aligned handoff: the first time insertion begins, place the plug at a noisy pre-insertion pose.
    fn maybe_handoff(&mut self, phase: u32) {
        if self.protocol == Protocol::OperatorAligned && !self.handoff_done && phase == 3 {
            self.handoff_done = true;
            let nxy = Normal::new(0.0f32, HANDOFF_SIGMA_XY).expect("finite");
            let nyaw = Normal::new(0.0f32, HANDOFF_SIGMA_YAW).expect("finite");
            let off = [nxy.sample(&mut self.handoff_rng), nxy.sample(&mut self.handoff_rng)];
            let yaw = nyaw.sample(&mut self.handoff_rng);
            if let Some(s) = self.scene.as_mut() {
                place_plug(s, off, yaw);
            }
            self.mode = Mode::AlignPort;
        }
    }

    fn expert_clean(&mut self) -> [f32; 7] {
        let Some(s) = self.scene.as_ref() else { return [0.0; 7] };
        let (w, g) = (&s.world, &s.gripper);
        let cp = w.pose(s.connector);
        let plug = cp.translation;
        let tcp = g.tcp(w).translation;
        let palm_yaw = g.yaw(w);
        let conn_yaw = yaw_of(cp.rotation);
        let held = g.pinches(w, s.housing) || (self.since_pinch <= HOLD_GAP);
        let grasp_z = s.rest_z + GRASP_ABOVE_PLUG;
        let carry_z = 0.17;
        if !held && matches!(self.mode, Mode::Lift | Mode::Transport | Mode::Lower | Mode::AlignPort) {
            self.mode = Mode::Approach;
        }
        // Labelling another policy's states (DAgger): a connector gripped while the expert still thinks it is
        // approaching was grasped by that policy, so the expert carries on from the lift. (Its own approach keeps
        // the fingers fully open, so its own demonstrations never take this branch.)
        if matches!(self.mode, Mode::Approach | Mode::Align | Mode::Descend) && g.closed_on(w, s.housing) {
            self.mode = Mode::Lift;
        }
        // Palm yaw that turns the plug square onto the port's (mod 90°).
        let plug_to_port = nearest_mod(0.0, conn_yaw, std::f32::consts::FRAC_PI_2) - conn_yaw;
        let port_yaw = palm_yaw + plug_to_port;
        // Where the TCP must go to put the plug's axis on the port's.
        let tcp_over_port = tcp + (s.port - plug);
        let (a, next) = match self.mode {
            Mode::Approach => {
                let yaw_t = nearest_mod(conn_yaw, palm_yaw, std::f32::consts::PI);
                let above = Vector::new(plug.x, plug.y, 0.075);
                let target =
                    if hdist(tcp, above) > 0.02 && tcp.z < 0.065 { Vector::new(tcp.x, tcp.y, 0.09) } else { above };
                let a = move_to(w, g, target, yaw_t, -1.0, 0.7);
                let ok = hdist(tcp, above) < 0.004 && (tcp.z - above.z).abs() < 0.01;
                (a, if ok { Mode::Align } else { Mode::Approach })
            }
            Mode::Align => {
                let yaw_t = nearest_mod(conn_yaw, palm_yaw, std::f32::consts::PI);
                let target = Vector::new(plug.x, plug.y, 0.052);
                let a = move_to(w, g, target, yaw_t, -1.0, 0.6);
                let ok = hdist(tcp, target) < 0.0006
                    && (tcp.z - target.z).abs() < 0.003
                    && wrap_pi(yaw_t - palm_yaw).abs() < 0.01;
                (a, if ok { Mode::Descend } else { Mode::Align })
            }
            Mode::Descend => {
                let yaw_t = nearest_mod(conn_yaw, palm_yaw, std::f32::consts::PI);
                let target = Vector::new(plug.x, plug.y, grasp_z);
                let a = move_to(w, g, target, yaw_t, -1.0, 0.5);
                (a, if (tcp.z - grasp_z).abs() < 0.0015 { Mode::Close(0) } else { Mode::Descend })
            }
            Mode::Close(n) => {
                (move_to(w, g, tcp, palm_yaw, 1.0, 0.5), if n >= 5 { Mode::Lift } else { Mode::Close(n + 1) })
            }
            Mode::Lift => {
                let a = move_to(w, g, Vector::new(tcp.x, tcp.y, carry_z), palm_yaw, 1.0, 0.7);
                (a, if (tcp.z - carry_z).abs() < 0.01 { Mode::Transport } else { Mode::Lift })
            }
            Mode::Transport => {
                let target = Vector::new(tcp_over_port.x, tcp_over_port.y, carry_z);
                let a = move_to(w, g, target, port_yaw, 1.0, 0.7);
                (a, if hdist(tcp, target) < 0.004 { Mode::Lower } else { Mode::Transport })
            }
            Mode::Lower => {
                let z = tcp.z + (PORT_TOP + PRE_INSERT_CLEARANCE - plug.z);
                let a = move_to(w, g, Vector::new(tcp_over_port.x, tcp_over_port.y, z), port_yaw, 1.0, 0.6);
                (
                    a,
                    if (plug.z - PORT_TOP - PRE_INSERT_CLEARANCE).abs() < 0.002 {
                        Mode::AlignPort
                    } else {
                        Mode::Lower
                    },
                )
            }
            Mode::AlignPort => {
                let z = tcp.z + (PORT_TOP + PRE_INSERT_CLEARANCE - plug.z);
                let a = move_to(w, g, Vector::new(tcp_over_port.x, tcp_over_port.y, z), port_yaw, 1.0, 0.6);
                let ok = hdist(plug, s.port) < 0.0003 && plug_to_port.abs() < 0.01;
                (a, if ok { Mode::Insert(0) } else { Mode::AlignPort })
            }
            Mode::Insert(stall) => {
                // Seat: the plug bottom on the port floor; keep correcting the axis on the way down.
                let floor = PORT_TOP - PORT_DEPTH;
                let z = tcp.z + (floor - 0.001 - plug.z);
                let mut a = move_to(w, g, Vector::new(tcp_over_port.x, tcp_over_port.y, z), port_yaw, 1.0, 0.5);
                a[2] = a[2].max(-0.2);
                let progress = plug.z < self.insert_best - 0.0002;
                self.insert_best = self.insert_best.min(plug.z);
                let seated = plug.z < floor + 0.0015;
                let entered = plug.z < PORT_TOP - 0.002;
                let next = if seated || (entered && stall >= 8) {
                    Mode::Release(0)
                } else if !entered && (hdist(plug, s.port) > 0.00045 || stall >= 4) {
                    // Drifted off the axis before entering (or resting on the rim): back off and re-align.
                    self.insert_best = f32::MAX;
                    Mode::AlignPort
                } else if progress {
                    Mode::Insert(0)
                } else {
                    Mode::Insert(stall + 1)
                };
                (a, next)
            }
            Mode::Release(n) => {
                (move_to(w, g, tcp, palm_yaw, -1.0, 0.5), if n >= 5 { Mode::Retreat } else { Mode::Release(n + 1) })
            }
            Mode::Retreat => (move_to(w, g, Vector::new(tcp.x, tcp.y, 0.16), palm_yaw, -1.0, 0.6), Mode::Retreat),
        };
        self.mode = next;
        a
    }

    fn run_expert_until_phase(&mut self, phase: u32) -> Result<(), EnvError> {
        let render = std::mem::replace(&mut self.cfg.render, false);
        let mut out =
            Err(EnvError::Backend(format!("the scripted expert did not reach phase {:?}", PHASES[phase as usize])));
        for _ in 0..MAX_STEPS {
            let p = self.flags_and_phase().1;
            if p == phase {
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

/// y_t from the stage flags and the TCP height — the same rule as [`crate::height_rule_controller`], so the
/// privileged labels and the paper's scripted oracle agree by construction.
fn phase_of(st: StageFlags, tcp_z: f64) -> u32 {
    if st.inserted {
        4
    } else if st.at_fixture {
        if tcp_z < INSERTION_HEIGHT { 3 } else { 2 }
    } else if st.picked {
        2
    } else if tcp_z < PICKUP_HEIGHT {
        1
    } else {
        0
    }
}

/// Rigidly move gripper + held connector so the plug is at the pre-insertion pose with the given error.
fn place_plug(s: &mut Scene, offset: [f32; 2], yaw: f32) {
    let cp = s.world.pose(s.connector);
    let conn_yaw = yaw_of(cp.rotation);
    let square = nearest_mod(0.0, conn_yaw, std::f32::consts::FRAC_PI_2);
    let want = Pose::from_parts(
        Vector::new(s.port.x + offset[0], s.port.y + offset[1], PORT_TOP + PRE_INSERT_CLEARANCE),
        Rotation::from_rotation_z(square + yaw - conn_yaw) * cp.rotation,
    );
    let delta = want * cp.inverse();
    let tcp = delta * s.gripper.tcp(&s.world);
    s.gripper.teleport(&mut s.world, tcp, &[s.connector]);
}

fn parse_protocol(p: Option<&str>) -> Result<Protocol, EnvError> {
    match p {
        None | Some("operator-aligned") => Ok(Protocol::OperatorAligned),
        Some("autonomous") => Ok(Protocol::Autonomous),
        Some(o) => {
            Err(EnvError::BadOption(format!("protocol {o:?}: expected \"operator-aligned\" or \"autonomous\"")))
        }
    }
}

impl Env for CableInsertion {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, options: &ResetOptions) -> Result<(Observation, StepInfo), EnvError> {
        let protocol = parse_protocol(options.protocol.as_deref())?;
        if options.init_state.is_some() {
            return Err(EnvError::BadOption("init_state: cable-insertion has no low-dimensional state".into()));
        }
        if let Some(t) = &options.task {
            return Err(EnvError::BadOption(format!("task {t:?}: cable-insertion has no task variants")));
        }
        let random_layout = manip::random_layout(options)?;
        let time_limit = manip::parse_time_limit(options, MAX_STEPS)?;
        self.protocol = protocol;
        self.time_limit = time_limit;
        self.build(seed, random_layout);
        self.noise_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_0fe4_be47);
        self.handoff_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x00a1_19ed);
        match options.entry_state.as_deref() {
            None => {}
            Some("pickup") => {
                self.run_expert_until_phase(1)?;
                let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x00e4_7e55);
                let s = self.scene.as_mut().expect("built");
                let tcp = s.gripper.tcp(&s.world);
                let d = Vector::new(rng.random_range(-0.002..0.002), rng.random_range(-0.002..0.002), 0.0);
                let r = Rotation::from_rotation_z(rng.random_range(-0.03..0.03)) * tcp.rotation;
                s.gripper.teleport(&mut s.world, Pose::from_parts(tcp.translation + d, r), &[]);
                self.mode = Mode::Align;
            }
            Some("insertion") => {
                // The standardized insertion entry is the operator-aligned handoff pose, whatever the protocol.
                let p = self.protocol;
                self.protocol = Protocol::OperatorAligned;
                self.run_expert_until_phase(3)?;
                self.maybe_handoff(3);
                self.protocol = p;
            }
            Some(e) => {
                return Err(EnvError::BadOption(format!(
                    "entry_state {e:?}: cable-insertion supports \"pickup\" and \"insertion\""
                )));
            }
        }
        self.t = 0;
        let obs = self.observation();
        let (stages, phase, _) = self.flags_and_phase();
        let state = Some(self.connector_state());
        Ok((obs, StepInfo { privileged_phase: Some(phase), stages, state, action_clamped: false }))
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        if !self.running {
            return Err(EnvError::NotRunning);
        }
        let s = self.scene.as_mut().ok_or(EnvError::NotRunning)?;
        let clamped = manip::apply_action(&self.spec, &mut s.world, &mut s.gripper, action)?;
        self.t += 1;
        self.update_pinch();
        let (_, phase, _) = self.flags_and_phase();
        self.maybe_handoff(phase);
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
            info: StepInfo {
                privileged_phase: Some(phase),
                stages,
                state: Some(self.connector_state()),
                action_clamped: clamped,
            },
        })
    }
}

impl SimEnv for CableInsertion {
    fn expert_action(&mut self) -> Vec<f32> {
        let a = self.expert_clean();
        add_noise(a, self.cfg.expert_noise, &mut self.noise_rng)
    }

    fn expert_action_pair(&mut self) -> (Vec<f32>, Vec<f32>) {
        let a = self.expert_clean();
        (a.to_vec(), add_noise(a, self.cfg.expert_noise, &mut self.noise_rng))
    }
}
