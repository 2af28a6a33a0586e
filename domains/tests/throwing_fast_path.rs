//! The steady-rolling fast path of the throwing simulator against the pure-rapier path
//! (`ThrowSimulator::fast_rolling(false)`), which is the reference: the fast path must give the
//! same outcomes while taking most contact steps off rapier.
//!
//! Every test is deterministic (fixed inputs or fixed seeds) and states its tolerance.

use std::sync::OnceLock;

use ofm_domains::throwing::{
    Ball, BallState, HiddenProperties, Shelf, Throw, ThrowSimulator, Trajectory,
};
use rand::SeedableRng;
use rand::rngs::ChaCha8Rng;

fn ball(radius: f64, drag: f64, rolling: f64) -> Ball {
    Ball::new(radius, drag, rolling).expect("valid ball")
}

fn throw(angle: f64, spin: f64) -> Throw {
    Throw::new(angle, spin).expect("valid throw")
}

/// A step the rolling map took: the ball touched a surface but rapier did not step it.
fn rolled(state: &BallState) -> bool {
    state.touching() && !state.rapier
}

fn rapier_steps(trajectory: &Trajectory) -> usize {
    trajectory.states.iter().filter(|s| s.rapier).count()
}

/// Number of random throws compared; the acceptance criterion asks for at least 500.
const THROWS: usize = 500;

/// `THROWS` random default-setting balls and throws, each simulated with the fast path and
/// with pure rapier; computed once and shared by the tests below.
fn random_pairs() -> &'static [(Ball, Trajectory, Trajectory)] {
    static PAIRS: OnceLock<Vec<(Ball, Trajectory, Trajectory)>> = OnceLock::new();
    PAIRS.get_or_init(|| {
        let fast = ThrowSimulator::default();
        let pure = ThrowSimulator::default().fast_rolling(false);
        let mut rng = ChaCha8Rng::seed_from_u64(5150);
        (0..THROWS)
            .map(|_| {
                let ball = HiddenProperties::CodeVersion.sample_ball(&mut rng);
                let throw = Throw::random(&mut rng);
                (
                    ball,
                    fast.trajectory(&ball, &throw).expect("valid throw"),
                    pure.trajectory(&ball, &throw).expect("valid throw"),
                )
            })
            .collect()
    })
}

#[test]
fn the_switch_defaults_to_fast_also_for_old_settings() {
    assert!(ThrowSimulator::default().fast_rolling_enabled());
    assert!(
        !ThrowSimulator::default()
            .fast_rolling(false)
            .fast_rolling_enabled()
    );
    // Settings serialised before the switch existed have no field for it.
    let mut json = serde_json::to_value(ThrowSimulator::default().fast_rolling(false)).unwrap();
    let removed = json
        .as_object_mut()
        .expect("settings serialise to an object")
        .remove("fast_rolling");
    assert_eq!(removed, Some(serde_json::Value::Bool(false)));
    let old: ThrowSimulator = serde_json::from_value(json).unwrap();
    assert_eq!(old, ThrowSimulator::default());
}

#[test]
fn distances_agree_with_pure_rapier_within_2_mm_for_99_percent_and_1_cm_for_all() {
    let mut errors: Vec<f64> = random_pairs()
        .iter()
        .map(|(_, fast, pure)| (fast.outcome.distance - pure.outcome.distance).abs())
        .collect();
    errors.sort_by(f64::total_cmp);
    let within_2mm = errors.iter().filter(|&&e| e <= 2e-3).count();
    let worst = errors[THROWS - 1];
    // Measured with this seed: median 1.1e-6 m, 99th percentile 5.3e-4 m, worst 6.2e-4 m;
    // all 500 within 2 mm. The residual comes from rapier, not from the map: on the shelf top
    // its f32 contact geometry, computed in the frame of the 20 m box whose origin lies
    // ~10 m from the ball (f32 spacing there ~1e-6 m), decelerates the rolling ball ~0.2 %
    // less than the rolling-resistance torque μ·N says (the bias scales with that distance:
    // a 4 m shelf gives 9 times less), so on long shelf rolls the fast path ends up to
    // ~0.6 mm short of rapier. On the ground the two agree to ~1e-5 m.
    assert!(
        within_2mm * 100 >= 99 * THROWS,
        "only {within_2mm} of {THROWS} throws within 2 mm (worst {worst} m)"
    );
    assert!(worst < 1e-2, "worst disagreement {worst} m");
}

