//! The throwing simulator; the physics it implements is described in the
//! [module documentation](super).

use rand::{Rng, RngExt};
use rand_distr::StandardNormal;
use rapier3d::prelude::{
    ActiveHooks, CoefficientCombineRule, ColliderBuilder, ColliderHandle,
    ContactModificationContext, PhysicsHooks, PhysicsWorld, RigidBodyBuilder, RigidBodyHandle,
    SharedShape, Vector,
};
use serde::{Deserialize, Serialize};

use super::{Ball, Throw, ThrowError};

mod rolling;

use rolling::{MAX_VERTICAL_SPEED, RollingLaw, RollingSetup, Support};

/// Contact material of a static surface, as the *effective* coefficients of the ball–surface
/// pair (the ball itself contributes a factor of 1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Surface {
    /// Coulomb friction coefficient of the pair.
    pub friction: f64,
    /// Restitution coefficient of the pair (for approaches faster than the threshold).
    pub restitution: f64,
    /// Factor applied to the ball's rolling-resistance coefficient on this surface.
    pub rolling_scale: f64,
}

impl Surface {
    /// The ground: friction 0.8, restitution 0.5, the ball's full rolling resistance.
    pub const GROUND: Self = Self {
        friction: 0.8,
        restitution: 0.5,
        rolling_scale: 1.0,
    };
    /// The shelf: friction 0.4, restitution 0.5, half the ball's rolling resistance.
    pub const SHELF: Self = Self {
        friction: 0.4,
        restitution: 0.5,
        rolling_scale: 0.5,
    };

    fn validate(&self, what: &'static [&'static str; 3]) -> Result<(), ThrowError> {
        for (name, value) in what
            .iter()
            .zip([self.friction, self.restitution, self.rolling_scale])
        {
            if !(value.is_finite() && value >= 0.0) {
                return Err(ThrowError::InvalidSetting {
                    name,
                    value,
                    reason: "must be non-negative and finite",
                });
            }
        }
        if self.restitution > 1.0 {
            return Err(ThrowError::InvalidSetting {
                name: what[1],
                value: self.restitution,
                reason: "must not exceed 1 (a bounce may not gain energy)",
            });
        }
        Ok(())
    }
}

/// The obstacle: a static box on the ground whose vertical front face faces the thrower.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Shelf {
    /// x of the front face (m).
    pub front: f64,
    /// x of the far end (m).
    pub back: f64,
    /// Height of the top face above the ground (m).
    pub height: f64,
    /// Contact material.
    pub surface: Surface,
}

impl Default for Shelf {
    /// DESIGN §5.1: 0.2 m high, front face at x = 1, extending to x = 21, [`Surface::SHELF`].
    fn default() -> Self {
        Self {
            front: 1.0,
            back: 21.0,
            height: 0.2,
            surface: Surface::SHELF,
        }
    }
}

/// The result of one throw.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ThrowOutcome {
    /// Final x of the ball's centre (m), plus the outcome noise if any was asked for.
    pub distance: f64,
    /// Number of simulated steps.
    pub steps: usize,
    /// Simulated time (s): `steps · time_step`.
    pub time: f64,
    /// Whether the ball touched the shelf at any step.
    pub hit_shelf: bool,
    /// Whether the run ended because the ball came to rest (`false`: the time cap was hit).
    pub stopped: bool,
}

/// The state of the ball after one step, as recorded by [`ThrowSimulator::trajectory`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BallState {
    /// Time since release (s).
    pub time: f64,
    /// Position of the centre (m), `[x, y]` (y is the height).
    pub position: [f64; 2],
    /// Linear velocity (m/s), `[vx, vy]`.
    pub velocity: [f64; 2],
    /// Angular velocity about +z (rad/s); a ball rolling towards +x has a negative value.
    pub angular_velocity: f64,
    /// Normal impulse (N·s) of the ground on the ball during the step leading to this state.
    pub ground_impulse: f64,
    /// Normal impulse (N·s) of the shelf on the ball during the step leading to this state.
    pub shelf_impulse: f64,
    /// Whether the step was resolved by rapier (`false`: by the simulator's own integrators,
    /// RK4 in free flight or the 1-D map of the rolling fast path).
    pub rapier: bool,
}

impl BallState {
    /// Whether a surface pushed on the ball during the step leading to this state.
    #[must_use]
    pub fn touching(&self) -> bool {
        self.ground_impulse > 0.0 || self.shelf_impulse > 0.0
    }
}

/// A recorded throw: the release state, the state after every step, and the outcome.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    /// `states[0]` is the release state, `states[k]` the state after step `k`.
    pub states: Vec<BallState>,
    /// The outcome of the throw (never noisy).
    pub outcome: ThrowOutcome,
}

