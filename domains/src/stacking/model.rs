//! The stacking model program (DESIGN §5.2): each block has a 3-d latent (its hidden mass and
//! centre of mass), the graph network observes each block's dimensions and pose, and predicts
//! whether the tower stands (Bernoulli on a logit).
//!
//! Pose features are taken relative to the bottom block (a tower's stability does not depend on
//! where it stands), and every feature is z-scored from the training data.

use super::{Block, StackingDataset, Tower};
use ofm_dsl::model::{BuildError, Normalisation};
use ofm_dsl::prelude::*;

/// Names of the observed per-block features.
pub const BLOCK_FEATURES: [&str; 6] = ["dx", "dy", "dz", "x", "y", "z"];

/// The paper's stacking model: `members` graph networks (messages from every block above to
/// the block below, 3 layers of 64; node update 64; mean readout; 1 round), 3-d latent per
/// block, Bernoulli outcome. The paper uses 7 members.
pub fn stacking_model(members: usize, seed: u64) -> Result<Model<GraphNet, Bernoulli>, BuildError> {
    model_with_latents(3, members, seed)
}

/// The same architecture without latents: the no-latent deep-ensemble baseline.
pub fn no_latent_model(
    members: usize,
    seed: u64,
) -> Result<Model<GraphNet, Bernoulli>, BuildError> {
    model_with_latents(0, members, seed)
}

fn model_with_latents(
    latent: usize,
    members: usize,
    seed: u64,
) -> Result<Model<GraphNet, Bernoulli>, BuildError> {
    Model::builder()
        .objects(Latents::per_object(latent))
        .observed(
            Features::per_object(&BLOCK_FEATURES).objects(ObjectCount::Between { min: 2, max: 5 }),
        )
        .dynamics(Ensemble::of(
            members,
            GraphNet::above_to_below(64).rounds(1),
        ))
        .outcome(Bernoulli::logits())
        .seed(seed)
        .build()
}

/// Observed features of a tower's blocks, row-major: dims, position relative to the bottom
/// block, and the height of each block's centre.
pub fn block_features(tower: &Tower) -> Vec<f64> {
    let heights = tower.bottom_heights();
    let base = tower.positions()[0];
    let mut f = Vec::with_capacity(tower.len() * BLOCK_FEATURES.len());
    for (k, (b, p)) in tower.blocks().iter().zip(tower.positions()).enumerate() {
        let d = b.dims();
        f.extend_from_slice(&[d[0], d[1], d[2], p[0] - base[0], p[1] - base[1]]);
        f.push(heights[k] + 0.5 * d[2]);
    }
    f
}

/// A tower of blocks `ids` (object ids, bottom to top) as a transition with outcome
/// `stable` (1 = stands).
pub fn transition(tower: &Tower, ids: &[usize], stable: bool) -> Transition {
    Transition {
        objects: ids.to_vec(),
        object_features: block_features(tower),
        globals: vec![],
        outcome: if stable { 1.0 } else { 0.0 },
    }
}

/// All labelled subtowers of a data set, objects numbered by block id.
pub fn transitions(data: &StackingDataset) -> Vec<Transition> {
    data.data
        .iter()
        .filter_map(|d| {
            let tower = data.datum_tower(d).ok()?;
            Some(transition(&tower, &d.block_ids, d.stable))
        })
        .collect()
}

/// Z-scores of the block features, computed from `data` (binary outcomes are not rescaled).
pub fn normalisation(data: &[Transition]) -> Normalisation {
    Normalisation::fit(data, 0, BLOCK_FEATURES.len(), false)
}

/// The 2-block tower of `top` placed at `top_pos` on `bottom` (at the origin).
pub fn pair_tower(bottom: &Block, top: &Block, top_pos: [f64; 2]) -> Option<Tower> {
    Tower::new(vec![*bottom, *top], vec![[0.0, 0.0], top_pos]).ok()
}
