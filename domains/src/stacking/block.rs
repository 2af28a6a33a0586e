//! Blocks with hidden mass and centre of mass, and sets of them.

use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};

/// Why a block's parameters are invalid. Each variant names the field and carries the value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BlockError {
    /// A dimension is not a positive finite length.
    #[error("dims[{axis}] must be a positive finite length in metres, got {value}")]
    Dim {
        /// Axis index (0 = x, 1 = y, 2 = z).
        axis: usize,
        /// The offending value.
        value: f64,
    },
    /// The mass is not a positive finite number.
    #[error("mass must be positive and finite, got {value}")]
    Mass {
        /// The offending value.
        value: f64,
    },
    /// A centre-of-mass coordinate is not finite.
    #[error("com[{axis}] must be finite, got {value}")]
    ComNotFinite {
        /// Axis index.
        axis: usize,
        /// The offending value.
        value: f64,
    },
    /// The centre of mass is not strictly inside the block.
    #[error(
        "com[{axis}] = {value} lies outside the block (must satisfy |com| < dims/2 = {half_extent})"
    )]
    ComOutside {
        /// Axis index.
        axis: usize,
        /// The offending coordinate (relative to the geometric centre).
        value: f64,
        /// Half the block's dimension on that axis.
        half_extent: f64,
    },
}

/// A rigid axis-aligned box: dimensions `[dx, dy, dz]` (m), mass (kg) and centre of mass
/// `[cx, cy, cz]` (m) relative to its geometric centre.
///
/// The centre of mass is required to lie *strictly* inside the box: a body with positive
/// volume density cannot have it on a face, and strictness is what makes the best overhang of
/// every valid block positive (see [`crate::stacking::overhang`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RawBlock", into = "RawBlock")]
pub struct Block {
    dims: [f64; 3],
    mass: f64,
    com: [f64; 3],
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBlock {
    dims: [f64; 3],
    mass: f64,
    com: [f64; 3],
}

impl TryFrom<RawBlock> for Block {
    type Error = BlockError;
    fn try_from(raw: RawBlock) -> Result<Self, Self::Error> {
        Block::new(raw.dims, raw.mass, raw.com)
    }
}

impl From<Block> for RawBlock {
    fn from(b: Block) -> Self {
        RawBlock {
            dims: b.dims,
            mass: b.mass,
            com: b.com,
        }
    }
}

impl Block {
    /// A validated block: positive finite dimensions, positive finite mass, finite centre of
    /// mass strictly inside the box.
    pub fn new(dims: [f64; 3], mass: f64, com: [f64; 3]) -> Result<Self, BlockError> {
        for (axis, &value) in dims.iter().enumerate() {
            if !(value.is_finite() && value > 0.0) {
                return Err(BlockError::Dim { axis, value });
            }
        }
        if !(mass.is_finite() && mass > 0.0) {
            return Err(BlockError::Mass { value: mass });
        }
        for (axis, &value) in com.iter().enumerate() {
            if !value.is_finite() {
                return Err(BlockError::ComNotFinite { axis, value });
            }
            let half_extent = 0.5 * dims[axis];
            if value.abs() >= half_extent {
                return Err(BlockError::ComOutside {
                    axis,
                    value,
                    half_extent,
                });
            }
        }
        Ok(Block { dims, mass, com })
    }

    /// Dimensions `[dx, dy, dz]` in metres.
    pub fn dims(&self) -> [f64; 3] {
        self.dims
    }

    /// Mass in kilograms.
    pub fn mass(&self) -> f64 {
        self.mass
    }

    /// Centre of mass relative to the geometric centre, in metres.
    pub fn com(&self) -> [f64; 3] {
        self.com
    }

    /// Principal moments of inertia about the centre of mass, `[Ixx, Iyy, Izz]` (kg·m²).
    ///
    /// The true mass distribution of a block with an off-centre COM is unknown; we use the
    /// uniform-box moments `m (d_j² + d_k²) / 12` about the COM, the convention the simulator
    /// and the paper's setting share.
    pub fn box_inertia(&self) -> [f64; 3] {
        let [dx, dy, dz] = self.dims;
        let k = self.mass / 12.0;
        [
            k * (dy * dy + dz * dz),
            k * (dx * dx + dz * dz),
            k * (dx * dx + dy * dy),
        ]
    }

