//! ofm-inference: engines (work in progress).

pub mod engine;
pub mod optim;
pub mod rng;
pub mod smc;
pub mod target;

pub mod adapt;
pub mod ensemble_target;
pub mod exact;
pub mod predictive;
pub mod train;
