//! Stacking physics: the closed form, the parry3d route and the rapier3d simulation agree, and
//! known towers behave as statics says they must.

use std::time::Instant;

use ofm_domains::stacking::check::{Physics, check};
use ofm_domains::stacking::data::{LabelPhysics, label_subtowers};
use ofm_domains::stacking::overhang::{
    execute_overhang, optimal_overhang, overhang_of, overhang_tower,
};
use ofm_domains::stacking::rapier_check::{RapierConfig, simulate};
use ofm_domains::stacking::stability::analyze;
use ofm_domains::stacking::tower::{TowerError, TowerSpec};
use ofm_domains::stacking::{
    Block, BlockDistribution, BlockError, BlockSet, Tower, TowerConfig, parry_check, sample_tower,
};
use rand::rngs::ChaCha8Rng;
use rand::{RngExt, SeedableRng};

fn block(dims: [f64; 3], mass: f64, com: [f64; 3]) -> Block {
    Block::new(dims, mass, com).unwrap()
}

fn cube(mass: f64, cx: f64) -> Block {
    block([0.1; 3], mass, [cx, 0.0, 0.0])
}

fn x_tower(blocks: Vec<Block>, xs: &[f64]) -> Tower {
    Tower::new(blocks, xs.iter().map(|&x| [x, 0.0]).collect()).unwrap()
}

/// Does every route call `tower` stable?
fn routes(tower: &Tower) -> (bool, bool, bool) {
    let rapier = simulate(tower, &RapierConfig::default()).unwrap();
    (
        analyze(tower).stable,
        parry_check::analyze(tower).stable,
        !rapier.fallen,
    )
}

#[test]
fn closed_form_parry_and_rapier_agree_on_random_towers() {
    let mut rng = ChaCha8Rng::seed_from_u64(2024);
    let set = BlockSet::sample(50, &BlockDistribution::default(), &mut rng).unwrap();
    let cfg = RapierConfig::default();
    let (mut n, mut stable, mut rapier_agree, mut single, mut single_agree) = (0, 0, 0, 0, 0);
    let mut rapier_time = 0.0;
    while n < 1000 {
        let (_, tower) = sample_tower(&set, &TowerConfig::default(), &mut rng).unwrap();
        let closed = analyze(&tower);
        // Towers within 2 mm of the boundary are left out: there the answer hinges on contact
        // compliance, which rigid statics does not model.
        if closed.margins.iter().any(|m| m.abs() <= 0.002) {
            continue;
        }
        n += 1;
        stable += usize::from(closed.stable);

        // parry computes the same quantities in f32 relative to the COM: signs must agree
        // exactly (|margin| > 2 mm ≫ f32 error) and values to 1e-6 m.
        let parry = parry_check::analyze(&tower);
        assert_eq!(parry.stable, closed.stable, "{:?} vs {:?}", parry, closed);
        assert_eq!(parry.first_failure, closed.first_failure);
        for (p, c) in parry.margins.iter().zip(&closed.margins) {
            let p = p.expect("nominal towers always have contact");
            assert!((p - c).abs() < 1e-6, "parry {p} vs closed {c}");
        }

        let t0 = Instant::now();
        let sim = simulate(&tower, &cfg).unwrap();
        rapier_time += t0.elapsed().as_secs_f64();
        rapier_agree += usize::from(sim.fallen != closed.stable);
        if closed.margins.iter().filter(|m| **m < 0.0).count() == 1 && sim.fallen {
            single += 1;
            single_agree += usize::from(sim.first_failure == closed.first_failure);
        }
    }
    // Both classes must be well represented for agreement to mean anything (~16 % stand).
    assert!((100..=900).contains(&stable), "{stable} stable of 1000");
    assert!(
        rapier_agree >= 990,
        "rapier agrees on {rapier_agree}/1000 ({stable} stable; {rapier_time:.1} s simulated)"
    );
    // With a single unstable interface the simulation must find the same one.
    assert!(
        single >= 100 && single_agree * 100 >= 99 * single,
        "{single_agree}/{single}"
    );
}