    /// Draws a block from `dist` with the caller's RNG.
    ///
    /// Draw order (fixed, so datasets are reproducible): dx, dy, dz, mass, cx, cy, cz.
    pub fn sample<R: Rng + ?Sized>(dist: &BlockDistribution, rng: &mut R) -> Self {
        let mut dims = [0.0; 3];
        for d in &mut dims {
            *d = uniform(rng, dist.dim_range);
        }
        let mass = uniform(rng, dist.mass_range);
        let mut com = [0.0; 3];
        for (c, &d) in com.iter_mut().zip(&dims) {
            let half = dist.com_fraction * d;
            *c = uniform(rng, (-half, half));
        }
        Block { dims, mass, com }
    }
}

/// `lo + (hi - lo)·u` with u ~ U[0, 1): unlike `random_range` it accepts `lo == hi`, which lets
/// a distribution pin a property (e.g. a fixed mass) without a special case.
fn uniform<R: Rng + ?Sized>(rng: &mut R, (lo, hi): (f64, f64)) -> f64 {
    let u: f64 = rng.random();
    lo + (hi - lo) * u
}

/// Why a [`BlockDistribution`] is invalid.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BlockDistributionError {
    /// The dimension range is not `0 < lo <= hi < ∞`.
    #[error("dim_range must satisfy 0 < lo <= hi < inf, got ({lo}, {hi})")]
    DimRange {
        /// Lower bound.
        lo: f64,
        /// Upper bound.
        hi: f64,
    },
    /// The mass range is not `0 < lo <= hi < ∞`.
    #[error("mass_range must satisfy 0 < lo <= hi < inf, got ({lo}, {hi})")]
    MassRange {
        /// Lower bound.
        lo: f64,
        /// Upper bound.
        hi: f64,
    },
    /// The COM fraction is not in `[0, 0.5)`.
    #[error("com_fraction must lie in [0, 0.5), got {value}")]
    ComFraction {
        /// The offending value.
        value: f64,
    },
}

/// The distribution blocks are drawn from (DESIGN §5.2 defaults).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BlockDistribution {
    /// Each dimension ~ U(lo, hi) metres; default (0.05, 0.15).
    pub dim_range: (f64, f64),
    /// Mass ~ U(lo, hi) kg; default (0.1, 1.0).
    pub mass_range: (f64, f64),
    /// Each COM coordinate ~ U(−f·d, f·d); default 0.45, i.e. the middle 90 % of the axis.
    pub com_fraction: f64,
}

impl Default for BlockDistribution {
    fn default() -> Self {
        BlockDistribution {
            dim_range: (0.05, 0.15),
            mass_range: (0.1, 1.0),
            com_fraction: 0.45,
        }
    }
}

impl BlockDistribution {
    /// Checks that every block this distribution can produce is valid.
    pub fn validate(&self) -> Result<(), BlockDistributionError> {
        let ok = |(lo, hi): (f64, f64)| lo.is_finite() && hi.is_finite() && lo > 0.0 && lo <= hi;
        if !ok(self.dim_range) {
            let (lo, hi) = self.dim_range;
            return Err(BlockDistributionError::DimRange { lo, hi });
        }
        if !ok(self.mass_range) {
            let (lo, hi) = self.mass_range;
            return Err(BlockDistributionError::MassRange { lo, hi });
        }
        if !(self.com_fraction >= 0.0 && self.com_fraction < 0.5) {
            return Err(BlockDistributionError::ComFraction {
                value: self.com_fraction,
            });
        }
        Ok(())
    }
}

/// An indexed collection of blocks (the objects of the stacking domain; the index is the
/// object id).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct BlockSet {
    blocks: Vec<Block>,
}

impl BlockSet {
    /// Wraps already-validated blocks.
    pub fn new(blocks: Vec<Block>) -> Self {
        BlockSet { blocks }
    }

