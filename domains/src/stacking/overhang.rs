//! Physics of the maximum-overhang task (DESIGN §5.2): a new block placed on top of a given
//! block as a 2-block tower, rewarded by how far its +x edge extends beyond the bottom block's.
//!
//! The bottom block stands at the origin; placements are the top block's centre `[x, y]`.
//! Reward `r = (x_top + dx_top/2) − (x_bottom + dx_bottom/2)`, earned only if the tower stands.
//!
//! **The optimum.** Stability at the block–block interface needs the top block's COM inside the
//! overlap, so `x_top + cx_top ≤ x_bottom + dx_bottom/2`, whence
//! `r ≤ R* = dx_top/2 − cx_top`, with equality when the top COM sits exactly on the bottom's
//! +x edge. The ground interface then holds automatically (the combined COM is a convex
//! combination of two points of the bottom footprint). Because a valid [`Block`] has its COM
//! strictly inside (`|cx| < dx/2`), **R\* > 0 for every valid top block**, so regret is always
//! defined.
//!
//! Execution places both blocks with Gaussian xy noise (as every tower in the domain, so task
//! outcomes and training labels follow one rule) and measures the reward from the executed
//! positions: 0 if the tower falls.

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::block::Block;
use super::stability;
use super::tower::{Tower, TowerError};

/// Why an overhang computation failed.
#[derive(Debug, thiserror::Error)]
pub enum OverhangError {
    /// The planned placement is not a valid tower (e.g. the blocks do not touch).
    #[error("invalid overhang placement: {0}")]
    Tower(#[from] TowerError),
    /// No f64 placement within a few ulps of the optimum passes the closed form (cannot happen
    /// for blocks whose size is far above f64 resolution).
    #[error("could not place the top COM on the edge x = {edge} in floating point")]
    Rounding {
        /// The bottom block's +x edge.
        edge: f64,
    },
}

/// The 2-block tower with `bottom` at the origin and `top` centred at `top_pos`.
pub fn overhang_tower(bottom: &Block, top: &Block, top_pos: [f64; 2]) -> Result<Tower, TowerError> {
    Tower::new(vec![*bottom, *top], vec![[0.0, 0.0], top_pos])
}

/// `(x_top + dx_top/2) − (x_bottom + dx_bottom/2)` of a tower's two lowest blocks, whether or
/// not it stands. Requires at least 2 blocks (returns `None` otherwise).
pub fn overhang_of(tower: &Tower) -> Option<f64> {
    if tower.len() < 2 {
        return None;
    }
    let (b, t) = (tower.blocks()[0].dims()[0], tower.blocks()[1].dims()[0]);
    let (xb, xt) = (tower.positions()[0][0], tower.positions()[1][0]);
    Some((xt + 0.5 * t) - (xb + 0.5 * b))
}

/// The true best overhang `R* = dx_top/2 − cx_top` and a placement attaining it.
///
/// The placement puts the top COM on the bottom's +x edge and at the bottom's centre line in
/// y (inside both footprints in y, since both COM offsets are strictly interior). In floating
/// point the COM may round past the edge, so `x` is stepped down by single ulps until the
/// closed form calls the tower stable: the placement's reward is within a few ulps of `R*`.
pub fn optimal_overhang(bottom: &Block, top: &Block) -> Result<(f64, [f64; 2]), OverhangError> {
    let edge = 0.5 * bottom.dims()[0];
    let r_star = 0.5 * top.dims()[0] - top.com()[0];
    let y = -top.com()[1];
    let mut x = edge - top.com()[0];
    for _ in 0..64 {
        let tower = overhang_tower(bottom, top, [x, y])?;
        if stability::analyze(&tower).stable {
            return Ok((r_star, [x, y]));
        }
        x = x.next_down();
    }
    Err(OverhangError::Rounding { edge })
}

/// The outcome of executing a planned placement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OverhangOutcome {
    /// Whether the executed tower stands (closed form).
    pub stood: bool,
    /// The executed overhang if it stood, else 0.
    pub achieved: f64,
    /// The true best overhang of this pair.
    pub r_star: f64,
    /// `(R* − achieved)/R*`; exactly 1 for a fallen tower.
    pub regret: f64,
    /// Executed positions `[bottom, top]`.
    pub executed_positions: Vec<[f64; 2]>,
}

/// Regret `(R* − achieved)/R*` (1 when the tower fell, i.e. `achieved = 0`). `r_star` must be
/// the positive optimum from [`optimal_overhang`].
pub fn regret(r_star: f64, achieved: f64) -> f64 {
    (r_star - achieved) / r_star
}

/// Executes the placement `top_pos` with Gaussian xy noise of s.d. `noise_sd` on both blocks
/// (draw order as [`Tower::perturbed`]) and scores it.
pub fn execute_overhang<R: Rng + ?Sized>(
    bottom: &Block,
    top: &Block,
    top_pos: [f64; 2],
    noise_sd: f64,
    rng: &mut R,
) -> Result<OverhangOutcome, OverhangError> {
    let (r_star, _) = optimal_overhang(bottom, top)?;
    let planned = overhang_tower(bottom, top, top_pos)?;
    let executed = planned.perturbed(noise_sd, rng)?;
    let stood = stability::analyze(&executed).stable;
    let achieved = if stood {
        overhang_of(&executed).unwrap_or(0.0)
    } else {
        0.0
    };
    Ok(OverhangOutcome {
        stood,
        achieved,
        r_star,
        regret: if stood { regret(r_star, achieved) } else { 1.0 },
        executed_positions: executed.positions().to_vec(),
    })
}