/// A deterministic simulator of the throwing domain with the physics of DESIGN §5.1,
/// described in the [module documentation](super).
///
/// # Rolling fast path
///
/// Most steps of a throw are the ball rolling on the ground or the shelf top, and a rapier
/// step costs ~40 k instructions. Once rapier's ball has been rolling steadily on a flat
/// surface — exactly one surface pushing with the resting impulse `m·g·dt`, no vertical
/// motion, no slip, and three consecutive rapier steps reproduced by the 1-D rolling map to
/// `f32` rounding — the simulator takes the steps itself with that map: the same forces
/// (drag, angular drag, rolling resistance `μ·m·g`, friction enforcing the no-slip
/// constraint with the sphere's inertia `2/5·m·r²`, i.e. effective mass `7/5·m`), applied in
/// `f64` in exactly rapier's order of operations, with rapier's lever arm (the ball rests
/// slightly sunk into the surface and rapier applies friction at mid-penetration). It hands
/// the exact state back to rapier before the ball can reach the shelf's face or an end of its
/// top face, and the stop rule and the time cap apply as usual. Rapier's rolling ball is not at
/// steady state above ~0.6 m/s (it sinks and spins fast); such rolls stay with rapier until
/// they slow down. On 500 random throws of default balls the outcomes agree with
/// [`fast_rolling(false)`](ThrowSimulator::fast_rolling) to 1e-6 m (median) and 0.6 mm (worst,
/// long rolls on the shelf top, where rapier's `f32` contact geometry in the frame of the 20 m
/// box decelerates the ball ~0.2 % less than the law says), with 89 instead of 296 rapier
/// steps per throw.
///
/// All settings have the documented defaults of [`ThrowSimulator::default`] and can be changed
/// with the builder methods; they are validated when a throw is simulated.
///
/// ```
/// use ofm_domains::throwing::{Ball, Throw, ThrowSimulator};
/// let sim = ThrowSimulator::default();
/// let ball = Ball::new(0.025, 1.0, 5e-4)?;
/// let throw = Throw::new(0.7, 0.0)?;
/// let outcome = sim.simulate(&ball, &throw)?;
/// assert!(outcome.distance > 0.0);
/// // Deterministic: the same inputs give bit-identical outcomes.
/// assert_eq!(outcome, sim.simulate(&ball, &throw)?);
/// // The same throw on flat ground, without the shelf:
/// let flat = ThrowSimulator::default().without_shelf().simulate(&ball, &throw)?;
/// assert!(!flat.hit_shelf);
/// # Ok::<(), ofm_domains::throwing::ThrowError>(())
/// ```
#[must_use]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ThrowSimulator {
    time_step: f64,
    max_time: f64,
    gravity: f64,
    mass: f64,
    release_height: f64,
    release_speed: f64,
    angular_drag: f64,
    stop_speed: f64,
    stop_steps: usize,
    restitution_threshold: f64,
    ground: Surface,
    shelf: Option<Shelf>,
    /// Absent from settings serialised before the fast path existed; those get it on.
    #[serde(default = "fast_rolling_default")]
    fast_rolling: bool,
}

/// The serde default of [`ThrowSimulator::fast_rolling`]: on, as in [`ThrowSimulator::default`].
fn fast_rolling_default() -> bool {
    true
}

impl Default for ThrowSimulator {
    /// DESIGN §5.1: `dt` = 1/240 s, at most 5 s, g = 9.81 m/s², mass 1 kg, release at height
    /// 0.25 m with speed 5 m/s, `d_ω` = 1e-5, stop below 0.01 m/s for 11 steps, no rebound
    /// below 0.2 m/s, [`Surface::GROUND`] and the default [`Shelf`]; the rolling fast path on.
    fn default() -> Self {
        Self {
            time_step: 1.0 / 240.0,
            max_time: 5.0,
            gravity: 9.81,
            mass: 1.0,
            release_height: 0.25,
            release_speed: 5.0,
            angular_drag: 1e-5,
            stop_speed: 0.01,
            stop_steps: 11,
            restitution_threshold: 0.2,
            ground: Surface::GROUND,
            shelf: Some(Shelf::default()),
            fast_rolling: true,
        }
    }
}

/// Clearance margin (m) of the hand-over between free flight and rapier.
///
/// The ball enters rapier once its clearance is at most two steps of travel plus this margin,
/// so no free-flight step can reach a surface; rapier's contact prediction distance is set to
/// two steps of travel at the fastest possible speed plus twice this margin, so every impact
/// is met by a speculative contact instead of a penetration.
const HANDOVER_MARGIN: f64 = 0.005;
/// Out-of-plane drift (m) beyond which the ball is moved back onto the throw plane.
const OUT_OF_PLANE_TOLERANCE: f32 = 1e-7;
/// Half-thickness (m) of the shelf box across the throw plane (irrelevant to the planar motion).
const SHELF_HALF_DEPTH: f32 = 1.0;

impl ThrowSimulator {
    /// Time step (s); default 1/240.
    pub fn time_step(mut self, dt: f64) -> Self {
        self.time_step = dt;
        self
    }

    /// Time cap (s); default 5.
    pub fn max_time(mut self, seconds: f64) -> Self {
        self.max_time = seconds;
        self
    }

    /// Gravitational acceleration (m/s², pointing down); default 9.81.
    pub fn gravity(mut self, g: f64) -> Self {
        self.gravity = g;
        self
    }

    /// Ball mass (kg); default 1.
    pub fn mass(mut self, kg: f64) -> Self {
        self.mass = kg;
        self
    }

    /// Release height of the ball's centre (m); default 0.25.
    pub fn release_height(mut self, metres: f64) -> Self {
        self.release_height = metres;
        self
    }

    /// Release speed (m/s); default 5.
    pub fn release_speed(mut self, speed: f64) -> Self {
        self.release_speed = speed;
        self
    }

