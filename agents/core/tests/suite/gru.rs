//! The fused GRU (`agent_core::gru`): values against hand-computed and f64 cells, gradients
//! against f64 finite differences and against the composed candle ops, thread-count
//! independence, and `Gru::step` against `Gru::seq`.

use agent_core::candle_core::{DType, Device, Tensor, Var};
use agent_core::candle_nn::VarMap;
use agent_core::*;

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

fn builder(seed: u64) -> (VarMap, ParamBuilder) {
    let vm = VarMap::new();
    let pb = ParamBuilder::new(&vm, agent_rng(seed), &Device::Cpu);
    (vm, pb)
}

/// The GRU's four variables under `prefix`, in the order w_ih, w_hh, b_ih, b_hh.
fn gru_vars(vm: &VarMap, prefix: &str) -> [Var; 4] {
    let data = vm.data().lock().unwrap();
    ["weight_ih_l0", "weight_hh_l0", "bias_ih_l0", "bias_hh_l0"]
        .map(|n| data.get(&format!("{prefix}.{n}")).unwrap().clone())
}

fn f64s(t: &Tensor) -> Vec<f64> {
    values(t).into_iter().map(f64::from).collect()
}

/// PyTorch's GRU equations in f64: all hidden states (B, T, H), flat, of `x` (B, T, in) from
/// `h0` (B, H).
#[allow(clippy::too_many_arguments)]
fn reference(
    [w_ih, w_hh, b_ih, b_hh]: [&[f64]; 4],
    x: &[f64],
    h0: &[f64],
    (b, t, f, h): (usize, usize, usize, usize),
) -> Vec<f64> {
    let sigmoid = |v: f64| 1.0 / (1.0 + (-v).exp());
    let mut out = vec![0.0; b * t * h];
    for bi in 0..b {
        let mut state = h0[bi * h..][..h].to_vec();
        for s in 0..t {
            let xs = &x[(bi * t + s) * f..][..f];
            let gi =
                |row: usize| b_ih[row] + (0..f).map(|k| w_ih[row * f + k] * xs[k]).sum::<f64>();
            let gh = |row: usize, st: &[f64]| {
                b_hh[row] + (0..h).map(|k| w_hh[row * h + k] * st[k]).sum::<f64>()
            };
            let next: Vec<f64> = (0..h)
                .map(|j| {
                    let r = sigmoid(gi(j) + gh(j, &state));
                    let z = sigmoid(gi(h + j) + gh(h + j, &state));
                    let n = (gi(2 * h + j) + r * gh(2 * h + j, &state)).tanh();
                    (1.0 - z) * n + z * state[j]
                })
                .collect();
            out[(bi * t + s) * h..][..h].copy_from_slice(&next);
            state = next;
        }
    }
    out
}

#[test]
fn fused_gru_equals_a_hand_computed_cell() {
    // H = 1, in = 1, every weight zero but W_in = 1: r = z = σ(0) = ½, n = tanh(x) and
    // h′ = ½·tanh(x) + ½·h. From h0 = 0 with x = 1, 1, −2:
    // h1 = ½·tanh 1, h2 = ½·tanh 1 + ½·h1, h3 = ½·tanh(−2) + ½·h2.
    let (vm, pb) = builder(1);
    let gru = Gru::new(&pb.pp("g"), 1, 1).unwrap();
    let d = &Device::Cpu;
    let [w_ih, w_hh, b_ih, b_hh] = gru_vars(&vm, "g");
    w_ih.set(&Tensor::new(&[[0f32], [0.0], [1.0]], d).unwrap())
        .unwrap();
    w_hh.set(&Tensor::zeros((3, 1), DType::F32, d).unwrap())
        .unwrap();
    b_ih.set(&Tensor::zeros(3, DType::F32, d).unwrap()).unwrap();
    b_hh.set(&Tensor::zeros(3, DType::F32, d).unwrap()).unwrap();
    let x = Tensor::new(&[[[1f32], [1.0], [-2.0]]], d).unwrap();
    let got = values(&gru.seq(&x, None).unwrap());
    let t1 = 1f64.tanh();
    let h1 = 0.5 * t1;
    let h2 = 0.5 * t1 + 0.5 * h1;
    let h3 = 0.5 * (-2f64).tanh() + 0.5 * h2;
    for (g, w) in got.iter().zip([h1, h2, h3]) {
        assert!((*g as f64 - w).abs() < 1e-6, "{got:?} vs {h1} {h2} {h3}");
    }
    // A recurrent weight: W_hz = 2 (z = σ(2h)), W_hn = −1 with b_hn = 0.5.
    w_hh.set(&Tensor::new(&[[0f32], [2.0], [-1.0]], d).unwrap())
        .unwrap();
    b_hh.set(&Tensor::new(&[0f32, 0.0, 0.5], d).unwrap())
        .unwrap();
    let h0 = Tensor::new(&[[0.3f32]], d).unwrap();
    let got = values(&gru.seq(&x, Some(&h0)).unwrap());
    let sig = |v: f64| 1.0 / (1.0 + (-v).exp());
    let mut h = 0.3f64;
    for (s, xv) in [1.0f64, 1.0, -2.0].iter().enumerate() {
        let r = 0.5;
        let z = sig(2.0 * h);
        let n = (xv + r * (-h + 0.5)).tanh();
        h = (1.0 - z) * n + z * h;
        assert!(
            (got[s] as f64 - h).abs() < 1e-6,
            "step {s}: {} vs {h}",
            got[s]
        );
    }
}

