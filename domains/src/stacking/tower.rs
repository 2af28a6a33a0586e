//! Towers: blocks stacked bottom to top without rotations, their JSON file format, and the
//! random tower distribution of DESIGN §5.2.

use rand::Rng;
use rand::RngExt;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::block::{Block, BlockError, BlockSet};

/// Why a tower (or a tower file, or a tower request) is invalid. Variants about one block carry
/// its index (0 = bottom) and the field concerned.
#[derive(Debug, thiserror::Error)]
pub enum TowerError {
    /// The file is not valid JSON.
    #[error("tower file is not valid JSON: {0}")]
    Json(#[from] serde_json::Error),
    /// The top level is not an object with a `blocks` array.
    #[error("tower file must be an object {{\"blocks\": [...]}}; {detail}")]
    Shape {
        /// What is wrong with the top level.
        detail: String,
    },
    /// A tower needs at least one block.
    #[error("a tower needs at least one block")]
    Empty,
    /// `blocks[block]` is not a JSON object.
    #[error("block {block}: must be an object with fields dims, mass, com, pos")]
    NotAnObject {
        /// Block index.
        block: usize,
    },
    /// A required field is missing.
    #[error("block {block}: missing field `{field}`")]
    MissingField {
        /// Block index.
        block: usize,
        /// Field name.
        field: &'static str,
    },
    /// A field the format does not define (often a typo).
    #[error("block {block}: unknown field `{field}` (expected dims, mass, com, pos)")]
    UnknownField {
        /// Block index.
        block: usize,
        /// The unknown field's name.
        field: String,
    },
    /// An array field has the wrong number of elements.
    #[error("block {block}: `{field}` must have {expected} numbers, got {found}")]
    WrongLength {
        /// Block index.
        block: usize,
        /// Field name.
        field: &'static str,
        /// Required length.
        expected: usize,
        /// Actual length (0 when the field is not an array).
        found: usize,
    },
    /// A field (or one of its elements) is not a number.
    #[error("block {block}: `{field}` element {index} is not a number: {found}")]
    NotANumber {
        /// Block index.
        block: usize,
        /// Field name.
        field: &'static str,
        /// Element index (0 for scalar fields).
        index: usize,
        /// The JSON value found instead.
        found: String,
    },
    /// A position coordinate is not finite.
    #[error("block {block}: pos[{axis}] must be finite, got {value}")]
    NonFinitePosition {
        /// Block index.
        block: usize,
        /// Axis (0 = x, 1 = y).
        axis: usize,
        /// The offending value.
        value: f64,
    },
    /// The block's own parameters are invalid.
    #[error("block {block}: {source}")]
    Block {
        /// Block index.
        block: usize,
        /// What is wrong with it.
        source: BlockError,
    },
    /// A block's footprint does not overlap, with positive area, the footprint of the block
    /// below it.
    #[error(
        "block {block} does not rest on block {below}: footprint overlap is {overlap_x} m in x and {overlap_y} m in y (both must be > 0)",
        below = block.saturating_sub(1)
    )]
    NotTouching {
        /// Index of the upper block (≥ 1).
        block: usize,
        /// Overlap length along x (≤ 0 means a gap).
        overlap_x: f64,
        /// Overlap length along y.
        overlap_y: f64,
    },
    /// Different numbers of blocks and positions.
    #[error("{blocks} blocks but {positions} positions")]
    LengthMismatch {
        /// Number of blocks.
        blocks: usize,
        /// Number of positions.
        positions: usize,
    },
    /// A block id does not exist in the block set.
    #[error("tower block {block}: id {id} is not in the block set of {set_len} blocks")]
    UnknownBlockId {
        /// Position in the tower.
        block: usize,
        /// The unknown id.
        id: usize,
        /// Size of the set.
        set_len: usize,
    },
    /// A block id appears twice in one tower.
    #[error("tower block {block}: id {id} already used lower in the tower")]
    DuplicateBlockId {
        /// Position in the tower of the second use.
        block: usize,
        /// The repeated id.
        id: usize,
    },
    /// The block set is too small for the requested tower heights.
    #[error(
        "towers of up to {needed} distinct blocks need a set of at least {needed}, got {available}"
    )]
    SetTooSmall {
        /// Blocks needed.
        needed: usize,
        /// Blocks available.
        available: usize,
    },
    /// Invalid [`TowerConfig`].
    #[error("invalid tower config: {detail}")]
    Config {
        /// What is wrong.
        detail: String,
    },
    /// Invalid execution noise.
    #[error("execution noise s.d. must be finite and >= 0, got {value}")]
    Noise {
        /// The offending value.
        value: f64,
    },
}

