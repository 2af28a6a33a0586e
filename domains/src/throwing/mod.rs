//! The throwing domain: balls with hidden properties thrown past a shelf (DESIGN §5.1).
//!
//! - [`ThrowSimulator`] simulates one planar throw with rapier3d and returns the final x of the
//!   ball ([`ThrowOutcome`]); [`ThrowSimulator::trajectory`] also records every step;
//! - [`Ball`] holds the per-ball properties, [`HiddenProperties`] says which of them are latent
//!   and samples them, [`Throw`] is the action (angle, spin; positive spin is topspin);
//! - [`ThrowDataset`] generates (in parallel, deterministically), saves and loads data sets;
//! - [`model`] is the model program, [`env`](mod@env) the adaptation environment and the goal task.
//!
//! Free flight away from surfaces and steady rolling on a flat surface are integrated by ofm
//! with exactly the laws (and, for rolling, the step order) rapier applies; rapier handles every
//! contact event. `ThrowSimulator::fast_rolling(false)` keeps rapier for the whole roll (the
//! two agree within 0.6 mm on 500 random throws; `domains/tests/throwing_fast_path.rs`).
//!
//! # Physics
//!
//! The world is y-up and the throw goes towards +x in the x–y plane. The ball is a solid
//! sphere of mass `m` = 1 kg and inertia `I = 2/5·m·r²`, released with its centre at
//! `(0, 0.25 m)` at 5 m/s, at the throw's angle above the horizontal, with angular velocity
//! `(0, 0, −spin)`. Nothing pushes it out of the plane; after each rapier step its state is
//! projected back onto the plane anyway (rapier's f32 contact normals carry ~1e-24
//! out-of-plane components). The axes are not locked instead, because with locked rotations
//! rapier 0.36 applies no friction on the first step of a new contact.
//!
//! - **Drag** (PyBullet's multibody damping), every step, in the air and on the ground: a
//!   force `−m·v·d·(1 + ‖v‖)` and a torque `−I·ω·d_ω·(1 + ‖ω‖)`, `d_ω` = 1e-5.
//! - **Rolling resistance** (rapier has none): while the ball touches a surface, a torque of
//!   magnitude `μ·N` against its rolling spin, `N` being the contact's normal impulse over the
//!   step divided by `dt` and `μ` the ball's coefficient (metres, as in Bullet) times the
//!   surface's [`Surface::rolling_scale`]. It is applied as the angular impulse `μ·J` at the
//!   end of the step, capped so that it can bring the spin to zero but never reverse it. Like
//!   Bullet's, it also acts during impacts, where `J` is large.
//! - **Materials**: rapier's `Multiply` combine rule with the ball's coefficients set to 1, so
//!   the effective pair coefficients are exactly the surfaces': ground friction 0.8,
//!   restitution 0.5, full rolling resistance; shelf friction 0.4, restitution 0.5, half the
//!   rolling resistance.
//! - **No slow rebounds**: rapier has no restitution velocity threshold (every new contact
//!   bounces), so a contact-modification hook zeroes the restitution of a contact the ball
//!   approaches slower than 0.2 m/s, like Bullet's `restitutionVelocityThreshold`.
//! - **Shelf**: a static box 0.2 m high whose front face is at x = 1 m, extending to x = 21 m.
//! - **Time**: steps of 1/240 s (rapier: 4 substeps); the run stops once the linear speed has
//!   stayed below 0.01 m/s for 11 consecutive steps, or at 5 s. The outcome is the final x of
//!   the ball's centre; optional Gaussian noise is added by
//!   [`ThrowSimulator::simulate_noisy`] from an explicit RNG.
//!
//! # Free flight and rapier
//!
//! Rapier integrates velocities with symplectic Euler per substep, which at 240 Hz with four
//! substeps misplaces a one-second flight by `g·(dt/4)·t/2 ≈ 5 mm`. While the ball is farther
//! from every surface than two steps of travel plus 5 mm, no contact can arise within the
//! step, and the simulator integrates the same force law itself with classical RK4 in `f64`
//! (error ~1e-9 m per flight). Closer than that, rapier steps the ball; its contact
//! prediction distance covers two steps of travel at the fastest possible speed, so every
//! impact is met by a speculative contact rather than a penetration. The ball returns to free
//! flight after a step in which no surface pushed on it, once it is clear again.
//!
//! Rapier's warm start is disabled: on a separating contact (a ball leaving the shelf face)
//! rapier integrates positions with the warm-started velocity and then removes it, lifting the
//! ball without velocity (up to 1e-3 J of spurious energy per event was measured). A single
//! sphere on static surfaces converges without warm start; mechanical energy then never rises
//! by more than ~1e-6 J (f32 rounding), and outcomes move by ~0.2 mm (median).

mod ball;
mod data;
mod error;
mod sim;

pub use ball::{
    Ball, DEFAULT_DRAG, DEFAULT_RADIUS, DEFAULT_ROLLING, HiddenProperties, MAX_THROW_ANGLE,
    MAX_THROW_SPIN, MIN_THROW_ANGLE, Throw,
};
pub use data::{ThrowDataset, ThrowRecord};
pub use error::ThrowError;
pub use sim::{BallState, Shelf, Surface, ThrowOutcome, ThrowSimulator, Trajectory};

pub mod env;
pub mod model;
