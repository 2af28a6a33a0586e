//! ofm-domains: throwing and stacking (work in progress).
pub mod stacking;
pub mod throwing;
