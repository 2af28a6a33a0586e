//! ofm-dsl: the model language (work in progress: see the crate docs once complete).

pub mod network;
pub mod scalar;