    /// Angular drag coefficient `d_ω`; default 1e-5.
    pub fn angular_drag(mut self, coefficient: f64) -> Self {
        self.angular_drag = coefficient;
        self
    }

    /// Speed (m/s) below which the ball counts as at rest; default 0.01.
    pub fn stop_speed(mut self, speed: f64) -> Self {
        self.stop_speed = speed;
        self
    }

    /// Number of consecutive resting steps that end the run; default 11.
    pub fn stop_steps(mut self, steps: usize) -> Self {
        self.stop_steps = steps;
        self
    }

    /// Approach speed (m/s) below which contacts do not rebound; default 0.2.
    pub fn restitution_threshold(mut self, speed: f64) -> Self {
        self.restitution_threshold = speed;
        self
    }

    /// Ground material; default [`Surface::GROUND`].
    pub fn ground(mut self, surface: Surface) -> Self {
        self.ground = surface;
        self
    }

    /// The obstacle, or `None` for flat ground only; default `Some(Shelf::default())`.
    pub fn shelf(mut self, shelf: Option<Shelf>) -> Self {
        self.shelf = shelf;
        self
    }

    /// Flat ground only: shorthand for `.shelf(None)`.
    pub fn without_shelf(self) -> Self {
        self.shelf(None)
    }

    /// Whether a ball rolling steadily on a flat surface is integrated by the 1-D rolling map
    /// instead of rapier; default `true`. `false` keeps rapier for every contact step: the
    /// reference the fast path is tested against, about 3 times slower on random throws (see
    /// the [type documentation](ThrowSimulator#rolling-fast-path)).
    pub fn fast_rolling(mut self, enabled: bool) -> Self {
        self.fast_rolling = enabled;
        self
    }

    /// Whether the rolling fast path is enabled (see [`ThrowSimulator::fast_rolling`]).
    #[must_use]
    pub fn fast_rolling_enabled(&self) -> bool {
        self.fast_rolling
    }

    /// The configured obstacle, if any.
    #[must_use]
    pub fn obstacle(&self) -> Option<&Shelf> {
        self.shelf.as_ref()
    }

    /// The configured time step (s).
    #[must_use]
    pub fn dt(&self) -> f64 {
        self.time_step
    }

    /// The configured gravitational acceleration (m/s²).
    #[must_use]
    pub fn gravity_acceleration(&self) -> f64 {
        self.gravity
    }

    /// The configured ball mass (kg).
    #[must_use]
    pub fn ball_mass(&self) -> f64 {
        self.mass
    }

    /// The configured angular drag coefficient `d_ω`.
    #[must_use]
    pub fn angular_drag_coefficient(&self) -> f64 {
        self.angular_drag
    }

    /// The release state `([x, y], [vx, vy], ω_z)` of a throw.
    #[must_use]
    pub fn release_state(&self, throw: &Throw) -> ([f64; 2], [f64; 2], f64) {
        let (sin, cos) = throw.angle.sin_cos();
        (
            [0.0, self.release_height],
            [self.release_speed * cos, self.release_speed * sin],
            -throw.spin,
        )
    }

