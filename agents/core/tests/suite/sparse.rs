//! `agent_core::sparse`: the sparse stem kernels give gemm's bits (the forward product, alone
//! and with the bias as the accumulator, and the weight gradient xᵀ·g over several reduction blocks), and the fused
//! stem layer gives the same values and gradients with and without them.

use std::sync::Arc;

use agent_core::candle_core::{Device, Tensor, Var};

use crate::bits;
use agent_core::sparse::{self, SparseRows, SPARSE_MAX_DENSITY};
use agent_core::{agent_rng, fused, rng};
use rand::Rng;

/// BEV-token-like data: `density` of the values nonzero (raster levels / 255 and random
/// bytes / 255), every fifth row all zeros.
fn raster_tokens(rows: usize, cols: usize, density: f64, seed: u64) -> Vec<f32> {
    let mut r = agent_rng(seed);
    let levels = [80u8, 120, 170, 255];
    (0..rows * cols)
        .map(|i| {
            let nonzero = r.random_bool(density) && (i / cols) % 5 != 4;
            if !nonzero {
                0.0
            } else if r.random_bool(0.5) {
                levels[r.random_range(0..levels.len())] as f32 / 255.0
            } else {
                r.random_range(1..=255u8) as f32 / 255.0
            }
        })
        .collect()
}

fn normal(rows: usize, cols: usize, seed: u64) -> Tensor {
    rng::normal_tensor(&mut agent_rng(seed), (rows, cols), &Device::Cpu).unwrap()
}

fn sparse_rows(x: &[f32], cols: usize) -> SparseRows {
    SparseRows::from_dense(x, cols, 1.0).expect("density 1 admits every matrix")
}

/// Whether this machine takes the sparse kernels (x86-64 with AVX2 + FMA); elsewhere every
/// product here is gemm's and the comparisons below hold trivially.
fn kernels_run() -> bool {
    let on = sparse::available();
    if !on {
        eprintln!("sparse kernels unavailable on this CPU: the comparisons compare gemm with gemm");
    }
    on
}

#[test]
fn weight_gradient_gives_gemms_bits_over_reduction_blocks() {
    kernels_run();
    // (rows, cols, n): one block; 16 blocks of 1024 (the stem at batch 64); 1,500 rows = two
    // equal blocks of 750; cols ≤ 64 and n ≤ 64, where gemm cuts blocks of 512 (512, 512, 276)
    // instead of equal ones.
    for (i, &(rows, cols, n)) in [
        (300, 240, 32),
        (16384, 240, 32),
        (1500, 240, 32),
        (1300, 40, 32),
    ]
    .iter()
    .enumerate()
    {
        let x = raster_tokens(rows, cols, 0.05, 10 + i as u64);
        let g = normal(rows, n, 20 + i as u64);
        let xt = Tensor::from_vec(x.clone(), (rows, cols), &Device::Cpu).unwrap();
        let gemm = xt.t().unwrap().matmul(&g).unwrap();
        let g_values = g.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let ours = sparse::transposed_product(&sparse_rows(&x, cols), &g_values, n)
            .unwrap_or_else(|| bits(&gemm).iter().map(|&b| f32::from_bits(b)).collect());
        let ours: Vec<u32> = ours.iter().map(|v| v.to_bits()).collect();
        assert_eq!(ours, bits(&gemm), "xᵀ·g, {rows} × {cols} × {n}");
    }
}

#[test]
fn forward_gives_gemms_bits_with_the_bias_as_accumulator() {
    kernels_run();
    // The stem (one block), and rows ≤ 64 with 700 columns: gemm cuts blocks of 512 + 188.
    for (i, &(rows, cols, n)) in [(4096, 240, 32), (48, 700, 32), (300, 700, 40)]
        .iter()
        .enumerate()
    {
        let x = raster_tokens(rows, cols, 0.05, 30 + i as u64);
        let w = normal(cols, n, 40 + i as u64);
        let b = normal(1, n, 50 + i as u64).squeeze(0).unwrap();
        let xt = Tensor::from_vec(x.clone(), (rows, cols), &Device::Cpu).unwrap();
        let dense = fused::dense_relu(&xt, &w, &b, false).unwrap();
        let ours = fused::sparse_dense_relu(Arc::new(sparse_rows(&x, cols)), &w, &b).unwrap();
        assert_eq!(bits(&ours), bits(&dense), "forward, {rows} × {cols} × {n}");
        // Before the ReLU (negative values too), from a zero accumulator: gemm's x·W.
        let mut acc = vec![0f32; rows * n];
        let w_values = w.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        if sparse::accumulate_product(&sparse_rows(&x, cols), &w_values, n, &mut acc).is_some() {
            let ours: Vec<u32> = acc.iter().map(|v| v.to_bits()).collect();
            assert_eq!(
                ours,
                bits(&xt.matmul(&w).unwrap()),
                "x·W, {rows} × {cols} × {n}"
            );
        }
    }
}