#[test]
fn parry_route_handles_flush_and_coincident_edges() {
    // Dimensions on a 1 cm grid and positions on a 5 mm grid make footprint edges coincide
    // exactly — the degenerate case of polygon intersection.
    let mut rng = ChaCha8Rng::seed_from_u64(77);
    let mut checked = 0;
    while checked < 3000 {
        let n = rng.random_range(2..=5);
        let blocks: Vec<Block> = (0..n)
            .map(|_| {
                let d = |rng: &mut ChaCha8Rng| f64::from(rng.random_range(5..=15u8)) * 0.01;
                block(
                    [d(&mut rng), d(&mut rng), 0.1],
                    rng.random_range(0.1..1.0),
                    [0.0; 3],
                )
            })
            .collect();
        let pos = (0..n)
            .map(|_| {
                let p = |rng: &mut ChaCha8Rng| f64::from(rng.random_range(-4..=4i8)) * 0.005;
                [p(&mut rng), p(&mut rng)]
            })
            .collect();
        let Ok(tower) = Tower::new(blocks, pos) else {
            continue;
        };
        checked += 1;
        let closed = analyze(&tower);
        let parry = parry_check::analyze(&tower);
        for (p, c) in parry.margins.iter().zip(&closed.margins) {
            let p = p.expect("touching blocks have contact");
            assert!((p - c).abs() < 1e-6, "parry {p} vs closed {c}: {tower:?}");
        }
        if closed.margins.iter().all(|m| m.abs() > 1e-6) {
            assert_eq!(parry.stable, closed.stable);
        }
    }
}

#[test]
fn centred_identical_blocks_stand() {
    let b = block([0.08, 0.12, 0.1], 0.4, [0.0; 3]);
    let tower = x_tower(vec![b; 4], &[0.0; 4]);
    let closed = analyze(&tower);
    assert_eq!(routes(&tower), (true, true, true));
    // Every interface has the full footprint: the margin is half the smaller side.
    for m in &closed.margins {
        assert!((m - 0.04).abs() < 1e-12, "{m}");
    }
}

#[test]
fn top_com_just_beyond_the_overlap_edge_falls_just_inside_stands() {
    // Top cube shifted by s has the contact x ∈ [s − 0.05, 0.05] and its COM at s + 0.02:
    // the COM is on the edge at s = 0.03.
    for (delta, stands) in [(-0.003, true), (0.003, false)] {
        let tower = x_tower(vec![cube(0.5, 0.0), cube(0.5, 0.02)], &[0.0, 0.03 + delta]);
        let closed = analyze(&tower);
        assert!(
            (closed.margins[1] + delta).abs() < 1e-12,
            "{:?}",
            closed.margins
        );
        assert_eq!(routes(&tower), (stands, stands, stands), "delta {delta}");
    }
    // The closed form resolves the edge far below simulation resolution.
    for (delta, stands) in [(-1e-9, true), (1e-9, false)] {
        let tower = x_tower(vec![cube(0.5, 0.0), cube(0.5, 0.02)], &[0.0, 0.03 + delta]);
        assert_eq!(analyze(&tower).stable, stands);
        assert_eq!(analyze(&tower).first_failure, (!stands).then_some(1));
    }
}

/// Blocks 1 and 2 as described in `heavy_low_block_rescues_an_overhang`, with block 1's mass.
fn rescue_tower(m1: f64) -> Tower {
    // Block 1 at x = 0.04 with COM at 0.02; block 2 at x = 0.10 with COM at 0.07.
    x_tower(
        vec![cube(0.5, 0.0), cube(m1, -0.02), cube(0.2, -0.03)],
        &[0.0, 0.04, 0.10],
    )
}

#[test]
fn heavy_low_block_rescues_an_overhang() {
    // Interface 1 (block 0 under block 1) has the contact x ∈ [−0.01, 0.05]. The top block's COM
    // (x = 0.07) alone lies 2 cm beyond it, but with a heavy block 1 (1 kg, COM 0.02) the
    // combined COM is (0.02 + 0.2·0.07)/1.2 = 0.02833, inside. The top block itself rests on
    // block 1's contact x ∈ [0.05, 0.09] with margin 0.02.
    let heavy = rescue_tower(1.0);
    let s = analyze(&heavy);
    assert!(
        (s.margins[1] - (0.05 - 0.034 / 1.2)).abs() < 1e-12,
        "{:?}",
        s.margins
    );
    assert!((s.margins[2] - 0.02).abs() < 1e-12);
    let top_alone = heavy.positions()[2][0] + heavy.blocks()[2].com()[0];
    assert!(
        top_alone > 0.05,
        "the top block alone would not be supported"
    );
    assert_eq!(routes(&heavy), (true, true, true));

    // The same geometry with a light block 1 (0.1 kg): combined COM 0.016/0.3 = 0.0533, 3.3 mm
    // beyond the edge — interface 1 fails.
    let light = rescue_tower(0.1);
    let s = analyze(&light);
    assert_eq!(s.first_failure, Some(1));
    assert!((s.margins[1] - (0.05 - 0.016 / 0.3)).abs() < 1e-12);
    assert_eq!(routes(&light), (false, false, false));
}