    /// Draws `n` blocks from `dist`, in order, from one RNG.
    pub fn sample<R: Rng + ?Sized>(
        n: usize,
        dist: &BlockDistribution,
        rng: &mut R,
    ) -> Result<Self, BlockDistributionError> {
        dist.validate()?;
        Ok(BlockSet {
            blocks: (0..n).map(|_| Block::sample(dist, rng)).collect(),
        })
    }

    /// Number of blocks.
    pub fn len(&self) -> usize {
        self.blocks.len()
    }

    /// True if the set has no block.
    pub fn is_empty(&self) -> bool {
        self.blocks.is_empty()
    }

    /// The block with id `id`, if any.
    pub fn get(&self, id: usize) -> Option<&Block> {
        self.blocks.get(id)
    }

    /// All blocks, indexed by id.
    pub fn blocks(&self) -> &[Block] {
        &self.blocks
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand::rngs::ChaCha8Rng;

    #[test]
    fn constructor_rejects_each_bad_field() {
        let ok = Block::new([0.1, 0.1, 0.1], 0.5, [0.0; 3]);
        assert!(ok.is_ok());
        assert_eq!(
            Block::new([0.1, -0.1, 0.1], 0.5, [0.0; 3]),
            Err(BlockError::Dim {
                axis: 1,
                value: -0.1
            })
        );
        assert!(matches!(
            Block::new([0.1, 0.1, f64::NAN], 0.5, [0.0; 3]),
            Err(BlockError::Dim { axis: 2, .. })
        ));
        assert_eq!(
            Block::new([0.1; 3], 0.0, [0.0; 3]),
            Err(BlockError::Mass { value: 0.0 })
        );
        // On the face is not inside.
        assert_eq!(
            Block::new([0.1; 3], 1.0, [0.05, 0.0, 0.0]),
            Err(BlockError::ComOutside {
                axis: 0,
                value: 0.05,
                half_extent: 0.05
            })
        );
        assert!(matches!(
            Block::new([0.1; 3], 1.0, [0.0, f64::INFINITY, 0.0]),
            Err(BlockError::ComNotFinite { axis: 1, .. })
        ));
    }

    #[test]
    fn samples_respect_the_distribution() {
        let dist = BlockDistribution::default();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let set = BlockSet::sample(2000, &dist, &mut rng).unwrap();
        let mut mean_mass = 0.0;
        for b in set.blocks() {
            // Sampled blocks must pass the validated constructor.
            assert_eq!(Block::new(b.dims(), b.mass(), b.com()).as_ref(), Ok(b));
            for a in 0..3 {
                assert!((0.05..0.15).contains(&b.dims()[a]));
                assert!(b.com()[a].abs() <= 0.45 * b.dims()[a]);
            }
            assert!((0.1..1.0).contains(&b.mass()));
            mean_mass += b.mass() / 2000.0;
        }
        // U(0.1, 1) has mean 0.55 and s.d. 0.26; the mean of 2000 has s.d. 0.0058, so 0.03 is
        // over 5 s.d.
        assert!((mean_mass - 0.55).abs() < 0.03, "{mean_mass}");
    }

    #[test]
    fn serde_round_trip_and_validation() {
        let b = Block::new([0.1, 0.08, 0.12], 0.4, [0.01, -0.02, 0.0]).unwrap();
        let s = serde_json::to_string(&b).unwrap();
        let back: Block = serde_json::from_str(&s).unwrap();
        assert_eq!(back, b);
        let bad = r#"{"dims":[0.1,0.1,0.1],"mass":-1.0,"com":[0,0,0]}"#;
        assert!(serde_json::from_str::<Block>(bad).is_err());
    }

    #[test]
    fn distribution_validation() {
        let mut d = BlockDistribution::default();
        assert!(d.validate().is_ok());
        d.com_fraction = 0.5;
        assert_eq!(
            d.validate(),
            Err(BlockDistributionError::ComFraction { value: 0.5 })
        );
    }
}