/// Blocks stacked bottom to top (index 0 on the ground), each at the horizontal position of its
/// geometric centre. Heights follow from stacking: block k's bottom face is at the sum of the
/// heights of the blocks below it.
///
/// [`Tower::new`] guarantees that every block rests on the one below with a footprint overlap of
/// positive area. A tower *executed* with placement noise ([`Tower::perturbed`]) may lose that
/// contact; stability analysis then counts the interface as failed.
#[derive(Debug, Clone, PartialEq)]
pub struct Tower {
    blocks: Vec<Block>,
    positions: Vec<[f64; 2]>,
}

impl Tower {
    /// A validated tower: at least one block, as many positions as blocks, finite positions,
    /// and positive-area contact between consecutive blocks.
    pub fn new(blocks: Vec<Block>, positions: Vec<[f64; 2]>) -> Result<Self, TowerError> {
        let tower = Self::unchecked_contacts(blocks, positions)?;
        for k in 1..tower.len() {
            let [ox, oy] = tower.overlap(k);
            if !(ox > 0.0 && oy > 0.0) {
                return Err(TowerError::NotTouching {
                    block: k,
                    overlap_x: ox,
                    overlap_y: oy,
                });
            }
        }
        Ok(tower)
    }

    /// Validates everything except contact (used for executed, noisy towers).
    fn unchecked_contacts(
        blocks: Vec<Block>,
        positions: Vec<[f64; 2]>,
    ) -> Result<Self, TowerError> {
        if blocks.len() != positions.len() {
            return Err(TowerError::LengthMismatch {
                blocks: blocks.len(),
                positions: positions.len(),
            });
        }
        if blocks.is_empty() {
            return Err(TowerError::Empty);
        }
        for (block, p) in positions.iter().enumerate() {
            for (axis, &value) in p.iter().enumerate() {
                if !value.is_finite() {
                    return Err(TowerError::NonFinitePosition { block, axis, value });
                }
            }
        }
        Ok(Tower { blocks, positions })
    }

    /// A tower of blocks taken from `set` by id (ids must be distinct), validated as in
    /// [`Tower::new`].
    pub fn from_set(
        set: &BlockSet,
        ids: &[usize],
        positions: Vec<[f64; 2]>,
    ) -> Result<Self, TowerError> {
        Tower::new(blocks_by_id(set, ids)?, positions)
    }

    /// Number of blocks.
    pub fn len(&self) -> usize {
        self.blocks.len()
    }

    /// Always false: a tower has at least one block.
    pub fn is_empty(&self) -> bool {
        self.blocks.is_empty()
    }

    /// Blocks, bottom to top.
    pub fn blocks(&self) -> &[Block] {
        &self.blocks
    }

    /// Horizontal positions of the geometric centres, bottom to top.
    pub fn positions(&self) -> &[[f64; 2]] {
        &self.positions
    }

    /// Height of each block's bottom face above the ground.
    pub fn bottom_heights(&self) -> Vec<f64> {
        let mut z = 0.0;
        self.blocks
            .iter()
            .map(|b| {
                let here = z;
                z += b.dims()[2];
                here
            })
            .collect()
    }

    /// Footprint of block `k`: `[[x_lo, x_hi], [y_lo, y_hi]]`. Panics if `k` is out of range.
    pub fn footprint(&self, k: usize) -> [[f64; 2]; 2] {
        let d = self.blocks[k].dims();
        let p = self.positions[k];
        [
            [p[0] - 0.5 * d[0], p[0] + 0.5 * d[0]],
            [p[1] - 0.5 * d[1], p[1] + 0.5 * d[1]],
        ]
    }

    /// Signed overlap lengths `[x, y]` of the footprints of blocks `k − 1` and `k` (negative:
    /// a gap). Panics unless `1 <= k < len`.
    pub fn overlap(&self, k: usize) -> [f64; 2] {
        let a = self.footprint(k - 1);
        let b = self.footprint(k);
        [0, 1].map(|ax| a[ax][1].min(b[ax][1]) - a[ax][0].max(b[ax][0]))
    }

