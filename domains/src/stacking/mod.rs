//! The stacking domain: blocks with hidden mass and centre of mass, towers, their stability
//! (closed form, parry3d geometry, rapier3d simulation), datasets and the overhang task.
//!
//! Conventions: x, y horizontal, z up, SI units. A block has dimensions `[dx, dy, dz]`, mass `m`
//! and COM `[cx, cy, cz]` relative to its geometric centre; in a tower, positions are the
//! horizontal positions of geometric centres, blocks are listed bottom to top and never rotated.
//!
//! ```
//! use ofm_domains::stacking::{Block, Tower, analyze};
//! let cube = Block::new([0.1; 3], 1.0, [0.0; 3]).unwrap();
//! // The top cube is shifted 4 cm along x: the contact spans x ∈ [−0.01, 0.05] and its COM,
//! // at x = 0.04, is 1 cm inside.
//! let tower = Tower::new(vec![cube, cube], vec![[0.0, 0.0], [0.04, 0.0]]).unwrap();
//! let s = analyze(&tower);
//! assert!(s.stable);
//! assert!((s.margins[1] - 0.01).abs() < 1e-12);
//! ```

pub mod block;
pub mod check;
pub mod data;
pub mod overhang;
pub mod parry_check;
pub mod rapier_check;
pub mod stability;
pub mod tower;

pub use block::{Block, BlockDistribution, BlockDistributionError, BlockError, BlockSet};
pub use check::{CheckError, CheckReport, Physics, check, check_with};
pub use data::{LabelPhysics, StackDatum, StackingConfig, StackingDataset, TowerRecord};
pub use overhang::{OverhangOutcome, execute_overhang, optimal_overhang};
pub use rapier_check::{RapierConfig, RapierOutcome};
pub use stability::{Stability, analyze};
pub use tower::{BlockSpec, Tower, TowerConfig, TowerError, TowerSpec, sample_tower};

pub mod env;
pub mod model;
