//! The parallel-jaw gripper: a dynamic palm pulled by a force-limited Cartesian impedance (a stiff spring to a
//! kinematic anchor that the 7-D delta actions move), and two *dynamic* fingers on prismatic force motors. A grasp
//! holds only through contact and Coulomb friction — there is no weld on command. The arm's force limit matters:
//! an infinitely strong kinematic palm would crush a connector through a port rim it should jam on.

use crate::world::{self, GRIPPER, SUBSTEPS, Shape, World};
use rapier3d::prelude::*;

/// Geometry and drive of a gripper (per task: the opening is sized to the objects, so grasps need mm precision).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GripperParams {
    /// Maximum half-opening: distance of each finger's inner face from the centre line (m).
    pub max_half_open: f32,
    /// Finger thickness along the closing axis (m).
    pub finger_thickness: f32,
    /// Finger width across the closing axis (m).
    pub finger_width: f32,
    /// Finger length (m).
    pub finger_length: f32,
    /// Height of the tool centre point above the finger tips (m).
    pub tcp_above_tips: f32,
    /// Maximum squeeze force per finger (N).
    pub max_force: f32,
    /// Force limit of the arm's Cartesian impedance, per axis (N).
    pub arm_max_force: f32,
    /// Translation per control step at |action| = 1 (m).
    pub dpos_scale: f32,
    /// Rotation per control step at |action| = 1 (rad).
    pub drot_scale: f32,
    /// Workspace lower corner for the TCP (m).
    pub ws_low: Vector,
    /// Workspace upper corner for the TCP (m).
    pub ws_high: Vector,
}

/// A gripper living in a [`World`].
pub struct Gripper {
    /// Parameters.
    pub p: GripperParams,
    /// Dynamic palm; its origin is the tool centre point (TCP).
    pub palm: RigidBodyHandle,
    /// Kinematic anchor the palm is sprung to (the commanded TCP pose).
    pub anchor: RigidBodyHandle,
    /// Fingers: index 0 on the palm's −x side, 1 on +x.
    pub fingers: [RigidBodyHandle; 2],
    /// Finger colliders.
    pub finger_colliders: [ColliderHandle; 2],
    joints: [ImpulseJointHandle; 2],
    /// Palm pose the current control step moves towards.
    target: Pose,
    start: Pose,
}

const FINGER_COLOR: [f32; 3] = [0.15, 0.15, 0.17];
const PALM_COLOR: [f32; 3] = [0.55, 0.56, 0.6];
/// Pad friction (rubber).
const FINGER_FRICTION: f32 = 1.2;
/// Motor stiffness (N/m) and damping (N·s/m) of the finger position drive.
const MOTOR_K: f32 = 3000.0;
const MOTOR_C: f32 = 40.0;
/// Furthest the anchor may lead the palm beyond one full step (m).
const MAX_LEAD: f32 = 0.003;
/// Relative squeeze-force change per metre of finger asymmetry (1 mm → 50 %).
const SYNC_GAIN: f32 = 500.0;
/// Relative squeeze-force change per m/s of asymmetry rate: ≈ critical damping of the synchronized pair.
const SYNC_DAMPING: f32 = 4.0;
/// Arm impedance: palm mass (kg), spring (N/m) and damping (N·s/m, ≈ critical).
const PALM_MASS: f32 = 1.0;
const ARM_K: f32 = 8000.0;
const ARM_C: f32 = 180.0;

