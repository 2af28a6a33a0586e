//! Physics-invariant tests of the throwing simulator (DESIGN §5.1), one per acceptance item.
//!
//! Every test is deterministic (fixed inputs or fixed seeds) and states its tolerance.

use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, FRAC_PI_8};

use ofm_domains::throwing::{
    Ball, BallState, HiddenProperties, MAX_THROW_ANGLE, MIN_THROW_ANGLE, Shelf, Throw, ThrowError,
    ThrowSimulator, Trajectory,
};
use rand::SeedableRng;
use rand::rngs::ChaCha8Rng;

fn ball(radius: f64, drag: f64, rolling: f64) -> Ball {
    Ball::new(radius, drag, rolling).expect("valid ball")
}

fn throw(angle: f64, spin: f64) -> Throw {
    Throw::new(angle, spin).expect("valid throw")
}

/// Mechanical energy (J): translational + rotational kinetic + potential.
fn energy(sim: &ThrowSimulator, ball: &Ball, state: &BallState) -> f64 {
    let m = sim.ball_mass();
    let inertia = 0.4 * m * ball.radius * ball.radius;
    let [vx, vy] = state.velocity;
    0.5 * m * (vx * vx + vy * vy)
        + 0.5 * inertia * state.angular_velocity * state.angular_velocity
        + m * sim.gravity_acceleration() * state.position[1]
}

/// The first state reached by a step in which a surface pushed on the ball.
fn first_contact(trajectory: &Trajectory) -> usize {
    trajectory
        .states
        .iter()
        .position(BallState::touching)
        .expect("the ball lands")
}

#[test]
fn without_drag_and_rolling_resistance_a_ball_on_flat_ground_never_stops() {
    let sim = ThrowSimulator::default().without_shelf().angular_drag(0.0);
    let max_steps = (5.0 * 240.0) as usize;
    for (angle, spin) in [
        (MIN_THROW_ANGLE, -10.0),
        (FRAC_PI_4, 0.0),
        (MAX_THROW_ANGLE, 10.0),
    ] {
        let outcome = sim
            .simulate(&ball(0.025, 0.0, 0.0), &throw(angle, spin))
            .unwrap();
        assert!(
            !outcome.stopped && outcome.steps == max_steps,
            "angle {angle}, spin {spin}: stopped after {} steps",
            outcome.steps
        );
        // Rolling without resistance keeps a speed of metres per second: the ball is far
        // beyond where any resisted throw ends.
        assert!(outcome.distance > 5.0, "{outcome:?}");
        assert!(!outcome.hit_shelf);
    }
}

#[test]
fn more_drag_gives_shorter_throws() {
    // Flat ground, so that a rebound from the shelf cannot reverse the order.
    let sim = ThrowSimulator::default().without_shelf();
    let drags = [0.25, 0.5, 0.75, 1.0, 1.25, 1.5];
    for (angle, spin) in [
        (MIN_THROW_ANGLE, 5.0),
        (FRAC_PI_4, -10.0),
        (MAX_THROW_ANGLE, 0.0),
    ] {
        let distances: Vec<f64> = drags
            .iter()
            .map(|&d| {
                sim.simulate(&ball(0.025, d, 5e-4), &throw(angle, spin))
                    .unwrap()
                    .distance
            })
            .collect();
        for pair in distances.windows(2) {
            assert!(
                pair[1] < pair[0],
                "angle {angle}, spin {spin}: distances {distances:?} over drags {drags:?}"
            );
        }
    }
}

#[test]
fn more_rolling_resistance_gives_shorter_rolls() {
    let sim = ThrowSimulator::default().without_shelf();
    let rollings = [0.0, 1e-4, 2.5e-4, 5e-4, 1e-3, 2e-3];
    for (angle, spin) in [(MIN_THROW_ANGLE, 0.0), (MAX_THROW_ANGLE, 10.0)] {
        let rolls: Vec<f64> = rollings
            .iter()
            .map(|&mu| {
                let trajectory = sim
                    .trajectory(&ball(0.025, 1.0, mu), &throw(angle, spin))
                    .unwrap();
                // The flight does not depend on μ_roll, so every ball lands at the same x.
                let landing = trajectory.states[first_contact(&trajectory)].position[0];
                trajectory.outcome.distance - landing
            })
            .collect();
        for pair in rolls.windows(2) {
            assert!(
                pair[1] < pair[0],
                "angle {angle}, spin {spin}: roll lengths {rolls:?} over μ_roll {rollings:?}"
            );
        }
    }
}

