//! Shared fixtures of the integration tests.
#![allow(dead_code)]

pub mod conjugate;
pub mod objects;
pub mod toy;
