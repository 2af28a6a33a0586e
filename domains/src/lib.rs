//! ofm-domains: throwing and stacking (work in progress).