#[test]
fn a_ball_reaching_the_face_slowly_stops_against_it() {
    // Released on the ground (centre at height r) rolling towards the shelf, the ball reaches
    // the face without climbing it (the face is 0.2 m high). Arriving slower than the
    // restitution threshold it does not rebound and comes to rest touching the face; arriving
    // fast it rebounds (the face's friction also eats its forward spin) and stops short.
    let radius = 0.025;
    let run = |speed: f64| {
        let sim = ThrowSimulator::default()
            .release_height(radius)
            .release_speed(speed);
        let trajectory = sim
            .trajectory(&ball(radius, 1.0, 5e-4), &throw(0.0, speed / radius))
            .unwrap();
        let first = trajectory
            .states
            .iter()
            .position(|s| s.shelf_impulse > 0.0)
            .expect("the ball reaches the face");
        let never_on_top = trajectory
            .states
            .iter()
            .filter(|s| s.shelf_impulse > 0.0)
            .all(|s| s.position[1] < Shelf::default().height);
        assert!(
            never_on_top,
            "speed {speed}: the ball touched the shelf's top"
        );
        (trajectory.states[first - 1].velocity[0], trajectory.outcome)
    };
    let face = Shelf::default().front - radius;
    for speed in [1.6, 1.65, 1.7] {
        let (arrival, outcome) = run(speed);
        assert!(
            arrival < 0.2,
            "speed {speed}: arrives at {arrival} m/s, not slowly"
        );
        // Tolerance 1 mm: at rest in contact the gap is below rapier's contact tolerance
        // (~1e-5 m), but the run may end, slower than 0.01 m/s, just before the ball touches.
        assert!(
            outcome.stopped && (outcome.distance - face).abs() < 1e-3,
            "speed {speed}: {outcome:?}, expected to rest at x = {face}"
        );
    }
    let (arrival, outcome) = run(2.5);
    assert!(arrival > 0.2, "arrives at {arrival} m/s");
    assert!(outcome.distance < face - 0.01, "{outcome:?}");
}

