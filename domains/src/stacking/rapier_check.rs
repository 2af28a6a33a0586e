//! Stability by rigid-body simulation with rapier3d: the validation of the closed form.
//!
//! Each block is a dynamic cuboid whose mass properties are set explicitly (the given mass, the
//! COM offset, and uniform-box moments about the COM); the ground is a static box with its top
//! face at z = 0; blocks start exactly touching, at rest. The tower is simulated for
//! [`RapierConfig::duration`] seconds and called *fallen* as soon as some interface *opens*:
//! block `k`, seen from the frame of its support (the ground for block 0, block `k − 1`
//! otherwise), tilts more than [`RapierConfig::tilt_threshold`] or its centre moves more than
//! [`RapierConfig::displacement_threshold`] from where it started. Measuring relative to the
//! support makes a group of blocks toppling together open only the interface it pivots on.
//!
//! Contacts: rapier's soft contacts have a stiffness proportional to the contact's effective
//! mass, so a heavy group resting on a light block leans under load; with the defaults (30 Hz,
//! 60 Hz against fixed bodies) towers whose COM is well inside the support rock over and fall.
//! We give all contacts the same 120 Hz natural frequency (damping ratio 10), take 4 substeps
//! per 1/240 s step, and disable contact recycling (its default 5 cm pose tolerance is the size
//! of a block). Measured on 5000 random towers whose smallest |margin| exceeds 2 mm: 99.9 %
//! agreement with the closed form, all disagreements being stable towers that lean over
//! (a 2–5 mm margin under a tall group); standing towers lean at most 0.03 rad and move at most
//! 2.2 mm relative to their support; falls are detected within 0.62 s. With 1/120 s steps
//! (same 4 substeps) agreement drops to 99.5 %.

use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

use super::tower::Tower;

/// Why a simulation could not run or gave no answer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RapierError {
    /// A configuration field is out of range.
    #[error("invalid rapier config: {field} = {value} ({requirement})")]
    Config {
        /// Field name.
        field: &'static str,
        /// The offending value.
        value: f64,
        /// What it must satisfy.
        requirement: &'static str,
    },
    /// The simulation produced non-finite body states (rapier quarantined them).
    #[error("the simulation diverged (non-finite state) at step {step}")]
    Diverged {
        /// Step index.
        step: usize,
    },
}

/// Simulation settings. Defaults are those validated against the closed form (see the
/// `stacking_physics` integration test).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RapierConfig {
    /// Step length (s); default 1/240 (with 1/120 loaded towers lean more: 0.5 % false falls).
    pub dt: f64,
    /// Solver substeps per step (rapier's `num_solver_iterations`); default 4.
    pub substeps: usize,
    /// Simulated time (s); default 1.5. A block group whose combined COM is 2 mm beyond the
    /// edge tilts past the threshold within ~0.8 s even in the tallest towers (measured: 0.62 s).
    pub duration: f64,
    /// Contact natural frequency (Hz), for block–block and block–ground contacts; default 120.
    pub contact_frequency: f64,
    /// Contact damping ratio; default 10 (rapier's own default ratio).
    pub contact_damping_ratio: f64,
    /// Friction coefficient of every collider; default 0.6 (wood on wood).
    pub friction: f64,
    /// Fallen if any block's up axis tilts more than this relative to its support (rad);
    /// default 0.15 (≈ 8.6°), five times the largest lean of a standing tower.
    pub tilt_threshold: f64,
    /// Fallen if any block's centre moves more than this relative to its support (m); default
    /// 0.02, nine times the largest such motion of a standing tower.
    pub displacement_threshold: f64,
    /// Stop as soon as a fall is detected (default true); otherwise simulate the full duration.
    pub stop_at_fall: bool,
}

impl Default for RapierConfig {
    fn default() -> Self {
        RapierConfig {
            dt: 1.0 / 240.0,
            substeps: 4,
            duration: 1.5,
            contact_frequency: 120.0,
            contact_damping_ratio: 10.0,
            friction: 0.6,
            tilt_threshold: 0.15,
            displacement_threshold: 0.02,
            stop_at_fall: true,
        }
    }
}

impl RapierConfig {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<(), RapierError> {
        let pos = |field, value: f64| {
            if value.is_finite() && value > 0.0 {
                Ok(())
            } else {
                Err(RapierError::Config {
                    field,
                    value,
                    requirement: "must be positive and finite",
                })
            }
        };
        pos("dt", self.dt)?;
        pos("duration", self.duration)?;
        pos("contact_frequency", self.contact_frequency)?;
        pos("tilt_threshold", self.tilt_threshold)?;
        pos("displacement_threshold", self.displacement_threshold)?;
        if self.substeps == 0 {
            return Err(RapierError::Config {
                field: "substeps",
                value: 0.0,
                requirement: "must be at least 1",
            });
        }
        for (field, value) in [
            ("contact_damping_ratio", self.contact_damping_ratio),
            ("friction", self.friction),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(RapierError::Config {
                    field,
                    value,
                    requirement: "must be finite and >= 0",
                });
            }
        }
        Ok(())
    }
}

/// What the simulation showed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RapierOutcome {
    /// Whether a fall was detected.
    pub fallen: bool,
    /// The lowest interface that had opened at least half a threshold when the fall was
    /// detected (comparable to the closed form's `first_failure`; when several interfaces are
    /// unstable the upper groups often topple first, so the two may differ).
    pub first_failure: Option<usize>,
    /// Simulated time at detection (s).
    pub fall_time: Option<f64>,
    /// Largest relative tilt seen at any interface (rad).
    pub max_tilt: f64,
    /// Largest relative displacement seen at any interface (m).
    pub max_displacement: f64,
    /// Steps simulated.
    pub steps: usize,
}