#[test]
fn hit_shelf_agrees_on_every_throw() {
    for (ball, fast, pure) in random_pairs() {
        assert_eq!(
            fast.outcome.hit_shelf, pure.outcome.hit_shelf,
            "{ball:?}: fast {:?}, pure {:?}",
            fast.outcome, pure.outcome
        );
    }
}

#[test]
fn the_fast_path_takes_most_contact_steps_off_rapier() {
    let pairs = random_pairs();
    let fast: usize = pairs.iter().map(|(_, f, _)| rapier_steps(f)).sum();
    let pure: usize = pairs.iter().map(|(_, _, p)| rapier_steps(p)).sum();
    let engaged = pairs
        .iter()
        .filter(|(_, f, _)| f.states.iter().any(rolled))
        .count();
    // Measured with this seed: 89 rapier steps per throw with the fast path against 296
    // without (the other ~200 steps are RK4 free flight), and the fast path engages in 429 of
    // the 500 throws (the others come to rest within a few dozen steps of rolling, before
    // rapier's depth has settled). The bounds only require it to do most of the rolling.
    assert!(
        fast * 5 < pure * 2,
        "rapier steps: {fast} with the fast path, {pure} without"
    );
    assert!(
        engaged * 10 >= 8 * THROWS,
        "the fast path engaged in only {engaged} of {THROWS} throws"
    );
    // Without the switch every contact step is rapier's.
    for (_, _, pure) in pairs {
        assert!(!pure.states.iter().any(rolled));
    }
}

#[test]
fn a_ball_rolling_to_the_face_is_handed_back_to_rapier_before_it() {
    // Released on the ground rolling towards the shelf, slowly enough to stop against the face
    // (as in the physics tests): the fast path must give the face contact to rapier.
    let radius = 0.025;
    let b = ball(radius, 1.0, 5e-4);
    for speed in [1.65, 2.5] {
        let sim = ThrowSimulator::default()
            .release_height(radius)
            .release_speed(speed);
        let t = throw(0.0, speed / radius);
        let fast = sim.trajectory(&b, &t).unwrap();
        let pure = sim.clone().fast_rolling(false).trajectory(&b, &t).unwrap();
        assert!(
            fast.states.iter().any(rolled),
            "speed {speed}: the fast path never engaged"
        );
        // Every step touching the shelf is rapier's, and the map stopped short of the face by
        // more than the hand-over margin (5 mm).
        assert!(
            fast.states
                .iter()
                .filter(|s| s.shelf_impulse > 0.0)
                .all(|s| s.rapier)
        );
        // Measured: the map hands over 5.8 mm before the face at 1.65 m/s.
        let closest = fast
            .states
            .iter()
            .filter(|s| rolled(s) && s.velocity[0] > 0.0)
            .map(|s| Shelf::default().front - radius - s.position[0])
            .fold(f64::INFINITY, f64::min);
        assert!(
            closest > 5e-3,
            "speed {speed}: rolled to {closest} m of the face"
        );
        // Tolerance 1e-4 m: on the ground the map follows rapier to f32 rounding (measured
        // differences 1.5e-6 m and 4e-7 m). At 2.5 m/s the ball reaches the face in rapier
        // (it is not at steady state that fast) and the map takes over after the rebound.
        let error = (fast.outcome.distance - pure.outcome.distance).abs();
        assert!(
            error < 1e-4 && fast.outcome.hit_shelf == pure.outcome.hit_shelf,
            "speed {speed}: fast {:?}, pure {:?}",
            fast.outcome,
            pure.outcome
        );
    }
}