#[test]
fn stem_layer_trains_with_the_same_gradients() {
    kernels_run();
    let (rows, cols, n) = (64 * 256, 240, 32);
    let values = raster_tokens(rows, cols, 0.04, 60);
    let nonzeros = Arc::new(sparse_rows(&values, cols));
    let x = Tensor::from_vec(values, (rows, cols), &Device::Cpu).unwrap();
    let w = Var::from_tensor(&normal(cols, n, 61)).unwrap();
    let b = Var::from_tensor(&normal(1, n, 62).squeeze(0).unwrap()).unwrap();
    let up = normal(rows, n, 63);
    let run = |sparse: bool| {
        let y = if sparse {
            fused::sparse_dense_relu(nonzeros.clone(), w.as_tensor(), b.as_tensor())
        } else {
            fused::dense_relu(&x, w.as_tensor(), b.as_tensor(), false)
        }
        .unwrap();
        let grads = (&y * &up).unwrap().sum_all().unwrap().backward().unwrap();
        [
            bits(&y),
            bits(grads.get(w.as_tensor()).unwrap()),
            bits(grads.get(b.as_tensor()).unwrap()),
        ]
    };
    assert_eq!(run(true), run(false));
}

#[test]
fn dense_data_is_left_to_gemm() {
    let x = raster_tokens(100, 240, 0.6, 70);
    assert!(SparseRows::from_dense(&x, 240, SPARSE_MAX_DENSITY).is_none());
    let sparse =
        SparseRows::from_dense(&raster_tokens(100, 240, 0.05, 71), 240, SPARSE_MAX_DENSITY)
            .expect("5 % nonzero is sparse");
    assert_eq!((sparse.rows(), sparse.cols()), (100, 240));
    assert!(
        sparse.density() > 0.02 && sparse.density() < 0.08,
        "{}",
        sparse.density()
    );
}

/// `n` BEV-like 15×64×64 rasters: the road channel half full, the others 1–7 % (raster levels
/// and random bytes), in blocks of 3 pixels as drawn shapes are.
fn rasters(n: usize, seed: u64) -> Vec<u8> {
    let mut r = agent_rng(seed);
    let levels = [80u8, 120, 170, 255];
    let mut out = vec![0u8; n * 15 * 64 * 64];
    for (i, v) in out.chunks_exact_mut(3).enumerate() {
        let channel = (i * 3 / (64 * 64)) % 15;
        let density = if channel == 0 {
            0.5
        } else {
            0.01 + 0.004 * channel as f64
        };
        if r.random_bool(density) {
            let level = if r.random_bool(0.7) {
                levels[r.random_range(0..levels.len())]
            } else {
                r.random_range(1..=255u8)
            };
            v.fill(level);
        }
    }
    out
}

