//! A deep ensemble: one architecture, several independently initialised parameter vectors.

use super::Network;
use rand::SeedableRng;
use rand::rngs::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// The generator for stream `stream` of `seed`: `ChaCha8Rng::seed_from_u64(seed)` switched to
/// ChaCha stream `stream`. Streams of one seed are independent, so per-member or per-particle
/// randomness derived this way is identical for any thread count or evaluation order.
pub fn member_rng(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream);
    rng
}

/// `members.len()` parameter vectors for the network `net`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Ensemble<N> {
    /// The shared architecture.
    pub net: N,
    /// One flat parameter vector per member, each of length `net.n_params()`.
    pub members: Vec<Vec<f64>>,
}

impl<N: Network> Ensemble<N> {
    /// `m` members, member `i` initialised by `net.init` from [`member_rng`]`(seed, i)`, so each
    /// member's draw is independent of `m` and of the others.
    pub fn init(net: N, m: usize, seed: u64) -> Self {
        let members = (0..m)
            .map(|i| net.init(&mut member_rng(seed, i as u64)))
            .collect();
        Ensemble { net, members }
    }

    /// Number of members.
    pub fn len(&self) -> usize {
        self.members.len()
    }

    /// Whether there are no members.
    pub fn is_empty(&self) -> bool {
        self.members.is_empty()
    }

    /// The architecture.
    pub fn net(&self) -> &N {
        &self.net
    }

    /// All members' parameters.
    pub fn members(&self) -> &[Vec<f64>] {
        &self.members
    }

    /// Member `i`'s parameters, if it exists.
    pub fn member(&self, i: usize) -> Option<&[f64]> {
        self.members.get(i).map(Vec::as_slice)
    }

    /// Member `i`'s parameters, mutably, if it exists.
    pub fn member_mut(&mut self, i: usize) -> Option<&mut [f64]> {
        self.members.get_mut(i).map(Vec::as_mut_slice)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::network::{IoDims, Network, ObjectCount, mlp::Mlp};
    use rand::Rng;

    fn throwing() -> Mlp {
        let mut net = Mlp::new([16, 64]).relu().reinject_latents();
        net.bind(&IoDims {
            globals: 2,
            object_features: 0,
            latent: 2,
            objects: ObjectCount::Exactly(1),
            outputs: 2,
        })
        .unwrap();
        net
    }

    #[test]
    fn members_are_independent_and_reproducible() {
        let e = Ensemble::init(throwing(), 3, 7);
        assert_eq!(e.len(), 3);
        assert!(e.members.iter().all(|m| m.len() == e.net.n_params()));
        assert_ne!(e.members[0], e.members[1]);
        assert_ne!(e.members[1], e.members[2]);
        // The same seed reproduces the members, and a member does not depend on the count.
        let again = Ensemble::init(throwing(), 5, 7);
        assert_eq!(&again.members[..3], &e.members[..]);
        assert_ne!(Ensemble::init(throwing(), 1, 8).members[0], e.members[0]);
        assert_eq!(e.member(2), Some(&e.members[2][..]));
        assert_eq!(e.member(3), None);
    }

    #[test]
    fn streams_differ_and_repeat() {
        let a: Vec<u64> = (0..4).map(|_| member_rng(1, 0).next_u64()).collect();
        assert!(a.windows(2).all(|w| w[0] == w[1]));
        assert_ne!(member_rng(1, 0).next_u64(), member_rng(1, 1).next_u64());
        assert_ne!(member_rng(1, 0).next_u64(), member_rng(2, 0).next_u64());
    }

    #[test]
    fn serde_round_trip() {
        let e = Ensemble::init(throwing(), 2, 1);
        let back: Ensemble<Mlp> =
            serde_json::from_str(&serde_json::to_string(&e).unwrap()).unwrap();
        assert_eq!(back.net, e.net);
        // serde_json's default float parser may be off by one ulp (exact round trips need its
        // `float_roundtrip` feature), so compare to a relative 1e-15.
        for (a, b) in back
            .members
            .iter()
            .flatten()
            .zip(e.members.iter().flatten())
        {
            assert!((a - b).abs() <= 1e-15 * b.abs());
        }
    }
}
