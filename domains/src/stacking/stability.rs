//! Closed-form static stability of a tower of axis-aligned boxes.
//!
//! Interface `k` is the contact under block `k`: the ground under block 0 (contact region: block
//! 0's whole footprint) or block `k − 1` under block `k` (contact region: the intersection of
//! their footprints). The tower stands iff at every interface the combined centre of mass (xy)
//! of blocks `k..n` lies in the contact region. For a single-support stack of rigid blocks this
//! is necessary and sufficient for static equilibrium with non-negative contact pressure.

use serde::{Deserialize, Serialize};

use super::tower::Tower;

/// Per-interface result of the closed form.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stability {
    /// Signed margin (m) of each interface, bottom to top; see [`signed_margin`].
    pub margins: Vec<f64>,
    /// Whether each interface has a contact region of positive area. Always true for a tower
    /// from [`Tower::new`]; an executed (noisy) tower may lose contact.
    pub supported: Vec<bool>,
    /// All interfaces supported and all margins ≥ 0.
    pub stable: bool,
    /// The lowest interface that fails (margin < 0 or unsupported).
    pub first_failure: Option<usize>,
}

/// Signed distance (m) of the point `c` to the axis-aligned rectangle `region`
/// (`[[x_lo, x_hi], [y_lo, y_hi]]`): inside, the distance to the nearest edge (≥ 0); outside,
/// minus the Euclidean distance to the rectangle.
///
/// When the region is empty on some axis (`lo > hi`, a gap between two footprints) the same
/// formula stays defined and is strictly negative (at least half the gap), and it is continuous
/// in the region's bounds everywhere, including through zero-width contact: margins vary
/// continuously with block offsets.
pub fn signed_margin(region: [[f64; 2]; 2], c: [f64; 2]) -> f64 {
    let mut inside = f64::INFINITY;
    let mut outside_sq = 0.0;
    for ax in 0..2 {
        let [lo, hi] = region[ax];
        inside = inside.min(c[ax] - lo).min(hi - c[ax]);
        let out = (lo - c[ax]).max(c[ax] - hi).max(0.0);
        outside_sq += out * out;
    }
    if outside_sq > 0.0 {
        -outside_sq.sqrt()
    } else {
        inside
    }
}

/// The combined xy centre of mass of blocks `k..n`, for every `k` (computed top down).
pub fn combined_coms(tower: &Tower) -> Vec<[f64; 2]> {
    let n = tower.len();
    let mut out = vec![[0.0; 2]; n];
    let (mut m, mut mx, mut my) = (0.0, 0.0, 0.0);
    for k in (0..n).rev() {
        let b = &tower.blocks()[k];
        let p = tower.positions()[k];
        let c = b.com();
        m += b.mass();
        mx += b.mass() * (p[0] + c[0]);
        my += b.mass() * (p[1] + c[1]);
        out[k] = [mx / m, my / m];
    }
    out
}

/// Contact region of interface `k` (see the module docs); may be empty (`lo > hi`) for an
/// executed tower.
pub fn contact_region(tower: &Tower, k: usize) -> [[f64; 2]; 2] {
    let f = tower.footprint(k);
    if k == 0 {
        return f;
    }
    let g = tower.footprint(k - 1);
    [0, 1].map(|ax| [f[ax][0].max(g[ax][0]), f[ax][1].min(g[ax][1])])
}

/// The closed-form stability of `tower`.
pub fn analyze(tower: &Tower) -> Stability {
    let coms = combined_coms(tower);
    let mut margins = Vec::with_capacity(tower.len());
    let mut supported = Vec::with_capacity(tower.len());
    for (k, &com) in coms.iter().enumerate() {
        let region = contact_region(tower, k);
        margins.push(signed_margin(region, com));
        supported.push(region.iter().all(|[lo, hi]| hi > lo));
    }
    let first_failure = (0..tower.len()).find(|&k| !(supported[k] && margins[k] >= 0.0));
    Stability {
        stable: first_failure.is_none(),
        margins,
        supported,
        first_failure,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn margin_of_a_unit_square() {
        let sq = [[0.0, 1.0], [0.0, 1.0]];
        assert_eq!(signed_margin(sq, [0.5, 0.5]), 0.5);
        assert_eq!(signed_margin(sq, [0.9, 0.5]), 0.09999999999999998);
        assert_eq!(signed_margin(sq, [1.0, 0.3]), 0.0);
        assert_eq!(signed_margin(sq, [2.0, 0.5]), -1.0);
        // Corner region: Euclidean distance to the corner (1, 1).
        assert!((signed_margin(sq, [1.3, 1.4]) + 0.5).abs() < 1e-15);
    }

    #[test]
    fn empty_region_is_strictly_negative() {
        // Gap of 0.2 on x, point in the middle of the gap.
        let gap = [[0.6, 0.4], [0.0, 1.0]];
        assert!((signed_margin(gap, [0.5, 0.5]) + 0.1).abs() < 1e-15);
    }
}
