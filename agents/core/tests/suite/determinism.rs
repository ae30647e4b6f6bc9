//! Reproducibility: same seed and data → bit-identical weights, whatever the thread count and
//! the CPU's cache sizes (`agent_core::numerics`).
//!
//! The thread and cache checks run this test binary again as child processes with
//! `RAYON_NUM_THREADS=1`, `2` and `3` (the variable candle's matmul reads on every call) and
//! with the cache sizes of other machines (`numerics::CACHE_INFO_ENV`, which gemm reads once per
//! process, hence the children), and compare the weight digests of the same short training run.

use agent_core::candle_core::{Device, Module};
use agent_core::candle_nn::VarMap;
use agent_core::*;

/// 8 encoder + head updates at batch 64 (real matmul sizes), seeded data; the weight digest.
fn train_digest(seed: u64) -> u64 {
    let dev = Device::Cpu;
    let cfg = EncoderConfig::default();
    let vm = VarMap::new();
    let pb = ParamBuilder::new(&vm, agent_rng(seed), &dev);
    let enc = StateEncoder::new(&pb.pp("enc"), &cfg).unwrap();
    let head = Mlp::new(&pb.pp("head"), 256, &[256], 2, Activation::Relu).unwrap();
    let mut adam = Adam::new(&vm, AdamConfig::default()).unwrap();
    let mut r = agent_rng(seed + 100);
    for _ in 0..8 {
        use rand::Rng;
        let bev: Vec<u8> = (0..64 * 15 * 64 * 64)
            .map(|_| if r.random::<f32>() < 0.2 { 255 } else { 0 })
            .collect();
        let m = rng::normal_tensor(&mut r, (64, 6), &dev).unwrap();
        let y = rng::uniform_tensor(&mut r, (64, 2), -1.0, 1.0, &dev).unwrap();
        let loss = dist::mse(
            &head
                .forward(&enc.forward_u8(&bev, &m).unwrap())
                .unwrap()
                .tanh()
                .unwrap(),
            &y,
        )
        .unwrap();
        adam.backward_step(&loss, Some(1.0)).unwrap();
    }
    weight_digest(&vm).unwrap()
}

#[test]
fn same_seed_same_weights() {
    assert_eq!(train_digest(3), train_digest(3));
    assert_ne!(train_digest(3), train_digest(4));
}

/// The weight digest of `train_digest(5)` on x86-64 with AVX2 + FMA, on every such machine
/// (made on an AMD EPYC with a 32 KiB 8-way L1; the same training with an Intel machine's cache
/// sizes and 1, 2 and 3 threads gives it too, see below). A change here is a change of the
/// numerics: of the patched blocking (`agent_core::numerics`), of candle, or of the encoder.
const GOLDEN_TRAIN_DIGEST: u64 = 584_356_975_845_909_785;

/// Cache sizes of real machines (`L1/ways,L2/ways,L3/ways`, per core), for the child runs.
const MACHINES: &[(&str, &str)] = &[
    // AMD EPYC (Zen 3 class): 32 KiB 8-way L1d, 512 KiB 8-way L2, 32 MiB 16-way L3.
    ("amd-epyc", "32768/8,524288/8,33554432/16"),
    // Intel Xeon (Ice Lake / Sapphire Rapids class): 48 KiB 12-way L1d, 2 MiB 16-way L2.
    ("intel-xeon", "49152/12,2097152/16,110100480/15"),
    // A small, odd one: 16 KiB 4-way L1d, 256 KiB 4-way L2, 4 MiB 16-way L3.
    ("small-odd", "16384/4,262144/4,4194304/16"),
];

/// A weight gradient of the encoder's stem (K = batch × tokens), the reduction whose order
/// used to follow the machine: (240 × 16,384)·(16,384 × 32).
const STEM_GRADIENT: (usize, usize, usize) = (240, 32, 64 * 256);

/// Child of the tests below: prints the training digest and the reduction depth of the stem
/// gradient as this process's kernels see them.
#[test]
#[ignore]
fn print_digest() {
    let (m, n, k) = STEM_GRADIENT;
    println!(
        "DIGEST={} KC={}",
        train_digest(5),
        numerics::matmul_reduction_depth(m, n, k)
    );
}

/// Runs `print_digest` in a child process with `threads` rayon threads and, if given, another
/// machine's cache sizes; returns (digest, reduction depth).
fn child_digest(threads: usize, cache_info: Option<&str>) -> (u64, usize) {
    let exe = std::env::current_exe().unwrap();
    let mut cmd = std::process::Command::new(exe);
    cmd.args([
        "--ignored",
        "--exact",
        "determinism::print_digest",
        "--nocapture",
        "--test-threads",
        "1",
    ])
    .env("RAYON_NUM_THREADS", threads.to_string())
    .env_remove(numerics::CACHE_INFO_ENV);
    if let Some(info) = cache_info {
        cmd.env(numerics::CACHE_INFO_ENV, info);
    }
    let out = cmd.output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    let field = |key: &str| -> String {
        let at = text
            .find(key)
            .unwrap_or_else(|| panic!("no {key} in {text}"));
        text[at + key.len()..]
            .split_whitespace()
            .next()
            .unwrap()
            .to_string()
    };
    (
        field("DIGEST=").parse().unwrap(),
        field("KC=").parse().unwrap(),
    )
}

#[test]
fn thread_count_does_not_change_results() {
    let one = child_digest(1, None);
    for threads in [2, 3] {
        assert_eq!(
            child_digest(threads, None),
            one,
            "1 vs {threads} threads gave different weights"
        );
    }
}

/// The blocking no longer comes from the machine: with the cache sizes of an AMD, an Intel and
/// a small odd machine (as gemm would have read them from `/sys`), and 1, 2 and 3 threads, the
/// kernels cut K the same way and the same training gives the same bits, the committed ones.
#[test]
fn cache_sizes_do_not_change_results() {
    let (m, n, k) = STEM_GRADIENT;
    let expected_depth = k / k.div_ceil(numerics::MATMUL_REDUCTION_BLOCK);
    assert_eq!(numerics::matmul_reduction_depth(m, n, k), expected_depth);
    let mut seen = Vec::new();
    for (i, (machine, info)) in MACHINES.iter().enumerate() {
        let threads = i + 1;
        let (digest, depth) = child_digest(threads, Some(info));
        assert_eq!(
            depth, expected_depth,
            "{machine}'s caches changed the reduction depth"
        );
        seen.push((machine, threads, digest));
    }
    assert!(
        seen.iter().all(|s| s.2 == seen[0].2),
        "the cache sizes changed the weights: {seen:?}"
    );
    match numerics::check() {
        Ok(()) => assert_eq!(
            seen[0].2, GOLDEN_TRAIN_DIGEST,
            "the training digest of x86-64 AVX2+FMA changed"
        ),
        Err(why) => sim::skip::skip("the golden training digest", &why),
    }
}