#[test]
fn margin_is_continuous_in_the_offsets() {
    // Sweep the top block of a 3-block tower along x through the loss of support and the loss
    // of contact, and the middle block along y. The signed distance to a box is 1-Lipschitz in
    // the point and in each bound; a shift δ of one block moves a combined COM by at most δ and
    // each bound by at most δ, so every margin may change by at most 2δ per step.
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let set = BlockSet::sample(10, &BlockDistribution::default(), &mut rng).unwrap();
    let base = Tower::from_set(
        &set,
        &[0, 1, 2],
        vec![[0.0, 0.0], [0.01, -0.005], [0.02, 0.0]],
    )
    .unwrap();
    let step = 1e-5;
    for (k, axis) in [(2usize, 0usize), (1, 1), (1, 0)] {
        let mut prev: Option<Vec<f64>> = None;
        let mut sign_changes = 0;
        for i in -20_000..=20_000 {
            let mut pos = base.positions().to_vec();
            pos[k][axis] += i as f64 * step;
            let t = base.with_positions_unchecked_contacts(pos).unwrap();
            let m = analyze(&t).margins;
            if let Some(p) = &prev {
                for (a, b) in p.iter().zip(&m) {
                    assert!(
                        (a - b).abs() <= 2.0 * step + 1e-15,
                        "jump {a} -> {b} at {i}"
                    );
                    sign_changes += usize::from((a < &0.0) != (b < &0.0));
                }
            }
            prev = Some(m);
        }
        // A ±0.2 m sweep must cross the stability boundary (so the sweep tests the joins).
        assert!(sign_changes >= 1, "block {k} axis {axis}");
    }
}

#[test]
fn optimal_overhang_is_stable_and_unbeaten() {
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    let set = BlockSet::sample(40, &BlockDistribution::default(), &mut rng).unwrap();
    for pair in 0..20 {
        let (bottom, top) = (set.blocks()[2 * pair], set.blocks()[2 * pair + 1]);
        let (r_star, place) = optimal_overhang(&bottom, &top).unwrap();
        assert!(r_star > 0.0);
        assert!((r_star - (0.5 * top.dims()[0] - top.com()[0])).abs() < 1e-15);
        let tower = overhang_tower(&bottom, &top, place).unwrap();
        assert!(analyze(&tower).stable, "the optimum must be called stable");
        let attained = overhang_of(&tower).unwrap();
        assert!((attained - r_star).abs() < 1e-12 && attained <= r_star + 1e-15);
        // A micrometre further out falls.
        let beyond = overhang_tower(&bottom, &top, [place[0] + 1e-6, place[1]]).unwrap();
        assert!(!analyze(&beyond).stable);

        // Random search over touching placements, half of them concentrated near the optimum:
        // no stable one beats R*.
        let (mut best, mut n_stable) = (f64::NEG_INFINITY, 0);
        let reach = [
            0.5 * (bottom.dims()[0] + top.dims()[0]),
            0.5 * (bottom.dims()[1] + top.dims()[1]),
        ];
        for i in 0..4000 {
            let p = if i % 2 == 0 {
                [
                    rng.random_range(-reach[0]..reach[0]),
                    rng.random_range(-reach[1]..reach[1]),
                ]
            } else {
                [
                    place[0] + rng.random_range(-0.002..0.002),
                    place[1] + rng.random_range(-0.01..0.01),
                ]
            };
            let Ok(t) = overhang_tower(&bottom, &top, p) else {
                continue;
            };
            if analyze(&t).stable {
                n_stable += 1;
                best = best.max(overhang_of(&t).unwrap());
            }
        }
        assert!(n_stable > 100, "{n_stable}");
        assert!(best <= r_star + 1e-15, "pair {pair}: {best} > R* {r_star}");
        // The search gets close, so R* is not a loose bound either.
        assert!(best > r_star - 0.002, "pair {pair}: {best} vs {r_star}");
    }
}

