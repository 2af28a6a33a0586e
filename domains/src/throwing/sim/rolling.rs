//! The steady-rolling fast path: a ball rolling without slipping on a flat horizontal surface,
//! integrated in one dimension instead of by rapier.
//!
//! # The law
//!
//! On a flat surface the normal force is `N = m·g` and the ball's centre stays at a constant
//! height; only the velocity `v` along x and the spin `ω` about +z change. The forces are
//! those of the full simulation: the drag force `−m·d·(1 + |v|)·v` on the centre, the
//! angular drag torque `−I·d_ω·(1 + |ω|)·ω`, the rolling-resistance torque `μ·N` against the
//! spin, and the friction force `F` at the contact point, which enforces the no-slip
//! constraint `v = −ω·ρ` (ρ is the lever arm from the centre to the contact point, see below).
//! With `I·dω/dt = ρ·F + τ` and `m·dv/dt = F + F_drag`, eliminating `F` gives the 1-D law
//!
//! ```text
//! (m + I/ρ²)·dv/dt = −m·d·(1 + |v|)·v − (I/ρ²)·d_ω·(1 + |v|/ρ)·v − sign(v)·μ·N/ρ,
//! ```
//!
//! which for a rigid sphere (`ρ = r`, `I = 2/5·m·r²`) has the effective mass `7/5·m`: the
//! rolling resistance alone decelerates the ball by `μ·g/(7/5·r)`.
//!
//! # The discretisation: rapier's own
//!
//! The fast path must hand back the state rapier would have reached, so it does not integrate
//! the ODE above with a generic scheme but applies, in `f64`, the exact map of one rapier step
//! of a ball in resting contact (the solver stages of `staged_island_solver::worker`):
//! the drag force and torque are evaluated once from the velocities at the start of the step
//! and held constant; each of the step's substeps (`h = dt/substeps`) adds their velocity
//! increments, then integrates the position with that velocity (friction is solved only in
//! the unbiased pass, after the position update), then solves friction, which on a single
//! contact of a sphere is the exact projection onto `v + ω·ρ = 0` that conserves the angular
//! momentum about the contact point; after the step the simulator removes the rolling
//! resistance's angular impulse `μ·J` (`J = m·g·dt`), capped at the spin. Gravity and the
//! normal impulse cancel, and the contact sits below the allowed penetration, so rapier
//! applies no correction along the normal and the height stays constant.
//!
//! Rapier's lever arm is not the radius: the ball rests a little sunk into the surface (the
//! depth left by the landing, below rapier's allowed linear error of 5 mm, is never
//! corrected), and rapier applies friction at the middle of the penetration, so
//! `ρ = r − depth/2`. With the depths seen in practice (≤ 0.1 mm) this makes the spin
//! ~0.2 % faster than `v/r` and changes the deceleration by ~0.1 %; the map uses rapier's
//! `ρ`, measured from the height at which the ball rolls, and then agrees with rapier's steps
//! to `f32` rounding (worst over 500 random throws: 4e-6 m/s in `v`, 4e-4 rad/s in `ω`).
//! With `ρ = r` it would disagree 70 times more. See [`RollingLaw::step`].
//!
//! # Where rapier is not at steady state
//!
//! Rapier's rolling ball is steady only below ~0.6 m/s. Faster, it sinks by about
//! `r·(1 − cos θ)` per step, θ being its rotation in one substep (consistent with rapier
//! reading the contact anchor, turned with the ball, as a gap), until a speed-dependent depth
//! (0.2 mm at 1 m/s, 0.7 mm at 2 m/s, 1.4 mm at 4 m/s, against 0.07 mm at 0.25 m/s); it
//! reports a spurious vertical velocity of −0.01 to −0.02 m/s and spins `depth/(2r)` faster
//! than `v/r` (1.4 % at 2 m/s). A physical sphere does none of this, but the fast path does
//! not replace it with the physical law, since the simulator's outcomes are rapier's: the map
//! takes over only after it has reproduced
//! [`ROLLING_CONFIRMATIONS`](super::ROLLING_CONFIRMATIONS) consecutive rapier steps (which
//! excludes the spurious vertical velocity, an unsettled depth and sliding), so a fast roll
//! stays with rapier until it has slowed down. In random throws of the default balls the ball
//! rolls that fast for ~14 steps per throw (median speed then 0.64 m/s, at most 1.1 m/s).

use super::FlightState;

/// The flat horizontal surface under a rolling ball.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Support {
    /// The ground plane y = 0.
    Ground,
    /// The top face of the shelf.
    ShelfTop,
}

