//! Layer tests: GRUs, the patch layout, the encoder, and a tiny regression through it.

use agent_core::candle_core::{DType, Device, Module, Tensor};
use agent_core::candle_nn::{self, rnn::RNN, VarMap};
use agent_core::*;

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

fn builder(seed: u64) -> (VarMap, ParamBuilder) {
    let vm = VarMap::new();
    let pb = ParamBuilder::new(&vm, agent_rng(seed), &Device::Cpu);
    (vm, pb)
}

#[test]
fn gru_matches_candles_gru_on_the_same_weights() {
    let (_vm, pb) = builder(1);
    let gru = Gru::new(&pb.pp("g"), 5, 7).unwrap();
    let theirs = candle_nn::rnn::gru(5, 7, Default::default(), pb.pp("g").candle_vb()).unwrap();
    let x = rng::normal_tensor(&mut agent_rng(2), (3, 4, 5), &Device::Cpu).unwrap();
    let ours = gru.seq(&x, None).unwrap();
    assert_eq!(ours.dims(), &[3, 4, 7]);
    let states = theirs.seq(&x).unwrap();
    let theirs =
        Tensor::stack(&states.iter().map(|s| s.h().clone()).collect::<Vec<_>>(), 1).unwrap();
    for (a, b) in values(&ours).iter().zip(values(&theirs)) {
        assert!((a - b).abs() < 1e-5, "{a} vs {b}");
    }
}

#[test]
fn bidirectional_and_stacked_gru_shapes_and_directions() {
    let (_vm, pb) = builder(1);
    let (b, t, f, h) = (2, 6, 3, 4);
    let bi = BiGru::new(&pb.pp("bi"), f, h).unwrap();
    let x = rng::normal_tensor(&mut agent_rng(3), (b, t, f), &Device::Cpu).unwrap();
    let y = bi.seq(&x).unwrap();
    assert_eq!(y.dims(), &[b, t, 2 * h]);
    assert_eq!(bi.summary(&x).unwrap().dims(), &[b, 2 * h]);
    // Changing the last input changes the backward half at t = 0 but not the forward half.
    let mut xv = values(&x);
    let last = (t - 1) * f; // batch 0, step t−1
    xv[last] += 1.0;
    let x2 = Tensor::from_vec(xv, (b, t, f), &Device::Cpu).unwrap();
    let y2 = bi.seq(&x2).unwrap();
    let at0 = |y: &Tensor| values(&y.narrow(0, 0, 1).unwrap().narrow(1, 0, 1).unwrap());
    let (a, c) = (at0(&y), at0(&y2));
    assert_eq!(
        a[..h],
        c[..h],
        "forward half at t=0 must not see the future"
    );
    assert_ne!(
        a[h..],
        c[h..],
        "backward half at t=0 reads the whole sequence"
    );

    let stacked = StackedGru::new(&pb.pp("sb"), f, h, 2, true).unwrap();
    assert_eq!(stacked.seq(&x).unwrap().dims(), &[b, t, 2 * h]);
    let uni = StackedGru::new(&pb.pp("su"), f, h, 3, false).unwrap();
    assert_eq!(uni.seq(&x).unwrap().dims(), &[b, t, h]);
}

/// A GRU written out in f64 from the weights in `vm` under `prefix` (PyTorch's equations, as
/// the `Gru` docs give them), over one sequence `xs` (T × in); every hidden state.
fn reference_gru(vm: &VarMap, prefix: &str, xs: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let data = vm.data().lock().unwrap();
    let get = |name: &str| -> Vec<f64> {
        let v = data
            .get(&format!("{prefix}.{name}"))
            .unwrap_or_else(|| panic!("no {prefix}.{name}"));
        values(v.as_tensor()).into_iter().map(f64::from).collect()
    };
    let (w_ih, w_hh, b_ih, b_hh) = (
        get("weight_ih_l0"),
        get("weight_hh_l0"),
        get("bias_ih_l0"),
        get("bias_hh_l0"),
    );
    let h = b_ih.len() / 3;
    let f = w_ih.len() / (3 * h);
    let sigmoid = |x: f64| 1.0 / (1.0 + (-x).exp());
    let mut state = vec![0.0; h];
    let mut out = Vec::new();
    for x in xs {
        assert_eq!(x.len(), f);
        let gi = |row: usize| b_ih[row] + (0..f).map(|k| w_ih[row * f + k] * x[k]).sum::<f64>();
        let gh = |row: usize, s: &[f64]| {
            b_hh[row] + (0..h).map(|k| w_hh[row * h + k] * s[k]).sum::<f64>()
        };
        let next: Vec<f64> = (0..h)
            .map(|j| {
                let r = sigmoid(gi(j) + gh(j, &state));
                let z = sigmoid(gi(h + j) + gh(h + j, &state));
                let n = (gi(2 * h + j) + r * gh(2 * h + j, &state)).tanh();
                (1.0 - z) * n + z * state[j]
            })
            .collect();
        state = next;
        out.push(state.clone());
    }
    out
}

