//! Seed derivation: one master seed, independent named substreams.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Conventional stream-name prefix for the sensor→controller direction.
pub const STREAM_SC: &str = "sc";
/// Conventional stream-name prefix for the controller→actuator direction.
pub const STREAM_CA: &str = "ca";

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Seed of the substream `name` under `master`:
/// `splitmix64(master ^ splitmix64(fnv1a64(name)))`.
///
/// Fixed arithmetic on `u64` only (no `std` hasher, whose output is not specified), so the
/// value is the same on every platform and Rust version. Different names give unrelated seeds.
pub fn substream_seed(master: u64, name: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in name.as_bytes() {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0000_0100_0000_01B3);
    }
    splitmix64(master ^ splitmix64(h))
}

/// The ChaCha8 generator of substream `name` (ChaCha output is specified, portable across
/// platforms; `seed_from_u64` expansion is specified by rand_core).
pub fn stream_rng(master: u64, name: &str) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(substream_seed(master, name))
}