/// Physical inputs of a [`RollingLaw`].
#[derive(Debug, Clone, Copy)]
pub(super) struct RollingSetup {
    /// The surface the ball rolls on.
    pub support: Support,
    /// Height (m) of the surface.
    pub surface_height: f64,
    /// Height (m) of the ball's centre.
    pub height: f64,
    /// Ball radius (m).
    pub radius: f64,
    /// Ball mass (kg).
    pub mass: f64,
    /// Gravitational acceleration (m/s²).
    pub gravity: f64,
    /// Step (s).
    pub dt: f64,
    /// Rapier substeps per step.
    pub substeps: usize,
    /// Linear drag coefficient d (1/s).
    pub drag: f64,
    /// Angular drag coefficient `d_ω`.
    pub angular_drag: f64,
    /// Effective rolling-resistance coefficient (m): the ball's times the surface's scale.
    pub rolling: f64,
    /// Effective friction coefficient of the pair.
    pub friction: f64,
}

/// Fraction of the Coulomb limit the map's friction impulses may use. Rolling needs only a
/// few per cent of it; a state that needs more is not steady rolling and goes back to rapier,
/// which handles sliding.
const FRICTION_HEADROOM: f64 = 0.5;

/// Tolerances of [`RollingLaw::predicts`]: several times the disagreement between the map
/// and rapier's `f32` steps measured over 500 random throws (position 4e-7 m, velocity 4e-6
/// m/s, spin 4e-4 rad/s), far below what any non-rolling motion produces in one step
/// (sliding changes `v` by ~1e-2 m/s per step, a lever arm off by 0.1 mm changes `ω` by ~1e-2
/// rad/s).
const POSITION_TOLERANCE: f64 = 2e-6;
const VELOCITY_TOLERANCE: f64 = 2e-5;
const SPIN_TOLERANCE: f64 = 2e-3;
/// Largest change of the centre's height (m) in a step of steady rolling. After a landing
/// rapier's ball keeps sinking for tens of steps, by a few 1e-6 m per step decaying by ~7 %
/// per step, deepening the penetration and so shortening the lever arm. The map takes over
/// once the sinking is slower than this; what rapier would still sink then (~1e-5 m, a
/// lever arm shorter by ~1e-4 relative) is of the order of rapier's own drift: even in long
/// steady rolls its depth creeps by ~1e-8 m per step. Waiting for 1e-7 instead costs ~20 more
/// rapier steps per throw and changes outcomes by ~5e-7 m (median over 500 random throws).
const HEIGHT_TOLERANCE: f64 = 5e-7;
/// Largest vertical speed (m/s) of a ball counted as resting on its support: rapier leaves
/// ~1e-6 m/s of `f32` noise; 1e-4 m/s moves the centre by 4e-7 m per step.
pub(super) const MAX_VERTICAL_SPEED: f64 = 1e-4;

/// The discrete rolling law of one ball on one flat surface (see the module documentation).
#[derive(Debug, Clone, Copy)]
pub(super) struct RollingLaw {
    support: Support,
    height: f64,
    dt: f64,
    substeps: usize,
    drag: f64,
    angular_drag: f64,
    inv_mass: f64,
    inv_inertia: f64,
    /// Lever arm ρ (m) of the friction impulse.
    lever: f64,
    /// Spin (rad/s) the rolling resistance removes per step: `μ·J/I`.
    spin_loss: f64,
    /// Largest friction impulse per substep (N·s) the map may apply.
    max_friction_impulse: f64,
    /// Normal impulse (N·s) of the support per step: `m·g·dt`.
    normal_impulse: f64,
}

impl RollingLaw {
    /// The law of a ball whose centre rolls at `setup.height`.
    pub(super) fn new(setup: &RollingSetup) -> Self {
        let depth = setup.surface_height + setup.radius - setup.height;
        let inertia = 0.4 * setup.mass * setup.radius * setup.radius;
        let normal_impulse = setup.mass * setup.gravity * setup.dt;
        let substeps = setup.substeps.max(1);
        Self {
            support: setup.support,
            height: setup.height,
            dt: setup.dt,
            substeps,
            drag: setup.drag,
            angular_drag: setup.angular_drag,
            inv_mass: 1.0 / setup.mass,
            inv_inertia: 1.0 / inertia,
            lever: setup.radius - 0.5 * depth,
            spin_loss: setup.rolling * normal_impulse / inertia,
            max_friction_impulse: FRICTION_HEADROOM * setup.friction * normal_impulse
                / substeps as f64,
            normal_impulse,
        }
    }

    /// The surface the ball rolls on.
    pub(super) fn support(&self) -> Support {
        self.support
    }

    /// Normal impulse (N·s) of the support on the ball per step.
    pub(super) fn normal_impulse(&self) -> f64 {
        self.normal_impulse
    }

