//! `agent_core::lean`: the dense layer, bias add, grouped add and ReLU give candle's composed ops' bits,
//! values and gradients alike; `agent_core::alloc` applies its settings.

use agent_core::candle_core::{Device, Tensor, Var};

use crate::bits;
use agent_core::{agent_rng, lean, rng};

/// A (rows, cols) variable of normal values with exact zeros, negative zeros and repeated
/// values mixed in (the cases where a reordered sum or another mask would differ).
fn awkward(rows: usize, cols: usize, seed: u64) -> Var {
    let mut r = agent_rng(seed);
    let mut v = rng::normal_tensor(&mut r, (rows, cols), &Device::Cpu)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    for (i, x) in v.iter_mut().enumerate() {
        match i % 7 {
            0 => *x = 0.0,
            3 => *x = -0.0,
            5 => *x *= 1e7,
            _ => {}
        }
    }
    Var::from_tensor(&Tensor::from_vec(v, (rows, cols), &Device::Cpu).unwrap()).unwrap()
}

/// The bits of `f`'s output and of the gradients of Σ out·up with respect to `vars`.
fn forward_and_grads(f: &dyn Fn() -> Tensor, vars: &[&Var], up: &Tensor) -> Vec<Vec<u32>> {
    let out = f();
    let grads = (&out * up).unwrap().sum_all().unwrap().backward().unwrap();
    let mut all = vec![bits(&out)];
    for v in vars {
        all.push(bits(grads.get(v.as_tensor()).expect("a gradient")));
    }
    all
}

#[test]
fn bias_add_and_relu_give_candles_bits() {
    // 1,500 rows: longer than any block a vectorised sum might use, so a reordering shows.
    let x = awkward(1500, 19, 1);
    let b = Var::from_tensor(&awkward(1, 19, 2).as_tensor().squeeze(0).unwrap()).unwrap();
    let up = awkward(1500, 19, 3).as_tensor().clone();
    let ours = forward_and_grads(
        &|| lean::relu(&lean::add_bias(x.as_tensor(), b.as_tensor()).unwrap()).unwrap(),
        &[&x, &b],
        &up,
    );
    let candle = forward_and_grads(
        &|| {
            x.as_tensor()
                .broadcast_add(b.as_tensor())
                .unwrap()
                .relu()
                .unwrap()
        },
        &[&x, &b],
        &up,
    );
    assert_eq!(ours, candle);
    // The ReLU's mask lets the gradient through at an exact zero input, as candle's (x ≥ 0).
    let z =
        Var::from_tensor(&Tensor::new(&[0f32, -0.0, -1.0, 2.0], &Device::Cpu).unwrap()).unwrap();
    let g = lean::relu(z.as_tensor())
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    assert_eq!(
        g.get(z.as_tensor()).unwrap().to_vec1::<f32>().unwrap(),
        vec![1.0, 1.0, 0.0, 1.0]
    );
}

#[test]
fn dense_layer_gives_candles_bits() {
    // Widths past gemm's register tiles and a depth past one reduction block would show
    // another order of summation; the input as a variable and as data (no gradient).
    let x = awkward(300, 1100, 7);
    let w = awkward(1100, 37, 8);
    let b = Var::from_tensor(&awkward(1, 37, 9).as_tensor().squeeze(0).unwrap()).unwrap();
    let up = awkward(300, 37, 10).as_tensor().clone();
    let ours = forward_and_grads(
        &|| lean::dense(x.as_tensor(), w.as_tensor(), b.as_tensor()).unwrap(),
        &[&x, &w, &b],
        &up,
    );
    let candle = forward_and_grads(
        &|| {
            x.as_tensor()
                .matmul(w.as_tensor())
                .unwrap()
                .broadcast_add(b.as_tensor())
                .unwrap()
        },
        &[&x, &w, &b],
        &up,
    );
    assert_eq!(ours, candle);
    // With x as data the weights' gradients are the same and x gets none.
    let data = x.as_tensor().detach();
    let out = lean::dense(&data, w.as_tensor(), b.as_tensor()).unwrap();
    let g = (&out * &up).unwrap().sum_all().unwrap().backward().unwrap();
    assert!(g.get(&data).is_none());
    assert_eq!(bits(g.get(w.as_tensor()).unwrap()), candle[2]);
    assert_eq!(bits(g.get(b.as_tensor()).unwrap()), candle[3]);
}

#[test]
fn grouped_add_gives_candles_bits() {
    let (g, k, h) = (40, 31, 13);
    let x = awkward(g * k, h, 4);
    let y = awkward(g, h, 5);
    let up = awkward(g * k, h, 6).as_tensor().clone();
    let ours = forward_and_grads(
        &|| lean::add_grouped(x.as_tensor(), y.as_tensor(), k).unwrap(),
        &[&x, &y],
        &up,
    );
    let candle = forward_and_grads(
        &|| {
            x.as_tensor()
                .reshape((g, k, h))
                .unwrap()
                .broadcast_add(&y.as_tensor().unsqueeze(1).unwrap())
                .unwrap()
                .reshape((g * k, h))
                .unwrap()
        },
        &[&x, &y],
        &up,
    );
    assert_eq!(ours, candle);
    // Shapes that do not group are an error, not a wrong answer.
    assert!(lean::add_grouped(x.as_tensor(), y.as_tensor(), k + 1).is_err());
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
#[test]
fn the_allocator_settings_apply() {
    // glibc refuses an mmap threshold above its ceiling: the constant must stay within it.
    assert!(agent_core::alloc::keep_freed_memory());
}
