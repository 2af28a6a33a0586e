//! ofm-inference: engines (work in progress).
