//! A seeded, serialisable random-number generator for engine states.
//!
//! Every engine keeps its randomness inside its state so that a checkpointed state resumes
//! with exactly the draws an uninterrupted run would have made. [`EngineRng`] wraps
//! [`ChaCha8Rng`] (which has no serde support in chacha20 0.10) and serialises the three
//! numbers that determine it completely: the 32-byte key, the 64-bit stream (nonce) and the
//! position in the keystream.
//!
//! ```
//! use ofm_inference::rng::EngineRng;
//! use rand::RngExt;
//!
//! let mut rng = EngineRng::stream(42, 3); // member 3's stream under run seed 42
//! let _burn: f64 = rng.random();
//! let json = serde_json::to_string(&rng).unwrap();
//! let mut restored: EngineRng = serde_json::from_str(&json).unwrap();
//! assert_eq!(rng.random::<u64>(), restored.random::<u64>());
//! ```

use core::convert::Infallible;
use core::fmt;

use rand::rngs::ChaCha8Rng;
use rand::{Rng, SeedableRng, TryCryptoRng, TryRng};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// 32-bit words per ChaCha block: the keystream position is stored as (block, word-in-block).
const BLOCK_WORDS: u128 = 16;

/// A ChaCha8 generator whose complete state can be serialised and restored.
///
/// Implements [`rand::Rng`] (through [`TryRng`] with an infallible error), so all of
/// `rand::RngExt` and `rand_distr` work on it. Two values compare equal when they will
/// produce the same future output.
#[derive(PartialEq, Eq)]
pub struct EngineRng {
    inner: ChaCha8Rng,
}

// chacha20 0.10 does not implement Clone for its generators; its state (key, stream,
// position) round-trips exactly, which is all a clone needs.
impl Clone for EngineRng {
    fn clone(&self) -> Self {
        Self {
            inner: ChaCha8Rng::deserialize_state(&self.inner.serialize_state()),
        }
    }
}

impl EngineRng {
    /// The generator for stream `index` under `seed`.
    ///
    /// Streams with the same seed and different indices are distinct ChaCha keystreams
    /// (different nonces under one key), hence statistically independent: use one per
    /// ensemble member, particle or object so that results do not depend on scheduling.
    #[must_use]
    pub fn stream(seed: u64, index: u64) -> Self {
        let mut inner = ChaCha8Rng::seed_from_u64(seed);
        inner.set_stream(index);
        Self { inner }
    }

    /// A new generator keyed by 32 bytes drawn from `self` (which advances).
    ///
    /// Use it to hand child generators to parallel work inside one step while keeping the
    /// step deterministic given the parent's state.
    #[must_use]
    pub fn fork(&mut self) -> Self {
        let mut key = [0u8; 32];
        self.inner.fill_bytes(&mut key);
        Self::from_seed(key)
    }

    /// The 32-byte ChaCha key.
    #[must_use]
    pub fn key(&self) -> [u8; 32] {
        self.inner.get_seed()
    }

    /// The stream (nonce) index.
    #[must_use]
    pub fn stream_index(&self) -> u64 {
        self.inner.get_stream()
    }

    /// Position in the keystream, in 32-bit words consumed so far.
    #[must_use]
    pub fn word_pos(&self) -> u128 {
        self.inner.get_word_pos()
    }
}

/// Free-function form of [`EngineRng::stream`]: the generator for stream `index` under `seed`.
#[must_use]
pub fn stream(seed: u64, index: u64) -> EngineRng {
    EngineRng::stream(seed, index)
}

impl SeedableRng for EngineRng {
    type Seed = [u8; 32];

    fn from_seed(seed: Self::Seed) -> Self {
        Self {
            inner: ChaCha8Rng::from_seed(seed),
        }
    }
}

impl TryRng for EngineRng {
    type Error = Infallible;

    #[inline]
    fn try_next_u32(&mut self) -> Result<u32, Self::Error> {
        Ok(self.inner.next_u32())
    }

    #[inline]
    fn try_next_u64(&mut self) -> Result<u64, Self::Error> {
        Ok(self.inner.next_u64())
    }

    #[inline]
    fn try_fill_bytes(&mut self, dst: &mut [u8]) -> Result<(), Self::Error> {
        self.inner.fill_bytes(dst);
        Ok(())
    }
}

impl TryCryptoRng for EngineRng {}

impl fmt::Debug for EngineRng {
    // The key is deliberately left out: it is long and says nothing to a reader.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("EngineRng")
            .field("stream", &self.stream_index())
            .field("word_pos", &self.word_pos())
            .finish_non_exhaustive()
    }
}

/// The serialised form. The word position is split into (block, word) because it needs 68
/// bits and not every serde format handles `u128`.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RngRepr {
    /// Key as 64 lowercase hex digits.
    key: String,
    stream: u64,
    block: u64,
    word: u8,
}