    /// The bottom `height` blocks as a tower (`1 <= height <= len`), `None` otherwise.
    pub fn prefix(&self, height: usize) -> Option<Tower> {
        if height == 0 || height > self.len() {
            return None;
        }
        Some(Tower {
            blocks: self.blocks[..height].to_vec(),
            positions: self.positions[..height].to_vec(),
        })
    }

    /// The tower as executed: every block's position gets independent Gaussian xy noise of
    /// standard deviation `sd` metres (draw order: block 0 x, y, block 1 x, y, …). The result
    /// may have lost contact somewhere; analysis counts that interface as failed.
    pub fn perturbed<R: Rng + ?Sized>(&self, sd: f64, rng: &mut R) -> Result<Tower, TowerError> {
        if !(sd.is_finite() && sd >= 0.0) {
            return Err(TowerError::Noise { value: sd });
        }
        let positions = self
            .positions
            .iter()
            .map(|p| {
                let ex: f64 = rng.sample(StandardNormal);
                let ey: f64 = rng.sample(StandardNormal);
                [p[0] + sd * ex, p[1] + sd * ey]
            })
            .collect();
        Ok(Tower {
            blocks: self.blocks.clone(),
            positions,
        })
    }

    /// The same blocks at other positions, validated for finiteness and length but not for
    /// contact (an executed placement).
    pub fn with_positions_unchecked_contacts(
        &self,
        positions: Vec<[f64; 2]>,
    ) -> Result<Tower, TowerError> {
        Tower::unchecked_contacts(self.blocks.clone(), positions)
    }
}

/// Looks up distinct ids in a set.
pub(crate) fn blocks_by_id(set: &BlockSet, ids: &[usize]) -> Result<Vec<Block>, TowerError> {
    let mut blocks = Vec::with_capacity(ids.len());
    for (block, &id) in ids.iter().enumerate() {
        if ids[..block].contains(&id) {
            return Err(TowerError::DuplicateBlockId { block, id });
        }
        let b = set.get(id).ok_or(TowerError::UnknownBlockId {
            block,
            id,
            set_len: set.len(),
        })?;
        blocks.push(*b);
    }
    Ok(blocks)
}

/// One block of a tower file: `{"dims": [dx, dy, dz], "mass": m, "com": [cx, cy, cz],
/// "pos": [x, y]}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BlockSpec {
    /// Dimensions (m).
    pub dims: [f64; 3],
    /// Mass (kg).
    pub mass: f64,
    /// Centre of mass relative to the geometric centre (m).
    pub com: [f64; 3],
    /// Horizontal position of the geometric centre (m).
    pub pos: [f64; 2],
}

/// The tower file format of `ofm stacking check`: `{"blocks": [BlockSpec, …]}`, bottom to top.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TowerSpec {
    /// Blocks, bottom to top.
    pub blocks: Vec<BlockSpec>,
}

