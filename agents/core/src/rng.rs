//! Seeded randomness for training.
//!
//! candle's CPU generator cannot be seeded (`Device::Cpu.set_seed` bails and `Tensor::randn`
//! draws from `rand::rng()`), so nothing in this workspace may call `Tensor::rand*` on CPU.
//! Every weight initialisation, mini-batch index, exploration sample and Gumbel draw comes
//! from one [`AgentRng`] (ChaCha8, fixed algorithm and stream, so a seed means the same
//! numbers on every platform) and reaches candle through `Tensor::from_vec`.

use candle_core::{Device, Result, Shape, Tensor};
use rand::{Rng, SeedableRng};

/// The generator every agent uses: ChaCha8 seeded from a `u64`.
pub type AgentRng = rand_chacha::ChaCha8Rng;

/// A generator for `seed`.
pub fn agent_rng(seed: u64) -> AgentRng {
    AgentRng::seed_from_u64(seed)
}

/// A child seed: lets one run seed independent streams (init, batches, noise) from one seed
/// without them overlapping. `stream` names the purpose (e.g. 0 = init, 1 = batches).
pub fn derive_seed(seed: u64, stream: u64) -> u64 {
    // SplitMix64 finaliser of (seed, stream): cheap, well mixed, stable.
    let mut z = seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// One standard-normal draw (Box–Muller on two uniforms in (0, 1]).
pub fn standard_normal(rng: &mut AgentRng) -> f32 {
    let u1: f64 = 1.0 - rng.random::<f64>(); // (0, 1]
    let u2: f64 = rng.random::<f64>();
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

/// A tensor of i.i.d. N(0, 1) draws.
pub fn normal_tensor(
    rng: &mut AgentRng,
    shape: impl Into<Shape>,
    device: &Device,
) -> Result<Tensor> {
    let shape = shape.into();
    let data: Vec<f32> = (0..shape.elem_count())
        .map(|_| standard_normal(rng))
        .collect();
    Tensor::from_vec(data, shape, device)
}

/// A tensor of i.i.d. U(lo, hi) draws.
pub fn uniform_tensor(
    rng: &mut AgentRng,
    shape: impl Into<Shape>,
    lo: f32,
    hi: f32,
    device: &Device,
) -> Result<Tensor> {
    let shape = shape.into();
    let data: Vec<f32> = (0..shape.elem_count())
        .map(|_| lo + (hi - lo) * rng.random::<f32>())
        .collect();
    Tensor::from_vec(data, shape, device)
}

/// The smallest uniform used for Gumbel noise: u ∈ [ε, 1 − ε] keeps −log(−log u) finite.
pub const GUMBEL_EPS: f64 = 1e-10;

/// A tensor of i.i.d. standard Gumbel draws g = −log(−log u), u ~ U(ε, 1 − ε).
pub fn gumbel_tensor(
    rng: &mut AgentRng,
    shape: impl Into<Shape>,
    device: &Device,
) -> Result<Tensor> {
    let shape = shape.into();
    let data: Vec<f32> = (0..shape.elem_count())
        .map(|_| {
            let u = rng.random::<f64>().clamp(GUMBEL_EPS, 1.0 - GUMBEL_EPS);
            (-(-u.ln()).ln()) as f32
        })
        .collect();
    Tensor::from_vec(data, shape, device)
}

/// `k` indices drawn uniformly with replacement from `0..n` (mini-batch sampling, as CORL's
/// replay buffer does).
pub fn sample_indices(rng: &mut AgentRng, n: usize, k: usize) -> Vec<usize> {
    assert!(n > 0, "cannot sample from an empty set");
    (0..k).map(|_| rng.random_range(0..n)).collect()
}

/// `n` draws from U(−bound, bound).
pub fn uniform_values(rng: &mut AgentRng, n: usize, bound: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-bound..=bound)).collect()
}

/// Settles the CPU thread counts once, at the start of `main`, before any candle op and
/// before other threads exist (it writes the process environment):
///
/// - `CANDLE_NUM_THREADS=1` unless the user set it: candle's elementwise ops then run on the
///   calling thread instead of candle's spinning barrier pool, while matmuls keep rayon's
///   threads. On 2 shared cores the barrier pool halved the encoder's training speed (see
///   [`crate::encoder`]).
/// - `RAYON_NUM_THREADS` set to the count candle's matmul would use (the physical cores)
///   unless the user set it: without it, candle asks for that count at every matrix product
///   (`candle_core::utils::get_num_threads`), and on Linux the answer is a fresh parse of
///   `/proc/cpuinfo` (`num_cpus::get_physical`: 61,112 reads in a 40 s `perf train`). Setting
///   it changes no count, so no bits; the planners' update rates rose 35–40 % on a 2-core AMD
///   EPYC (`perf train`, alternating runs with and without).
/// - rayon's global pool built with rayon's own default size (the logical CPUs), which the
///   variable above would otherwise change on machines with SMT.
pub fn configure_cpu_threads() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // `set_var` is safe in edition 2021; this runs before other threads start.
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let matmul_threads = candle_core::utils::get_num_threads();
        std::env::set_var("RAYON_NUM_THREADS", matmul_threads.to_string());
        let logical = std::thread::available_parallelism().map_or(1, |n| n.get());
        // An error means a global pool exists already (a caller built it first): keep it.
        let _ = rayon::ThreadPoolBuilder::new()
            .num_threads(logical)
            .build_global();
    }
}
