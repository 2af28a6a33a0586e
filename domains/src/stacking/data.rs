//! Stacking datasets: a block set, random towers built from it, and the labelled subtowers.
//!
//! Each tower is built block by block with execution noise (one noise draw per block, shared by
//! all its subtowers, as when a robot stacks the blocks one after another). After placing block
//! `h − 1` the subtower of height `h` is labelled stable or not; heights `2..=n` are labelled in
//! order and labelling stops after the first fall. Every labelled subtower is a datum.
//!
//! Reproducibility: the block set comes from `ChaCha8Rng::seed_from_u64(seed)`; tower `i` uses
//! its own generator seeded from `(seed, i)` by a SplitMix64 mix, so generation runs in
//! parallel (rayon) and gives identical results for any thread count.

use std::path::Path;

use rand::SeedableRng;
use rand::rngs::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::block::{BlockDistribution, BlockDistributionError, BlockSet};
use super::rapier_check::{self, RapierConfig, RapierError};
use super::stability;
use super::tower::{Tower, TowerConfig, TowerError, sample_tower};

/// The file format version written by [`StackingDataset::save`].
pub const FORMAT_VERSION: u32 = 1;

/// Which rule labels the data. One rule serves training labels and task outcomes alike.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LabelPhysics {
    /// The closed form (default).
    Analytic,
    /// rapier3d simulation with the given settings.
    Rapier(RapierConfig),
}

/// How a dataset is generated (DESIGN §5.2 defaults).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StackingConfig {
    /// Blocks in the set; default 50.
    pub n_blocks: usize,
    /// Towers built; default 2500.
    pub n_towers: usize,
    /// Block distribution.
    pub blocks: BlockDistribution,
    /// Tower distribution.
    pub towers: TowerConfig,
    /// Execution noise s.d. (m) on every block's xy position; default 0.003.
    pub noise_sd: f64,
    /// Labelling rule; default analytic.
    pub physics: LabelPhysics,
}

impl Default for StackingConfig {
    fn default() -> Self {
        StackingConfig {
            n_blocks: 50,
            n_towers: 2500,
            blocks: BlockDistribution::default(),
            towers: TowerConfig::default(),
            noise_sd: 0.003,
            physics: LabelPhysics::Analytic,
        }
    }
}

/// A built tower: the block ids, the planned and the executed positions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TowerRecord {
    /// Block ids, bottom to top (distinct).
    pub block_ids: Vec<usize>,
    /// Planned positions (what a model observes).
    pub positions: Vec<[f64; 2]>,
    /// Positions as executed with noise (what the physics saw).
    pub executed_positions: Vec<[f64; 2]>,
}

/// One labelled subtower.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StackDatum {
    /// Index of the tower it belongs to.
    pub tower: usize,
    /// Block ids, bottom to top (a prefix of the tower's ids; length ≥ 2).
    pub block_ids: Vec<usize>,
    /// Planned positions.
    pub positions: Vec<[f64; 2]>,
    /// The outcome: true if the executed subtower stands.
    pub stable: bool,
}

/// Why generation, loading or validation failed.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// Invalid block distribution.
    #[error(transparent)]
    Blocks(#[from] BlockDistributionError),
    /// Invalid tower settings or tower.
    #[error(transparent)]
    Tower(#[from] TowerError),
    /// The simulation failed.
    #[error("tower {tower}: {source}")]
    Rapier {
        /// Tower index.
        tower: usize,
        /// The failure.
        source: RapierError,
    },
    /// Invalid noise level.
    #[error("noise_sd must be finite and >= 0, got {value}")]
    Noise {
        /// The offending value.
        value: f64,
    },
    /// Reading or writing the file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The failure.
        source: std::io::Error,
    },
    /// The file is not valid dataset JSON.
    #[error("dataset JSON: {0}")]
    Json(#[from] serde_json::Error),
    /// The file's version is not supported.
    #[error("dataset format version {found} is not supported (expected {FORMAT_VERSION})")]
    Version {
        /// The version found.
        found: u32,
    },
    /// The content is inconsistent.
    #[error("invalid dataset: {detail}")]
    Invalid {
        /// What is wrong.
        detail: String,
    },
    /// A tower of the file is invalid.
    #[error("tower {tower}: {source}")]
    BadTower {
        /// Tower index.
        tower: usize,
        /// The failure.
        source: TowerError,
    },
}

/// A generated stacking dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StackingDataset {
    /// File format version ([`FORMAT_VERSION`]).
    pub version: u32,
    /// The seed it was generated from.
    pub seed: u64,
    /// The settings it was generated with.
    pub config: StackingConfig,
    /// The block set (object id = index).
    pub blocks: BlockSet,
    /// The towers built.
    pub towers: Vec<TowerRecord>,
    /// The labelled subtowers, tower by tower, heights ascending.
    pub data: Vec<StackDatum>,
}

/// SplitMix64 finaliser: decorrelates the per-tower seeds derived from one master seed.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The generator of tower `index` of a dataset with master seed `seed`.
pub fn tower_rng(seed: u64, index: usize) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(mix(mix(seed) ^ mix(index as u64 ^ 0x5354_4143_4B00_0000)))
}