#[test]
fn a_ball_rolling_off_the_back_of_the_shelf_is_handed_back_before_the_edge() {
    // The ball is released rolling on the top of a shelf that ends 0.4 m ahead, and rolls
    // off its back end onto the ground.
    let radius = 0.025;
    let shelf = Shelf {
        front: -0.5,
        back: 0.4,
        ..Shelf::default()
    };
    let b = ball(radius, 0.6, 2e-4);
    for speed in [0.4, 0.5] {
        let fast = ThrowSimulator::default()
            .shelf(Some(shelf))
            // 10 µm above the top, so that rounding cannot put the ball into the shelf.
            .release_height(shelf.height + radius + 1e-5)
            .release_speed(speed);
        let pure = fast.clone().fast_rolling(false);
        let t = throw(0.0, speed / radius);
        let f = fast.trajectory(&b, &t).unwrap();
        let p = pure.trajectory(&b, &t).unwrap();
        let on_top: Vec<f64> = f
            .states
            .iter()
            .filter(|s| rolled(s) && s.shelf_impulse > 0.0)
            .map(|s| s.position[0])
            .collect();
        assert!(!on_top.is_empty(), "speed {speed}: never rolled on the top");
        // The map keeps more than the 5 mm margin from the top's ends (measured: it hands
        // over 6–7 mm before the back end).
        for x in on_top {
            assert!(
                x - shelf.front > 5e-3 && shelf.back - x > 5e-3,
                "speed {speed}: rolled on the top at x = {x}"
            );
        }
        // Rapier takes the ball over the edge; it lands on the ground and rolls on there.
        assert!(f.outcome.distance > shelf.back + radius, "{:?}", f.outcome);
        // Tolerance 1e-3 m: rapier's shelf-top bias (see the random-throw test) acts over
        // 0.4 m here, and the fall off the edge can amplify small differences (measured
        // 1.6e-6 m and 8.3e-5 m).
        let error = (f.outcome.distance - p.outcome.distance).abs();
        assert!(
            error < 1e-3 && f.outcome.hit_shelf == p.outcome.hit_shelf,
            "speed {speed}: fast {:?}, pure {:?}",
            f.outcome,
            p.outcome
        );
    }
}

#[test]
fn the_stop_rule_and_the_time_cap_fire_inside_the_fast_path() {
    let sim = ThrowSimulator::default().without_shelf();
    let t = throw(0.6, 3.0);
    // A resisted ball comes to rest while the map is rolling it: the stop rule's last 11
    // steps are all the map's.
    let resisted = sim.trajectory(&ball(0.025, 1.0, 5e-4), &t).unwrap();
    assert!(resisted.outcome.stopped);
    let last = &resisted.states[resisted.states.len() - 11..];
    assert!(
        last.iter().all(rolled),
        "the run did not end in the fast path"
    );
    let reference = sim
        .clone()
        .fast_rolling(false)
        .simulate(&ball(0.025, 1.0, 5e-4), &t)
        .unwrap();
    // Tolerance 1e-4 m on the ground, as above.
    assert!((resisted.outcome.distance - reference.distance).abs() < 1e-4);

    // Without drag and rolling resistance a ball set rolling on the ground at 0.4 m/s rolls
    // until the 5 s cap, in the map. (Faster rolls stay with rapier: from ~0.6 m/s its
    // rolling ball is not at steady state, see the module documentation of `sim::rolling`.)
    let (radius, speed) = (0.025, 0.4);
    let rolling = ThrowSimulator::default()
        .without_shelf()
        .angular_drag(0.0)
        .release_height(radius)
        .release_speed(speed);
    let start = throw(0.0, speed / radius);
    let free = rolling.trajectory(&ball(radius, 0.0, 0.0), &start).unwrap();
    assert!(!free.outcome.stopped && free.outcome.steps == 1200);
    assert!(rolled(free.states.last().unwrap()));
    let reference = rolling
        .clone()
        .fast_rolling(false)
        .simulate(&ball(radius, 0.0, 0.0), &start)
        .unwrap();
    // Tolerance 2e-4 m over 2 m of rolling (measured 5.3e-5 m). The map conserves the
    // rolling speed exactly; the difference is rapier's: when the map takes over, rapier's
    // ball is still sinking by up to 5e-7 m per step (`rolling::HEIGHT_TOLERANCE`), and its
    // deeper contact later shortens the lever arm, which slows the rolling ball by 1e-4 of
    // its speed.
    assert!(
        (free.outcome.distance - reference.distance).abs() < 2e-4,
        "fast {:?}, pure {reference:?}",
        free.outcome
    );
}
