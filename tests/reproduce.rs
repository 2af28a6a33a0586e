//! `ofm reproduce` at a tiny configuration: every output file exists with the documented
//! schema, and two shards merged equal one unsharded run, byte for byte.

use ofm::reproduce::results::{Figure, Results, Strategy};
use ofm::reproduce::{DomainChoice, ReproduceArgs, run};
use std::path::{Path, PathBuf};

fn args(out: &Path) -> ReproduceArgs {
    ReproduceArgs {
        domain: DomainChoice::All,
        runs: 2,
        quick: false,
        tiny: true,
        seed: 5,
        threads: None,
        out: out.to_owned(),
        shard: None,
        merge: Vec::new(),
        quiet: true,
    }
}

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ofm-reproduce-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

const FILES: [&str; 9] = [
    "runs.json",
    "runs.csv",
    "summary.md",
    "figure2_stacking.svg",
    "figure2_stacking.csv",
    "figure2_throwing.svg",
    "figure2_throwing.csv",
    "figure3.svg",
    "figure3.csv",
];

#[test]
fn tiny_reproduction_writes_every_file_and_shards_merge_exactly() {
    let whole = dir("whole");
    let summary = run(&args(&whole)).unwrap();
    for f in FILES {
        assert!(whole.join(f).is_file(), "missing {f}");
    }
    let results: Results =
        serde_json::from_str(&std::fs::read_to_string(whole.join("runs.json")).unwrap()).unwrap();
    // 2 runs × (3 throwing + 3 stacking strategies + 2 for Figure 3).
    assert_eq!(results.runs.len(), 16);
    assert_eq!(summary.runs, 16);
    for r in &results.runs {
        assert_eq!(r.values.len(), 4, "budget 3 ⇒ steps 0..=3");
        assert_eq!(r.actions.len(), 3);
        assert_eq!(r.outcomes.len(), 3);
        assert!(r.values.iter().all(|v| v.is_finite()));
        assert_eq!(r.metric, r.figure.metric());
    }
    let fig3: Vec<_> = results
        .runs
        .iter()
        .filter(|r| r.figure == Figure::Fig3)
        .map(|r| r.strategy)
        .collect();
    assert!(fig3.contains(&Strategy::InformationGain) && fig3.contains(&Strategy::SingleNetwork));
    let summary_md = std::fs::read_to_string(whole.join("summary.md")).unwrap();
    assert!(summary_md.contains("## Claims"));
    let csv = std::fs::read_to_string(whole.join("runs.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 16 * 4);

    // Two shards, merged.
    let (a, b, merged) = (dir("a"), dir("b"), dir("merged"));
    run(&ReproduceArgs {
        shard: Some((1, 2)),
        ..args(&a)
    })
    .unwrap();
    run(&ReproduceArgs {
        shard: Some((2, 2)),
        ..args(&b)
    })
    .unwrap();
    run(&ReproduceArgs {
        merge: vec![a.clone(), b.clone()],
        ..args(&merged)
    })
    .unwrap();
    for f in FILES {
        assert_eq!(
            std::fs::read(whole.join(f)).unwrap(),
            std::fs::read(merged.join(f)).unwrap(),
            "{f} differs between the merged shards and the single run"
        );
    }
    // Merging a shard with itself is refused.
    assert!(
        run(&ReproduceArgs {
            merge: vec![a.clone(), a.clone()],
            ..args(&dir("dup"))
        })
        .is_err()
    );
    for d in [whole, a, b, merged] {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn runs_and_threads_beyond_their_limits_are_usage_errors() {
    use ofm::reproduce::{MAX_RUNS, MAX_THREADS, ReproduceError};
    let out = dir("limits");
    let refused = |a: &ReproduceArgs| match run(a) {
        Err(ReproduceError::Usage { option, .. }) => option,
        other => panic!("expected a usage error, got {other:?}"),
    };
    let runs = ReproduceArgs {
        runs: MAX_RUNS + 1,
        ..args(&out)
    };
    assert_eq!(refused(&runs), "runs");
    let threads = ReproduceArgs {
        threads: Some(MAX_THREADS + 1),
        ..args(&out)
    };
    assert_eq!(refused(&threads), "threads");
    assert!(!out.exists(), "nothing is written");
}