/// Labels the subtowers of heights `2..=n` of an executed tower in order, stopping after the
/// first that falls. Returns `(height, stable)` pairs.
pub fn label_subtowers(
    executed: &Tower,
    physics: &LabelPhysics,
) -> Result<Vec<(usize, bool)>, RapierError> {
    let mut out = Vec::new();
    for h in 2..=executed.len() {
        let Some(sub) = executed.prefix(h) else { break };
        let stable = match physics {
            LabelPhysics::Analytic => stability::analyze(&sub).stable,
            LabelPhysics::Rapier(cfg) => !rapier_check::simulate(&sub, cfg)?.fallen,
        };
        out.push((h, stable));
        if !stable {
            break;
        }
    }
    Ok(out)
}

impl StackingDataset {
    /// Generates a dataset deterministically from `seed`.
    pub fn generate(config: &StackingConfig, seed: u64) -> Result<Self, DatasetError> {
        if !(config.noise_sd.is_finite() && config.noise_sd >= 0.0) {
            return Err(DatasetError::Noise {
                value: config.noise_sd,
            });
        }
        if let LabelPhysics::Rapier(cfg) = &config.physics {
            cfg.validate()
                .map_err(|source| DatasetError::Rapier { tower: 0, source })?;
        }
        let blocks = BlockSet::sample(
            config.n_blocks,
            &config.blocks,
            &mut ChaCha8Rng::seed_from_u64(seed),
        )?;
        config.towers.validate(blocks.len())?;
        let built: Vec<(TowerRecord, Vec<(usize, bool)>)> = (0..config.n_towers)
            .into_par_iter()
            .map(|i| {
                let mut rng = tower_rng(seed, i);
                let (ids, planned) = sample_tower(&blocks, &config.towers, &mut rng)?;
                let executed = planned.perturbed(config.noise_sd, &mut rng)?;
                let labels = label_subtowers(&executed, &config.physics)
                    .map_err(|source| DatasetError::Rapier { tower: i, source })?;
                let record = TowerRecord {
                    block_ids: ids,
                    positions: planned.positions().to_vec(),
                    executed_positions: executed.positions().to_vec(),
                };
                Ok((record, labels))
            })
            .collect::<Result<_, DatasetError>>()?;
        let mut towers = Vec::with_capacity(built.len());
        let mut data = Vec::new();
        for (i, (record, labels)) in built.into_iter().enumerate() {
            for (h, stable) in labels {
                data.push(StackDatum {
                    tower: i,
                    block_ids: record.block_ids[..h].to_vec(),
                    positions: record.positions[..h].to_vec(),
                    stable,
                });
            }
            towers.push(record);
        }
        Ok(StackingDataset {
            version: FORMAT_VERSION,
            seed,
            config: *config,
            blocks,
            towers,
            data,
        })
    }

    /// The planned tower of datum `d` (blocks looked up in the set).
    pub fn datum_tower(&self, d: &StackDatum) -> Result<Tower, TowerError> {
        Tower::from_set(&self.blocks, &d.block_ids, d.positions.clone())
    }

    /// Checks internal consistency: ids in range and distinct, lengths, planned towers valid,
    /// executed positions finite, data exactly the labelled prefixes of their towers in order
    /// (heights 2, 3, … with only the last possibly unstable, and no datum missing before the
    /// first fall or the top), and — for analytic labels — every label equal to the closed
    /// form on the executed positions.
    pub fn validate(&self) -> Result<(), DatasetError> {
        let invalid = |detail: String| Err(DatasetError::Invalid { detail });
        if self.version != FORMAT_VERSION {
            return Err(DatasetError::Version {
                found: self.version,
            });
        }
        if self.blocks.len() != self.config.n_blocks || self.towers.len() != self.config.n_towers {
            return invalid(format!(
                "config says {} blocks and {} towers, file has {} and {}",
                self.config.n_blocks,
                self.config.n_towers,
                self.blocks.len(),
                self.towers.len()
            ));
        }
        let mut executed = Vec::with_capacity(self.towers.len());
        for (i, t) in self.towers.iter().enumerate() {
            let bad = |source| DatasetError::BadTower { tower: i, source };
            let planned =
                Tower::from_set(&self.blocks, &t.block_ids, t.positions.clone()).map_err(bad)?;
            let n = planned.len();
            if n < self.config.towers.min_blocks || n > self.config.towers.max_blocks {
                return invalid(format!(
                    "tower {i} has {n} blocks, outside {}..={}",
                    self.config.towers.min_blocks, self.config.towers.max_blocks
                ));
            }
            executed.push(
                planned
                    .with_positions_unchecked_contacts(t.executed_positions.clone())
                    .map_err(bad)?,
            );
        }
        let mut next = 0;
        for (i, t) in self.towers.iter().enumerate() {
            let mut h = 2;
            let mut fell = false;
            while next < self.data.len() && self.data[next].tower == i {
                let d = &self.data[next];
                if fell || h > t.block_ids.len() {
                    return invalid(format!(
                        "datum {next}: tower {i} has no subtower left to label"
                    ));
                }
                if d.block_ids[..] != t.block_ids[..h]
                    || d.positions.len() != h
                    || d.positions[..] != t.positions[..h]
                {
                    return invalid(format!(
                        "datum {next} is not the height-{h} subtower of tower {i}"
                    ));
                }
                if let LabelPhysics::Analytic = self.config.physics {
                    let sub = executed[i].prefix(h).ok_or_else(|| DatasetError::Invalid {
                        detail: format!("datum {next}: no height-{h} prefix"),
                    })?;
                    if stability::analyze(&sub).stable != d.stable {
                        return invalid(format!(
                            "datum {next}: label {} disagrees with the closed form on the executed positions",
                            d.stable
                        ));
                    }
                }
                fell = !d.stable;
                h += 1;
                next += 1;
            }
            if !fell && h <= t.block_ids.len() {
                return invalid(format!(
                    "tower {i}: subtower of height {h} is missing (labelling stops only after a fall)"
                ));
            }
        }
        if next != self.data.len() {
            return invalid(format!(
                "datum {next} refers to tower {} out of order or out of range",
                self.data[next].tower
            ));
        }
        Ok(())
    }