impl Serialize for EngineRng {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        use fmt::Write as _;
        let mut key = String::with_capacity(64);
        for byte in self.key() {
            // Writing to a String cannot fail.
            let _ = write!(key, "{byte:02x}");
        }
        let pos = self.word_pos();
        RngRepr {
            key,
            stream: self.stream_index(),
            // The position is at most 68 bits, so the block index fits in 64.
            block: u64::try_from(pos / BLOCK_WORDS).unwrap_or(u64::MAX),
            word: u8::try_from(pos % BLOCK_WORDS).unwrap_or(0),
        }
        .serialize(serializer)
    }
}

impl<'de> Deserialize<'de> for EngineRng {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        let repr = RngRepr::deserialize(deserializer)?;
        if repr.key.len() != 64 || !repr.key.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(D::Error::custom(format!(
                "EngineRng key must be 64 hex digits, got {:?}",
                repr.key
            )));
        }
        if u128::from(repr.word) >= BLOCK_WORDS {
            return Err(D::Error::custom(format!(
                "EngineRng word offset must be < {BLOCK_WORDS}, got {}",
                repr.word
            )));
        }
        let mut key = [0u8; 32];
        for (i, byte) in key.iter_mut().enumerate() {
            *byte = u8::from_str_radix(&repr.key[2 * i..2 * i + 2], 16)
                .map_err(|e| D::Error::custom(format!("EngineRng key: {e}")))?;
        }
        let mut inner = ChaCha8Rng::from_seed(key);
        // set_stream resets the position, so it must come first.
        inner.set_stream(repr.stream);
        inner.set_word_pos(u128::from(repr.block) * BLOCK_WORDS + u128::from(repr.word));
        Ok(Self { inner })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::RngExt;

    fn roundtrip(rng: &EngineRng) -> EngineRng {
        let json = serde_json::to_string(rng).expect("serialise");
        serde_json::from_str(&json).expect("deserialise")
    }

    #[test]
    fn restores_mid_stream_and_mid_block() {
        // 37 words: crosses two 16-word blocks and stops inside the third (and inside the
        // generator's multi-block buffer), the hardest case for position bookkeeping.
        let mut rng = EngineRng::stream(7, 11);
        for _ in 0..37 {
            let _ = rng.next_u32();
        }
        let mut restored = roundtrip(&rng);
        assert_eq!(restored, rng);
        assert_eq!(restored.word_pos(), 37);
        let a: Vec<u64> = (0..200).map(|_| rng.next_u64()).collect();
        let b: Vec<u64> = (0..200).map(|_| restored.next_u64()).collect();
        assert_eq!(a, b);
    }

    #[test]
    fn restores_after_mixed_draws_and_fill_bytes() {
        let mut rng = EngineRng::seed_from_u64(3);
        let _: f64 = rng.random();
        let mut buf = [0u8; 13];
        rng.fill_bytes(&mut buf);
        let _: u32 = rng.random_range(0..10);
        let mut restored = roundtrip(&rng);
        let a: Vec<f64> = (0..100).map(|_| rng.random()).collect();
        let b: Vec<f64> = (0..100).map(|_| restored.random()).collect();
        assert_eq!(a, b);
    }

    #[test]
    fn fresh_generator_roundtrips() {
        let rng = EngineRng::stream(0, 0);
        assert_eq!(roundtrip(&rng), rng);
        assert_eq!(rng.word_pos(), 0);
    }

    #[test]
    fn streams_differ_and_are_reproducible() {
        let draw = |seed, index| {
            let mut r = stream(seed, index);
            (0..8).map(|_| r.next_u64()).collect::<Vec<_>>()
        };
        assert_eq!(draw(5, 1), draw(5, 1));
        assert_ne!(draw(5, 1), draw(5, 2));
        assert_ne!(draw(5, 1), draw(6, 1));
        assert_eq!(stream(5, 9).stream_index(), 9);
    }

    #[test]
    fn fork_is_deterministic_and_advances_parent() {
        let mut a = EngineRng::seed_from_u64(1);
        let mut b = a.clone();
        let mut ca = a.fork();
        let mut cb = b.fork();
        assert_eq!(ca.next_u64(), cb.next_u64());
        assert_eq!(a.word_pos(), 8);
        assert_ne!(a.next_u64(), ca.next_u64());
    }

    #[test]
    fn rejects_malformed_state() {
        let bad_key = r#"{"key":"zz","stream":0,"block":0,"word":0}"#;
        let err = serde_json::from_str::<EngineRng>(bad_key).unwrap_err();
        assert!(err.to_string().contains("64 hex digits"), "{err}");
        let key = "0".repeat(64);
        let bad_word = format!(r#"{{"key":"{key}","stream":0,"block":0,"word":16}}"#);
        let err = serde_json::from_str::<EngineRng>(&bad_word).unwrap_err();
        assert!(err.to_string().contains("word offset"), "{err}");
    }
}