#[test]
fn overhang_execution_scores_regret() {
    let bottom = block([0.1, 0.1, 0.05], 0.5, [0.01, 0.0, 0.0]);
    let top = block([0.12, 0.08, 0.06], 0.3, [0.02, -0.01, 0.0]);
    let (r_star, place) = optimal_overhang(&bottom, &top).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    // Planned exactly at the optimum, 3 mm noise makes it fall about half of the time.
    let (mut fell, mut stood) = (0, 0);
    for _ in 0..400 {
        let out = execute_overhang(&bottom, &top, place, 0.003, &mut rng).unwrap();
        assert_eq!(out.r_star, r_star);
        if out.stood {
            stood += 1;
            assert!(out.regret >= -1e-12 && out.regret < 1.0);
            assert!((out.regret - (r_star - out.achieved) / r_star).abs() < 1e-15);
        } else {
            fell += 1;
            assert_eq!((out.achieved, out.regret), (0.0, 1.0));
        }
    }
    // P(fall) = P(relative x noise, s.d. 3√2 mm, > 0) = 1/2: 200 ± 10 of 400; ±60 is 6 s.d.
    assert!((140..=260).contains(&fell), "{fell} fell, {stood} stood");
    // Planned 1 cm back from the edge (> 3 s.d. of the relative noise), it almost always
    // stands with regret ≈ 0.01/R*.
    let safe = [place[0] - 0.01, place[1]];
    let out = execute_overhang(&bottom, &top, safe, 0.003, &mut rng).unwrap();
    assert!(out.stood && (out.regret - 0.01 / r_star).abs() < 0.15);
}

#[test]
fn subtower_labelling_stops_at_the_first_fall() {
    // Height 3 falls (block 2's COM at x = 0.12 is beyond the contact x ∈ [−0.015, 0.05]), yet
    // the full 4-block tower stands: block 3 (1 kg, COM at 0) is a counterweight that pulls the
    // combined COM of blocks 2–3 back to 0.036/1.3 = 0.0277. Labelling must stop at height 3.
    let tower = x_tower(
        vec![
            cube(0.5, 0.0),
            cube(0.5, 0.0),
            block([0.15, 0.1, 0.05], 0.3, [0.06, 0.0, 0.0]),
            cube(1.0, 0.0),
        ],
        &[0.0, 0.0, 0.06, 0.0],
    );
    assert!(analyze(&tower).stable);
    assert!(!analyze(&tower.prefix(3).unwrap()).stable);
    let labels = label_subtowers(&tower, &LabelPhysics::Analytic).unwrap();
    assert_eq!(labels, vec![(2, true), (3, false)]);
    // The simulation sees the same history.
    let rapier = label_subtowers(&tower, &LabelPhysics::Rapier(RapierConfig::default())).unwrap();
    assert_eq!(rapier, labels);
    assert!(!simulate(&tower, &RapierConfig::default()).unwrap().fallen);
}

const GOOD: &str = r#"{"blocks": [
  {"dims": [0.1, 0.1, 0.1], "mass": 0.5, "com": [0, 0, 0], "pos": [0, 0]},
  {"dims": [0.1, 0.1, 0.1], "mass": 0.5, "com": [0.02, 0, 0], "pos": [0.02, 0]}
]}"#;

fn spec_err(text: &str) -> TowerError {
    TowerSpec::from_json(text).unwrap_err()
}