/// Sequence `b` of a (B, T, D) tensor as T rows of D values.
fn rows(t: &Tensor, b: usize) -> Vec<Vec<f64>> {
    let (_, steps, d) = t.dims3().unwrap();
    let v = values(&t.narrow(0, b, 1).unwrap());
    (0..steps)
        .map(|s| v[s * d..(s + 1) * d].iter().map(|&x| x as f64).collect())
        .collect()
}

fn assert_rows_close(ours: &[Vec<f64>], want: &[Vec<f64>], what: &str) {
    assert_eq!(ours.len(), want.len(), "{what}: steps");
    for (t, (a, b)) in ours.iter().zip(want).enumerate() {
        assert_eq!(a.len(), b.len(), "{what}: width at step {t}");
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-5, "{what} step {t}: {x} vs {y}");
        }
    }
}

/// The bidirectional and stacked GRUs against the f64 reference: the backward half is the
/// reference GRU over the reversed sequence, reversed back; a stacked layer reads the layer
/// below's outputs; summaries are the two last states.
#[test]
fn bidirectional_and_stacked_grus_equal_a_hand_written_gru() {
    let (vm, pb) = builder(7);
    let (b, t, f, h) = (2, 5, 3, 4);
    let x = rng::normal_tensor(&mut agent_rng(8), (b, t, f), &Device::Cpu).unwrap();
    let concat = |a: &[Vec<f64>], c: &[Vec<f64>]| -> Vec<Vec<f64>> {
        a.iter()
            .zip(c)
            .map(|(a, c)| a.iter().chain(c).copied().collect())
            .collect()
    };
    let bi_ref = |prefix: &str, xs: &[Vec<f64>]| -> Vec<Vec<f64>> {
        let fwd = reference_gru(&vm, &format!("{prefix}.fwd"), xs);
        let rev: Vec<Vec<f64>> = xs.iter().rev().cloned().collect();
        let mut bwd = reference_gru(&vm, &format!("{prefix}.bwd"), &rev);
        bwd.reverse();
        concat(&fwd, &bwd)
    };

    let bi = BiGru::new(&pb.pp("bi"), f, h).unwrap();
    let y = bi.seq(&x).unwrap();
    let summary = bi.summary(&x).unwrap();
    for seq in 0..b {
        let xs = rows(&x, seq);
        let want = bi_ref("bi", &xs);
        assert_rows_close(&rows(&y, seq), &want, "BiGru::seq");
        // Summary: the forward half's last state and the backward half's state at t = 0.
        let s = values(&summary.narrow(0, seq, 1).unwrap());
        let expect: Vec<f64> = want[t - 1][..h]
            .iter()
            .chain(&want[0][h..])
            .copied()
            .collect();
        assert_rows_close(
            &[s.iter().map(|&v| v as f64).collect()],
            &[expect],
            "BiGru::summary",
        );
    }

    let stacked = StackedGru::new(&pb.pp("sb"), f, h, 2, true).unwrap();
    let uni = StackedGru::new(&pb.pp("su"), f, h, 2, false).unwrap();
    let (ys, yu) = (stacked.seq(&x).unwrap(), uni.seq(&x).unwrap());
    for seq in 0..b {
        let xs = rows(&x, seq);
        let l0 = bi_ref("sb.layer0", &xs);
        assert_rows_close(&rows(&ys, seq), &bi_ref("sb.layer1", &l0), "stacked BiGru");
        let u0 = reference_gru(&vm, "su.layer0", &xs);
        assert_rows_close(
            &rows(&yu, seq),
            &reference_gru(&vm, "su.layer1", &u0),
            "stacked Gru",
        );
    }
}

