//! One-shot stability checks of a tower, as `ofm stacking check` runs them.

use std::fmt;
use std::str::FromStr;

use rand::SeedableRng;
use rand::rngs::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::rapier_check::{self, RapierConfig, RapierError};
use super::stability;
use super::tower::{Tower, TowerError};

/// Which physics decides `stable`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Physics {
    /// The closed-form rule of [`stability`].
    Analytic,
    /// A rapier3d simulation ([`rapier_check`]).
    Rapier,
}

/// An unknown physics name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown physics `{0}` (expected `analytic` or `rapier`)")]
pub struct UnknownPhysics(pub String);

impl FromStr for Physics {
    type Err = UnknownPhysics;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "analytic" => Ok(Physics::Analytic),
            "rapier" => Ok(Physics::Rapier),
            other => Err(UnknownPhysics(other.to_string())),
        }
    }
}

impl fmt::Display for Physics {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Physics::Analytic => "analytic",
            Physics::Rapier => "rapier",
        })
    }
}

/// Why a check failed.
#[derive(Debug, thiserror::Error)]
pub enum CheckError {
    /// The noise level is invalid.
    #[error(transparent)]
    Tower(#[from] TowerError),
    /// The simulation failed.
    #[error(transparent)]
    Rapier(#[from] RapierError),
}

/// The result printed by `ofm stacking check`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckReport {
    /// Whether the (executed) tower stands, according to the chosen physics.
    pub stable: bool,
    /// Closed-form signed margins (m) of the executed tower, interface 0 (ground) first.
    pub margins: Vec<f64>,
    /// The lowest failing interface: from the closed form for `analytic`, from the simulation
    /// (the lowest interface that opened) for `rapier`.
    pub first_failure: Option<usize>,
}

/// Checks `tower` with default simulation settings; see [`check_with`].
pub fn check(
    tower: &Tower,
    physics: Physics,
    noise: f64,
    seed: u64,
) -> Result<CheckReport, CheckError> {
    check_with(tower, physics, noise, seed, &RapierConfig::default())
}

/// Executes `tower` with Gaussian xy placement noise of s.d. `noise` metres on every block
/// (drawn from `ChaCha8Rng::seed_from_u64(seed)`; `noise = 0` leaves it exact), then judges it
/// with `physics`. Margins always come from the closed form.
pub fn check_with(
    tower: &Tower,
    physics: Physics,
    noise: f64,
    seed: u64,
    rapier: &RapierConfig,
) -> Result<CheckReport, CheckError> {
    let executed = if noise == 0.0 {
        tower.clone()
    } else {
        tower.perturbed(noise, &mut ChaCha8Rng::seed_from_u64(seed))?
    };
    let closed = stability::analyze(&executed);
    let (stable, first_failure) = match physics {
        Physics::Analytic => (closed.stable, closed.first_failure),
        Physics::Rapier => {
            let out = rapier_check::simulate(&executed, rapier)?;
            (!out.fallen, out.first_failure)
        }
    };
    Ok(CheckReport {
        stable,
        margins: closed.margins,
        first_failure,
    })
}
