//! Data sets of throws: generation (parallel, deterministic), JSON save and validated load.

use std::path::Path;

use rand::SeedableRng;
use rand::rngs::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{Ball, HiddenProperties, Throw, ThrowError, ThrowSimulator};

/// One simulated throw of a data set.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ThrowRecord {
    /// Index of the thrown ball in [`ThrowDataset::balls`].
    pub ball: usize,
    /// Release angle (rad).
    pub angle: f64,
    /// Spin (rad/s), positive = topspin.
    pub spin: f64,
    /// Outcome: final x of the ball's centre (m), noise included if any.
    pub distance: f64,
}

impl ThrowRecord {
    /// The throw (action) of this record.
    #[must_use]
    pub fn throw(&self) -> Throw {
        Throw {
            angle: self.angle,
            spin: self.spin,
        }
    }
}

/// A set of balls and of throws made with them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ThrowDataset {
    /// The balls (their hidden properties are the ground truth of the latents).
    pub balls: Vec<Ball>,
    /// The throws, grouped by ball in ball order.
    pub throws: Vec<ThrowRecord>,
}

impl ThrowDataset {
    /// Generates `n_balls` balls of the given setting and `throws_per_ball` random throws of
    /// each, with Gaussian outcome noise of standard deviation `noise_sd` (0 for none).
    ///
    /// Every random input — balls, then for each ball its throws (angle, spin) and noise draw —
    /// is drawn sequentially from one `ChaCha8Rng` seeded with `seed`; only the deterministic
    /// simulations then run in parallel on the rayon pool. The result is therefore identical
    /// for a given seed whatever the number of threads.
    ///
    /// # Errors
    /// [`ThrowError::InvalidNoise`] for a negative or non-finite `noise_sd`; any error of
    /// [`ThrowSimulator::simulate`].
    pub fn generate(
        sim: &ThrowSimulator,
        setting: HiddenProperties,
        n_balls: usize,
        throws_per_ball: usize,
        noise_sd: f64,
        seed: u64,
    ) -> Result<Self, ThrowError> {
        if !(noise_sd.is_finite() && noise_sd >= 0.0) {
            return Err(ThrowError::InvalidNoise { noise_sd });
        }
        sim.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let balls: Vec<Ball> = (0..n_balls)
            .map(|_| setting.sample_ball(&mut rng))
            .collect();
        let mut inputs = Vec::with_capacity(n_balls * throws_per_ball);
        for ball in 0..n_balls {
            for _ in 0..throws_per_ball {
                let throw = Throw::random(&mut rng);
                let z: f64 = rand::RngExt::sample(&mut rng, rand_distr::StandardNormal);
                inputs.push((ball, throw, noise_sd * z));
            }
        }
        let throws = inputs
            .par_iter()
            .map(|&(ball, throw, noise)| {
                let outcome = sim.simulate(&balls[ball], &throw)?;
                Ok(ThrowRecord {
                    ball,
                    angle: throw.angle,
                    spin: throw.spin,
                    distance: outcome.distance + noise,
                })
            })
            .collect::<Result<Vec<_>, ThrowError>>()?;
        Ok(Self { balls, throws })
    }

    /// The throws of ball `ball`.
    pub fn throws_of(&self, ball: usize) -> impl Iterator<Item = &ThrowRecord> {
        self.throws.iter().filter(move |record| record.ball == ball)
    }

    /// Checks that every ball is valid, every throw names an existing ball, has a valid
    /// action and a finite distance.
    ///
    /// # Errors
    /// [`ThrowError::InvalidBall`] or [`ThrowError::InvalidRecord`] for the first offender.
    pub fn validate(&self) -> Result<(), ThrowError> {
        for (index, ball) in self.balls.iter().enumerate() {
            ball.validate().map_err(|source| ThrowError::InvalidBall {
                index,
                source: Box::new(source),
            })?;
        }
        for (record, throw) in self.throws.iter().enumerate() {
            if throw.ball >= self.balls.len() {
                return Err(ThrowError::InvalidRecord {
                    record,
                    reason: format!(
                        "ball index {} out of range ({} balls)",
                        throw.ball,
                        self.balls.len()
                    ),
                });
            }
            throw
                .throw()
                .validate()
                .map_err(|source| ThrowError::InvalidRecord {
                    record,
                    reason: source.to_string(),
                })?;
            if !throw.distance.is_finite() {
                return Err(ThrowError::InvalidRecord {
                    record,
                    reason: format!("distance {} is not finite", throw.distance),
                });
            }
        }
        Ok(())
    }

    /// Serialises to pretty JSON.
    ///
    /// # Errors
    /// Cannot fail for valid data (JSON cannot hold non-finite floats: they become `null`,
    /// which [`ThrowDataset::from_json`] then rejects).
    pub fn to_json(&self) -> Result<String, serde_json::Error> {
        serde_json::to_string_pretty(self)
    }

    /// Parses and validates a data set from JSON text.
    ///
    /// # Errors
    /// [`ThrowError::Json`] (with an empty path) for malformed JSON; as
    /// [`ThrowDataset::validate`] for inconsistent contents.
    pub fn from_json(text: &str) -> Result<Self, ThrowError> {
        let dataset: Self = serde_json::from_str(text).map_err(|source| ThrowError::Json {
            path: Default::default(),
            source,
        })?;
        dataset.validate()?;
        Ok(dataset)
    }