impl TowerSpec {
    /// Parses and validates a tower file. Errors name the block index and the field.
    pub fn from_json(text: &str) -> Result<Tower, TowerError> {
        let value: Value = serde_json::from_str(text)?;
        let obj = value.as_object().ok_or_else(|| TowerError::Shape {
            detail: format!("found {}", json_kind(&value)),
        })?;
        if let Some(extra) = obj.keys().find(|k| k.as_str() != "blocks") {
            return Err(TowerError::Shape {
                detail: format!("unknown top-level field `{extra}`"),
            });
        }
        let list = obj
            .get("blocks")
            .ok_or_else(|| TowerError::Shape {
                detail: "missing field `blocks`".into(),
            })?
            .as_array()
            .ok_or_else(|| TowerError::Shape {
                detail: "`blocks` is not an array".into(),
            })?;
        if list.is_empty() {
            return Err(TowerError::Empty);
        }
        let mut blocks = Vec::with_capacity(list.len());
        let mut positions = Vec::with_capacity(list.len());
        for (block, entry) in list.iter().enumerate() {
            let fields = entry.as_object().ok_or(TowerError::NotAnObject { block })?;
            if let Some(extra) = fields
                .keys()
                .find(|k| !["dims", "mass", "com", "pos"].contains(&k.as_str()))
            {
                return Err(TowerError::UnknownField {
                    block,
                    field: extra.clone(),
                });
            }
            let get = |field: &'static str| {
                fields
                    .get(field)
                    .ok_or(TowerError::MissingField { block, field })
            };
            let dims: [f64; 3] = numbers(block, "dims", get("dims")?)?;
            let [mass]: [f64; 1] = match get("mass")? {
                Value::Number(n) => [n.as_f64().unwrap_or(f64::NAN)],
                other => {
                    return Err(TowerError::NotANumber {
                        block,
                        field: "mass",
                        index: 0,
                        found: other.to_string(),
                    });
                }
            };
            let com: [f64; 3] = numbers(block, "com", get("com")?)?;
            let pos: [f64; 2] = numbers(block, "pos", get("pos")?)?;
            blocks.push(
                Block::new(dims, mass, com)
                    .map_err(|source| TowerError::Block { block, source })?,
            );
            positions.push(pos);
        }
        Tower::new(blocks, positions)
    }

    /// The file form of a tower.
    pub fn from_tower(tower: &Tower) -> TowerSpec {
        TowerSpec {
            blocks: tower
                .blocks()
                .iter()
                .zip(tower.positions())
                .map(|(b, &pos)| BlockSpec {
                    dims: b.dims(),
                    mass: b.mass(),
                    com: b.com(),
                    pos,
                })
                .collect(),
        }
    }

    /// Pretty JSON text of a tower, readable back by [`TowerSpec::from_json`].
    pub fn to_json(tower: &Tower) -> String {
        // Serialising plain structs of finite f64s cannot fail.
        serde_json::to_string_pretty(&TowerSpec::from_tower(tower))
            .unwrap_or_else(|e| unreachable!("TowerSpec serialisation failed: {e}"))
    }
}

fn json_kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

fn numbers<const N: usize>(
    block: usize,
    field: &'static str,
    v: &Value,
) -> Result<[f64; N], TowerError> {
    let arr = v.as_array().ok_or(TowerError::WrongLength {
        block,
        field,
        expected: N,
        found: 0,
    })?;
    if arr.len() != N {
        return Err(TowerError::WrongLength {
            block,
            field,
            expected: N,
            found: arr.len(),
        });
    }
    let mut out = [0.0; N];
    for (index, (o, x)) in out.iter_mut().zip(arr).enumerate() {
        *o = x.as_f64().ok_or_else(|| TowerError::NotANumber {
            block,
            field,
            index,
            found: x.to_string(),
        })?;
    }
    Ok(out)
}

/// The random tower distribution (DESIGN §5.2 defaults).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TowerConfig {
    /// Fewest blocks in a tower (default 2).
    pub min_blocks: usize,
    /// Most blocks in a tower (default 5); the height is uniform on `min..=max`.
    pub max_blocks: usize,
    /// Offsets are `((d_below + d_this)/2) ⊙ clip(scale·N(0, I), −clip, clip)`; default 0.5.
    pub offset_scale: f64,
    /// Clip bound, in `[0, 1)` so that consecutive blocks always overlap; default 0.95.
    pub offset_clip: f64,
}

impl Default for TowerConfig {
    fn default() -> Self {
        TowerConfig {
            min_blocks: 2,
            max_blocks: 5,
            offset_scale: 0.5,
            offset_clip: 0.95,
        }
    }
}

impl TowerConfig {
    /// Checks the configuration against a set of `set_len` blocks.
    pub fn validate(&self, set_len: usize) -> Result<(), TowerError> {
        if self.min_blocks == 0 || self.min_blocks > self.max_blocks {
            return Err(TowerError::Config {
                detail: format!(
                    "need 1 <= min_blocks <= max_blocks, got {} and {}",
                    self.min_blocks, self.max_blocks
                ),
            });
        }
        if !(self.offset_scale.is_finite() && self.offset_scale >= 0.0) {
            return Err(TowerError::Config {
                detail: format!(
                    "offset_scale must be finite and >= 0, got {}",
                    self.offset_scale
                ),
            });
        }
        if !(self.offset_clip >= 0.0 && self.offset_clip < 1.0) {
            return Err(TowerError::Config {
                detail: format!("offset_clip must lie in [0, 1), got {}", self.offset_clip),
            });
        }
        if set_len < self.max_blocks {
            return Err(TowerError::SetTooSmall {
                needed: self.max_blocks,
                available: set_len,
            });
        }
        Ok(())
    }
}