/// A random GRU problem: the GRU, its variables, x (B, T, in) and h0 (B, H) as variables, and
/// the weights u of the loss L = Σ u ⊙ h.
struct Problem {
    vm: VarMap,
    gru: Gru,
    x: Var,
    h0: Var,
    u: Tensor,
    dims: (usize, usize, usize, usize),
}

fn problem(seed: u64, dims: (usize, usize, usize, usize)) -> Problem {
    let (b, t, f, h) = dims;
    let (vm, pb) = builder(seed);
    let gru = Gru::new(&pb.pp("g"), f, h).unwrap();
    let mut r = agent_rng(seed ^ 0x9e37);
    let d = &Device::Cpu;
    let x = Var::from_tensor(&rng::normal_tensor(&mut r, (b, t, f), d).unwrap()).unwrap();
    let h0 =
        Var::from_tensor(&(rng::normal_tensor(&mut r, (b, h), d).unwrap() * 0.5).unwrap()).unwrap();
    let u = rng::normal_tensor(&mut r, (b, t, h), d).unwrap();
    Problem {
        vm,
        gru,
        x,
        h0,
        u,
        dims,
    }
}

impl Problem {
    /// The six gradients (x, W_ih, W_hh, b_ih, b_hh, h0) of L with the fused or composed GRU.
    fn grads(&self, fused: bool) -> (Tensor, Vec<Tensor>) {
        let y = if fused {
            self.gru.seq(self.x.as_tensor(), Some(self.h0.as_tensor()))
        } else {
            self.gru
                .seq_composed(self.x.as_tensor(), Some(self.h0.as_tensor()))
        }
        .unwrap();
        let g = (&y * &self.u)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let [w_ih, w_hh, b_ih, b_hh] = gru_vars(&self.vm, "g");
        let grads = [&self.x, &w_ih, &w_hh, &b_ih, &b_hh, &self.h0]
            .iter()
            .map(|v| g.get(v.as_tensor()).expect("a gradient").clone())
            .collect();
        (y, grads)
    }
}

const NAMES: [&str; 6] = ["x", "W_ih", "W_hh", "b_ih", "b_hh", "h0"];

