//! Seeded random streams.
//!
//! Every random choice in the simulator comes from a ChaCha8 stream derived from the episode
//! seed, a purpose tag and an actor id, so adding an actor or a random call in one place
//! never shifts the numbers drawn anywhere else, and no global generator exists.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Purpose tags for [`stream`]: one per consumer of randomness.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u64)]
pub enum Purpose {
    /// Background vehicle spawning.
    VehicleSpawn = 1,
    /// One background vehicle's choices (turns, driver style).
    Vehicle = 2,
    /// Walker spawning.
    WalkerSpawn = 3,
    /// One walker's choices.
    Walker = 4,
    /// Respawning removed actors.
    Respawn = 5,
    /// Anything a caller outside the simulator needs (expert noise, route sampling).
    External = 6,
}

/// SplitMix64 finaliser: a bijective mix with good avalanche, used to combine seed parts.
pub fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The random stream for `purpose` and `id` in the episode with `seed`.
pub fn stream(seed: u64, purpose: Purpose, id: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(mix(mix(seed) ^ mix((purpose as u64) << 48 ^ id)))
}

/// A 64-bit FNV-1a hasher for state digests: tiny, stable across platforms and releases.
#[derive(Clone, Copy, Debug)]
pub struct Digest(pub u64);

impl Default for Digest {
    fn default() -> Self {
        Self(0xcbf2_9ce4_8422_2325)
    }
}

impl Digest {
    /// Feeds bytes.
    pub fn bytes(&mut self, b: &[u8]) {
        for &x in b {
            self.0 ^= x as u64;
            self.0 = self.0.wrapping_mul(0x100_0000_01b3);
        }
    }
    /// Feeds the exact bits of an `f32`.
    pub fn f32(&mut self, x: f32) {
        self.bytes(&x.to_bits().to_le_bytes());
    }
    /// Feeds a `u64`.
    pub fn u64(&mut self, x: u64) {
        self.bytes(&x.to_le_bytes());
    }
}

/// The largest seed data collection may use: data seeds are `1..=DATA_SEED_MAX`.
pub const DATA_SEED_MAX: u64 = 1_000_000;

/// The first evaluation seed. Evaluation seeds are `EVAL_SEED_BASE, EVAL_SEED_BASE + 1, ..`,
/// disjoint from the data seeds, so that no evaluated episode's traffic was ever in a dataset.
pub const EVAL_SEED_BASE: u64 = DATA_SEED_MAX + 1;

/// The first `n` evaluation seeds.
pub fn evaluation_seeds(n: usize) -> Vec<u64> {
    (0..n as u64).map(|k| EVAL_SEED_BASE + k).collect()
}

/// Whether `seed` is reserved for evaluation (not a data seed).
pub fn is_evaluation_seed(seed: u64) -> bool {
    seed >= EVAL_SEED_BASE
}