#[test]
fn encoder_reads_the_rasters_nonzeros_with_the_dense_bits() {
    use agent_core::candle_nn::VarMap;
    use agent_core::nn::ParamBuilder;
    use agent_core::{EncoderConfig, StateEncoder};
    let on = kernels_run();
    let config = EncoderConfig {
        widths: vec![32, 64, 128, 256],
        measurement_inputs: vec![4, 5],
        ..EncoderConfig::default()
    };
    let varmap = VarMap::new();
    let encoder = StateEncoder::new(
        &ParamBuilder::new(&varmap, agent_rng(80), &Device::Cpu),
        &config,
    )
    .unwrap();
    let batch = 64;
    let bevs = rasters(batch, 81);
    let meas = normal(batch, 2, 82);
    let tokens = encoder.layout().batch_tensor(&bevs, &Device::Cpu).unwrap();
    // The nonzeros are the dense tokens' nonzeros, in the same rows and columns.
    let nonzeros = encoder
        .layout()
        .sparse_tokens(&bevs)
        .unwrap()
        .expect("a BEV-like batch is sparse");
    assert!(nonzeros.density() < 0.1, "{}", nonzeros.density());
    let dense: Vec<u32> = nonzeros.to_dense().iter().map(|v| v.to_bits()).collect();
    assert_eq!(dense, bits(&tokens));
    // The features and every parameter's gradient: forward_u8 (sparse where available)
    // against the dense token path.
    let up = normal(batch, config.feature, 83);
    let vars = varmap.all_vars();
    let run = |f: Tensor| {
        let grads = (&f * &up).unwrap().sum_all().unwrap().backward().unwrap();
        let mut all = vec![bits(&f)];
        all.extend(vars.iter().map(|v| bits(grads.get(v.as_tensor()).unwrap())));
        all
    };
    let via_nonzeros = run(encoder.forward_u8(&bevs, &meas).unwrap());
    let via_tokens = run(encoder.forward(&tokens, &meas).unwrap());
    assert_eq!(via_nonzeros.len(), via_tokens.len());
    for (i, (a, b)) in via_nonzeros.iter().zip(&via_tokens).enumerate() {
        assert!(
            a == b,
            "output {i} of {} differs (sparse kernels: {on})",
            via_tokens.len()
        );
    }
    // Random bytes are dense: the tokens path.
    let noise: Vec<u8> = {
        let mut r = agent_rng(84);
        (0..15 * 64 * 64)
            .map(|_| r.random_range(0..=255u8))
            .collect()
    };
    assert!(encoder.layout().sparse_tokens(&noise).unwrap().is_none());
}

/// `sparse_tokens` against `batch_tensor` on layouts that take the word scans (patch 4: rows
/// of one 64-pixel segment, of three 8-byte words, of a 64- and an 8-pixel segment; 15
/// channels, the most whose token count fits the count pass's byte) and on layouts that take
/// the byte-by-byte scan (patch 8; rows of 20 pixels; 16 channels, tokens of 256 values), with
/// every byte value (0x80 and 0x7F included: the nonzero-byte mask's edge cases), runs that
/// cross words, and one token of the first image lit in every value.
#[test]
fn raster_nonzeros_match_the_dense_tokens_on_every_layout() {
    use agent_core::encoder::PatchLayout;
    for (channels, size, patch, levels) in [
        (15, 64, 4, 3),
        (3, 24, 4, 1),
        (2, 72, 4, 1),
        (15, 24, 4, 1),
        (15, 64, 8, 2),
        (2, 20, 4, 0),
        (16, 32, 4, 1),
    ] {
        let layout = PatchLayout::new(channels, size, patch, levels).unwrap();
        let mut r = agent_rng(90 + size as u64);
        let len = channels * size * size;
        let mut bevs = vec![0u8; 3 * len];
        for (i, v) in bevs.iter_mut().enumerate() {
            // Every ninth byte counts 0, 1, 2, … (each value at least once), the others are
            // sparse values in runs of 1-5 pixels.
            *v = if i % 9 == 0 {
                (i / 9) as u8
            } else if r.random_bool(0.02) {
                [0x80, 0x7F, 0x01, 0xFF][r.random_range(0..4)]
            } else {
                0
            };
        }
        for i in (1..bevs.len()).step_by(7) {
            if bevs[i] != 0 && i % 9 != 0 {
                let run = r.random_range(1..6).min(bevs.len() - i);
                let v = bevs[i];
                for j in (i..i + run).filter(|j| j % 9 != 0) {
                    bevs[j] = v;
                }
            }
        }
        // The patch at the first image's top-left corner, every channel.
        for c in 0..channels {
            for y in 0..patch {
                bevs[c * size * size + y * size..][..patch].fill(0xFF);
            }
        }
        let tokens = layout.batch_tensor(&bevs, &Device::Cpu).unwrap();
        let nonzeros = layout
            .sparse_tokens(&bevs)
            .unwrap()
            .expect("sparse rasters");
        assert_eq!(
            nonzeros.rows(),
            3 * layout.tokens(),
            "{channels}x{size} patch {patch}"
        );
        let dense: Vec<u32> = nonzeros.to_dense().iter().map(|v| v.to_bits()).collect();
        assert!(
            dense == bits(&tokens),
            "{channels}x{size}x{size}, patch {patch}: the nonzeros differ from the tokens"
        );
    }
}