impl Gripper {
    /// Build the gripper with its TCP at `tcp` (fingers open).
    pub fn new(w: &mut World, p: GripperParams, tcp: Pose) -> Self {
        let palm_hz = 0.008;
        let finger_top = p.finger_length - p.tcp_above_tips;
        let palm_local = Pose::translation(0.0, 0.0, finger_top + palm_hz);
        let palm_half = Vector::new(p.max_half_open + p.finger_thickness, p.finger_width / 2.0, palm_hz);
        let palm_volume = 8.0 * palm_half.x * palm_half.y * palm_half.z;
        let (palm, _) = w.add(
            // The arm compensates its own weight, so the palm carries no gravity.
            RigidBodyBuilder::dynamic().pose(tcp).gravity_scale(0.0).can_sleep(false),
            Shape::Cuboid(palm_half),
            palm_local,
            GRIPPER,
            0.5,
            PALM_MASS / palm_volume,
            PALM_COLOR,
        );
        let anchor = w.phys.bodies.insert(RigidBodyBuilder::kinematic_position_based().pose(tcp));
        let mut arm = GenericJointBuilder::new(JointAxesMask::ANG_AXES).contacts_enabled(false);
        for axis in [JointAxis::LinX, JointAxis::LinY, JointAxis::LinZ] {
            arm = arm
                .motor_model(axis, MotorModel::ForceBased)
                .motor_position(axis, 0.0, ARM_K, ARM_C)
                .motor_max_force(axis, p.arm_max_force);
        }
        w.phys.impulse_joints.insert(anchor, palm, arm, true);
        let zc = finger_top - p.finger_length / 2.0;
        let half = Vector::new(p.finger_thickness / 2.0, p.finger_width / 2.0, p.finger_length / 2.0);
        let mut fingers = [palm; 2];
        let mut fcs = [ColliderHandle::invalid(); 2];
        let mut joints = [ImpulseJointHandle::invalid(); 2];
        for (i, sign) in [-1.0f32, 1.0].into_iter().enumerate() {
            let d = p.max_half_open + p.finger_thickness / 2.0;
            let local = Pose::translation(sign * d, 0.0, zc);
            let (f, c) = w.add(
                RigidBodyBuilder::dynamic()
                    .pose(tcp * local)
                    .can_sleep(false)
                    .angular_damping(2.0)
                    .ccd_enabled(true),
                Shape::Cuboid(half),
                Pose::IDENTITY,
                GRIPPER,
                FINGER_FRICTION,
                // ~0.1 kg per finger: a lighter finger driven at `max_force` crosses a box wall within one substep.
                0.1 / (p.finger_thickness * p.finger_width * p.finger_length),
                FINGER_COLOR,
            );
            let lo = p.finger_thickness / 2.0;
            let hi = p.max_half_open + p.finger_thickness / 2.0;
            let joint = PrismaticJointBuilder::new(Vector::new(sign, 0.0, 0.0))
                .local_anchor1(Vector::new(0.0, 0.0, zc))
                .local_anchor2(Vector::ZERO)
                .limits([lo, hi])
                .motor_model(MotorModel::ForceBased)
                .motor_position(hi, MOTOR_K, MOTOR_C)
                .motor_max_force(p.max_force)
                .contacts_enabled(false);
            joints[i] = w.phys.impulse_joints.insert(palm, f, joint, true);
            fingers[i] = f;
            fcs[i] = c;
        }
        Self { p, palm, anchor, fingers, finger_colliders: fcs, joints, target: tcp, start: tcp }
    }

    /// TCP pose.
    pub fn tcp(&self, w: &World) -> Pose {
        w.pose(self.palm)
    }

    /// Half-opening of each finger: distance of its inner face from the palm centre line (m).
    pub fn finger_openings(&self, w: &World) -> [f32; 2] {
        let palm = self.tcp(w);
        let mut out = [0.0; 2];
        for (i, sign) in [-1.0f32, 1.0].into_iter().enumerate() {
            let local = palm.inverse_transform_point(w.pose(self.fingers[i]).translation);
            out[i] = sign * local.x - self.p.finger_thickness / 2.0;
        }
        out
    }

    /// Apply a clamped 7-D action: set the palm's target pose for this control step and the finger drive.
    /// The gripper component maps −1 → fully open, +1 → fully closed (squeezing at `max_force`).
    pub fn command(&mut self, w: &mut World, a: &[f32; 7]) {
        // Step the anchor (so a steady load such as a held part's weight is carried without a steady error), but
        // keep it within `MAX_LEAD` of the palm: a blocked palm then pushes with a bounded force and does not jump
        // when it comes free.
        let anchor = w.pose(self.anchor);
        let palm = self.tcp(w).translation;
        let dpos = Vector::new(a[0], a[1], a[2]) * self.p.dpos_scale;
        let drot = Vector::new(a[3], a[4], a[5]) * self.p.drot_scale;
        let lead = (anchor.translation + dpos - palm).clamp_length_max(MAX_LEAD + self.p.dpos_scale);
        let t = (palm + lead).clamp(self.p.ws_low, self.p.ws_high);
        let r = (Rotation::from_scaled_axis(drot) * anchor.rotation).normalize();
        self.start = w.pose(self.anchor);
        self.target = Pose::from_parts(t, r);
        // Binary gripper (a₆ > 0 closes, otherwise fully open), as LIBERO evaluations binarize the gripper action:
        // with a proportional opening a policy's −0.8 instead of −1 narrows the 70 mm jaw to 63 mm, which no
        // longer passes over a 62 mm item — a failure of the action's amplitude, not of the grasp's precision.
        let open = if a[6] > 0.0 { 0.0 } else { self.p.max_half_open };
        let d = open + self.p.finger_thickness / 2.0;
        for j in self.joints {
            if let Some(joint) = w.phys.impulse_joints.get_mut(j, true) {
                joint.data.set_motor_position(JointAxis::LinX, d, MOTOR_K, MOTOR_C);
            }
        }
    }