/// Every gradient of the fused op against central finite differences of the f64 reference
/// (ε = 1e-6, exact to ~1e-9): the f32 analytic gradient may differ by f32 rounding only,
/// |fused − fd| ≤ 1e-4·(1 + |fd|).
#[test]
fn fused_gru_gradients_equal_finite_differences_of_the_f64_cell() {
    let p = problem(3, (2, 4, 3, 5));
    let (b, t, f, h) = p.dims;
    let (y, grads) = p.grads(true);
    let [w_ih, w_hh, b_ih, b_hh] = gru_vars(&p.vm, "g");
    let mut params: Vec<Vec<f64>> = [&p.x, &w_ih, &w_hh, &b_ih, &b_hh, &p.h0]
        .iter()
        .map(|v| f64s(v.as_tensor()))
        .collect();
    let u = f64s(&p.u);
    let loss = |ps: &[Vec<f64>]| -> f64 {
        let out = reference(
            [&ps[1], &ps[2], &ps[3], &ps[4]],
            &ps[0],
            &ps[5],
            (b, t, f, h),
        );
        out.iter().zip(&u).map(|(o, u)| o * u).sum()
    };
    // The forward values too.
    let want = reference(
        [&params[1], &params[2], &params[3], &params[4]],
        &params[0],
        &params[5],
        (b, t, f, h),
    );
    for (g, w) in values(&y).iter().zip(&want) {
        assert!((*g as f64 - w).abs() < 1e-5, "forward {g} vs {w}");
    }
    let eps = 1e-6;
    for (which, grad) in grads.iter().enumerate() {
        let analytic = values(grad);
        assert_eq!(analytic.len(), params[which].len(), "{}", NAMES[which]);
        for i in 0..analytic.len() {
            let keep = params[which][i];
            params[which][i] = keep + eps;
            let up = loss(&params);
            params[which][i] = keep - eps;
            let down = loss(&params);
            params[which][i] = keep;
            let fd = (up - down) / (2.0 * eps);
            let a = analytic[i] as f64;
            assert!(
                (a - fd).abs() <= 1e-4 * (1.0 + fd.abs()),
                "∂{}[{i}]: fused {a} vs finite differences {fd}",
                NAMES[which]
            );
        }
    }
}

/// max |a − b| / max |b| over two tensors.
fn relative_gap(a: &Tensor, b: &Tensor) -> f64 {
    let (a, b) = (values(a), values(b));
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())) as f64;
    let gap = a
        .iter()
        .zip(&b)
        .fold(0f32, |m, (p, q)| m.max((p - q).abs())) as f64;
    gap / scale.max(1e-30)
}

#[test]
fn fused_gru_equals_the_composed_ops_values_and_gradients() {
    // Sizes past the per-row loops' edge cases: H not a multiple of 4 or 8, T > 1, B > 1.
    let p = problem(5, (5, 7, 6, 9));
    let (yf, gf) = p.grads(true);
    let (yc, gc) = p.grads(false);
    assert!(relative_gap(&yf, &yc) < 1e-6, "values");
    for (i, (a, c)) in gf.iter().zip(&gc).enumerate() {
        let gap = relative_gap(a, c);
        assert!(gap < 1e-5, "∂{}: relative gap {gap}", NAMES[i]);
    }
    // Without h0 the fused op starts from zeros, as the composed one does.
    let yf = p.gru.seq(p.x.as_tensor(), None).unwrap();
    let yc = p.gru.seq_composed(p.x.as_tensor(), None).unwrap();
    assert!(relative_gap(&yf, &yc) < 1e-6);
    let gf = (&yf * &p.u).unwrap().sum_all().unwrap().backward().unwrap();
    let gc = (&yc * &p.u).unwrap().sum_all().unwrap().backward().unwrap();
    let [w_ih, w_hh, b_ih, b_hh] = gru_vars(&p.vm, "g");
    for v in [&p.x, &w_ih, &w_hh, &b_ih, &b_hh] {
        let gap = relative_gap(
            gf.get(v.as_tensor()).unwrap(),
            gc.get(v.as_tensor()).unwrap(),
        );
        assert!(gap < 1e-5, "h0 = None: relative gap {gap}");
    }
}

#[test]
fn bidirectional_gru_gradients_equal_the_composed_ops() {
    // BiGru runs the fused op on a reversed sequence: its gradients reach both directions'
    // weights and x as the composed maths gives them.
    let (vm, pb) = builder(9);
    let bi = BiGru::new(&pb.pp("bi"), 4, 6).unwrap();
    let d = &Device::Cpu;
    let mut r = agent_rng(10);
    let x = Var::from_tensor(&rng::normal_tensor(&mut r, (3, 5, 4), d).unwrap()).unwrap();
    let u = rng::normal_tensor(&mut r, (3, 12), d).unwrap();
    let fused = (bi.summary(x.as_tensor()).unwrap() * &u)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    // The composed summary, written out from the two directions' variables.
    let [f, b] = ["bi.fwd", "bi.bwd"].map(|prefix| {
        let pb = ParamBuilder::new(&vm, agent_rng(0), d).pp(prefix);
        Gru::new(&pb, 4, 6).unwrap()
    });
    let xf = f.seq_composed(x.as_tensor(), None).unwrap();
    let xb = b
        .seq_composed(&gru::reverse_time(x.as_tensor()).unwrap(), None)
        .unwrap();
    let last = |y: &Tensor| y.narrow(1, 4, 1).unwrap().squeeze(1).unwrap();
    let composed = (Tensor::cat(&[last(&xf), last(&xb)], 1).unwrap() * &u)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let mut vars = vec![x.clone()];
    vars.extend(gru_vars(&vm, "bi.fwd"));
    vars.extend(gru_vars(&vm, "bi.bwd"));
    for v in &vars {
        let gap = relative_gap(
            fused.get(v.as_tensor()).unwrap(),
            composed.get(v.as_tensor()).unwrap(),
        );
        assert!(gap < 1e-5, "relative gap {gap}");
    }
}

