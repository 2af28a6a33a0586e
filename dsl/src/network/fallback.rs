//! Default reverse pass by chunked forward mode (being written by the network helper).
use super::{Batch, BatchGrads, Network};

/// Exact VJP via forward mode (temporary body; replaced by the network helper).
pub fn vjp_by_forward_mode<N: Network + ?Sized, F>(
    _net: &N,
    _params: &[f64],
    _batch: &Batch,
    _cotangent: F,
    _grads: &mut BatchGrads,
) where
    F: FnMut(&[f64], &mut [f64]),
{
    unimplemented!("fallback vjp is being written")
}