    /// Set the palm's kinematic target for substep `k` (1-based) of the control step: a straight interpolation,
    /// so the palm sweeps rather than jumps.
    pub fn drive(&self, w: &mut World, k: usize) {
        let s = k as f32 / SUBSTEPS as f32;
        let pose = Pose::from_parts(
            self.start.translation.lerp(self.target.translation, s),
            self.start.rotation.slerp(self.target.rotation, s),
        );
        w.phys.bodies[self.anchor].set_next_kinematic_position(pose);
        // A real parallel gripper is mechanically synchronized (one motor, symmetric linkage), so a held part stays
        // centred. Two independent force-saturated motors are neutral to a sideways shift of the finger pair; shift
        // the squeeze towards the finger that is further out to emulate the linkage, keeping the total force.
        let o = self.finger_openings(w);
        let palm = &w.phys.bodies[self.palm];
        let x = palm.rotation() * Vector::X;
        let vp = palm.linvel();
        let rate: [f32; 2] = std::array::from_fn(|i| {
            let sign = if i == 0 { -1.0 } else { 1.0 };
            sign * (w.phys.bodies[self.fingers[i]].linvel() - vp).dot(x)
        });
        let mean = (o[0] + o[1]) / 2.0;
        let mean_rate = (rate[0] + rate[1]) / 2.0;
        for (i, j) in self.joints.into_iter().enumerate() {
            let sync = SYNC_GAIN * (o[i] - mean) + SYNC_DAMPING * (rate[i] - mean_rate);
            let f = self.p.max_force * (1.0 + sync).clamp(0.2, 1.8);
            if let Some(joint) = w.phys.impulse_joints.get_mut(j, false) {
                joint.data.set_motor_max_force(JointAxis::LinX, f);
            }
        }
    }

    /// Teleport the palm, and the fingers with it, to `tcp` (no sweep); velocities zeroed. Used only to construct
    /// reset and phase-entry states. Returns the rigid transform applied.
    pub fn teleport(&mut self, w: &mut World, tcp: Pose, carry: &[RigidBodyHandle]) -> Pose {
        let delta = tcp * self.tcp(w).inverse();
        for &h in [self.palm, self.anchor].iter().chain(self.fingers.iter()).chain(carry) {
            let b = &mut w.phys.bodies[h];
            let np = delta * *b.position();
            b.set_position(np, true);
            b.set_linvel(Vector::ZERO, true);
            b.set_angvel(Vector::ZERO, true);
        }
        w.phys.bodies[self.anchor].set_next_kinematic_position(tcp);
        self.start = tcp;
        self.target = tcp;
        delta
    }

    /// 8-D proprioception: TCP position (3), axis-angle of the palm rotation (3), finger openings (2).
    pub fn proprio(&self, w: &World) -> Vec<f32> {
        let tcp = self.tcp(w);
        let aa = tcp.rotation.to_scaled_axis();
        let o = self.finger_openings(w);
        vec![tcp.translation.x, tcp.translation.y, tcp.translation.z, aa.x, aa.y, aa.z, o[0], o[1]]
    }

    /// Whether both fingers touch collider `c`.
    pub fn pinches(&self, w: &World, c: ColliderHandle) -> bool {
        self.finger_colliders.iter().all(|&f| w.touching(f, c))
    }

    /// Whether both fingers touch collider `c` and both have closed in from the full opening by more than 2 mm:
    /// a grasp that somebody commanded, not an item that drifted between open fingers.
    pub fn closed_on(&self, w: &World, c: ColliderHandle) -> bool {
        self.pinches(w, c) && self.finger_openings(w).iter().all(|&o| o < self.p.max_half_open - 0.002)
    }

    /// Whether either finger touches collider `c`.
    pub fn touches(&self, w: &World, c: ColliderHandle) -> bool {
        self.finger_colliders.iter().any(|&f| w.touching(f, c))
    }

    /// Yaw of the palm.
    pub fn yaw(&self, w: &World) -> f32 {
        world::yaw_of(self.tcp(w).rotation)
    }
}

/// Parse and clamp a 7-D manipulation action: returns the clamped action and whether anything was clamped.
/// Out-of-range components are clamped to [−1, 1] (documented behaviour); length and finiteness are checked by
/// the caller through [`routerlt_core::check_action`].
pub fn clamp7(a: &[f32]) -> ([f32; 7], bool) {
    let mut out = [0.0; 7];
    let mut clamped = false;
    for (o, &x) in out.iter_mut().zip(a) {
        let c = x.clamp(-1.0, 1.0);
        clamped |= c != x;
        *o = c;
    }
    (out, clamped)
}