/// A random tower of distinct blocks from `set`: its block ids and the (planned) tower, with
/// the bottom block centred at the origin.
///
/// Draw order: height, the ids (`rand::seq::index::sample`), then per block above the bottom
/// one standard normal for x and one for y.
pub fn sample_tower<R: Rng + ?Sized>(
    set: &BlockSet,
    config: &TowerConfig,
    rng: &mut R,
) -> Result<(Vec<usize>, Tower), TowerError> {
    config.validate(set.len())?;
    let n = rng.random_range(config.min_blocks..=config.max_blocks);
    let ids = rand::seq::index::sample(rng, set.len(), n).into_vec();
    let blocks = blocks_by_id(set, &ids)?;
    let mut positions = Vec::with_capacity(n);
    positions.push([0.0, 0.0]);
    for k in 1..n {
        let below: [f64; 2] = positions[k - 1];
        let (db, dt) = (blocks[k - 1].dims(), blocks[k].dims());
        let mut p = [0.0; 2];
        for ax in 0..2 {
            let u: f64 = rng.sample(StandardNormal);
            let v = (config.offset_scale * u).clamp(-config.offset_clip, config.offset_clip);
            p[ax] = below[ax] + 0.5 * (db[ax] + dt[ax]) * v;
        }
        positions.push(p);
    }
    let tower = Tower::new(blocks, positions)?;
    Ok((ids, tower))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stacking::block::BlockDistribution;
    use rand::SeedableRng;
    use rand::rngs::ChaCha8Rng;

    fn cube() -> Block {
        Block::new([0.1; 3], 1.0, [0.0; 3]).unwrap()
    }

    #[test]
    fn new_rejects_gaps_and_mismatches() {
        assert!(Tower::new(vec![cube(), cube()], vec![[0.0, 0.0], [0.099, 0.0]]).is_ok());
        let err = Tower::new(vec![cube(), cube()], vec![[0.0, 0.0], [0.1, 0.0]]).unwrap_err();
        assert!(
            matches!(err, TowerError::NotTouching { block: 1, .. }),
            "{err}"
        );
        let err = Tower::new(vec![cube()], vec![]).unwrap_err();
        assert!(matches!(
            err,
            TowerError::LengthMismatch {
                blocks: 1,
                positions: 0
            }
        ));
        assert!(matches!(Tower::new(vec![], vec![]), Err(TowerError::Empty)));
    }

    #[test]
    fn heights_stack() {
        let a = Block::new([0.1, 0.1, 0.07], 1.0, [0.0; 3]).unwrap();
        let b = Block::new([0.1, 0.1, 0.11], 1.0, [0.0; 3]).unwrap();
        let t = Tower::new(vec![a, b, a], vec![[0.0; 2]; 3]).unwrap();
        let h = t.bottom_heights();
        assert_eq!(h[0], 0.0);
        assert!((h[1] - 0.07).abs() < 1e-15 && (h[2] - 0.18).abs() < 1e-15);
    }

    #[test]
    fn sampled_towers_follow_the_offset_rule() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let set = BlockSet::sample(50, &BlockDistribution::default(), &mut rng).unwrap();
        let cfg = TowerConfig::default();
        let mut heights = [0usize; 6];
        for _ in 0..500 {
            let (ids, t) = sample_tower(&set, &cfg, &mut rng).unwrap();
            heights[t.len()] += 1;
            let mut sorted = ids.clone();
            sorted.sort();
            sorted.dedup();
            assert_eq!(sorted.len(), ids.len(), "ids must be distinct");
            for k in 1..t.len() {
                for ax in 0..2 {
                    let half_sum = 0.5 * (t.blocks()[k - 1].dims()[ax] + t.blocks()[k].dims()[ax]);
                    let off = t.positions()[k][ax] - t.positions()[k - 1][ax];
                    assert!(off.abs() <= 0.95 * half_sum + 1e-15);
                }
            }
        }
        // Each of the 4 heights has probability 1/4: 125 ± 9.7 (s.d.) out of 500.
        for h in 2..=5 {
            assert!((85..=165).contains(&heights[h]), "{heights:?}");
        }
        assert_eq!(heights[0] + heights[1], 0);
    }

    #[test]
    fn spec_round_trip() {
        let t = Tower::new(vec![cube(), cube()], vec![[0.0, 0.0], [0.02, -0.01]]).unwrap();
        let back = TowerSpec::from_json(&TowerSpec::to_json(&t)).unwrap();
        assert_eq!(back, t);
    }
}