/// `step` from the previous step's own output against `seq` over the whole sequence: equal to
/// 1e-6. Not bit for bit: the input projection is one matmul over B·T rows in `seq` and over
/// B rows in `step`, and gemm's kernels for the two row counts round some sums differently
/// (1 ulp seen).
#[test]
fn step_equals_seq_to_1e_6() {
    for (seed, dims) in [
        (11, (3, 6, 5, 7)),
        (12, (64, 4, 32, 128)),
        (13, (1, 3, 4, 4)),
    ] {
        let p = problem(seed, dims);
        let (b, t, f, _) = dims;
        let x = p.x.as_tensor();
        for h0 in [Some(p.h0.as_tensor().clone()), None] {
            let all = p.gru.seq(x, h0.as_ref()).unwrap();
            let mut state = h0
                .clone()
                .unwrap_or_else(|| Tensor::zeros(p.h0.dims(), DType::F32, &Device::Cpu).unwrap());
            let mut worst = 0f32;
            for s in 0..t {
                let xs = x.narrow(1, s, 1).unwrap().reshape((b, f)).unwrap();
                state = p.gru.step(&xs, &state).unwrap();
                assert_eq!(state.dims(), &[b, dims.3]);
                let want = all.narrow(1, s, 1).unwrap().squeeze(1).unwrap();
                for (g, w) in values(&state).iter().zip(values(&want)) {
                    worst = worst.max((g - w).abs());
                }
            }
            assert!(
                worst <= 1e-6,
                "{dims:?}, h0 given: {}: step vs seq {worst}",
                h0.is_some()
            );
        }
    }
    // `step` records no graph: its output has no gradient path to the weights.
    let p = problem(14, (2, 1, 3, 4));
    let x = p.x.as_tensor().reshape((2, 3)).unwrap();
    let next = p.gru.step(&x, p.h0.as_tensor()).unwrap();
    assert!(!next.track_op());
}

/// FNV-1a over the bits of the output and every gradient of a GRU large enough that the
/// products and the gate loops take their threaded paths.
fn threaded_digest() -> u64 {
    let p = problem(17, (64, 5, 48, 128));
    let (y, grads) = p.grads(true);
    let mut hash = 0xcbf2_9ce4_8422_2325u64;
    for t in std::iter::once(&y).chain(&grads) {
        for v in values(t) {
            for byte in v.to_bits().to_le_bytes() {
                hash = (hash ^ byte as u64).wrapping_mul(0x100_0000_01b3);
            }
        }
    }
    hash
}

/// Child of the test below: prints the digest as this process's threads compute it.
#[test]
#[ignore]
fn print_gru_digest() {
    println!("GRU_DIGEST={}", threaded_digest());
}

#[test]
fn fused_gru_gives_the_same_bits_with_1_and_2_threads() {
    let digest = |threads: usize| -> String {
        let out = std::process::Command::new(std::env::current_exe().unwrap())
            .args([
                "--ignored",
                "--exact",
                "gru::print_gru_digest",
                "--nocapture",
                "--test-threads",
                "1",
            ])
            .env("RAYON_NUM_THREADS", threads.to_string())
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        let at = text
            .find("GRU_DIGEST=")
            .unwrap_or_else(|| panic!("no digest in {text}"));
        text[at + 11..]
            .split_whitespace()
            .next()
            .unwrap()
            .to_string()
    };
    let one = digest(1);
    assert_eq!(digest(2), one, "1 vs 2 threads gave different bits");
}