    /// Checks every setting.
    ///
    /// # Errors
    /// [`ThrowError::InvalidSetting`] naming the first offending setting.
    pub fn validate(&self) -> Result<(), ThrowError> {
        let positive = [
            ("time_step", self.time_step),
            ("max_time", self.max_time),
            ("mass", self.mass),
        ];
        for (name, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(ThrowError::InvalidSetting {
                    name,
                    value,
                    reason: "must be positive and finite",
                });
            }
        }
        let non_negative = [
            ("gravity", self.gravity),
            ("release_height", self.release_height),
            ("release_speed", self.release_speed),
            ("angular_drag", self.angular_drag),
            ("stop_speed", self.stop_speed),
            ("restitution_threshold", self.restitution_threshold),
        ];
        for (name, value) in non_negative {
            if !(value.is_finite() && value >= 0.0) {
                return Err(ThrowError::InvalidSetting {
                    name,
                    value,
                    reason: "must be non-negative and finite",
                });
            }
        }
        if self.stop_steps == 0 {
            return Err(ThrowError::InvalidSetting {
                name: "stop_steps",
                value: 0.0,
                reason: "must be at least 1",
            });
        }
        if self.max_time / self.time_step > 1e8 {
            return Err(ThrowError::InvalidSetting {
                name: "max_time",
                value: self.max_time,
                reason: "needs more than 1e8 steps at this time step",
            });
        }
        self.ground.validate(&[
            "ground.friction",
            "ground.restitution",
            "ground.rolling_scale",
        ])?;
        if let Some(shelf) = &self.shelf {
            shelf.surface.validate(&[
                "shelf.friction",
                "shelf.restitution",
                "shelf.rolling_scale",
            ])?;
            for (name, value) in [
                ("shelf.front", shelf.front),
                ("shelf.back", shelf.back),
                ("shelf.height", shelf.height),
            ] {
                if !value.is_finite() {
                    return Err(ThrowError::InvalidSetting {
                        name,
                        value,
                        reason: "must be finite",
                    });
                }
            }
            if shelf.back <= shelf.front {
                return Err(ThrowError::InvalidSetting {
                    name: "shelf.back",
                    value: shelf.back,
                    reason: "must lie beyond shelf.front",
                });
            }
            if shelf.height <= 0.0 {
                return Err(ThrowError::InvalidSetting {
                    name: "shelf.height",
                    value: shelf.height,
                    reason: "must be positive",
                });
            }
        }
        Ok(())
    }

    /// Simulates one throw of `ball`; deterministic (same inputs ⇒ bit-identical outcome).
    ///
    /// # Errors
    /// Invalid ball ([`Ball::validate`]), throw ([`Throw::validate`]) or settings
    /// ([`ThrowSimulator::validate`]); [`ThrowError::Diverged`] if the state became non-finite.
    pub fn simulate(&self, ball: &Ball, throw: &Throw) -> Result<ThrowOutcome, ThrowError> {
        self.run(ball, throw, &mut |_| {})
    }

    /// Simulates one throw and adds Gaussian outcome noise `N(0, noise_sd²)` to the distance,
    /// drawn from `rng` (exactly one standard-normal draw, even when `noise_sd` is 0).
    ///
    /// # Errors
    /// [`ThrowError::InvalidNoise`] unless `noise_sd` is non-negative and finite; otherwise as
    /// [`ThrowSimulator::simulate`].
    pub fn simulate_noisy<R: Rng + ?Sized>(
        &self,
        ball: &Ball,
        throw: &Throw,
        noise_sd: f64,
        rng: &mut R,
    ) -> Result<ThrowOutcome, ThrowError> {
        if !(noise_sd.is_finite() && noise_sd >= 0.0) {
            return Err(ThrowError::InvalidNoise { noise_sd });
        }
        let mut outcome = self.simulate(ball, throw)?;
        let z: f64 = rng.sample(StandardNormal);
        outcome.distance += noise_sd * z;
        Ok(outcome)
    }

    /// Simulates one throw and records the ball's state after every step.
    ///
    /// # Errors
    /// As [`ThrowSimulator::simulate`].
    pub fn trajectory(&self, ball: &Ball, throw: &Throw) -> Result<Trajectory, ThrowError> {
        let (position, velocity, angular_velocity) = self.release_state(throw);
        let mut states = vec![BallState {
            time: 0.0,
            position,
            velocity,
            angular_velocity,
            ground_impulse: 0.0,
            shelf_impulse: 0.0,
            rapier: false,
        }];
        let outcome = self.run(ball, throw, &mut |state| states.push(*state))?;
        Ok(Trajectory { states, outcome })
    }

    fn run(
        &self,
        ball: &Ball,
        throw: &Throw,
        record: &mut dyn FnMut(&BallState),
    ) -> Result<ThrowOutcome, ThrowError> {
        ball.validate()?;
        throw.validate()?;
        self.validate()?;
        if self.clearance(0.0, self.release_height, ball.radius) < 0.0 {
            return Err(ThrowError::InvalidSetting {
                name: "release_height",
                value: self.release_height,
                reason: "puts the released ball inside the ground or the shelf",
            });
        }

        let dt = self.time_step;
        let inertia = 0.4 * self.mass * ball.radius * ball.radius;
        let mut world = RapierWorld::new(self, ball);
        let (position, velocity, spin) = self.release_state(throw);
        let mut state = FlightState {
            x: position[0],
            y: position[1],
            vx: velocity[0],
            vy: velocity[1],
            w: spin,
        };
        // Rounding keeps e.g. 5 s / (1/240 s) at exactly 1200 steps.
        let max_steps = ((self.max_time / dt).round() as usize).max(1);
        let mut mode = Mode::Flight;
        // Consecutive rapier steps reproduced by the rolling map (see `rolling_candidate`).
        let mut confirmed_rolling = 0;
        let mut slow_steps = 0;
        let mut hit_shelf = false;
        let mut steps = 0;
        let mut stopped = false;
        while steps < max_steps {
            steps += 1;
            // The rolling map's next state, computed while deciding whether it may take it.
            let mut rolled = None;
            match mode {
                Mode::Flight => {
                    if self.clearance(state.x, state.y, ball.radius) <= handover_reach(&state, dt) {
                        world.set_state(&state);
                        mode = Mode::Rapier;
                    }
                }
                Mode::Rolling(law) => {
                    // Back to rapier before the ball can reach an edge or the face, and for a
                    // step the map cannot take (it would need to slide).
                    let near = self.obstacle_clearance(law.support(), &state, ball.radius)
                        <= handover_reach(&state, dt);
                    rolled = if near { None } else { law.step(&state) };
                    if rolled.is_none() {
                        world.set_state(&state);
                        mode = Mode::Rapier;
                        confirmed_rolling = 0;
                    }
                }
                Mode::Rapier => {}
            }
            let stepped_by_rapier = matches!(mode, Mode::Rapier);
            let contact = match mode {
                Mode::Rapier => {
                    let before = state;
                    let contact = world.step(self, ball, inertia, &mut state);
                    // Leave rapier only after a step in which nothing pushed on the ball
                    // (rapier treats a contact with a past impulse as resting, not as a new
                    // impact), and once the ball is clear by more than the entry reach.
                    if !contact.touching()
                        && self.clearance(state.x, state.y, ball.radius)
                            > handover_reach(&state, dt) + HANDOVER_MARGIN
                    {
                        mode = Mode::Flight;
                    }
                    if self.fast_rolling {
                        match self.rolling_candidate(ball, &before, &state, &contact, &world) {
                            Some(law) => {
                                confirmed_rolling += 1;
                                if confirmed_rolling >= ROLLING_CONFIRMATIONS
                                    && self.obstacle_clearance(law.support(), &state, ball.radius)
                                        > handover_reach(&state, dt) + HANDOVER_MARGIN
                                {
                                    mode = Mode::Rolling(law);
                                }
                            }
                            None => confirmed_rolling = 0,
                        }
                    }
                    contact
                }
                Mode::Rolling(law) => {
                    // Still rolling, so the map accepted the step above.
                    if let Some(next) = rolled {
                        state = next;
                    }
                    let impulse = law.normal_impulse();
                    match law.support() {
                        Support::Ground => ContactSummary {
                            ground_impulse: impulse,
                            shelf_impulse: 0.0,
                        },
                        Support::ShelfTop => ContactSummary {
                            ground_impulse: 0.0,
                            shelf_impulse: impulse,
                        },
                    }
                }
                Mode::Flight => {
                    self.free_flight_step(ball, &mut state);
                    ContactSummary::default()
                }
            };
            hit_shelf |= contact.shelf_impulse > 0.0;
            if !state.is_finite() {
                return Err(ThrowError::Diverged { step: steps });
            }
            record(&BallState {
                time: steps as f64 * dt,
                position: [state.x, state.y],
                velocity: [state.vx, state.vy],
                angular_velocity: state.w,
                ground_impulse: contact.ground_impulse,
                shelf_impulse: contact.shelf_impulse,
                rapier: stepped_by_rapier,
            });
            if state.vx.hypot(state.vy) < self.stop_speed {
                slow_steps += 1;
                if slow_steps >= self.stop_steps {
                    stopped = true;
                    break;
                }
            } else {
                slow_steps = 0;
            }
        }
        Ok(ThrowOutcome {
            distance: state.x,
            steps,
            time: steps as f64 * dt,
            hit_shelf,
            stopped,
        })
    }

    /// An upper bound of the ball's speed (m/s): drag, friction and bounces only dissipate, so
    /// the ball can never be faster than after falling from its release height to the ground.
    fn speed_bound(&self) -> f64 {
        (self.release_speed * self.release_speed + 2.0 * self.gravity * self.release_height).sqrt()
    }

    /// Distance (m) from the ball's surface to the nearest static surface (negative when
    /// penetrating the ground).
    fn clearance(&self, x: f64, y: f64, radius: f64) -> f64 {
        (y - radius).min(self.shelf_clearance(x, y, radius))
    }

    /// Distance (m) from the ball's surface to the shelf (infinite without one).
    fn shelf_clearance(&self, x: f64, y: f64, radius: f64) -> f64 {
        self.shelf.as_ref().map_or(f64::INFINITY, |shelf| {
            let dx = (shelf.front - x).max(x - shelf.back).max(0.0);
            let dy = (y - shelf.height).max(0.0);
            dx.hypot(dy) - radius
        })
    }

    /// How far (m) a ball rolling on `support` is from any contact other than its support:
    /// on the ground, the shelf; on the shelf top, the nearer end of the top face, beyond
    /// which the ball would tip over the edge.
    fn obstacle_clearance(&self, support: Support, state: &FlightState, radius: f64) -> f64 {
        match (support, &self.shelf) {
            (Support::ShelfTop, Some(shelf)) => (state.x - shelf.front).min(shelf.back - state.x),
            (Support::ShelfTop, None) => f64::NEG_INFINITY,
            (Support::Ground, _) => self.shelf_clearance(state.x, state.y, radius),
        }
    }

    /// The rolling law of the ball after the rapier step `before → after`, if that step was
    /// one of steady rolling on a flat surface: exactly one surface, the ground or the shelf's
    /// top face, pushed on the ball with the impulse `m·g·dt` of resting contact (within
    /// 0.1 %), the ball's vertical speed is noise, its contact point does not slip, and the
    /// rolling map reproduces rapier's step within `f32` rounding.
    fn rolling_candidate(
        &self,
        ball: &Ball,
        before: &FlightState,
        after: &FlightState,
        contact: &ContactSummary,
        world: &RapierWorld,
    ) -> Option<RollingLaw> {
        let weight_impulse = self.mass * self.gravity * self.time_step;
        let (support, impulse, surface_height, surface) = if contact.shelf_impulse == 0.0 {
            (Support::Ground, contact.ground_impulse, 0.0, self.ground)
        } else if contact.ground_impulse == 0.0 {
            let shelf = self.shelf.as_ref()?;
            let on_top = after.y > shelf.height && (shelf.front..=shelf.back).contains(&after.x);
            if !on_top {
                return None;
            }
            (
                Support::ShelfTop,
                contact.shelf_impulse,
                shelf.height,
                shelf.surface,
            )
        } else {
            return None;
        };
        if !(weight_impulse > 0.0
            && surface.friction > 0.0
            && (impulse - weight_impulse).abs() <= 1e-3 * weight_impulse
            && after.vy.abs() <= MAX_VERTICAL_SPEED)
        {
            return None;
        }
        let setup = |height: f64| {
            RollingLaw::new(&RollingSetup {
                support,
                surface_height,
                height,
                radius: ball.radius,
                mass: self.mass,
                gravity: self.gravity,
                dt: self.time_step,
                substeps: world.substeps,
                drag: ball.drag,
                angular_drag: self.angular_drag,
                rolling: ball.rolling * surface.rolling_scale,
                friction: surface.friction,
            })
        };
        let law = setup(after.y);
        (law.is_rolling(after) && setup(before.y).predicts(before, after)).then_some(law)
    }

    /// One classical RK4 step of the drag-and-gravity ODE (mass and inertia cancel out).
    fn free_flight_step(&self, ball: &Ball, s: &mut FlightState) {
        let (d, dw, g) = (ball.drag, self.angular_drag, self.gravity);
        let deriv = |vx: f64, vy: f64, w: f64| {
            let k = d * (1.0 + vx.hypot(vy));
            (vx, vy, -k * vx, -g - k * vy, -dw * (1.0 + w.abs()) * w)
        };
        let h = self.time_step;
        let k1 = deriv(s.vx, s.vy, s.w);
        let k2 = deriv(
            s.vx + 0.5 * h * k1.2,
            s.vy + 0.5 * h * k1.3,
            s.w + 0.5 * h * k1.4,
        );
        let k3 = deriv(
            s.vx + 0.5 * h * k2.2,
            s.vy + 0.5 * h * k2.3,
            s.w + 0.5 * h * k2.4,
        );
        let k4 = deriv(s.vx + h * k3.2, s.vy + h * k3.3, s.w + h * k3.4);
        let avg = |a: f64, b: f64, c: f64, e: f64| h / 6.0 * (a + 2.0 * b + 2.0 * c + e);
        s.x += avg(k1.0, k2.0, k3.0, k4.0);
        s.y += avg(k1.1, k2.1, k3.1, k4.1);
        s.vx += avg(k1.2, k2.2, k3.2, k4.2);
        s.vy += avg(k1.3, k2.3, k3.3, k4.3);
        s.w += avg(k1.4, k2.4, k3.4, k4.4);
    }
}

