//! Fuzzing the bring-your-own-data parsers and validators: mutated specification, data, model
//! and posterior files (byte flips, truncations, deleted/duplicated/swapped lines, swapped
//! fields, huge/NaN/negative numbers, stray punctuation) must produce errors, never panics.
//! Mutations come from a seeded ChaCha8Rng, so a failure reproduces exactly.

use ofm::byod::data::IdMap;
use ofm::byod::{
    AdaptArgs, AdaptMethod, DataFormat, Dataset, OutcomeRule, PosteriorFile, Schema, Spec,
    TrainArgs, TrainedModel, run_adapt, run_train,
};
use rand::rngs::ChaCha8Rng;
use rand::{RngExt, SeedableRng};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

fn docs() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/byod")
}

const NUMBERS: [&str; 16] = [
    "1e308",
    "-1e308",
    "1e999",
    "-1e999",
    "NaN",
    "nan",
    "inf",
    "-inf",
    "-1",
    "0",
    "-0",
    "1e-320",
    "18446744073709551616",
    "18446744073709551615",
    "99999999999",
    "4.5",
];

const JUNK: [&str; 12] = [
    "{", "}", "[", "]", "\"", ",", ";", ":", "\n", "\u{0}", "é", "\u{feff}",
];

/// Byte ranges of the numbers in `text`.
fn numbers(text: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < text.len() {
        let c = text[i];
        if c.is_ascii_digit() || (c == b'-' && text.get(i + 1).is_some_and(u8::is_ascii_digit)) {
            let start = i;
            i += 1;
            while i < text.len() && (text[i].is_ascii_digit() || b".eE+-".contains(&text[i])) {
                i += 1;
            }
            out.push((start, i));
        } else {
            i += 1;
        }
    }
    out
}

/// Byte ranges of the double-quoted strings in `text` (contents only).
fn strings(text: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < text.len() {
        if text[i] == b'"' {
            let start = i + 1;
            let mut j = start;
            while j < text.len() && text[j] != b'"' {
                j += 1;
            }
            if j < text.len() {
                out.push((start, j));
            }
            i = j + 1;
        } else {
            i += 1;
        }
    }
    out
}

fn splice(text: &[u8], (a, b): (usize, usize), with: &[u8]) -> Vec<u8> {
    let mut out = text[..a].to_vec();
    out.extend_from_slice(with);
    out.extend_from_slice(&text[b..]);
    out
}

/// Applies one random mutation.
fn mutate_once(text: &[u8], rng: &mut ChaCha8Rng) -> Vec<u8> {
    if text.is_empty() {
        return JUNK[rng.random_range(0..JUNK.len())].as_bytes().to_vec();
    }
    match rng.random_range(0..9) {
        // Byte flip.
        0 => {
            let mut t = text.to_vec();
            let i = rng.random_range(0..t.len());
            t[i] = if rng.random_bool(0.5) {
                t[i] ^ (1 << rng.random_range(0..8))
            } else {
                rng.random()
            };
            t
        }
        // Truncation.
        1 => text[..rng.random_range(0..text.len())].to_vec(),
        // Delete, duplicate or swap lines.
        2..=4 => {
            let mut lines: Vec<&[u8]> = text.split(|&b| b == b'\n').collect();
            let i = rng.random_range(0..lines.len());
            match rng.random_range(0..3) {
                0 => {
                    lines.remove(i);
                }
                1 => lines.insert(i, lines[i]),
                _ => {
                    let j = rng.random_range(0..lines.len());
                    lines.swap(i, j);
                }
            }
            lines.join(&b'\n')
        }
        // Swap two quoted strings (field names or ids).
        5 => {
            let s = strings(text);
            if s.len() < 2 {
                return text.to_vec();
            }
            let (i, j) = (rng.random_range(0..s.len()), rng.random_range(0..s.len()));
            let (a, b) = if s[i].0 <= s[j].0 {
                (s[i], s[j])
            } else {
                (s[j], s[i])
            };
            if a == b || a.1 > b.0 {
                return text.to_vec();
            }
            let mut out = text[..a.0].to_vec();
            out.extend_from_slice(&text[b.0..b.1]);
            out.extend_from_slice(&text[a.1..b.0]);
            out.extend_from_slice(&text[a.0..a.1]);
            out.extend_from_slice(&text[b.1..]);
            out
        }
        // Replace a number by a huge, non-finite, negative or fractional one.
        6 | 7 => {
            let n = numbers(text);
            if n.is_empty() {
                return text.to_vec();
            }
            let r = n[rng.random_range(0..n.len())];
            splice(
                text,
                r,
                NUMBERS[rng.random_range(0..NUMBERS.len())].as_bytes(),
            )
        }
        // Insert punctuation.
        _ => {
            let i = rng.random_range(0..=text.len());
            splice(
                text,
                (i, i),
                JUNK[rng.random_range(0..JUNK.len())].as_bytes(),
            )
        }
    }
}

