//! `ofm bench …`: release-mode benchmarks printing JSON. Timings use the median of repeated
//! runs after a warm-up, single-threaded unless the output says otherwise.
