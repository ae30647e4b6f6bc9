//! Measures the encoder designs compared in `agent_core::encoder`'s docs: candle's stock
//! conv2d CNN, 2×2 patch convs written as permute + matmul (DESIGN §9's variant), and our
//! Z-ordered patch-merge network (P = 2 and P = 4). Each: 15×64×64, batch 64, training step
//! = u8 → f32, forward, MSE on a linear head to 2, backward, Adam.
//!
//! `cargo run --release -p agent-core --example encoder_alternatives [steps]`

use std::time::Instant;

use agent_core::candle_core::{Device, Module, Result, Tensor};
use agent_core::candle_nn::VarMap;
use agent_core::nn::{Init, Linear, ParamBuilder};
use agent_core::obs::bev_to_tensor;
use agent_core::{agent_rng, encoder_train_throughput, Adam, AdamConfig, EncoderConfig};

const C: usize = 15;
const S: usize = 64;
const B: usize = 64;

fn time_steps(steps: usize, mut step: impl FnMut() -> Result<()>) -> Result<f64> {
    for _ in 0..3 {
        step()?;
    }
    let t = Instant::now();
    for _ in 0..steps {
        step()?;
    }
    Ok((steps * B) as f64 / t.elapsed().as_secs_f64())
}

fn bevs() -> Vec<u8> {
    use rand::Rng;
    let mut rng = agent_rng(7);
    (0..B * C * S * S)
        .map(|_| [0u8, 0, 0, 0, 80, 120, 255, 255][rng.random_range(0..8)])
        .collect()
}

/// candle's conv2d, 4 × (k3, s2, p1), 32-64-64-64, then 1024 → 256.
fn stock_conv(steps: usize) -> Result<f64> {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let pb = ParamBuilder::new(&vm, agent_rng(1), &dev);
    let widths = [C, 32, 64, 64, 64];
    let convs: Vec<(Tensor, Tensor)> = (0..4)
        .map(|i| {
            let p = pb.pp(&format!("conv{i}"));
            let fan_in = widths[i] * 9;
            let b = 1.0 / (fan_in as f32).sqrt();
            Ok((
                p.get(
                    &[widths[i + 1], widths[i], 3, 3],
                    "weight",
                    Init::Uniform(b),
                )?,
                p.get(&[widths[i + 1]], "bias", Init::Uniform(b))?,
            ))
        })
        .collect::<Result<_>>()?;
    let fc = Linear::new(&pb.pp("fc"), 4 * 4 * 64, 256)?;
    let head = Linear::new(&pb.pp("head"), 256, 2)?;
    let mut adam = Adam::new(&vm, AdamConfig::default())?;
    let raw = bevs();
    let target = Tensor::zeros((B, 2), agent_core::candle_core::DType::F32, &dev)?;
    time_steps(steps, || {
        let mut h = bev_to_tensor(&raw, C, S, S, &dev)?;
        for (w, b) in &convs {
            h = h
                .conv2d(w, 1, 2, 1, 1)?
                .broadcast_add(&b.reshape((1, (), 1, 1))?)?
                .relu()?;
        }
        let f = fc.forward(&h.flatten_from(1)?)?.relu()?;
        let loss = (head.forward(&f)?.tanh()? - &target)?.sqr()?.mean_all()?;
        adam.step(&loss.backward()?)
    })
}

/// 2×2 stride-2 patch convs as reshape + permute + contiguous + matmul (channels-last),
/// 32-64-64-64, then 1024 → 256.
fn permute_patch(steps: usize) -> Result<f64> {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let pb = ParamBuilder::new(&vm, agent_rng(1), &dev);
    let widths = [C, 32, 64, 64, 64];
    let layers: Vec<Linear> = (0..4)
        .map(|i| Linear::new(&pb.pp(&format!("patch{i}")), 4 * widths[i], widths[i + 1]))
        .collect::<Result<_>>()?;
    let fc = Linear::new(&pb.pp("fc"), 4 * 4 * 64, 256)?;
    let head = Linear::new(&pb.pp("head"), 256, 2)?;
    let mut adam = Adam::new(&vm, AdamConfig::default())?;
    let raw = bevs();
    let target = Tensor::zeros((B, 2), agent_core::candle_core::DType::F32, &dev)?;
    time_steps(steps, || {
        // (B, C, H, W) → channels-last (B, H, W, C)
        let mut h = bev_to_tensor(&raw, C, S, S, &dev)?
            .permute((0, 2, 3, 1))?
            .contiguous()?;
        let mut side = S;
        for (i, l) in layers.iter().enumerate() {
            let c = widths[i];
            let half = side / 2;
            let x = h
                .reshape((B, half, 2, half, 2, c))?
                .permute((0, 1, 3, 2, 4, 5))?
                .contiguous()?
                .reshape((B * half * half, 4 * c))?;
            h = l
                .forward(&x)?
                .relu()?
                .reshape((B, half, half, widths[i + 1]))?;
            side = half;
        }
        let f = fc.forward(&h.flatten_from(1)?)?.relu()?;
        let loss = (head.forward(&f)?.tanh()? - &target)?.sqr()?.mean_all()?;
        adam.step(&loss.backward()?)
    })
}

fn main() -> Result<()> {
    if std::env::var_os("KEEP_CANDLE_POOL").is_none() {
        agent_core::rng::configure_cpu_threads();
    }
    let steps: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(10);
    println!(
        "threads (RAYON_NUM_THREADS or cores): {}",
        agent_core::candle_core::utils::get_num_threads()
    );
    println!(
        "stock conv2d (k3 s2 p1) 32-64-64-64 -> 256: {:.0} images/s",
        stock_conv(steps.min(5))?
    );
    println!(
        "2x2 patch convs, permute + matmul: {:.0} images/s",
        permute_patch(steps)?
    );
    let ours = |patch: usize, widths: Vec<usize>, meas: usize| -> Result<f64> {
        let cfg = EncoderConfig {
            patch,
            widths,
            measurement_dim: meas,
            ..Default::default()
        };
        Ok(encoder_train_throughput(&cfg, B, 3, steps * 3, 1)?.images_per_sec)
    };
    println!(
        "ours, Z-order P=2, 32-64-64-64 -> 1024 -> 256, no measurements: {:.0} images/s",
        ours(2, vec![32, 64, 64, 64], 0)?
    );
    println!(
        "ours, Z-order P=4, 32-64-64-64, no measurements: {:.0} images/s",
        ours(4, vec![32, 64, 64, 64], 0)?
    );
    println!(
        "ours, Z-order P=4, 32-64-64-64 + measurement MLP (default): {:.0} images/s",
        ours(4, vec![32, 64, 64, 64], 6)?
    );
    println!(
        "ours, Z-order P=4, 64-64-64-64 + measurements: {:.0} images/s",
        ours(4, vec![64, 64, 64, 64], 6)?
    );
    println!(
        "ours, Z-order P=4, 64-128-128-128 + measurements: {:.0} images/s",
        ours(4, vec![64, 128, 128, 128], 6)?
    );
    Ok(())
}
