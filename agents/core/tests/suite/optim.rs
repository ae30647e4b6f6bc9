//! Optimiser, clipping, Polyak, seeded init and checkpoint tests.

use agent_core::candle_core::{Device, Module, Tensor, Var};
use agent_core::candle_nn::{self, Optimizer, VarMap};
use agent_core::checkpoint::{load_config, load_parts, save_checkpoint};
use agent_core::optim::named_tensors;
use agent_core::*;

fn scalar_var(vm: &VarMap, name: &str, value: &[f32]) -> Var {
    let v = Var::from_tensor(&Tensor::new(value, &Device::Cpu).unwrap()).unwrap();
    vm.data().lock().unwrap().insert(name.into(), v.clone());
    v
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

#[test]
fn adam_two_steps_match_hand_computation_and_candle() {
    // loss = θ², θ₀ = 1, lr 0.1: step 1 θ = 1 − 0.1·ĝ/√ĝ² = 0.9;
    // step 2 g = 1.8, m = 0.36, v = 0.007236, m̂ = 1.894737, v̂ = 3.619810 → θ = 0.8004122.
    let vm = VarMap::new();
    let theta = scalar_var(&vm, "theta", &[1.0]);
    let mut adam = Adam::new(
        &vm,
        AdamConfig {
            lr: 0.1,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(adam.config().weight_decay, 0.0);
    let mut ours = vec![];
    for _ in 0..2 {
        let loss = theta.as_tensor().sqr().unwrap().sum_all().unwrap();
        adam.backward_step(&loss, None).unwrap();
        ours.push(values(theta.as_tensor())[0]);
    }
    // f32 arithmetic, as torch's: agreement to a few ulps of θ.
    assert!((ours[0] - 0.9).abs() < 2e-6, "{ours:?}");
    assert!((ours[1] - 0.800_412_2).abs() < 2e-6, "{ours:?}");

    // candle's AdamW with weight_decay 0.0 explicitly gives the same (its default, 0.01,
    // decays: `Adam` never takes it).
    let w = Var::new(&[1.0f32], &Device::Cpu).unwrap();
    let params = candle_nn::ParamsAdamW {
        lr: 0.1,
        weight_decay: 0.0,
        ..Default::default()
    };
    let mut opt = candle_nn::AdamW::new(vec![w.clone()], params).unwrap();
    for &expect in &ours {
        opt.backward_step(&w.as_tensor().sqr().unwrap().sum_all().unwrap())
            .unwrap();
        assert!((values(w.as_tensor())[0] - expect).abs() < 2e-6);
    }
}

#[test]
fn adam_moments_of_a_weight_without_gradient_decay_to_zero_not_to_subnormals() {
    // loss = a·θ₀ + 0·θ₁ once with a = 1, then 0 for 850 steps: m = 0.1·0.9ⁿ would be
    // subnormal from n ≈ 810 until it underflows near n ≈ 960; it is flushed to exactly 0.
    let vm = VarMap::new();
    let theta = scalar_var(&vm, "theta", &[1.0, 1.0]);
    let mut adam = Adam::new(&vm, AdamConfig::default()).unwrap();
    let weights = |a: f32| Tensor::new(&[a, 0.0], &Device::Cpu).unwrap();
    let step = |adam: &mut Adam, a: f32| {
        let loss = (theta.as_tensor() * weights(a)).unwrap().sum_all().unwrap();
        adam.backward_step(&loss, None).unwrap();
    };
    step(&mut adam, 1.0);
    let after_one = values(theta.as_tensor())[0];
    for _ in 0..850 {
        step(&mut adam, 0.0);
    }
    let state = named_tensors(adam.state());
    let m = values(&state["m.theta"]);
    let v = values(&state["v.theta"]);
    assert_eq!(m[0], 0.0, "first moment {:e}", m[0]);
    assert!(v[0] > 0.0 && v[0].is_normal(), "second moment {:e}", v[0]);
    assert!(m.iter().chain(&v).all(|x| *x == 0.0 || x.is_normal()));
    // The weight kept moving while m was normal, then stopped.
    assert!(values(theta.as_tensor())[0] < after_one);
}

#[test]
fn adam_state_is_checkpointable() {
    let vm = VarMap::new();
    let theta = scalar_var(&vm, "theta", &[1.0, -2.0]);
    let mut adam = Adam::new(&vm, AdamConfig::default()).unwrap();
    let loss = theta.as_tensor().sqr().unwrap().sum_all().unwrap();
    adam.backward_step(&loss, None).unwrap();
    let names: Vec<String> = named_tensors(adam.state()).into_keys().collect();
    assert_eq!(names, ["m.theta", "step", "v.theta"]);
    adam.sync_step_from_state().unwrap();
    assert_eq!(adam.steps(), 1);
}

#[test]
fn gradient_clipping_scales_to_max_norm_only_above_it() {
    let vm = VarMap::new();
    let a = scalar_var(&vm, "a", &[0.0, 0.0]);
    let b = scalar_var(&vm, "b", &[0.0]);
    // loss = 3a₀ + 4a₁ + 12b → gradient (3, 4, 12), global norm 13.
    let loss = || {
        let la = (a.as_tensor() * &Tensor::new(&[3f32, 4.0], &Device::Cpu).unwrap())
            .unwrap()
            .sum_all()
            .unwrap();
        (la + (b.as_tensor() * 12.0).unwrap().sum_all().unwrap()).unwrap()
    };
    let vars = [a.clone(), b.clone()];
    let mut grads = loss().backward().unwrap();
    let n = clip_grad_norm(&mut grads, vars.iter(), 1.0).unwrap();
    assert!((n - 13.0).abs() < 1e-5);
    assert!((grad_norm(&grads, vars.iter()).unwrap() - 1.0).abs() < 1e-6);
    let ga = values(grads.get(a.as_tensor()).unwrap());
    assert!((ga[0] - 3.0 / 13.0).abs() < 1e-6 && (ga[1] - 4.0 / 13.0).abs() < 1e-6);
    let mut grads = loss().backward().unwrap();
    clip_grad_norm(&mut grads, vars.iter(), 100.0).unwrap();
    assert_eq!(values(grads.get(a.as_tensor()).unwrap()), [3.0, 4.0]);
    assert_eq!(values(grads.get(b.as_tensor()).unwrap()), [12.0]);
}

#[test]
fn polyak_target_is_a_real_copy() {
    let online = VarMap::new();
    let w = scalar_var(&online, "w", &[1.0, 2.0]);
    let target = target_copy(&online).unwrap();
    // Changing the online weights does not touch the copy.
    w.set(&Tensor::new(&[5f32, 10.0], &Device::Cpu).unwrap())
        .unwrap();
    let tw = named_tensors(&target)["w"].clone();
    assert_eq!(values(&tw), [1.0, 2.0]);
    // θ′ ← τθ + (1 − τ)θ′ with τ = 0.1: (0.5 + 0.9, 1 + 1.8).
    polyak_update(&online, &target, 0.1).unwrap();
    let got = values(&named_tensors(&target)["w"]);
    assert!(
        (got[0] - 1.4).abs() < 1e-6 && (got[1] - 2.8).abs() < 1e-6,
        "{got:?}"
    );
    // …and it stays a separate copy afterwards.
    w.set(&Tensor::new(&[-7f32, -7.0], &Device::Cpu).unwrap())
        .unwrap();
    let again = values(&named_tensors(&target)["w"]);
    assert_eq!(got, again);
}

#[test]
fn polyak_in_place_has_the_bits_of_candles_composed_ops() {
    // Values of every magnitude, signed zeros and subnormals (the +0 of candle's affine maps
    // turns −0 into +0), over a length that is not a multiple of the vector width.
    let mut r = agent_rng(7);
    let mut draw = |n: usize| {
        let mut v = rng::normal_tensor(&mut r, n, &Device::Cpu)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for (i, x) in v.iter_mut().enumerate() {
            *x *= [1.0, 1e-30, 1e30, 1e-41][i % 4];
        }
        v[..4].copy_from_slice(&[-0.0, 0.0, -0.0, f32::MIN_POSITIVE / 3.0]);
        v
    };
    let n = 1003;
    let (a, b) = (draw(n), draw(n));
    for tau in [5e-3, 0.1, 1.0 / 3.0] {
        let online = VarMap::new();
        scalar_var(&online, "w", &a);
        let target = VarMap::new();
        scalar_var(&target, "w", &b);
        polyak_update(&online, &target, tau).unwrap();
        let (ta, tb) = (
            Tensor::new(a.as_slice(), &Device::Cpu).unwrap(),
            Tensor::new(b.as_slice(), &Device::Cpu).unwrap(),
        );
        let composed = ((ta * tau).unwrap() + (tb * (1.0 - tau)).unwrap()).unwrap();
        let bits = |v: Vec<f32>| v.into_iter().map(f32::to_bits).collect::<Vec<_>>();
        assert_eq!(
            bits(values(&named_tensors(&target)["w"])),
            bits(values(&composed)),
            "tau {tau}"
        );
    }
}

#[test]
fn vectorised_loops_keep_the_bits_of_the_plain_loop() {
    // Adam's update expression on values of every magnitude: the loop compiled for AVX2
    // (where the CPU has it) gives the baseline loop's bits.
    let mut r = agent_rng(9);
    let m = rng::normal_tensor(&mut r, 4099, &Device::Cpu)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let v: Vec<f32> = m
        .iter()
        .enumerate()
        .map(|(i, x)| x * x * [1.0, 1e-20, 1e20][i % 3])
        .collect();
    let run = |out: &mut Vec<f32>| {
        for ((o, &mi), &vi) in out.iter_mut().zip(&m).zip(&v) {
            *o -= 1e-4 * ((mi / 0.19) / ((vi / 0.0199).sqrt() + 1e-8));
        }
    };
    let mut plain = vec![0.5f32; m.len()];
    run(&mut plain);
    let mut wide = vec![0.5f32; m.len()];
    agent_core::numerics::vectorised(|| run(&mut wide));
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&plain), bits(&wide));
}

fn small_encoder() -> EncoderConfig {
    EncoderConfig {
        size: 32,
        patch: 4,
        widths: vec![8, 16, 16],
        image_feature: 32,
        measurement_dim: 3,
        measurement_hidden: 8,
        feature: 32,
        ..Default::default()
    }
}

fn build(seed: u64) -> (VarMap, StateEncoder, Mlp) {
    let vm = VarMap::new();
    let pb = ParamBuilder::new(&vm, agent_rng(seed), &Device::Cpu);
    let enc = StateEncoder::new(&pb.pp("encoder"), &small_encoder()).unwrap();
    let head = Mlp::new(&pb.pp("head"), 32, &[16], 2, Activation::Relu).unwrap();
    (vm, enc, head)
}

#[test]
fn seeded_init_is_reproducible() {
    let d1 = weight_digest(&build(1).0).unwrap();
    let d1b = weight_digest(&build(1).0).unwrap();
    let d2 = weight_digest(&build(2).0).unwrap();
    assert_eq!(d1, d1b);
    assert_ne!(d1, d2);
    // The values follow the documented init: U(±1/√in).
    let t = named_tensors(&build(1).0);
    let stem = values(&t["encoder.stem.weight"]);
    let bound = 1.0 / ((15 * 16) as f32).sqrt();
    assert!(stem.iter().all(|x| x.abs() <= bound));
    assert!(stem.iter().any(|x| x.abs() > 0.5 * bound));
}

#[test]
fn checkpoint_round_trip() {
    let dir = std::env::temp_dir().join(format!("agent-core-ckpt-{}", std::process::id()));
    let (vm, ..) = build(1);
    let cfg = small_encoder();
    save_checkpoint(&dir, &cfg, &[("model", &vm)]).unwrap();
    let loaded: EncoderConfig = load_config(&dir).unwrap();
    assert_eq!(loaded, cfg);
    let (mut other, enc, head) = build(2);
    assert_ne!(weight_digest(&other).unwrap(), weight_digest(&vm).unwrap());
    load_parts(&dir, &mut [("model", &mut other)]).unwrap();
    let (a, b) = (named_tensors(&vm), named_tensors(&other));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (k, t) in &a {
        assert_eq!(values(t), values(&b[k]), "{k}");
    }
    // The layers built before loading see the loaded weights (loading writes in place).
    let (_, enc1, head1) = build(1);
    let bev = vec![255u8; 15 * 32 * 32];
    let m = Tensor::zeros((1, 3), agent_core::candle_core::DType::F32, &Device::Cpu).unwrap();
    let out =
        |e: &StateEncoder, h: &Mlp| values(&h.forward(&e.forward_u8(&bev, &m).unwrap()).unwrap());
    assert_eq!(out(&enc, &head), out(&enc1, &head1));
    // A checkpoint of another architecture is refused.
    let vm3 = VarMap::new();
    let pb = ParamBuilder::new(&vm3, agent_rng(0), &Device::Cpu);
    Linear::new(&pb.pp("not_there"), 3, 3).unwrap();
    let mut vm3 = vm3;
    assert!(load_parts(&dir, &mut [("model", &mut vm3)]).is_err());
    std::fs::remove_dir_all(&dir).ok();
}