#[test]
fn tower_file_errors_name_block_and_field() {
    let t = TowerSpec::from_json(GOOD).unwrap();
    assert_eq!(t.len(), 2);

    let e = spec_err(&GOOD.replace(
        "[0.1, 0.1, 0.1], \"mass\": 0.5, \"com\": [0.02",
        "[0.1, -0.1, 0.1], \"mass\": 0.5, \"com\": [0.02",
    ));
    assert!(
        matches!(
            e,
            TowerError::Block {
                block: 1,
                source: BlockError::Dim { axis: 1, .. }
            }
        ),
        "{e}"
    );
    assert!(
        e.to_string().contains("block 1") && e.to_string().contains("dims[1]"),
        "{e}"
    );

    let e = spec_err(&GOOD.replace("[0.02, 0, 0]", "[0.06, 0, 0]"));
    assert!(
        matches!(
            e,
            TowerError::Block {
                block: 1,
                source: BlockError::ComOutside { axis: 0, .. }
            }
        ),
        "{e}"
    );

    let e = spec_err(&GOOD.replace("\"pos\": [0.02, 0]", "\"pos\": [0.2, 0]"));
    assert!(matches!(e, TowerError::NotTouching { block: 1, .. }), "{e}");
    assert!(e.to_string().contains("does not rest on block 0"), "{e}");

    let e = spec_err(&GOOD.replace("\"com\": [0, 0, 0]", "\"com\": [0, 0]"));
    assert!(
        matches!(
            e,
            TowerError::WrongLength {
                block: 0,
                field: "com",
                expected: 3,
                found: 2
            }
        ),
        "{e}"
    );

    let e = spec_err(&GOOD.replace("\"pos\": [0, 0]", "\"pos\": [0, 0, 0]"));
    assert!(
        matches!(
            e,
            TowerError::WrongLength {
                block: 0,
                field: "pos",
                ..
            }
        ),
        "{e}"
    );

    let e = spec_err(&GOOD.replace(
        "\"mass\": 0.5, \"com\": [0.02",
        "\"mass\": \"heavy\", \"com\": [0.02",
    ));
    assert!(
        matches!(
            e,
            TowerError::NotANumber {
                block: 1,
                field: "mass",
                ..
            }
        ),
        "{e}"
    );

    let e = spec_err(&GOOD.replace(
        "\"mass\": 0.5, \"com\": [0.02",
        "\"mass\": 0, \"com\": [0.02",
    ));
    assert!(
        matches!(
            e,
            TowerError::Block {
                block: 1,
                source: BlockError::Mass { .. }
            }
        ),
        "{e}"
    );

    let e = spec_err(&GOOD.replace("\"pos\": [0.02, 0]", "\"pos\": [0.02, null]"));
    assert!(
        matches!(
            e,
            TowerError::NotANumber {
                block: 1,
                field: "pos",
                index: 1,
                ..
            }
        ),
        "{e}"
    );

    let e = spec_err(&GOOD.replace(", \"pos\": [0, 0]", ""));
    assert!(
        matches!(
            e,
            TowerError::MissingField {
                block: 0,
                field: "pos"
            }
        ),
        "{e}"
    );

    let e = spec_err(&GOOD.replace("\"com\": [0, 0, 0]", "\"centre\": [0, 0, 0]"));
    assert!(
        matches!(e, TowerError::UnknownField { block: 0, .. }),
        "{e}"
    );

    // JSON cannot spell NaN or infinity; an overflowing literal is rejected by the parser.
    assert!(matches!(
        spec_err(&GOOD.replace(
            "\"mass\": 0.5, \"com\": [0.02",
            "\"mass\": 1e999, \"com\": [0.02"
        )),
        TowerError::Json(_)
    ));
    assert!(matches!(spec_err(r#"{"blocks": []}"#), TowerError::Empty));
    assert!(matches!(spec_err(r#"[1, 2]"#), TowerError::Shape { .. }));
    assert!(matches!(
        spec_err(r#"{"blocks": [3]}"#),
        TowerError::NotAnObject { block: 0 }
    ));
    assert!(matches!(spec_err("{"), TowerError::Json(_)));
}

#[test]
fn check_reports_and_noise() {
    let t = TowerSpec::from_json(GOOD).unwrap();
    let a = check(&t, Physics::Analytic, 0.0, 0).unwrap();
    assert!(a.stable && a.first_failure.is_none());
    assert!((a.margins[1] - 0.01).abs() < 1e-12);
    let r = check(&t, Physics::Rapier, 0.0, 0).unwrap();
    assert_eq!((r.stable, &r.margins), (true, &a.margins));
    let json = serde_json::to_value(&a).unwrap();
    assert_eq!(
        json.as_object().unwrap().keys().collect::<Vec<_>>(),
        ["first_failure", "margins", "stable"]
    );

    // Same seed, same execution; another seed, another one.
    let n1 = check(&t, Physics::Analytic, 0.003, 1).unwrap();
    assert_eq!(n1, check(&t, Physics::Analytic, 0.003, 1).unwrap());
    assert_ne!(
        n1.margins,
        check(&t, Physics::Analytic, 0.003, 2).unwrap().margins
    );
    assert_ne!(n1.margins, a.margins);

    // Unstable tower: both physics name interface 1.
    let over =
        TowerSpec::from_json(&GOOD.replace("\"pos\": [0.02, 0]", "\"pos\": [0.04, 0]")).unwrap();
    let a = check(&over, Physics::Analytic, 0.0, 0).unwrap();
    let r = check(&over, Physics::Rapier, 0.0, 0).unwrap();
    assert_eq!((a.stable, a.first_failure), (false, Some(1)));
    assert_eq!((r.stable, r.first_failure), (false, Some(1)));

    assert!(check(&t, Physics::Analytic, -1.0, 0).is_err());
    assert!(check(&t, Physics::Analytic, f64::NAN, 0).is_err());
    assert_eq!("rapier".parse::<Physics>().unwrap(), Physics::Rapier);
    assert!("bullet".parse::<Physics>().is_err());
}