fn mutate(text: &[u8], rng: &mut ChaCha8Rng) -> Vec<u8> {
    let mut t = mutate_once(text, rng);
    for _ in 0..rng.random_range(0..3) {
        t = mutate_once(&t, rng);
    }
    t
}

/// Messages of panics caught so far (the hook records instead of printing).
static PANICS: Mutex<Vec<String>> = Mutex::new(Vec::new());

struct Counter {
    cases: usize,
    panics: Vec<(String, String)>,
}

impl Counter {
    fn check(&mut self, what: &str, input: &[u8], f: impl FnOnce()) {
        self.cases += 1;
        if catch_unwind(AssertUnwindSafe(f)).is_err() {
            let msg = PANICS.lock().unwrap().pop().unwrap_or_default();
            self.panics.push((
                format!("{what}: {msg}"),
                String::from_utf8_lossy(input).chars().take(400).collect(),
            ));
        }
    }
}

fn read(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap()
}

/// The first `n` lines of a file.
fn head(p: &Path, n: usize) -> Vec<u8> {
    let text = String::from_utf8(read(p)).unwrap();
    text.lines()
        .take(n)
        .map(|l| format!("{l}\n"))
        .collect::<String>()
        .into_bytes()
}

#[test]
fn mutated_files_produce_errors_never_panics() {
    std::panic::set_hook(Box::new(|info| {
        PANICS.lock().unwrap().push(info.to_string());
    }));
    let d = docs();
    let origin = Path::new("fuzzed");
    let throwing_spec = read(&d.join("throwing/spec.json"));
    let stacking_spec = read(&d.join("stacking/spec.json"));
    let fixed_spec = br#"{"latents": {"dim": 1, "prior": {"mean": [0.5], "std": [2]}},
        "features": {"transition": ["a"], "object": ["w"], "objects": {"exactly": 2}},
        "network": {"kind": "mlp", "hidden": [], "activation": "softplus"},
        "ensemble": 2, "outcome": {"likelihood": "gaussian", "scale": "fixed", "sigma": 0.3},
        "normalise": false, "seed": 4}"#
        .to_vec();
    let graph_spec = br#"{"latents": {"dim": 2},
        "features": {"object": ["w"], "transition": ["t"], "objects": {"min": 1}},
        "network": {"kind": "graph", "width": 4, "rounds": 2, "relation": "below_to_above",
                    "message_widths": [4, 3], "update_widths": [5], "readout_widths": [2, 2]},
        "ensemble": 1, "outcome": {"likelihood": "bernoulli"}}"#
        .to_vec();
    let specs = [throwing_spec, stacking_spec, fixed_spec, graph_spec];
    let throwing = Spec::from_bytes(&specs[0], origin).unwrap();
    let stacking = Spec::from_bytes(&specs[1], origin).unwrap();
    let ts = Schema::of(&throwing, origin).unwrap();
    let ss = Schema::of(&stacking, origin).unwrap();
    let data: Vec<(Vec<u8>, DataFormat, &Schema)> = vec![
        (
            head(&d.join("throwing/train.jsonl"), 12),
            DataFormat::JsonLines,
            &ts,
        ),
        (read(&d.join("throwing/test.csv")), DataFormat::Csv, &ts),
        (
            head(&d.join("throwing/candidates.csv"), 12),
            DataFormat::Csv,
            &ts,
        ),
        (
            head(&d.join("stacking/towers.csv"), 12),
            DataFormat::Csv,
            &ss,
        ),
        (
            read(&d.join("stacking/new_block.jsonl")),
            DataFormat::JsonLines,
            &ss,
        ),
        (
            head(&d.join("stacking/candidates.jsonl"), 6),
            DataFormat::JsonLines,
            &ss,
        ),
    ];
    let table: Vec<String> = (0..8).map(|k| format!("ball-{k}")).collect();

    let mut rng = ChaCha8Rng::seed_from_u64(20_240_611);
    let mut c = Counter {
        cases: 0,
        panics: Vec::new(),
    };
    let mut accepted = 0;
    for i in 0..4000 {
        let input = mutate(&specs[i % specs.len()], &mut rng);
        c.check("spec", &input, || {
            if let Ok(spec) = Spec::from_bytes(&input, origin) {
                accepted += 1;
                let _ = Schema::of(&spec, origin);
                let _ = spec.to_json_pretty();
            }
        });
    }
    let mut data_accepted = 0;
    for i in 0..8000 {
        let (base, format, schema) = &data[i % data.len()];
        let input = mutate(base, &mut rng);
        c.check("data", &input, || {
            for rule in [OutcomeRule::Required, OutcomeRule::Optional] {
                if let Ok(ds) = Dataset::parse(&input, origin, *format, schema, rule) {
                    data_accepted += 1;
                    let ids = ds.ids_in_order();
                    let _ = ds.transitions(&IdMap::training(&ids));
                    let _ = ds.transitions(&IdMap::training(&table));
                    let _ = ds.new_object(&table);
                }
            }
        });
    }

    // Model and posterior files of a tiny model.
    let tmp = std::env::temp_dir().join(format!("ofm-byod-fuzz-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let spec_path = tmp.join("spec.json");
    std::fs::write(
        &spec_path,
        br#"{"latents": {"dim": 2}, "features": {"transition": ["angle", "spin"]},
            "network": {"kind": "mlp", "hidden": [3], "reinject_latents": true},
            "ensemble": 2, "outcome": {"likelihood": "gaussian"}}"#,
    )
    .unwrap();
    let model_path = tmp.join("model.json");
    let mut t = TrainArgs::new(&spec_path, d.join("throwing/train.jsonl"), &model_path);
    t.steps = Some(1);
    t.latent_samples = 1;
    t.quiet = true;
    run_train(&t).unwrap();
    let vi = tmp.join("vi.json");
    let mut a = AdaptArgs::new(
        &model_path,
        d.join("throwing/new_ball.jsonl"),
        &vi,
        AdaptMethod::Vi,
    );
    a.steps = Some(1);
    a.anneal_steps = Some(0);
    run_adapt(&a).unwrap();
    let smc = tmp.join("smc.json");
    let mut a = AdaptArgs::new(
        &model_path,
        d.join("throwing/new_ball.jsonl"),
        &smc,
        AdaptMethod::Smc,
    );
    a.particles = Some(5);
    run_adapt(&a).unwrap();
    let model_bytes = read(&model_path);
    let tm = TrainedModel::from_bytes(&model_bytes, origin).unwrap();
    let posteriors = [read(&vi), read(&smc)];
    let mut model_accepted = 0;
    for _ in 0..400 {
        let input = mutate(&model_bytes, &mut rng);
        c.check("model", &input, || {
            if TrainedModel::from_bytes(&input, origin).is_ok() {
                model_accepted += 1;
            }
        });
    }
    let mut posterior_accepted = 0;
    for i in 0..2000 {
        let input = mutate(&posteriors[i % 2], &mut rng);
        c.check("posterior", &input, || {
            if let Ok(p) = PosteriorFile::from_bytes(&input, origin) {
                posterior_accepted += 1;
                let _ = p.check_model(&tm, origin);
            }
        });
    }
    let _ = std::fs::remove_dir_all(&tmp);
    let _ = std::panic::take_hook();

    assert!(c.cases >= 14_000);
    // Mutations that keep a spec valid (e.g. another width) are a minority but must occur,
    // or the fuzzer would only be testing the JSON parser.
    let accepted = [accepted, data_accepted, model_accepted, posterior_accepted];
    eprintln!("valid after mutation (spec, data, model, posterior): {accepted:?}");
    assert!(
        accepted.iter().all(|&n| n >= 20),
        "too few mutated files stayed valid: {accepted:?}"
    );
    assert!(
        c.panics.is_empty(),
        "{} of {} inputs panicked; first: {:#?}",
        c.panics.len(),
        c.cases,
        &c.panics[..c.panics.len().min(3)]
    );
}