/// The clearance (m) below which the ball must be handed to rapier: two steps of travel plus
/// [`HANDOVER_MARGIN`].
fn handover_reach(state: &FlightState, dt: f64) -> f64 {
    2.0 * state.vx.hypot(state.vy) * dt + HANDOVER_MARGIN
}

/// Number of consecutive rapier steps the rolling map must reproduce before it takes over:
/// one could match by coincidence at a transition (a landing, the end of a slide), three in a
/// row are steady rolling.
const ROLLING_CONFIRMATIONS: usize = 3;

/// Which integrator takes the next step.
#[derive(Debug, Clone, Copy)]
enum Mode {
    /// RK4 free flight, far from every surface.
    Flight,
    /// Rapier, near or on a surface.
    Rapier,
    /// The 1-D rolling map, rolling steadily on a flat surface away from edges.
    Rolling(RollingLaw),
}

/// The planar state of the ball, in `f64`.
#[derive(Debug, Clone, Copy)]
struct FlightState {
    x: f64,
    y: f64,
    vx: f64,
    vy: f64,
    /// Angular velocity about +z.
    w: f64,
}

impl FlightState {
    fn is_finite(&self) -> bool {
        [self.x, self.y, self.vx, self.vy, self.w]
            .iter()
            .all(|v| v.is_finite())
    }
}

