//! Affine normalisation of inputs and outcomes, with statistics computed from data and stored
//! with the model.

use super::Transition;
use serde::{Deserialize, Serialize};

/// `(x − shift) / scale` per coordinate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Affine {
    /// Subtracted first.
    pub shift: Vec<f64>,
    /// Then divided by (positive).
    pub scale: Vec<f64>,
}

impl Affine {
    /// The identity map in `n` dimensions.
    pub fn identity(n: usize) -> Self {
        Affine {
            shift: vec![0.0; n],
            scale: vec![1.0; n],
        }
    }

    /// Z-scores from the columns of row-major `values` (`width` wide): mean and standard
    /// deviation, with a scale of 1 for a constant column (so it maps to 0 rather than NaN).
    pub fn z_score(values: &[f64], width: usize) -> Self {
        let rows = values.len().checked_div(width).unwrap_or(0);
        let mut shift = vec![0.0; width];
        let mut scale = vec![1.0; width];
        if rows == 0 {
            return Affine { shift, scale };
        }
        for j in 0..width {
            let mean = (0..rows).map(|r| values[r * width + j]).sum::<f64>() / rows as f64;
            let var = (0..rows)
                .map(|r| (values[r * width + j] - mean).powi(2))
                .sum::<f64>()
                / rows as f64;
            shift[j] = mean;
            if var.sqrt() > 1e-12 * mean.abs().max(1.0) {
                scale[j] = var.sqrt();
            }
        }
        Affine { shift, scale }
    }

    /// Dimension.
    pub fn len(&self) -> usize {
        self.shift.len()
    }
    /// Whether zero-dimensional.
    pub fn is_empty(&self) -> bool {
        self.shift.is_empty()
    }

    /// Normalises `x` (repeating the map over consecutive rows of this width) into `out`.
    pub fn apply_rows(&self, x: &[f64], out: &mut Vec<f64>) {
        let w = self.len();
        for (i, &v) in x.iter().enumerate() {
            let j = i % w;
            out.push((v - self.shift[j]) / self.scale[j]);
        }
    }

    /// Checks the map is well formed: finite shifts, positive finite scales.
    pub fn is_valid(&self) -> bool {
        self.shift.len() == self.scale.len()
            && self.shift.iter().all(|s| s.is_finite())
            && self.scale.iter().all(|s| s.is_finite() && *s > 0.0)
    }
}

/// How a model's raw inputs and outcome map to the network's units.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalisation {
    /// Per-transition features.
    pub globals: Affine,
    /// Per-object features (shared by all objects).
    pub objects: Affine,
    /// The outcome (identity for binary outcomes).
    pub outcome: Affine,
}

impl Normalisation {
    /// No normalisation.
    pub fn identity(globals: usize, object_features: usize) -> Self {
        Normalisation {
            globals: Affine::identity(globals),
            objects: Affine::identity(object_features),
            outcome: Affine::identity(1),
        }
    }

    /// Z-scores computed from `data`; the outcome is z-scored only when `continuous_outcome`.
    pub fn fit(
        data: &[Transition],
        globals: usize,
        object_features: usize,
        continuous_outcome: bool,
    ) -> Self {
        let g: Vec<f64> = data
            .iter()
            .flat_map(|t| t.globals.iter().copied())
            .collect();
        let o: Vec<f64> = data
            .iter()
            .flat_map(|t| t.object_features.iter().copied())
            .collect();
        let y: Vec<f64> = data.iter().map(|t| t.outcome).collect();
        Normalisation {
            globals: Affine::z_score(&g, globals),
            objects: Affine::z_score(&o, object_features),
            outcome: if continuous_outcome {
                Affine::z_score(&y, 1)
            } else {
                Affine::identity(1)
            },
        }
    }

    /// Outcome in network units.
    pub fn outcome_to_model(&self, y: f64) -> f64 {
        (y - self.outcome.shift[0]) / self.outcome.scale[0]
    }
    /// Outcome in raw units.
    pub fn outcome_to_raw(&self, y: f64) -> f64 {
        self.outcome.shift[0] + self.outcome.scale[0] * y
    }
    /// ln of the outcome scale: the Jacobian term between raw and normalised log-densities.
    pub fn log_outcome_scale(&self) -> f64 {
        self.outcome.scale[0].ln()
    }
}