#[test]
fn gaussian_heads() {
    let (_vm, pb) = builder(1);
    let x = rng::normal_tensor(&mut agent_rng(4), (5, 8), &Device::Cpu).unwrap();
    let head = GaussianHead::new(&pb.pp("g"), 8, &[16], 2, false).unwrap();
    let (mean, log_std) = head.forward(&x).unwrap();
    assert_eq!(mean.dims(), &[5, 2]);
    assert_eq!(values(&log_std), vec![0.0; 10]); // free log σ starts at 0
    let th = TanhGaussianHead::new(&pb.pp("t"), 8, &[16], 2).unwrap();
    let eps = rng::normal_tensor(&mut agent_rng(5), (5, 2), &Device::Cpu).unwrap();
    let (a, lp) = th.sample(&x, &eps).unwrap();
    assert!(values(&a).iter().all(|v| v.abs() <= 1.0));
    assert_eq!(lp.dims(), &[5]);
    // The sample's log-prob agrees with scoring the same action (away from ±1).
    let again = th.log_prob(&x, &a).unwrap();
    for (p, q) in values(&lp).iter().zip(values(&again)) {
        assert!((p - q).abs() < 2e-2 * p.abs().max(1.0), "{p} vs {q}");
    }
}

#[test]
fn patch_layout_is_a_hierarchical_z_order() {
    let (c, s, p) = (2, 16, 2);
    let layout = PatchLayout::new(c, s, p, 2).unwrap(); // 8×8 tokens, 2 merges → G = 2
    assert_eq!(
        (layout.tokens(), layout.token_dim(), layout.grid()),
        (64, 8, 2)
    );
    // Raster value = its own pixel position (mod 256) so we can read where each token came from.
    let bev: Vec<u8> = (0..c * s * s).map(|i| (i % 256) as u8).collect();
    let mut out = vec![0f32; bev.len()];
    layout.write_image(&bev, &mut out);
    // Every pixel is used exactly once.
    let mut seen: Vec<u32> = out.iter().map(|v| (v * 255.0).round() as u32).collect();
    seen.sort();
    let mut expect: Vec<u32> = bev.iter().map(|&v| v as u32).collect();
    expect.sort();
    assert_eq!(seen, expect);
    // Token (ty, tx) → first value (c 0, py 0, px 0) = pixel (p·ty, p·tx).
    let first = |r: usize| (out[r * 8] * 255.0).round() as usize;
    let pos = |ty: usize, tx: usize| (ty * p * s + tx * p) % 256;
    // Rows 0..4 are the 2×2 block at the origin, in (dy, dx) order; rows 4..8 the next block.
    assert_eq!(
        [first(0), first(1), first(2), first(3)],
        [pos(0, 0), pos(0, 1), pos(1, 0), pos(1, 1)]
    );
    assert_eq!(first(4), pos(0, 2));
    assert_eq!(first(8), pos(2, 0));
    // Row 16 starts the second cell of the final 2×2 grid: tokens (0, 4).
    assert_eq!(first(16), pos(0, 4));
    // Sizes that do not divide are refused.
    assert!(PatchLayout::new(15, 60, 4, 3).is_err());
}

#[test]
fn encoder_shapes_and_192px() {
    let (_vm, pb) = builder(1);
    let enc = StateEncoder::new(&pb, &EncoderConfig::default()).unwrap();
    let bev = vec![0u8; 2 * 15 * 64 * 64];
    let m = Tensor::zeros((2, 6), DType::F32, &Device::Cpu).unwrap();
    assert_eq!(enc.forward_u8(&bev, &m).unwrap().dims(), &[2, 256]);
    let cfg192 = EncoderConfig {
        size: 192,
        ..Default::default()
    };
    let layout = PatchLayout::for_config(&cfg192).unwrap();
    assert_eq!((layout.tokens(), layout.grid()), (48 * 48, 6));
}