    /// Writes the data set to `path` as JSON.
    ///
    /// # Errors
    /// [`ThrowError::Io`] if the file cannot be written.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), ThrowError> {
        let path = path.as_ref();
        let text = self.to_json().map_err(|source| ThrowError::Json {
            path: path.to_path_buf(),
            source,
        })?;
        std::fs::write(path, text).map_err(|source| ThrowError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Reads and validates a data set written by [`ThrowDataset::save`].
    ///
    /// # Errors
    /// [`ThrowError::Io`] if the file cannot be read, [`ThrowError::Json`] if it is not a data
    /// set, [`ThrowError::InvalidBall`] / [`ThrowError::InvalidRecord`] if its contents are
    /// inconsistent.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ThrowError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ThrowError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_json(&text).map_err(|error| match error {
            ThrowError::Json { source, .. } => ThrowError::Json {
                path: path.to_path_buf(),
                source,
            },
            other => other,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small(noise_sd: f64, seed: u64) -> ThrowDataset {
        ThrowDataset::generate(
            &ThrowSimulator::default(),
            HiddenProperties::CodeVersion,
            3,
            3,
            noise_sd,
            seed,
        )
        .unwrap()
    }

    fn temp_path(name: &str) -> std::path::PathBuf {
        std::env::temp_dir().join(format!("ofm-throwing-{}-{name}.json", std::process::id()))
    }

    #[test]
    fn generation_is_deterministic_for_any_thread_count() {
        let on = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| small(0.05, 9))
        };
        let one = on(1);
        assert_eq!(one, on(2));
        assert_eq!(one.balls.len(), 3);
        assert_eq!(one.throws.len(), 9);
        assert!(
            one.throws
                .iter()
                .map(|t| t.ball)
                .eq([0, 0, 0, 1, 1, 1, 2, 2, 2])
        );
        assert_eq!(one.throws_of(1).count(), 3);
        assert_ne!(one, small(0.05, 10));
    }

    #[test]
    fn records_hold_the_simulated_outcome_plus_noise() {
        let sim = ThrowSimulator::default();
        let clean = small(0.0, 4);
        for record in &clean.throws {
            let outcome = sim
                .simulate(&clean.balls[record.ball], &record.throw())
                .unwrap();
            assert_eq!(record.distance, outcome.distance);
        }
        // Same seed, so the same balls and throws; only the noise draws differ from zero.
        let noisy = small(0.1, 4);
        assert_eq!(noisy.balls, clean.balls);
        let mut differ = 0;
        for (n, c) in noisy.throws.iter().zip(&clean.throws) {
            assert_eq!((n.angle, n.spin), (c.angle, c.spin));
            // 0.1 m noise: a 6σ deviation would be implausible.
            assert!((n.distance - c.distance).abs() < 0.6);
            differ += usize::from(n.distance != c.distance);
        }
        assert_eq!(differ, clean.throws.len());
        assert!(matches!(
            ThrowDataset::generate(&sim, HiddenProperties::PaperText, 1, 1, -1.0, 0),
            Err(ThrowError::InvalidNoise { .. })
        ));
    }

    #[test]
    fn save_and_load_round_trip() {
        let dataset = small(0.02, 1);
        let path = temp_path("round-trip");
        dataset.save(&path).unwrap();
        let loaded = ThrowDataset::load(&path);
        std::fs::remove_file(&path).unwrap();
        assert_eq!(loaded.unwrap(), dataset);
    }

    #[test]
    fn bad_files_are_rejected_with_clear_errors() {
        let missing = temp_path("does-not-exist");
        assert!(matches!(
            ThrowDataset::load(&missing),
            Err(ThrowError::Io { path, .. }) if path == missing
        ));

        let path = temp_path("malformed");
        std::fs::write(&path, "{\"balls\": [").unwrap();
        let malformed = ThrowDataset::load(&path);
        std::fs::remove_file(&path).unwrap();
        assert!(matches!(malformed, Err(ThrowError::Json { path: p, .. }) if p == path));

        let ball = r#"{"radius": 0.025, "drag": 1.0, "rolling": 0.0005}"#;
        let record = |ball: usize, angle: f64| {
            format!(r#"{{"ball": {ball}, "angle": {angle}, "spin": 0.0, "distance": 1.0}}"#)
        };
        let doc =
            |balls: &str, throws: &str| format!(r#"{{"balls": [{balls}], "throws": [{throws}]}}"#);
        assert!(ThrowDataset::from_json(&doc(ball, &record(0, 0.5))).is_ok());
        assert!(matches!(
            ThrowDataset::from_json(&doc(
                ball,
                &format!("{},{}", record(0, 0.5), record(1, 0.5))
            )),
            Err(ThrowError::InvalidRecord { record: 1, .. })
        ));
        assert!(matches!(
            ThrowDataset::from_json(&doc(ball, &record(0, 2.0))),
            Err(ThrowError::InvalidRecord { record: 0, .. })
        ));
        let negative = r#"{"radius": -0.025, "drag": 1.0, "rolling": 0.0005}"#;
        assert!(matches!(
            ThrowDataset::from_json(&doc(&format!("{ball},{negative}"), "")),
            Err(ThrowError::InvalidBall { index: 1, .. })
        ));
        // Non-finite numbers are written as `null` by serde_json and fail to parse back.
        let null_distance = r#"{"ball": 0, "angle": 0.5, "spin": 0.0, "distance": null}"#;
        assert!(matches!(
            ThrowDataset::from_json(&doc(ball, null_distance)),
            Err(ThrowError::Json { .. })
        ));
    }
}
