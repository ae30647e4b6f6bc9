//! Reproducibility: same seed and data → bit-identical weights; and whether candle's CPU
//! matmul depends on the thread count.
//!
//! The thread check runs this test binary twice more as child processes with
//! `RAYON_NUM_THREADS=1` and `=2` (the variable candle's matmul reads on every call) and
//! compares the weight digests of the same short training run.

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

/// Helper for `thread_count_does_not_change_results`: prints the digest.
#[test]
#[ignore]
fn print_digest() {
    println!("DIGEST={}", train_digest(5));
}

fn digest_with_threads(n: usize) -> u64 {
    let exe = std::env::current_exe().unwrap();
    let out = std::process::Command::new(exe)
        .args([
            "--ignored",
            "--exact",
            "determinism::print_digest",
            "--nocapture",
            "--test-threads",
            "1",
        ])
        .env("RAYON_NUM_THREADS", n.to_string())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    let at = text
        .find("DIGEST=")
        .unwrap_or_else(|| panic!("no digest in {text}"));
    let rest = &text[at + "DIGEST=".len()..];
    rest.split_whitespace().next().unwrap().parse().unwrap()
}

#[test]
fn thread_count_does_not_change_results() {
    assert_eq!(
        digest_with_threads(1),
        digest_with_threads(2),
        "1 vs 2 threads gave different weights"
    );
}