/// What the contacts did during one rapier step.
#[derive(Debug, Clone, Copy, Default)]
struct ContactSummary {
    /// Total normal impulse (N·s) of the ground on the ball.
    ground_impulse: f64,
    /// Total normal impulse (N·s) of the shelf on the ball.
    shelf_impulse: f64,
}

impl ContactSummary {
    fn touching(&self) -> bool {
        self.ground_impulse > 0.0 || self.shelf_impulse > 0.0
    }
}

/// Sets the restitution of a contact to zero when the ball approaches the surface slower than
/// the threshold, emulating Bullet's restitution velocity threshold.
struct BounceThreshold {
    ball: ColliderHandle,
    ball_body: RigidBodyHandle,
    threshold: f32,
}

impl PhysicsHooks for BounceThreshold {
    fn modify_solver_contacts(&self, context: &mut ContactModificationContext) {
        let ball_is_first = context.collider1 == self.ball;
        let velocity = context.bodies[self.ball_body].linvel();
        let Some(manifold) = context.rigid_mut() else {
            return;
        };
        // The manifold normal points out of the first collider; orient it out of the ball.
        // Only the centre's velocity matters: on a sphere the lever arm to any contact point
        // is parallel to the normal, so spin adds no normal velocity.
        let out_of_ball = if ball_is_first {
            *manifold.normal
        } else {
            -*manifold.normal
        };
        let approach_speed = velocity.dot(out_of_ball);
        if approach_speed < self.threshold {
            *manifold.restitution = 0.0;
        }
    }
}

/// A rapier world holding the ball, the ground and optionally the shelf.
struct RapierWorld {
    world: PhysicsWorld,
    hooks: BounceThreshold,
    ball_body: RigidBodyHandle,
    ball_collider: ColliderHandle,
    ground: ColliderHandle,
    shelf: Option<ColliderHandle>,
    /// Rapier's substeps per step (its solver iterations), mirrored by the rolling map.
    substeps: usize,
}