    /// Whether `state` rolls without slipping: the contact point's velocity is at most the
    /// slip the last step's rolling-resistance impulse left (friction removes it during the
    /// next step) plus `VELOCITY_TOLERANCE`.
    pub(super) fn is_rolling(&self, state: &FlightState) -> bool {
        (state.vx + state.w * self.lever).abs() <= self.spin_loss * self.lever + VELOCITY_TOLERANCE
    }

    /// Whether one step of the map from `from` lands on `to` (a state rapier computed) within
    /// the tolerances; `false` too when the map refuses the step.
    pub(super) fn predicts(&self, from: &FlightState, to: &FlightState) -> bool {
        self.step(from).is_some_and(|next| {
            (next.x - to.x).abs() <= POSITION_TOLERANCE
                && (self.height - to.y).abs() <= HEIGHT_TOLERANCE
                && (next.vx - to.vx).abs() <= VELOCITY_TOLERANCE
                && to.vy.abs() <= MAX_VERTICAL_SPEED
                && (next.w - to.w).abs() <= SPIN_TOLERANCE
        })
    }

    /// One step of `dt`, or `None` if a substep would need more friction than the map allows
    /// (then the state is not steady rolling and rapier must take the step).
    ///
    /// The returned state has the law's height and no vertical velocity.
    pub(super) fn step(&self, state: &FlightState) -> Option<FlightState> {
        let (mut x, mut v, mut w) = (state.x, state.vx, state.w);
        // Evaluated once per step from the initial velocities, as the simulator hands rapier
        // forces that stay constant over the step's substeps.
        let acceleration = -self.drag * (1.0 + v.abs()) * v;
        let angular_acceleration = -self.angular_drag * (1.0 + w.abs()) * w;
        let h = self.dt / self.substeps as f64;
        // The friction impulse P that zeroes the slip s = v + ω·ρ: v += P/m, ω += ρ·P/I.
        let compliance = self.inv_mass + self.lever * self.lever * self.inv_inertia;
        for _ in 0..self.substeps {
            v += h * acceleration;
            w += h * angular_acceleration;
            x += h * v;
            let impulse = -(v + w * self.lever) / compliance;
            if impulse.abs() > self.max_friction_impulse {
                return None;
            }
            v += impulse * self.inv_mass;
            w += impulse * self.lever * self.inv_inertia;
        }
        // Rolling resistance: the angular impulse μ·J against the spin, never reversing it.
        let reduction = self.spin_loss.min(w.abs());
        w -= reduction.copysign(w);
        Some(FlightState {
            x,
            y: self.height,
            vx: v,
            vy: 0.0,
            w,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn setup(radius: f64, drag: f64, angular_drag: f64, rolling: f64, dt: f64) -> RollingSetup {
        RollingSetup {
            support: Support::Ground,
            surface_height: 0.0,
            height: radius,
            radius,
            mass: 1.0,
            gravity: 9.81,
            dt,
            substeps: 4,
            drag,
            angular_drag,
            rolling,
            friction: 0.8,
        }
    }

    fn rolling_state(v: f64, radius: f64) -> FlightState {
        FlightState {
            x: 0.0,
            y: radius,
            vx: v,
            vy: 0.0,
            w: -v / radius,
        }
    }

    /// Runs the map until the ball stops or `max_steps`; returns the final state.
    fn roll(law: &RollingLaw, mut state: FlightState, max_steps: usize) -> FlightState {
        for _ in 0..max_steps {
            state = law
                .step(&state)
                .expect("steady rolling needs little friction");
            if state.vx.abs() < 1e-9 {
                break;
            }
        }
        state
    }

    #[test]
    fn rolling_resistance_alone_decelerates_by_mu_g_over_seven_fifths_r() {
        // No drag: the deceleration is constant, a = μ·g/(7/5·r), and a ball rolling at v0
        // stops after v0²/(2a). The map is first order in dt (the resistance impulse comes
        // after the step and friction one substep later), so with dt = 1e-5 s the distance
        // is exact to ~v0·dt = 1e-5 m (measured 7.5e-6 m); tolerance 1e-4 m.
        let (radius, mu, v0) = (0.025, 5e-4, 1.0);
        let law = RollingLaw::new(&setup(radius, 0.0, 0.0, mu, 1e-5));
        let end = roll(&law, rolling_state(v0, radius), 10_000_000);
        let a = mu * 9.81 / (1.4 * radius);
        let expected = v0 * v0 / (2.0 * a);
        assert!(
            (end.x - expected).abs() < 1e-4,
            "rolled {} m, expected {expected} m",
            end.x
        );
        // A sphere sliding without rolling would need an effective mass of m, and stop at
        // 7/5 of this distance: the test tells the two apart by metres.
        assert!(end.vx.abs() < 1e-9 && end.vx >= 0.0, "{end:?}");
    }

    #[test]
    fn the_map_converges_to_the_rolling_ode() {
        // With every force on, compare against RK4 (h = 1e-4 s, exact to ~1e-12) of
        // (7/5·m)·dv/dt = −m·d·(1+|v|)·v − (2/5·m)·d_ω·(1+|v|/r)·v − μ·m·g/r, x' = v, over
        // 0.5 s. Angular drag is exaggerated (d_ω = 0.05) so that its coupling matters. The
        // map at dt = 1e-5 s is first-order accurate; tolerance 1e-4 m and 1e-4 m/s
        // (measured 3.7e-6 m and 5.3e-6 m/s).
        let (radius, drag, dw, mu, v0) = (0.025, 1.0, 0.05, 5e-4, 1.5);
        let law = RollingLaw::new(&setup(radius, drag, dw, mu, 1e-5));
        let mut state = rolling_state(v0, radius);
        for _ in 0..50_000 {
            state = law.step(&state).unwrap();
        }
        let accel = |v: f64| {
            -(drag * (1.0 + v.abs()) * v
                + 0.4 * dw * (1.0 + v.abs() / radius) * v
                + mu * 9.81 / radius)
                / 1.4
        };
        let (mut x, mut v) = (0.0, v0);
        let h = 1e-4;
        for _ in 0..5_000 {
            let (k1x, k1v) = (v, accel(v));
            let (k2x, k2v) = (v + 0.5 * h * k1v, accel(v + 0.5 * h * k1v));
            let (k3x, k3v) = (v + 0.5 * h * k2v, accel(v + 0.5 * h * k2v));
            let (k4x, k4v) = (v + h * k3v, accel(v + h * k3v));
            x += h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x);
            v += h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v);
        }
        assert!(v > 0.1, "the reference must still be rolling, v = {v}");
        assert!(
            (state.x - x).abs() < 1e-4 && (state.vx - v).abs() < 1e-4,
            "map ({}, {}) vs ODE ({x}, {v})",
            state.x,
            state.vx
        );
        // The spin stays locked to the speed (up to the resistance's per-step slip).
        assert!(law.is_rolling(&state), "{state:?}");
    }

    #[test]
    fn rapiers_lever_arm_is_the_middle_of_the_penetration() {
        // Sunk by 0.2 mm, the ball's friction acts 0.1 mm above the surface: after a step
        // without resistance the spin is exactly −v/(r − 0.1 mm).
        let radius = 0.025;
        let mut s = setup(radius, 1.0, 1e-5, 0.0, 1.0 / 240.0);
        s.height = radius - 2e-4;
        let law = RollingLaw::new(&s);
        let next = law.step(&rolling_state(1.0, radius)).unwrap();
        let lever = radius - 1e-4;
        assert!(
            (next.vx + next.w * lever).abs() < 1e-12,
            "slip {} m/s",
            next.vx + next.w * lever
        );
        assert_eq!(next.y, radius - 2e-4);
        assert_eq!(next.vy, 0.0);
    }

    #[test]
    fn resistance_never_reverses_the_spin_and_the_ball_stops() {
        let radius = 0.025;
        let law = RollingLaw::new(&setup(radius, 1.0, 1e-5, 1e-3, 1.0 / 240.0));
        let mut state = rolling_state(0.05, radius);
        for _ in 0..400 {
            state = law.step(&state).unwrap();
            // Moving towards +x the spin is ≤ 0 and the speed ≥ 0 throughout.
            assert!(state.w <= 0.0 && state.vx >= 0.0, "{state:?}");
        }
        assert!(state.vx < 1e-6, "{state:?}");
    }

    #[test]
    fn sliding_states_are_refused() {
        // A ball sliding at 1 m/s without spin needs far more friction than rolling does.
        let radius = 0.025;
        let law = RollingLaw::new(&setup(radius, 1.0, 1e-5, 5e-4, 1.0 / 240.0));
        let sliding = FlightState {
            w: 0.0,
            ..rolling_state(1.0, radius)
        };
        assert!(!law.is_rolling(&sliding));
        assert!(law.step(&sliding).is_none());
        let rolling = rolling_state(1.0, radius);
        assert!(law.is_rolling(&rolling));
        let next = law.step(&rolling).unwrap();
        assert!(law.predicts(&rolling, &next));
        let off = FlightState {
            vx: next.vx + 1e-3,
            ..next
        };
        assert!(!law.predicts(&rolling, &off));
    }
}