    /// JSON text of the dataset.
    pub fn to_json(&self) -> Result<String, DatasetError> {
        Ok(serde_json::to_string(self)?)
    }

    /// Parses and validates JSON text.
    pub fn from_json(text: &str) -> Result<Self, DatasetError> {
        let ds: StackingDataset = serde_json::from_str(text)?;
        ds.validate()?;
        Ok(ds)
    }

    /// Writes the dataset as JSON.
    pub fn save(&self, path: &Path) -> Result<(), DatasetError> {
        std::fs::write(path, self.to_json()?).map_err(|source| DatasetError::Io {
            path: path.display().to_string(),
            source,
        })
    }

    /// Reads and validates a dataset written by [`StackingDataset::save`].
    pub fn load(path: &Path) -> Result<Self, DatasetError> {
        let text = std::fs::read_to_string(path).map_err(|source| DatasetError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_json(&text)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> StackingConfig {
        StackingConfig {
            n_blocks: 12,
            n_towers: 60,
            ..StackingConfig::default()
        }
    }

    #[test]
    fn identical_for_any_thread_count() {
        let run = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| StackingDataset::generate(&small(), 11).unwrap())
        };
        let (a, b) = (run(1), run(3));
        assert_eq!(a, b);
        assert_ne!(a, StackingDataset::generate(&small(), 12).unwrap());
    }

    #[test]
    fn labels_stop_at_the_first_fall_and_validate() {
        let ds = StackingDataset::generate(&small(), 5).unwrap();
        ds.validate().unwrap();
        let (mut stable, mut fell) = (0, 0);
        for (i, t) in ds.towers.iter().enumerate() {
            let mine: Vec<&StackDatum> = ds.data.iter().filter(|d| d.tower == i).collect();
            assert!(!mine.is_empty(), "height 2 is always labelled");
            for (j, d) in mine.iter().enumerate() {
                assert_eq!(d.block_ids.len(), j + 2);
                // Only the last datum of a tower may be a fall.
                assert!(d.stable || j + 1 == mine.len());
            }
            let last = mine[mine.len() - 1];
            assert!(!last.stable || last.block_ids.len() == t.block_ids.len());
            stable += mine.iter().filter(|d| d.stable).count();
            fell += mine.iter().filter(|d| !d.stable).count();
        }
        // Both outcomes must occur for the labelling to be exercised.
        assert!(stable > 5 && fell > 5, "{stable} {fell}");
    }

    #[test]
    fn json_round_trip_and_tamper_detection() {
        let ds = StackingDataset::generate(&small(), 9).unwrap();
        let text = ds.to_json().unwrap();
        assert_eq!(StackingDataset::from_json(&text).unwrap(), ds);

        let mut flipped = ds.clone();
        flipped.data[0].stable = !flipped.data[0].stable;
        let err = StackingDataset::from_json(&flipped.to_json().unwrap()).unwrap_err();
        assert!(matches!(err, DatasetError::Invalid { .. }), "{err}");

        let mut dropped = ds.clone();
        let idx = dropped
            .data
            .iter()
            .position(|d| d.stable)
            .expect("some stable datum");
        dropped.data.remove(idx);
        assert!(StackingDataset::from_json(&dropped.to_json().unwrap()).is_err());

        let mut bad_id = ds.clone();
        bad_id.towers[3].block_ids[0] = 99;
        let err = StackingDataset::from_json(&bad_id.to_json().unwrap()).unwrap_err();
        assert!(
            matches!(err, DatasetError::BadTower { tower: 3, .. }),
            "{err}"
        );

        let mut bad_block = serde_json::to_value(&ds).unwrap();
        bad_block["blocks"][0]["mass"] = serde_json::json!(-1.0);
        assert!(StackingDataset::from_json(&bad_block.to_string()).is_err());
    }
}