impl RapierWorld {
    fn new(sim: &ThrowSimulator, ball: &Ball) -> Self {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, -sim.gravity as f32, 0.0);
        world.integration_parameters.dt = sim.time_step as f32;
        world.integration_parameters.normalized_prediction_distance =
            (2.0 * sim.speed_bound() * sim.time_step + 2.0 * HANDOVER_MARGIN) as f32;
        // Warm-starting re-applies the previous step's impulses before solving. On a contact
        // that is separating (a ball leaving the shelf face) rapier integrates positions with
        // the warm-started velocity and only then removes it, lifting the ball without velocity:
        // measured up to 1e-3 J of spurious energy per event. A single sphere on static
        // surfaces converges without it (on one surface its normal and friction rows decouple);
        // energy then rises by at most ~1e-6 J (f32 rounding), and outcomes move by ~0.2 mm.
        world.integration_parameters.warmstart_coefficient = 0.0;

        let body = RigidBodyBuilder::dynamic()
            .translation(Vector::new(0.0, sim.release_height as f32, 0.0))
            .can_sleep(false);
        // A solid sphere collider given the mass gets inertia 2/5·m·r² from its shape.
        let collider = ColliderBuilder::ball(ball.radius as f32)
            .mass(sim.mass as f32)
            .friction(1.0)
            .restitution(1.0)
            .friction_combine_rule(CoefficientCombineRule::Multiply)
            .restitution_combine_rule(CoefficientCombineRule::Multiply)
            .active_hooks(ActiveHooks::MODIFY_SOLVER_CONTACTS);
        let (ball_body, ball_collider) = world.insert(body, collider);

        let ground = ColliderBuilder::new(SharedShape::halfspace(Vector::Y))
            .friction(sim.ground.friction as f32)
            .restitution(sim.ground.restitution as f32)
            .friction_combine_rule(CoefficientCombineRule::Multiply)
            .restitution_combine_rule(CoefficientCombineRule::Multiply);
        let ground = world.insert_collider(ground, None);

        let shelf = sim.shelf.as_ref().map(|shelf| {
            let half_length = 0.5 * (shelf.back - shelf.front);
            let collider = ColliderBuilder::cuboid(
                half_length as f32,
                (0.5 * shelf.height) as f32,
                SHELF_HALF_DEPTH,
            )
            .translation(Vector::new(
                (shelf.front + half_length) as f32,
                (0.5 * shelf.height) as f32,
                0.0,
            ))
            .friction(shelf.surface.friction as f32)
            .restitution(shelf.surface.restitution as f32)
            .friction_combine_rule(CoefficientCombineRule::Multiply)
            .restitution_combine_rule(CoefficientCombineRule::Multiply);
            world.insert_collider(collider, None)
        });

