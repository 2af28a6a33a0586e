//! The built-in architectures as one serialisable type.

use super::graph::GraphNet;
use super::mlp::Mlp;
use super::{
    Batch, BatchGrads, BindError, IoDims, LatentGrid, Network, ParamLayout, Precision, Sample,
};
use crate::scalar::Scalar;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// A built-in network. Serialises with a `"kind"` tag (`"mlp"` or `"graph"`) beside the
/// variant's own fields.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
#[must_use]
pub enum Architecture {
    /// A multilayer perceptron over a fixed number of objects.
    Mlp(Mlp),
    /// A message-passing network over any number of objects.
    Graph(GraphNet),
}

impl From<Mlp> for Architecture {
    fn from(net: Mlp) -> Self {
        Architecture::Mlp(net)
    }
}

impl From<GraphNet> for Architecture {
    fn from(net: GraphNet) -> Self {
        Architecture::Graph(net)
    }
}

impl Architecture {
    /// Scalars one sample of `n_objects` objects stores in a batched pass
    /// ([`Mlp::tape_values`], [`GraphNet::tape_values`]).
    pub fn tape_values(&self, n_objects: usize) -> usize {
        match self {
            Architecture::Mlp(n) => n.tape_values(),
            Architecture::Graph(n) => n.tape_values(n_objects),
        }
    }
}

impl Network for Architecture {
    fn io(&self) -> IoDims {
        match self {
            Architecture::Mlp(n) => n.io(),
            Architecture::Graph(n) => n.io(),
        }
    }

    fn bind(&mut self, model: &IoDims) -> Result<(), BindError> {
        match self {
            Architecture::Mlp(n) => n.bind(model),
            Architecture::Graph(n) => n.bind(model),
        }
    }

    fn layout(&self) -> ParamLayout {
        match self {
            Architecture::Mlp(n) => n.layout(),
            Architecture::Graph(n) => n.layout(),
        }
    }

    fn n_params(&self) -> usize {
        match self {
            Architecture::Mlp(n) => n.n_params(),
            Architecture::Graph(n) => n.n_params(),
        }
    }

    fn init<R: Rng + ?Sized>(&self, rng: &mut R) -> Vec<f64> {
        match self {
            Architecture::Mlp(n) => n.init(rng),
            Architecture::Graph(n) => n.init(rng),
        }
    }

    fn forward<D: Scalar>(&self, params: &[D], sample: &Sample<'_, D>) -> Vec<D> {
        match self {
            Architecture::Mlp(n) => n.forward(params, sample),
            Architecture::Graph(n) => n.forward(params, sample),
        }
    }

    fn forward_batch(&self, params: &[f64], batch: &Batch, out: &mut Vec<f64>) {
        match self {
            Architecture::Mlp(n) => n.forward_batch(params, batch, out),
            Architecture::Graph(n) => n.forward_batch(params, batch, out),
        }
    }

    fn forward_latent_grid(&self, params: &[f64], grid: &LatentGrid<'_>, out: &mut Vec<f64>) {
        match self {
            Architecture::Mlp(n) => n.forward_latent_grid(params, grid, out),
            Architecture::Graph(n) => n.forward_latent_grid(params, grid, out),
        }
    }

    fn grid_precision(&self) -> Precision {
        match self {
            Architecture::Mlp(n) => n.grid_precision(),
            Architecture::Graph(n) => n.grid_precision(),
        }
    }

    fn forward_latent_grid_f32(&self, params: &[f64], grid: &LatentGrid<'_>, out: &mut Vec<f32>) {
        match self {
            Architecture::Mlp(n) => n.forward_latent_grid_f32(params, grid, out),
            Architecture::Graph(n) => n.forward_latent_grid_f32(params, grid, out),
        }
    }

    fn vjp_batch<F>(&self, params: &[f64], batch: &Batch, cotangent: F, grads: &mut BatchGrads)
    where
        F: FnMut(&[f64], &mut [f64]),
    {
        match self {
            Architecture::Mlp(n) => n.vjp_batch(params, batch, cotangent, grads),
            Architecture::Graph(n) => n.vjp_batch(params, batch, cotangent, grads),
        }
    }

    fn vjp_batch_inputs<F>(
        &self,
        params: &[f64],
        batch: &Batch,
        cotangent: F,
        grads: &mut BatchGrads,
    ) where
        F: FnMut(&[f64], &mut [f64]),
    {
        match self {
            Architecture::Mlp(n) => n.vjp_batch_inputs(params, batch, cotangent, grads),
            Architecture::Graph(n) => n.vjp_batch_inputs(params, batch, cotangent, grads),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::network::ObjectCount;

    #[test]
    fn dispatch_and_tagged_serde() {
        let dims = IoDims {
            globals: 0,
            object_features: 6,
            latent: 3,
            objects: ObjectCount::Between { min: 2, max: 5 },
            outputs: 1,
        };
        let mut a: Architecture = GraphNet::above_to_below(8).into();
        a.bind(&dims).unwrap();
        let json = serde_json::to_value(&a).unwrap();
        assert_eq!(json["kind"], "graph");
        let back: Architecture = serde_json::from_value(json).unwrap();
        assert_eq!(back, a);
        assert_eq!(a.io(), dims);
        let Architecture::Graph(g) = &a else {
            panic!("not a graph")
        };
        assert_eq!(a.n_params(), g.n_params());
        assert_eq!(a.layout(), g.layout());

        let mut m: Architecture = Mlp::new([4]).into();
        assert_eq!(serde_json::to_value(&m).unwrap()["kind"], "mlp");
        // An MLP cannot take a variable number of objects.
        assert!(matches!(m.bind(&dims), Err(BindError::ObjectCount { .. })));
    }
}
