//! The rapier world every manipulation task builds on: mm-scale integration settings, materials, collision
//! groups, and the list of visual primitives the renderer draws.

use rapier3d::prelude::*;

/// Physics substep, seconds. 240 Hz keeps 1 mm-clearance contacts stable at `length_unit` 0.01.
pub const PHYSICS_DT: f32 = 1.0 / 240.0;
/// Control period, seconds (20 Hz, as LIBERO).
pub const CONTROL_DT: f32 = 0.05;
/// Physics substeps per control step.
pub const SUBSTEPS: usize = 12;

/// Collision group of the gripper bodies (palm, fingers): they never collide with each other.
pub const GRIPPER: Group = Group::GROUP_1;
/// Collision group of fixed scenery (table, basket, fixture).
pub const SCENERY: Group = Group::GROUP_2;
/// Collision group of movable objects.
pub const OBJECTS: Group = Group::GROUP_3;

/// Interaction groups for a collider of `member`.
pub fn groups(member: Group) -> InteractionGroups {
    let filter = if member == GRIPPER { SCENERY | OBJECTS } else { Group::ALL };
    InteractionGroups::new(member, filter, InteractionTestMode::And)
}

/// A primitive shape the renderer knows, in the body's local frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Shape {
    /// Box with half-extents.
    Cuboid(Vector),
    /// Cylinder along local z: radius, half-height.
    Cylinder(f32, f32),
}

/// One visual primitive attached to a rigid body.
#[derive(Clone, Debug)]
pub struct Visual {
    /// Body it moves with.
    pub body: RigidBodyHandle,
    /// Pose relative to the body.
    pub local: Pose,
    /// Shape.
    pub shape: Shape,
    /// Base colour (linear-ish RGB in 0..=1).
    pub color: [f32; 3],
}

/// A rapier world plus the visuals to draw.
pub struct World {
    /// The rapier world.
    pub phys: PhysicsWorld,
    /// Everything the cameras see.
    pub visuals: Vec<Visual>,
}

impl Default for World {
    fn default() -> Self {
        Self::new()
    }
}

impl World {
    /// An empty world with the mm-scale settings and z-up gravity.
    pub fn new() -> Self {
        let mut phys = PhysicsWorld::new();
        phys.gravity = Vector::new(0.0, 0.0, -9.81);
        let ip = &mut phys.integration_parameters;
        ip.dt = PHYSICS_DT;
        // Objects are centimetres across: at the default unit the 20 mm prediction distance and 5 mm slop would
        // swallow a 1 mm clearance.
        ip.length_unit = 0.01;
        ip.friction_model = FrictionModel::Coulomb;
        ip.num_solver_iterations = 4;
        // Stiffer contacts than the defaults (30 Hz): soft contacts scale with the effective mass, and a 25 g
        // connector squeezed at 12 N sank 8 mm into the fingers.
        ip.contact_softness = SpringCoefficients { natural_frequency: 200.0, damping_ratio: 5.0 };
        ip.static_contact_softness = SpringCoefficients { natural_frequency: 200.0, damping_ratio: 5.0 };
        // A squeezing finger slides along its contact for the whole grasp; recycled manifolds went stale and let
        // the fingers sink through the item.
        ip.contact_recycling = false;
        // 1 mm speculative margin: a closing finger moves ~1.5 mm per substep.
        ip.normalized_prediction_distance = 0.1;
        // 0.1 m/s penetration recovery (the default 3·length_unit = 3 cm/s cannot undo a squeeze).
        ip.normalized_max_corrective_velocity = 10.0;
        Self { phys, visuals: Vec::new() }
    }

    /// Insert a body with one collider of `shape` at `local`, and register its visual.
    #[allow(clippy::too_many_arguments)]
    pub fn add(
        &mut self,
        body: RigidBodyBuilder,
        shape: Shape,
        local: Pose,
        member: Group,
        friction: f32,
        density: f32,
        color: [f32; 3],
    ) -> (RigidBodyHandle, ColliderHandle) {
        let h = self.phys.bodies.insert(body);
        let c = self.attach(h, shape, local, member, friction, density, color);
        (h, c)
    }

    /// Attach another collider (and visual) to an existing body.
    #[allow(clippy::too_many_arguments)]
    pub fn attach(
        &mut self,
        body: RigidBodyHandle,
        shape: Shape,
        local: Pose,
        member: Group,
        friction: f32,
        density: f32,
        color: [f32; 3],
    ) -> ColliderHandle {
        let cb = match shape {
            Shape::Cuboid(he) => ColliderBuilder::cuboid(he.x, he.y, he.z).position(local),
            // parry cylinders stand along local y; turn them to z.
            Shape::Cylinder(r, hh) => ColliderBuilder::cylinder(hh, r)
                .position(local * Pose::rotation(Vector::new(std::f32::consts::FRAC_PI_2, 0.0, 0.0))),
        };
        let cb = cb.friction(friction).density(density).collision_groups(groups(member)).restitution(0.0);
        let c = self.phys.colliders.insert_with_parent(cb, body, &mut self.phys.bodies);
        self.visuals.push(Visual { body, local, shape, color });
        c
    }

    /// Add a fixed box (scenery).
    pub fn fixed_box(&mut self, center: Vector, half: Vector, friction: f32, color: [f32; 3]) -> ColliderHandle {
        let b = RigidBodyBuilder::fixed().translation(center);
        self.add(b, Shape::Cuboid(half), Pose::IDENTITY, SCENERY, friction, 1000.0, color).1
    }

    /// Advance one physics substep.
    pub fn substep(&mut self) {
        self.phys.step();
    }

    /// Pose of a body.
    pub fn pose(&self, h: RigidBodyHandle) -> Pose {
        *self.phys.bodies[h].position()
    }

    /// Whether two colliders touch (an active contact this substep).
    pub fn touching(&self, a: ColliderHandle, b: ColliderHandle) -> bool {
        self.phys.narrow_phase.contact_pair(a, b).is_some_and(|p| p.has_any_active_contact())
    }
}

/// Yaw (rotation about world z) of a rotation, in (−π, π].
pub fn yaw_of(r: Rotation) -> f32 {
    let x = r * Vector::X;
    x.y.atan2(x.x)
}

/// Wrap an angle to (−π, π].
pub fn wrap_pi(a: f32) -> f32 {
    let t = std::f32::consts::TAU;
    let w = (a + std::f32::consts::PI).rem_euclid(t) - std::f32::consts::PI;
    if w <= -std::f32::consts::PI { w + t } else { w }
}

/// The representative of `target` modulo `period` closest to `current`.
pub fn nearest_mod(target: f32, current: f32, period: f32) -> f32 {
    let d = (target - current).rem_euclid(period);
    if d > period / 2.0 { current + d - period } else { current + d }
}