        let substeps = world.integration_parameters.num_solver_iterations;
        Self {
            world,
            substeps,
            hooks: BounceThreshold {
                ball: ball_collider,
                ball_body,
                threshold: sim.restitution_threshold as f32,
            },
            ball_body,
            ball_collider,
            ground,
            shelf,
        }
    }

    /// Hands the free-flight state to rapier.
    fn set_state(&mut self, s: &FlightState) {
        let body = &mut self.world.bodies[self.ball_body];
        body.set_translation(Vector::new(s.x as f32, s.y as f32, 0.0), true);
        body.set_linvel(Vector::new(s.vx as f32, s.vy as f32, 0.0), true);
        body.set_angvel(Vector::new(0.0, 0.0, s.w as f32), true);
    }

    /// One rapier step with drag and rolling resistance; updates `s` from the body.
    fn step(
        &mut self,
        sim: &ThrowSimulator,
        ball: &Ball,
        inertia: f64,
        s: &mut FlightState,
    ) -> ContactSummary {
        let body = &mut self.world.bodies[self.ball_body];
        let linvel = body.linvel();
        let angvel = body.angvel();
        let drag = -(sim.mass as f32) * (ball.drag as f32) * (1.0 + linvel.length()) * linvel;
        let angular_drag =
            -(inertia as f32) * (sim.angular_drag as f32) * (1.0 + angvel.length()) * angvel;
        body.reset_forces(false);
        body.reset_torques(false);
        body.add_force(drag, false);
        body.add_torque(angular_drag, false);

        self.world.step_with_events(&self.hooks, &());

        let ground_impulse = self.normal_impulse(self.ground);
        let shelf_impulse = self.shelf.map_or(0.0, |h| self.normal_impulse(h));

        // Rolling resistance: the angular impulse budget μ·J of each touching surface, spent
        // against the rolling spin and never beyond stopping it. Every contact normal lies in
        // the x–y plane, so all of ω_z is rolling spin.
        let shelf_scale = sim.shelf.map_or(0.0, |shelf| shelf.surface.rolling_scale);
        let budget = ball.rolling
            * (sim.ground.rolling_scale * ground_impulse + shelf_scale * shelf_impulse);
        let body = &mut self.world.bodies[self.ball_body];
        let mut w = f64::from(body.angvel().z);
        if budget > 0.0 && w != 0.0 {
            let reduction = (budget / inertia).min(w.abs());
            w -= reduction.copysign(w);
        }
        // Nothing drives the ball out of the throw plane, but rapier's f32 contact normals
        // carry ~1e-24 out-of-plane components; projecting back keeps the motion exactly
        // planar. (Locking the axes instead makes rapier skip friction on new contacts.)
        // Moving a body is a user change that costs rapier a broad-phase and contact update,
        // so the (physically irrelevant) z drift is only reset once it is measurable.
        let position = body.translation();
        if position.z.abs() > OUT_OF_PLANE_TOLERANCE {
            body.set_translation(Vector::new(position.x, position.y, 0.0), false);
        }
        let linvel = body.linvel();
        body.set_linvel(Vector::new(linvel.x, linvel.y, 0.0), false);
        body.set_angvel(Vector::new(0.0, 0.0, w as f32), false);
        *s = FlightState {
            x: f64::from(position.x),
            y: f64::from(position.y),
            vx: f64::from(linvel.x),
            vy: f64::from(linvel.y),
            w: f64::from(body.angvel().z),
        };
        ContactSummary {
            ground_impulse,
            shelf_impulse,
        }
    }

    fn normal_impulse(&self, surface: ColliderHandle) -> f64 {
        self.world
            .narrow_phase
            .contact_pair(self.ball_collider, surface)
            .map_or(0.0, |pair| f64::from(pair.total_impulse_magnitude()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Puts the ball at `(x, y)` with velocity `(vx, vy)`, steps rapier once, and returns the
    /// effective (friction, restitution) of the ball's contact with `surface`.
    fn pair_coefficients(
        x: f64,
        y: f64,
        vy: f64,
        surface: fn(&RapierWorld) -> ColliderHandle,
    ) -> (f32, f32) {
        let sim = ThrowSimulator::default();
        let ball = Ball::default();
        let mut world = RapierWorld::new(&sim, &ball);
        let mut state = FlightState {
            x,
            y,
            vx: 0.0,
            vy,
            w: 0.0,
        };
        world.set_state(&state);
        world.step(&sim, &ball, 0.4 * ball.radius * ball.radius, &mut state);
        let pair = world
            .world
            .narrow_phase
            .contact_pair(world.ball_collider, surface(&world))
            .expect("the ball touches the surface");
        let manifold = &pair.manifolds()[0];
        (manifold.data.friction, manifold.data.restitution)
    }

    #[test]
    fn effective_pair_coefficients_are_the_surface_values() {
        let r = crate::throwing::DEFAULT_RADIUS;
        let ground = |w: &RapierWorld| w.ground;
        let shelf = |w: &RapierWorld| w.shelf.expect("default has a shelf");
        // Impacts at 1 m/s (above the threshold) keep the pair restitution ...
        assert_eq!(pair_coefficients(0.5, r + 0.001, -1.0, ground), (0.8, 0.5));
        assert_eq!(
            pair_coefficients(3.0, 0.2 + r + 0.001, -1.0, shelf),
            (0.4, 0.5)
        );
        // ... slower approaches lose it.
        assert_eq!(pair_coefficients(0.5, r + 0.001, -0.1, ground), (0.8, 0.0));
        assert_eq!(
            pair_coefficients(3.0, 0.2 + r + 0.001, -0.1, shelf),
            (0.4, 0.0)
        );
    }

    #[test]
    fn clearance_measures_the_gap_to_the_nearest_surface() {
        let sim = ThrowSimulator::default();
        let r = 0.025;
        // Above the ground, far from the shelf.
        assert!((sim.clearance(0.0, 0.25, r) - 0.225).abs() < 1e-12);
        // In front of the face, higher than the gap: 0.1 m from the face.
        assert!((sim.clearance(0.9 - r, 0.15, r) - 0.1).abs() < 1e-12);
        // Above the shelf top.
        assert!((sim.clearance(2.0, 0.3, r) - (0.1 - r)).abs() < 1e-12);
        // Diagonally off the front top edge (1, 0.2): 0.05 m away along the diagonal.
        let d = 0.05 / 2f64.sqrt();
        assert!((sim.clearance(1.0 - d, 0.2 + d, r) - (0.05 - r)).abs() < 1e-12);
        // Without the shelf only the ground counts.
        let flat = ThrowSimulator::default().without_shelf();
        assert!((flat.clearance(1.0, 0.1, r) - 0.075).abs() < 1e-12);
    }

    #[test]
    fn settings_are_validated() {
        assert!(ThrowSimulator::default().validate().is_ok());
        let bad = [
            ThrowSimulator::default().time_step(-1.0),
            ThrowSimulator::default().max_time(f64::NAN),
            ThrowSimulator::default().mass(0.0),
            ThrowSimulator::default().gravity(-9.81),
            ThrowSimulator::default().stop_steps(0),
            ThrowSimulator::default().restitution_threshold(f64::INFINITY),
            ThrowSimulator::default().ground(Surface {
                restitution: 1.5,
                ..Surface::GROUND
            }),
            ThrowSimulator::default().shelf(Some(Shelf {
                back: 0.5,
                ..Shelf::default()
            })),
            ThrowSimulator::default().shelf(Some(Shelf {
                height: 0.0,
                ..Shelf::default()
            })),
        ];
        for sim in bad {
            assert!(
                matches!(sim.validate(), Err(ThrowError::InvalidSetting { .. })),
                "{sim:?} accepted"
            );
        }
    }
}
