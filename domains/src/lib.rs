//! **ofm-domains** — the paper's two domains as model programs with physics simulators.
//!
//! * [`throwing`]: a ball with hidden drag and rolling resistance thrown past a shelf
//!   (rapier3d), the 10-member MLP model program, the goal-distance task and the adaptation
//!   environment;
//! * [`stacking`]: blocks with hidden mass and centre of mass, the closed-form / parry / rapier
//!   stability checks, the 7-member graph-network model program, the maximum-overhang task and
//!   the adaptation environment.
//!
//! ```
//! use ofm_domains::stacking::{Block, Tower, analyze};
//! use ofm_domains::throwing::{Ball, Throw, ThrowSimulator};
//!
//! // Two identical centred blocks stand; shift the top one's COM past the edge and it falls.
//! let b = Block::new([0.1, 0.1, 0.1], 0.5, [0.0; 3])?;
//! assert!(analyze(&Tower::new(vec![b, b], vec![[0.0, 0.0], [0.0, 0.0]])?).stable);
//! assert!(!analyze(&Tower::new(vec![b, b], vec![[0.0, 0.0], [0.06, 0.0]])?).stable);
//!
//! // A throw with the default ball lands somewhere between the release point and 5 m.
//! let outcome = ThrowSimulator::default().simulate(&Ball::default(), &Throw::new(0.8, 0.0)?)?;
//! assert!(outcome.distance > 0.0 && outcome.distance < 5.0);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod stacking;
pub mod throwing;