/// Classical RK4 of dv/dt = g − d·(1 + ‖v‖)·v, dx/dt = v at step `h`, written independently
/// of the simulator; returns the position at every multiple of `dt` up to `steps`.
fn reference_flight(
    start: ([f64; 2], [f64; 2]),
    drag: f64,
    g: f64,
    dt: f64,
    substeps: usize,
    steps: usize,
) -> Vec<[f64; 2]> {
    let f = |s: [f64; 4]| {
        let k = drag * (1.0 + s[2].hypot(s[3]));
        [s[2], s[3], -k * s[2], -g - k * s[3]]
    };
    let h = dt / substeps as f64;
    let mut s = [start.0[0], start.0[1], start.1[0], start.1[1]];
    let mut out = vec![[s[0], s[1]]];
    let axpy = |s: [f64; 4], a: f64, k: [f64; 4]| std::array::from_fn(|i| s[i] + a * k[i]);
    for _ in 0..steps {
        for _ in 0..substeps {
            let k1 = f(s);
            let k2 = f(axpy(s, 0.5 * h, k1));
            let k3 = f(axpy(s, 0.5 * h, k2));
            let k4 = f(axpy(s, h, k3));
            s = std::array::from_fn(|i| {
                s[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
            });
        }
        out.push([s[0], s[1]]);
    }
    out
}

#[test]
fn free_flight_matches_an_independent_ode_integration() {
    let sim = ThrowSimulator::default();
    let cases = [
        (ball(0.025, 0.0, 5e-4), throw(FRAC_PI_8, 10.0)),
        (ball(0.025, 0.5, 5e-4), throw(FRAC_PI_4, -10.0)),
        (ball(0.025, 1.5, 1e-3), throw(MAX_THROW_ANGLE, 3.0)),
        (ball(0.06, 1.0, 1e-4), throw(1.2, 0.0)),
    ];
    let mut worst = 0.0f64;
    for (ball, throw) in cases {
        let trajectory = sim.trajectory(&ball, &throw).unwrap();
        let contact = first_contact(&trajectory);
        let (position, velocity, _) = sim.release_state(&throw);
        // 100 RK4 substeps per simulator step: the reference is exact to ~1e-12 m.
        let reference = reference_flight(
            (position, velocity),
            ball.drag,
            sim.gravity_acceleration(),
            sim.dt(),
            100,
            contact - 1,
        );
        // Every state before the first contact, including the few steps rapier takes while
        // the ball approaches a surface (integrated with its symplectic Euler).
        for (k, expected) in reference.iter().enumerate() {
            let got = trajectory.states[k].position;
            let error = (got[0] - expected[0]).hypot(got[1] - expected[1]);
            worst = worst.max(error);
            // Tolerance of the acceptance criterion: 1e-3 m.
            assert!(
                error < 1e-3,
                "{ball:?} {throw:?}: step {k}, error {error} m"
            );
        }
    }
    // The flight itself is integrated with RK4; only the last ≤ 3 approach steps use rapier's
    // symplectic Euler, which errs by ~g·dt·(dt/4)/2 ≈ 2e-5 m per step (measured worst: 1.1e-4
    // m), so the pre-contact error stays well below the criterion.
    assert!(worst < 2e-4, "worst pre-contact error {worst} m");
}

#[test]
fn mechanical_energy_never_increases() {
    let sim = ThrowSimulator::default();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut cases: Vec<(Ball, Throw)> = (0..30)
        .map(|_| {
            (
                HiddenProperties::CodeVersion.sample_ball(&mut rng),
                Throw::random(&mut rng),
            )
        })
        .collect();
    cases.push((ball(0.06, 0.0, 0.0), throw(FRAC_PI_4, 10.0)));
    cases.push((ball(0.02, 0.5, 1e-3), throw(0.3, -10.0)));
    for (ball, throw) in cases {
        let trajectory = sim.trajectory(&ball, &throw).unwrap();
        let mut lowest = f64::INFINITY;
        for (k, state) in trajectory.states.iter().enumerate() {
            let e = energy(&sim, &ball, state);
            // Tolerance 1e-5 J (7e-7 of the ~15 J release energy): rapier holds the ball's
            // state in f32, whose rounding of a 5 m/s velocity is ~3e-7 m/s, i.e. ~1.5e-6 J;
            // the worst rise measured over 1000 random throws is 1.3e-6 J.
            assert!(
                e <= lowest + 1e-5,
                "{ball:?} {throw:?}: energy rose to {e} J at step {k} (had fallen to {lowest} J)"
            );
            lowest = lowest.min(e);
        }
    }
}

#[test]
fn random_throws_show_the_three_outcome_regimes() {
    let sim = ThrowSimulator::default();
    let mut rng = ChaCha8Rng::seed_from_u64(2024);
    let n = 200;
    let (mut short, mut face, mut shelf, mut shelf_in_band) = (0, 0, 0, 0);
    for _ in 0..n {
        let ball = HiddenProperties::CodeVersion.sample_ball(&mut rng);
        let outcome = sim.simulate(&ball, &Throw::random(&mut rng)).unwrap();
        let face_x = 1.0 - ball.radius;
        // Band of 5 mm around the face: balls at rest against it end within ~0.3 mm.
        if (outcome.distance - face_x).abs() < 5e-3 {
            face += 1;
        } else if outcome.distance < face_x {
            short += 1;
        } else {
            shelf += 1;
            if (1.5..=3.3).contains(&outcome.distance) {
                shelf_in_band += 1;
            }
        }
    }
    let fraction = |k: usize| k as f64 / n as f64;
    // Measured with this seed: short 0.76, face 0.09, shelf 0.15 (28 of 30 in 1.5–3.3 m);
    // 1000-throw runs with other seeds give short 0.73–0.77, face 0.07–0.10, shelf 0.16–0.17.
    // The bounds only require each regime to be common.
    assert!(fraction(short) > 0.4, "short of the shelf: {short}/{n}");
    assert!(fraction(face) > 0.05, "stopped at the face: {face}/{n}");
    assert!(fraction(shelf) > 0.08, "on the shelf: {shelf}/{n}");
    // A throw that lands on the shelf slides and rolls on: almost all end 1.5–3.3 m away.
    assert!(
        shelf_in_band as f64 >= 0.85 * shelf as f64,
        "only {shelf_in_band} of {shelf} shelf outcomes in 1.5–3.3 m"
    );
}

#[test]
fn bounces_slower_than_the_threshold_do_not_rebound() {
    // Dropped straight down (speed 0) with no drag, onto flat ground.
    let radius = 0.025;
    let ball = ball(radius, 0.0, 0.0);
    let rebound = |drop_height: f64| {
        let sim = ThrowSimulator::default()
            .without_shelf()
            .release_speed(0.0)
            .release_height(radius + drop_height);
        let trajectory = sim.trajectory(&ball, &throw(FRAC_PI_2, 0.0)).unwrap();
        let k = first_contact(&trajectory);
        (
            -trajectory.states[k - 1].velocity[1],
            trajectory.states[k].velocity[1],
        )
    };
    // Impact at ~1 m/s: restitution 0.5. Tolerance 0.03 m/s: rapier takes the approach speed
    // at the start of the impact step, up to one step of gravity (0.04 m/s) off the speed
    // at the moment of impact.
    let (approach, after) = rebound(0.05);
    assert!(
        (after - 0.5 * approach).abs() < 0.03,
        "approach {approach}, rebound {after}"
    );
    // Impact at ~0.15 m/s, below the 0.2 m/s threshold: the ball stays down.
    let (approach, after) = rebound(0.001);
    assert!(approach < 0.2, "approach {approach}");
    assert!(after.abs() < 1e-3, "approach {approach}, rebound {after}");
}

#[test]
fn positive_spin_is_topspin() {
    let sim = ThrowSimulator::default().without_shelf();
    let b = ball(0.025, 1.0, 5e-4);
    let top = throw(FRAC_PI_4, 10.0);
    assert_eq!(
        sim.release_state(&top).2,
        -10.0,
        "topspin turns clockwise about +z"
    );
    let topspin = sim.trajectory(&b, &top).unwrap();
    let backspin = sim.trajectory(&b, &throw(FRAC_PI_4, -10.0)).unwrap();
    // The flights are identical (spin does not act in the air) ...
    let k = first_contact(&topspin);
    assert_eq!(k, first_contact(&backspin));
    // ... and at the first bounce ground friction turns topspin into forward speed.
    assert!(topspin.states[k].velocity[0] > backspin.states[k].velocity[0]);
    assert!(topspin.outcome.distance > backspin.outcome.distance);
}

#[test]
fn invalid_inputs_are_rejected_with_their_values() {
    let sim = ThrowSimulator::default();
    let good = Ball::default();
    for angle in [-0.01, FRAC_PI_2 + 0.01, f64::NAN, f64::INFINITY] {
        let bad = Throw { angle, spin: 0.0 };
        assert!(
            matches!(sim.simulate(&good, &bad), Err(ThrowError::AngleOutOfRange { angle: a }) if a.to_bits() == angle.to_bits()),
            "angle {angle}"
        );
    }
    // The whole CLI range [0, π/2] is accepted, not only the sampling range.
    for angle in [0.0, FRAC_PI_2] {
        sim.simulate(&good, &throw(angle, 0.0)).unwrap();
    }
    let spinning = Throw {
        angle: 0.5,
        spin: f64::NAN,
    };
    assert!(matches!(
        sim.simulate(&good, &spinning),
        Err(ThrowError::NonFiniteSpin { .. })
    ));

    let ok = throw(0.5, 0.0);
    let with = |radius, drag, rolling| Ball {
        radius,
        drag,
        rolling,
    };
    assert!(matches!(
        sim.simulate(&with(0.0, 1.0, 1e-4), &ok),
        Err(ThrowError::InvalidRadius { radius }) if radius == 0.0
    ));
    assert!(matches!(
        sim.simulate(&with(f64::INFINITY, 1.0, 1e-4), &ok),
        Err(ThrowError::InvalidRadius { .. })
    ));
    assert!(matches!(
        sim.simulate(&with(0.025, -1.0, 1e-4), &ok),
        Err(ThrowError::InvalidDrag { drag }) if drag == -1.0
    ));
    assert!(matches!(
        sim.simulate(&with(0.025, 1.0, -1e-4), &ok),
        Err(ThrowError::InvalidRolling { rolling }) if rolling == -1e-4
    ));
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    assert!(matches!(
        sim.simulate_noisy(&good, &ok, -0.1, &mut rng),
        Err(ThrowError::InvalidNoise { noise_sd }) if noise_sd == -0.1
    ));
    assert!(matches!(
        sim.simulate_noisy(&good, &ok, f64::NAN, &mut rng),
        Err(ThrowError::InvalidNoise { .. })
    ));
    assert!(matches!(
        ThrowSimulator::default()
            .time_step(0.0)
            .simulate(&good, &ok),
        Err(ThrowError::InvalidSetting {
            name: "time_step",
            ..
        })
    ));
    assert!(matches!(
        ThrowSimulator::default()
            .release_height(0.01)
            .simulate(&good, &ok),
        Err(ThrowError::InvalidSetting {
            name: "release_height",
            ..
        })
    ));
}

#[test]
fn simulation_is_deterministic_and_noise_is_seeded() {
    let sim = ThrowSimulator::default();
    let b = ball(0.025, 0.8, 3e-4);
    let t = throw(1.0, -4.0);
    let first = sim.trajectory(&b, &t).unwrap();
    // Another throw in between must not leave state behind.
    sim.simulate(&ball(0.05, 1.4, 1e-3), &throw(0.4, 9.0))
        .unwrap();
    assert_eq!(first, sim.trajectory(&b, &t).unwrap());
    assert_eq!(first.outcome, sim.simulate(&b, &t).unwrap());

    let noisy = |seed| {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        sim.simulate_noisy(&b, &t, 0.1, &mut rng).unwrap().distance
    };
    assert_eq!(noisy(5), noisy(5));
    assert_ne!(noisy(5), noisy(6));
    // Noise is added to, not mixed into, the simulation.
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let silent = sim.simulate_noisy(&b, &t, 0.0, &mut rng).unwrap();
    assert_eq!(silent, first.outcome);
    assert!(
        (noisy(5) - first.outcome.distance).abs() < 0.5,
        "a 5σ draw is implausible"
    );
}