#[test]
fn tiny_regression_through_the_encoder_learns() {
    // Target: the fraction of lit pixels of channel 0 in the left and right halves (×2 − 1).
    let cfg = EncoderConfig {
        size: 32,
        widths: vec![16, 32, 32],
        image_feature: 64,
        measurement_dim: 2,
        measurement_hidden: 16,
        feature: 64,
        ..Default::default()
    };
    let (vm, pb) = builder(7);
    let enc = StateEncoder::new(&pb.pp("enc"), &cfg).unwrap();
    let head = Linear::new(&pb.pp("head"), 64, 2).unwrap();
    let mut adam = Adam::new(
        &vm,
        AdamConfig {
            lr: 1e-3,
            ..Default::default()
        },
    )
    .unwrap();
    let mut r = agent_rng(8);
    let n = 32;
    let len = 15 * 32 * 32;
    let batch = |r: &mut AgentRng| {
        use rand::Rng;
        let mut bev = vec![0u8; n * len];
        let mut y = vec![0f32; n * 2];
        for i in 0..n {
            let (pl, pr) = (r.random::<f32>(), r.random::<f32>());
            let (mut cl, mut cr) = (0, 0);
            for row in 0..32 {
                for col in 0..32 {
                    let on = r.random::<f32>() < if col < 16 { pl } else { pr };
                    if on {
                        bev[i * len + row * 32 + col] = 255;
                        if col < 16 {
                            cl += 1
                        } else {
                            cr += 1
                        }
                    }
                }
            }
            y[2 * i] = cl as f32 / 512.0 * 2.0 - 1.0;
            y[2 * i + 1] = cr as f32 / 512.0 * 2.0 - 1.0;
        }
        (bev, Tensor::from_vec(y, (n, 2), &Device::Cpu).unwrap())
    };
    let m = rng::normal_tensor(&mut r, (n, 2), &Device::Cpu).unwrap();
    let (eval_bev, eval_y) = batch(&mut agent_rng(99));
    let eval = |e: &StateEncoder, h: &Linear| {
        let p = h.forward(&e.forward_u8(&eval_bev, &m).unwrap()).unwrap();
        dist::mse(&p, &eval_y).unwrap().to_scalar::<f32>().unwrap()
    };
    let before = eval(&enc, &head);
    for _ in 0..150 {
        let (bev, y) = batch(&mut r);
        let loss = dist::mse(
            &head.forward(&enc.forward_u8(&bev, &m).unwrap()).unwrap(),
            &y,
        )
        .unwrap();
        adam.backward_step(&loss, Some(10.0)).unwrap();
    }
    let after = eval(&enc, &head);
    assert!(
        after < 0.2 * before && after < 0.05,
        "held-out loss {before} → {after}"
    );
}

#[test]
fn fused_dense_relu_matches_composed_ops() {
    // Values and all three gradients of relu(x·W + b) against candle's own ops.
    let d = &Device::Cpu;
    let mut r = agent_rng(21);
    let x =
        agent_core::candle_core::Var::from_tensor(&rng::normal_tensor(&mut r, (37, 9), d).unwrap())
            .unwrap();
    let w =
        agent_core::candle_core::Var::from_tensor(&rng::normal_tensor(&mut r, (9, 5), d).unwrap())
            .unwrap();
    let b = agent_core::candle_core::Var::from_tensor(&rng::normal_tensor(&mut r, 5, d).unwrap())
        .unwrap();
    let up = rng::normal_tensor(&mut r, (37, 5), d).unwrap();
    let fused = fused::dense_relu(x.as_tensor(), w.as_tensor(), b.as_tensor(), true).unwrap();
    let plain = x
        .as_tensor()
        .matmul(w.as_tensor())
        .unwrap()
        .broadcast_add(b.as_tensor())
        .unwrap()
        .relu()
        .unwrap();
    let close = |a: &Tensor, c: &Tensor| {
        for (p, q) in values(a).iter().zip(values(c)) {
            assert!((p - q).abs() < 1e-5, "{p} vs {q}");
        }
    };
    close(&fused, &plain);
    let gf = (&fused * &up)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let gp = (&plain * &up)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    for v in [&x, &w, &b] {
        close(
            gf.get(v.as_tensor()).unwrap(),
            gp.get(v.as_tensor()).unwrap(),
        );
    }
    // Without input_grad, x gets no gradient.
    let nf = fused::dense_relu(x.as_tensor(), w.as_tensor(), b.as_tensor(), false).unwrap();
    let g = nf.sum_all().unwrap().backward().unwrap();
    assert!(g.get(x.as_tensor()).is_none());
    assert!(g.get(w.as_tensor()).is_some());
}

#[test]
fn mlp_forward_repeated_equals_the_concat() {
    let (_vm, pb) = builder(11);
    let mlp = Mlp::new(&pb.pp("q"), 5 + 2, &[8, 8], 1, Activation::Relu).unwrap();
    let mut r = agent_core::agent_rng(3);
    let dev = Device::Cpu;
    let s = agent_core::rng::normal_tensor(&mut r, (3, 5), &dev).unwrap();
    let a = agent_core::rng::normal_tensor(&mut r, (3 * 4, 2), &dev).unwrap();
    let rep = s
        .unsqueeze(1)
        .unwrap()
        .broadcast_as((3, 4, 5))
        .unwrap()
        .contiguous()
        .unwrap()
        .reshape((12, 5))
        .unwrap();
    let want = values(&mlp.forward(&Tensor::cat(&[&rep, &a], 1).unwrap()).unwrap());
    let got = values(&mlp.forward_repeated(&s, &a, 4).unwrap());
    for (g, w) in got.iter().zip(&want) {
        assert!((g - w).abs() < 1e-5, "{got:?} vs {want:?}");
    }
}