/// Simulates `tower` and reports whether it falls.
pub fn simulate(tower: &Tower, config: &RapierConfig) -> Result<RapierOutcome, RapierError> {
    config.validate()?;
    let mut world = PhysicsWorld::new();
    world.gravity = Vector::new(0.0, 0.0, -9.81);
    let p = &mut world.integration_parameters;
    p.dt = config.dt as f32;
    p.num_solver_iterations = config.substeps;
    let soft = SpringCoefficients::new(
        config.contact_frequency as f32,
        config.contact_damping_ratio as f32,
    );
    p.contact_softness = soft;
    p.static_contact_softness = soft;
    p.contact_recycling = false;

    let friction = config.friction as f32;
    // Work relative to the bottom block so f32 keeps sub-micrometre resolution wherever the
    // tower stands (the physics is translation invariant).
    let origin = tower.positions()[0];
    // The ground must extend well beyond anything that can fall off the tower.
    let reach = tower
        .blocks()
        .iter()
        .zip(tower.positions())
        .map(|(b, p)| {
            let d = b.dims();
            (p[0] - origin[0]).abs().max((p[1] - origin[1]).abs()) + d[0].max(d[1]).max(d[2])
        })
        .sum::<f64>();
    let half = (10.0 * reach).max(1.0) as f32;
    let ground = world.bodies.insert(RigidBodyBuilder::fixed());
    world.colliders.insert_with_parent(
        ColliderBuilder::cuboid(half, half, 0.5)
            .translation(Vector::new(0.0, 0.0, -0.5))
            .friction(friction)
            .restitution(0.0),
        ground,
        &mut world.bodies,
    );

    let heights = tower.bottom_heights();
    let mut handles = Vec::with_capacity(tower.len());
    let mut start = Vec::with_capacity(tower.len());
    for (k, b) in tower.blocks().iter().enumerate() {
        let d = b.dims();
        let c = b.com();
        let inertia = b.box_inertia();
        let pos = tower.positions()[k];
        let centre = Vector::new(
            (pos[0] - origin[0]) as f32,
            (pos[1] - origin[1]) as f32,
            (heights[k] + 0.5 * d[2]) as f32,
        );
        let body = world.bodies.insert(
            RigidBodyBuilder::dynamic()
                .translation(centre)
                .can_sleep(false),
        );
        let props = MassProperties::new(
            Vector::new(c[0] as f32, c[1] as f32, c[2] as f32),
            b.mass() as f32,
            Vector::new(inertia[0] as f32, inertia[1] as f32, inertia[2] as f32),
        );
        world.colliders.insert_with_parent(
            ColliderBuilder::cuboid(0.5 * d[0] as f32, 0.5 * d[1] as f32, 0.5 * d[2] as f32)
                .mass_properties(props)
                .friction(friction)
                .restitution(0.0),
            body,
            &mut world.bodies,
        );
        handles.push(body);
        start.push(centre);
    }

    let n_steps = (config.duration / config.dt).ceil() as usize;
    let n = handles.len();
    let mut outcome = RapierOutcome {
        fallen: false,
        first_failure: None,
        fall_time: None,
        max_tilt: 0.0,
        max_displacement: 0.0,
        steps: 0,
    };
    let mut tilt = vec![0.0f64; n];
    let mut slip = vec![0.0f64; n];
    let mut poses: Vec<(Rotation, Vector)> = vec![(Rotation::IDENTITY, Vector::ZERO); n];
    for step in 0..n_steps {
        world.step();
        outcome.steps = step + 1;
        if !world.quarantine().is_empty() {
            return Err(RapierError::Diverged { step });
        }
        for (k, &h) in handles.iter().enumerate() {
            let rb = &world.bodies[h];
            poses[k] = (*rb.rotation(), rb.translation());
            if !(poses[k].0.is_finite() && poses[k].1.is_finite()) {
                return Err(RapierError::Diverged { step });
            }
        }
        for k in 0..n {
            // Motion of block k in the frame of what supports it: the ground for block 0,
            // block k − 1 otherwise. A group of blocks moving rigidly opens only the interface
            // it pivots on, and the lean of lower blocks under load is not counted twice.
            let (q, t) = poses[k];
            let (rel_q, rel_t, rel_t0) = if k == 0 {
                (q, t, start[0])
            } else {
                let (qb, tb) = poses[k - 1];
                let inv = qb.inverse();
                (inv * q, inv * (t - tb), start[k] - start[k - 1])
            };
            let up = rel_q * Vector::Z;
            tilt[k] = f64::from(up.z.clamp(-1.0, 1.0)).acos();
            slip[k] = f64::from((rel_t - rel_t0).length());
            outcome.max_tilt = outcome.max_tilt.max(tilt[k]);
            outcome.max_displacement = outcome.max_displacement.max(slip[k]);
        }
        let opened = |k: usize, frac: f64| {
            tilt[k] > frac * config.tilt_threshold || slip[k] > frac * config.displacement_threshold
        };
        if !outcome.fallen && (0..n).any(|k| opened(k, 1.0)) {
            outcome.fallen = true;
            outcome.fall_time = Some((step + 1) as f64 * config.dt);
            outcome.first_failure = (0..n).find(|&k| opened(k, 0.5));
            if config.stop_at_fall {
                break;
            }
        }
    }
    Ok(outcome)
}
