//! GRUs: the cell with PyTorch's gates and variable names, bidirectional and stacked GRUs, and
//! the recurrence as one fused candle op.
//!
//! **Why our own GRU.** candle's GRU is single-layer and forward-only, and its
//! `states_to_tensor` returns (B, T·H), not (B, T, H). [`Gru`] has PyTorch's gate layout and
//! variable names (`weight_ih_l0`, …; r, z, n gates) and projects the whole input sequence with
//! one matmul, so only the recurrent product runs per step. [`BiGru`] runs one forward and one
//! time-reversed GRU and concatenates their per-step outputs (B, T, 2H); [`StackedGru`] feeds
//! each layer's sequence to the next.
//!
//! **Why the recurrence is one op.** Written with candle's ops, every step of the recurrence is
//! a matmul, a bias add, six narrows, two sigmoids, a tanh and five elementwise ops, each a
//! graph node with its own allocation, and the backward pass walks all of them (about 25 nodes
//! a step, each gradient accumulated through `zeros_like` + `add`). At sequence 10, batch 64,
//! 256 → 256 (`perf train`'s `gru_step_ms`, 2 threads, AMD EPYC) a training step (forward, MSE
//! backward, Adam) took 40–48 ms composed and 14–16 ms fused, about what PyTorch's `nn.GRU`
//! took on the same machine (15–17 ms). On the CPU in f32, [`Gru::seq`] computes the input
//! projection x·W_ihᵀ + b_ih of all steps as one product over the B·T rows (its own op, which
//! computes ∂x only when x carries a gradient: candle's matmul backward always computes it, a
//! product as large as all the recurrent ones, thrown away when x is data) and runs the
//! recurrence over the T steps as one custom op on (gi, W_hh, b_hh):
//!
//! - forward: per step one `gemm` call gh = b_hh + h·W_hhᵀ (the bias folded in as the
//!   accumulator), then the gates in one loop. σ and tanh are our own branch-free f32
//!   polynomials (Cephes' `expf` and `tanhf`, within a few ulp), which vectorise: glibc's
//!   `tanhf` alone took 20 ns a value, 3 ms of a step;
//! - backward through time: the op keeps nothing but its output, the hidden states. It
//!   rebuilds the previous states from them, recomputes every step's gh with one `gemm` over
//!   all B·T rows, walks the steps backwards (the gates again, in one loop, and one `gemm` per
//!   step for the carry ∂h·W_hh), and then gets ∂W_hh = Σ_t ∂ghᵀ·h_{t−1} as one `gemm` over all
//!   B·T rows and ∂b_hh as column sums in row order.
//!
//! **The initial state.** `h0` travels into the op behind b_hh in one vector (`[b_hh, h0]`,
//! one `cat`), so the op's backward returns ∂h0 with ∂b_hh and candle's `cat` hands each its
//! part: an `h0` computed from variables gets its gradient (tested).
//!
//! **Determinism.** The gate loops are elementwise, split across threads by batch row only;
//! the products are `gemm` calls that split the output, never the reduction, across threads
//! (see [`crate::numerics`]); column sums run in row order. The same inputs give the same bits
//! with any thread count (tested with 1 and 2).
//!
//! Other devices and dtypes run the same maths with candle's composed ops.

use candle_core::{
    CpuStorage, CustomOp3, DType, Layout, Result, Shape, Storage, StorageRef, Tensor,
};
use rayon::prelude::*;

use crate::nn::{Init, ParamBuilder};

/// A single-layer, forward-in-time GRU with PyTorch's gates and variable names.
///
/// r = σ(W_ir x + b_ir + W_hr h + b_hr), z = σ(W_iz x + b_iz + W_hz h + b_hz),
/// n = tanh(W_in x + b_in + r ⊙ (W_hn h + b_hn)), h′ = (1 − z) ⊙ n + z ⊙ h.
#[derive(Clone, Debug)]
pub struct Gru {
    w_ih: Tensor,
    w_hh: Tensor,
    b_ih: Tensor,
    b_hh: Tensor,
    hidden: usize,
}

impl Gru {
    /// A GRU `in_dim → hidden`, initialised as PyTorch does (U(±1/√hidden)). Variables are
    /// `weight_ih_l0` (3H, in), `weight_hh_l0` (3H, H), `bias_ih_l0`, `bias_hh_l0` (3H), the
    /// layout candle's `rnn::gru` reads, so candle's GRU can be built on the same map.
    pub fn new(pb: &ParamBuilder, in_dim: usize, hidden: usize) -> Result<Self> {
        let k = Init::Uniform(1.0 / (hidden as f32).sqrt());
        let w_ih = pb.get(&[3 * hidden, in_dim], "weight_ih_l0", k)?;
        let w_hh = pb.get(&[3 * hidden, hidden], "weight_hh_l0", k)?;
        let b_ih = pb.get(&[3 * hidden], "bias_ih_l0", k)?;
        let b_hh = pb.get(&[3 * hidden], "bias_hh_l0", k)?;
        Ok(Self {
            w_ih,
            w_hh,
            b_ih,
            b_hh,
            hidden,
        })
    }

    /// The hidden size H.
    pub fn hidden(&self) -> usize {
        self.hidden
    }

    /// Runs over `x: (B, T, in)` from `h0: (B, H)` (zeros if `None`); returns all hidden
    /// states (B, T, H). Gradients reach x, every weight and `h0`.
    pub fn seq(&self, x: &Tensor, h0: Option<&Tensor>) -> Result<Tensor> {
        if !self.fused_applies(x, h0) {
            return self.seq_composed(x, h0);
        }
        let gi = self.input_projection(x)?;
        recurrence(&gi, &self.w_hh, &self.b_hh, h0, true)
    }

    /// One step for acting: the next state (B, H) from `x: (B, in)` and `h: (B, H)`, without
    /// a gradient. It runs the same kernels as [`Gru::seq`] with T = 1, so the states it gives
    /// step by step are bit-identical to `seq`'s over the whole sequence (tested).
    pub fn step(&self, x: &Tensor, h: &Tensor) -> Result<Tensor> {
        let (b, f) = x.dims2()?;
        let x = x.detach().reshape((b, 1, f))?;
        let h = h.detach();
        let weights = self.detached();
        let out = if weights.fused_applies(&x, Some(&h)) {
            let gi = weights.input_projection(&x)?;
            recurrence(&gi, &weights.w_hh, &weights.b_hh, Some(&h), false)?
        } else {
            weights.seq_composed(&x, Some(&h))?
        };
        out.squeeze(1)
    }

    /// The same GRU with its weights detached from the graph.
    fn detached(&self) -> Self {
        Self {
            w_ih: self.w_ih.detach(),
            w_hh: self.w_hh.detach(),
            b_ih: self.b_ih.detach(),
            b_hh: self.b_hh.detach(),
            hidden: self.hidden,
        }
    }

    /// Whether the fused CPU op runs (f32 on the CPU), else candle's composed ops.
    fn fused_applies(&self, x: &Tensor, h0: Option<&Tensor>) -> bool {
        x.device().is_cpu()
            && x.dtype() == DType::F32
            && self.w_hh.dtype() == DType::F32
            && h0.is_none_or(|h| h.dtype() == DType::F32 && h.device().is_cpu())
    }

    /// x·W_ihᵀ + b_ih of every step as one product over the B·T rows: (B, T, in) →
    /// (B, T, 3H). On the CPU in f32 this is the [`Projection`] op, which skips ∂x when x is
    /// data; elsewhere candle's matmul.
    fn input_projection(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, f) = x.dims3()?;
        if t == 0 {
            candle_core::bail!("Gru::seq: empty sequence");
        }
        let rows = x.reshape((b * t, f))?.contiguous()?;
        let projection = Projection {
            input_grad: x.track_op(),
        };
        rows.apply_op3(
            &self.w_ih.contiguous()?,
            &self.b_ih.contiguous()?,
            projection,
        )?
        .reshape((b, t, 3 * self.hidden))
    }

    /// The input projection with candle's ops (matmul + broadcast add).
    fn composed_projection(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, f) = x.dims3()?;
        if t == 0 {
            candle_core::bail!("Gru::seq: empty sequence");
        }
        x.reshape((b * t, f))?
            .matmul(&self.w_ih.t()?)?
            .broadcast_add(&self.b_ih)?
            .reshape((b, t, 3 * self.hidden))
    }

    /// [`Gru::seq`] written with candle's ops, one graph node per operation of every step: the
    /// path of other devices and dtypes, and the reference the fused op is tested and timed
    /// against.
    #[doc(hidden)]
    pub fn seq_composed(&self, x: &Tensor, h0: Option<&Tensor>) -> Result<Tensor> {
        let (b, t, _) = x.dims3()?;
        let h = self.hidden;
        let gi = self.composed_projection(x)?;
        let w_hh_t = self.w_hh.t()?;
        let mut state = match h0 {
            Some(h0) => h0.clone(),
            None => Tensor::zeros((b, h), x.dtype(), x.device())?,
        };
        let mut outs = Vec::with_capacity(t);
        for step in 0..t {
            let gi_t = gi.narrow(1, step, 1)?.squeeze(1)?;
            let gh = state.matmul(&w_hh_t)?.broadcast_add(&self.b_hh)?;
            let r = candle_nn::ops::sigmoid(&(gi_t.narrow(1, 0, h)? + gh.narrow(1, 0, h)?)?)?;
            let z = candle_nn::ops::sigmoid(&(gi_t.narrow(1, h, h)? + gh.narrow(1, h, h)?)?)?;
            let n = (gi_t.narrow(1, 2 * h, h)? + r.mul(&gh.narrow(1, 2 * h, h)?)?)?.tanh()?;
            // h' = n + z ⊙ (h − n)
            state = (&n + z.mul(&(&state - &n)?)?)?;
            outs.push(state.clone());
        }
        Tensor::stack(&outs, 1)
    }
}

/// Reverses a (B, T, …) tensor along time.
pub fn reverse_time(x: &Tensor) -> Result<Tensor> {
    x.flip(&[1])
}

/// A bidirectional GRU: per-step outputs `[forward_t, backward_t]`, (B, T, 2H).
#[derive(Clone, Debug)]
pub struct BiGru {
    fwd: Gru,
    bwd: Gru,
}

impl BiGru {
    /// Two GRUs `in_dim → hidden`, named `fwd` and `bwd`.
    pub fn new(pb: &ParamBuilder, in_dim: usize, hidden: usize) -> Result<Self> {
        Ok(Self {
            fwd: Gru::new(&pb.pp("fwd"), in_dim, hidden)?,
            bwd: Gru::new(&pb.pp("bwd"), in_dim, hidden)?,
        })
    }

    /// All steps, (B, T, 2H): at step t the forward half has read x_0..x_t, the backward half
    /// x_t..x_{T−1}.
    pub fn seq(&self, x: &Tensor) -> Result<Tensor> {
        let f = self.fwd.seq(x, None)?;
        let b = reverse_time(&self.bwd.seq(&reverse_time(x)?, None)?)?;
        Tensor::cat(&[f, b], 2)
    }

    /// The summary of a whole sequence, (B, 2H): the forward GRU's last state and the backward
    /// GRU's last state (the one that has read x_0), as PyTorch's `h_n` gives.
    pub fn summary(&self, x: &Tensor) -> Result<Tensor> {
        let t = x.dim(1)?;
        let f = self.fwd.seq(x, None)?.narrow(1, t - 1, 1)?.squeeze(1)?;
        let b = self
            .bwd
            .seq(&reverse_time(x)?, None)?
            .narrow(1, t - 1, 1)?
            .squeeze(1)?;
        Tensor::cat(&[f, b], 1)
    }
}

/// Stacked GRU layers (optionally bidirectional): layer `i + 1` reads layer `i`'s sequence.
#[derive(Clone, Debug)]
pub enum StackedGru {
    /// Forward-only layers.
    Uni(Vec<Gru>),
    /// Bidirectional layers.
    Bi(Vec<BiGru>),
}

impl StackedGru {
    /// `layers` layers of `hidden` units, named `layer0`, `layer1`, ….
    pub fn new(
        pb: &ParamBuilder,
        in_dim: usize,
        hidden: usize,
        layers: usize,
        bidirectional: bool,
    ) -> Result<Self> {
        let width = if bidirectional { 2 * hidden } else { hidden };
        if bidirectional {
            (0..layers)
                .map(|i| {
                    BiGru::new(
                        &pb.pp(&format!("layer{i}")),
                        if i == 0 { in_dim } else { width },
                        hidden,
                    )
                })
                .collect::<Result<Vec<_>>>()
                .map(StackedGru::Bi)
        } else {
            (0..layers)
                .map(|i| {
                    Gru::new(
                        &pb.pp(&format!("layer{i}")),
                        if i == 0 { in_dim } else { width },
                        hidden,
                    )
                })
                .collect::<Result<Vec<_>>>()
                .map(StackedGru::Uni)
        }
    }

    /// The last layer's per-step outputs, (B, T, H) or (B, T, 2H).
    pub fn seq(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        match self {
            StackedGru::Uni(layers) => {
                for l in layers {
                    h = l.seq(&h, None)?;
                }
            }
            StackedGru::Bi(layers) => {
                for l in layers {
                    h = l.seq(&h)?;
                }
            }
        }
        Ok(h)
    }
}

/// The recurrence over `gi: (B, T, 3H)` (input projections, b_ih included) as one op: all
/// hidden states (B, T, H). With `grad = false` no graph node is recorded.
fn recurrence(
    gi: &Tensor,
    w_hh: &Tensor,
    b_hh: &Tensor,
    h0: Option<&Tensor>,
    grad: bool,
) -> Result<Tensor> {
    let (b, _, three_h) = gi.dims3()?;
    let hidden = three_h / 3;
    if w_hh.dims() != [three_h, hidden] || b_hh.dims() != [three_h] {
        candle_core::bail!(
            "gru recurrence: W_hh {:?}, b_hh {:?} for 3H = {three_h}",
            w_hh.dims(),
            b_hh.dims()
        );
    }
    let third = match h0 {
        Some(h0) => {
            if h0.dims() != [b, hidden] {
                candle_core::bail!("Gru::seq: h0 {:?}, expected ({b}, {hidden})", h0.dims());
            }
            Tensor::cat(&[b_hh, &h0.flatten_all()?], 0)?
        }
        None => b_hh.clone(),
    };
    let gi = gi.contiguous()?;
    let w_hh = w_hh.contiguous()?;
    let third = third.contiguous()?;
    if grad {
        gi.apply_op3(&w_hh, &third, Recurrence)
    } else {
        gi.apply_op3_no_bwd(&w_hh, &third, &Recurrence)
    }
}

/// The input projection x·W_ihᵀ + b_ih as one op: x (rows, in), W_ih (3H, in), b_ih (3H) →
/// (rows, 3H). Why not candle's matmul: its backward computes ∂x even when x is data (a full
/// (rows, 3H)·(3H, in) product thrown away, as long as the recurrent part of a step) and
/// reduces ∂b_ih with a strided sum. Forward: b_ih broadcast, then one `gemm` accumulating
/// x·W_ihᵀ into it. Backward: ∂W_ih = ∂ᵀ·x (one `gemm`), ∂b_ih = column sums in row order,
/// ∂x = ∂·W_ih only with `input_grad`.
struct Projection {
    input_grad: bool,
}

impl CustomOp3 for Projection {
    fn name(&self) -> &'static str {
        "gru_input_projection"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (rows, f) = l1.shape().dims2()?;
        let (n, f2) = l2.shape().dims2()?;
        if f != f2 || l3.shape().dims() != [n] {
            candle_core::bail!(
                "gru input projection: shapes {:?} {:?} {:?}",
                l1.shape(),
                l2.shape(),
                l3.shape()
            );
        }
        let x = contiguous_f32(s1, l1, "x")?;
        let w = contiguous_f32(s2, l2, "W_ih")?;
        let b = contiguous_f32(s3, l3, "b_ih")?;
        let mut dst = Vec::with_capacity(rows * n);
        for _ in 0..rows {
            dst.extend_from_slice(b);
        }
        gemm_into(rows, n, f, &mut dst, n, true, x, (1, f), w, (f, 1));
        Ok((CpuStorage::F32(dst), Shape::from((rows, n))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (rows, f) = x.dims2()?;
        let n = b.dim(0)?;
        let grad = grad.contiguous()?;
        let (dw, db, dx) = {
            let x_v = CpuValues::new(x, "x")?;
            let w_v = CpuValues::new(w, "W_ih")?;
            let g_v = CpuValues::new(&grad, "gradient")?;
            let g = g_v.slice();
            let mut dw = vec![0f32; n * f];
            gemm_into(
                n,
                f,
                rows,
                &mut dw,
                f,
                false,
                g,
                (n, 1),
                x_v.slice(),
                (1, f),
            );
            let mut db = vec![0f32; n];
            for row in g.chunks_exact(n) {
                for (acc, v) in db.iter_mut().zip(row) {
                    *acc += v;
                }
            }
            let dx = self.input_grad.then(|| {
                let mut dx = vec![0f32; rows * f];
                gemm_into(
                    rows,
                    f,
                    n,
                    &mut dx,
                    f,
                    false,
                    g,
                    (1, n),
                    w_v.slice(),
                    (1, f),
                );
                dx
            });
            (dw, db, dx)
        };
        let dev = x.device();
        let dx = dx
            .map(|dx| Tensor::from_vec(dx, (rows, f), dev))
            .transpose()?;
        Ok((
            dx,
            Some(Tensor::from_vec(dw, (n, f), dev)?),
            Some(Tensor::from_vec(db, n, dev)?),
        ))
    }
}

/// The fused recurrence: inputs gi (B, T, 3H), W_hh (3H, H) and `[b_hh, h0]` (3H or
/// 3H + B·H values), output (B, T, H).
struct Recurrence;

/// Sizes of one recurrence call.
#[derive(Clone, Copy)]
struct Dims {
    batch: usize,
    steps: usize,
    hidden: usize,
}

impl Dims {
    fn from_shapes(gi: &Shape, w_hh: &Shape, third: &Shape) -> Result<(Self, bool)> {
        let (batch, steps, three_h) = gi.dims3()?;
        let hidden = three_h / 3;
        let len = third.dims1()?;
        if three_h % 3 != 0 || w_hh.dims() != [three_h, hidden] {
            candle_core::bail!("gru recurrence: shapes {gi:?} {w_hh:?} {third:?}");
        }
        let has_h0 = if len == three_h {
            false
        } else if len == three_h + batch * hidden {
            true
        } else {
            candle_core::bail!("gru recurrence: [b_hh, h0] has {len} values");
        };
        Ok((
            Self {
                batch,
                steps,
                hidden,
            },
            has_h0,
        ))
    }
}

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    crate::fused::op_f32(s, l, "gru recurrence", what)
}

/// A read guard on a contiguous f32 CPU tensor's values.
struct CpuValues<'a> {
    guard: StorageRef<'a>,
    start: usize,
    end: usize,
}

impl<'a> CpuValues<'a> {
    fn new(t: &'a Tensor, what: &str) -> Result<Self> {
        let (guard, layout) = t.storage_and_layout();
        let Some((start, end)) = layout.contiguous_offsets() else {
            candle_core::bail!("gru recurrence: {what} must be contiguous");
        };
        if !matches!(&*guard, Storage::Cpu(CpuStorage::F32(_))) {
            candle_core::bail!("gru recurrence: {what} must be f32 on the CPU");
        }
        Ok(Self { guard, start, end })
    }

    fn slice(&self) -> &[f32] {
        match &*self.guard {
            Storage::Cpu(CpuStorage::F32(v)) => &v[self.start..self.end],
            // `new` accepts only f32 CPU storage.
            _ => unreachable!("checked in CpuValues::new"),
        }
    }
}

use crate::fused::gemm_into;

/// Whether a gate loop over `values` elements is split across rayon's threads (by batch row).
fn parallel_gates(values: usize) -> bool {
    values >= 1 << 13 && candle_core::utils::get_num_threads() > 1
}

/// e^x for the gates, in plain f32 arithmetic that the compiler vectorises (glibc's `tanhf`
/// took 20 ns a value, more than the recurrent product of a step): Cephes' `expf` (range
/// reduction by ln 2 in two parts, a degree-6 polynomial, the power of two built in the
/// exponent bits), within 2 ulp of e^x for x in [−87, 88] and clamped outside. Only IEEE
/// adds and multiplies (Rust contracts none into FMAs), so every x86-64 machine gives the same
/// bits, vector lanes and scalar tail alike.
#[inline(always)]
fn exp(x: f32) -> f32 {
    // 1.5·2^23: adding it rounds to an integer held in the low mantissa bits.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let v = x * std::f32::consts::LOG2_E + ROUND;
    let n = v - ROUND;
    let k = v.to_bits().wrapping_sub(ROUND.to_bits()) as i32;
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let mut p = 1.987_569_2e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 0.166_666_65;
    p = p * r + 0.5;
    let e = p * (r * r) + r + 1.0;
    e * f32::from_bits(((k + 127) as u32) << 23)
}

/// σ(x) = 1 / (1 + e^−x).
#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// tanh x: Cephes' odd polynomial below |x| = 0.625, else 1 − 2 / (e^{2|x|} + 1) with x's
/// sign; both are computed and one is selected, so the loop stays branch-free.
#[inline(always)]
fn tanh(x: f32) -> f32 {
    let a = x.abs();
    let big = (1.0 - 2.0 / (exp(2.0 * a) + 1.0)).copysign(x);
    let z = x * x;
    let mut p = -5.704_988_7e-3f32;
    p = p * z + 2.063_909e-2;
    p = p * z - 5.373_971_6e-2;
    p = p * z + 0.133_314_42;
    p = p * z - 0.333_332_8;
    let small = x + x * z * p;
    if a < 0.625 {
        small
    } else {
        big
    }
}

/// [`forward_row_plain`] compiled for AVX2 where the CPU has it
/// ([`crate::numerics::vectorised`]: 8 lanes instead of SSE2's 4, the same bits).
#[inline]
fn forward_row(gi: &[f32], gh: &[f32], h_prev: &[f32], out: &mut [f32]) {
    crate::numerics::vectorised(move || forward_row_plain(gi, gh, h_prev, out))
}

/// One batch row of one step: h′ (H values, into `out`) from the row's gi and gh (3H) and
/// its previous state.
#[inline(always)]
fn forward_row_plain(gi: &[f32], gh: &[f32], h_prev: &[f32], out: &mut [f32]) {
    let hidden = out.len();
    let (gi_r, gi_z, gi_n) = (
        &gi[..hidden],
        &gi[hidden..2 * hidden],
        &gi[2 * hidden..3 * hidden],
    );
    let (gh_r, gh_z, gh_n) = (
        &gh[..hidden],
        &gh[hidden..2 * hidden],
        &gh[2 * hidden..3 * hidden],
    );
    let h_prev = &h_prev[..hidden];
    for j in 0..hidden {
        let r = sigmoid(gi_r[j] + gh_r[j]);
        let z = sigmoid(gi_z[j] + gh_z[j]);
        let n = tanh(gi_n[j] + r * gh_n[j]);
        // h′ = n + z ⊙ (h − n)
        out[j] = n + z * (h_prev[j] - n);
    }
}

/// [`backward_row_plain`] compiled for AVX2 where the CPU has it (as [`forward_row`]).
#[inline]
fn backward_row(
    gi: &[f32],
    gh: &[f32],
    h_prev: &[f32],
    dout: &[f32],
    carry: &mut [f32],
    dgi: &mut [f32],
    dgh: &mut [f32],
) {
    crate::numerics::vectorised(move || backward_row_plain(gi, gh, h_prev, dout, carry, dgi, dgh))
}

/// One batch row of one step backwards: from ∂L/∂h′ = `dout` + `carry`, the gradients of the
/// row's gi and gh (3H each) and, into `carry`, the part z ⊙ ∂h′ of ∂L/∂h (the part through
/// gh is the caller's product).
#[inline(always)]
fn backward_row_plain(
    gi: &[f32],
    gh: &[f32],
    h_prev: &[f32],
    dout: &[f32],
    carry: &mut [f32],
    dgi: &mut [f32],
    dgh: &mut [f32],
) {
    let hidden = carry.len();
    let (gi_r, gi_z, gi_n) = (
        &gi[..hidden],
        &gi[hidden..2 * hidden],
        &gi[2 * hidden..3 * hidden],
    );
    let (gh_r, gh_z, gh_n) = (
        &gh[..hidden],
        &gh[hidden..2 * hidden],
        &gh[2 * hidden..3 * hidden],
    );
    let (h_prev, dout) = (&h_prev[..hidden], &dout[..hidden]);
    let (dgi_r, rest) = dgi[..3 * hidden].split_at_mut(hidden);
    let (dgi_z, dgi_n) = rest.split_at_mut(hidden);
    let (dgh_r, rest) = dgh[..3 * hidden].split_at_mut(hidden);
    let (dgh_z, dgh_n) = rest.split_at_mut(hidden);
    for j in 0..hidden {
        let r = sigmoid(gi_r[j] + gh_r[j]);
        let z = sigmoid(gi_z[j] + gh_z[j]);
        let n = tanh(gi_n[j] + r * gh_n[j]);
        let dh = dout[j] + carry[j];
        let dn_pre = dh * (1.0 - z) * (1.0 - n * n);
        let dz_pre = dh * (h_prev[j] - n) * z * (1.0 - z);
        let dr_pre = dn_pre * gh_n[j] * r * (1.0 - r);
        dgi_r[j] = dr_pre;
        dgi_z[j] = dz_pre;
        dgi_n[j] = dn_pre;
        dgh_r[j] = dr_pre;
        dgh_z[j] = dz_pre;
        dgh_n[j] = dn_pre * r;
        carry[j] = dh * z;
    }
}

impl Recurrence {
    /// All hidden states (B, T, H).
    fn forward(d: Dims, gi: &[f32], w_hh: &[f32], b_hh: &[f32], h0: Option<&[f32]>) -> Vec<f32> {
        let Dims {
            batch,
            steps,
            hidden,
        } = d;
        let three_h = 3 * hidden;
        let mut out = vec![0f32; batch * steps * hidden];
        let mut gh = vec![0f32; batch * three_h];
        let zeros = vec![0f32; if h0.is_none() { batch * hidden } else { 0 }];
        for s in 0..steps {
            for row in gh.chunks_exact_mut(three_h) {
                row.copy_from_slice(b_hh);
            }
            // gh ← b_hh + h_{s−1}·W_hhᵀ; h_{s−1} is h0 (rows of H) or the output's step s−1
            // (rows of T·H); with no h0 the first step's product is zero.
            if s > 0 {
                gemm_into(
                    batch,
                    three_h,
                    hidden,
                    &mut gh,
                    three_h,
                    true,
                    &out[(s - 1) * hidden..],
                    (1, steps * hidden),
                    w_hh,
                    (hidden, 1),
                );
            } else if let Some(h0) = h0 {
                gemm_into(
                    batch,
                    three_h,
                    hidden,
                    &mut gh,
                    three_h,
                    true,
                    h0,
                    (1, hidden),
                    w_hh,
                    (hidden, 1),
                );
            }
            let h_first = h0.unwrap_or(&zeros);
            let step_row = |(bi, seq): (usize, &mut [f32])| {
                let gi_row = &gi[(bi * steps + s) * three_h..][..three_h];
                let gh_row = &gh[bi * three_h..][..three_h];
                let (before, rest) = seq.split_at_mut(s * hidden);
                let h_prev = if s == 0 {
                    &h_first[bi * hidden..][..hidden]
                } else {
                    &before[(s - 1) * hidden..]
                };
                forward_row(gi_row, gh_row, h_prev, &mut rest[..hidden]);
            };
            if parallel_gates(batch * hidden) {
                out.par_chunks_mut(steps * hidden)
                    .enumerate()
                    .for_each(step_row);
            } else {
                out.chunks_mut(steps * hidden)
                    .enumerate()
                    .for_each(step_row);
            }
        }
        out
    }
}

/// One batch row's share of a backward step: (row, ((its ∂gi, its ∂gh), its carry)).
type BackwardRow<'a> = (usize, ((&'a mut [f32], &'a mut [f32]), &'a mut [f32]));

/// The gradients of one recurrence call.
struct Grads {
    gi: Vec<f32>,
    w_hh: Vec<f32>,
    b_hh: Vec<f32>,
    h0: Option<Vec<f32>>,
}

impl Recurrence {
    /// Backpropagation through time from the output `out` and its gradient `dout` (B, T, H).
    #[allow(clippy::too_many_arguments)]
    fn backward(
        d: Dims,
        gi: &[f32],
        w_hh: &[f32],
        b_hh: &[f32],
        h0: Option<&[f32]>,
        out: &[f32],
        dout: &[f32],
    ) -> Grads {
        let Dims {
            batch,
            steps,
            hidden,
        } = d;
        let three_h = 3 * hidden;
        let rows = batch * steps;
        // The previous state of every (b, t): h0 (or zeros) at t = 0, else out[b, t − 1].
        let mut h_prev = vec![0f32; rows * hidden];
        for bi in 0..batch {
            let dst = &mut h_prev[bi * steps * hidden..][..steps * hidden];
            if let Some(h0) = h0 {
                dst[..hidden].copy_from_slice(&h0[bi * hidden..][..hidden]);
            }
            dst[hidden..].copy_from_slice(&out[bi * steps * hidden..][..(steps - 1) * hidden]);
        }
        // Every step's gh = b_hh + h_prev·W_hhᵀ in one product over all rows.
        let mut gh = vec![0f32; rows * three_h];
        for row in gh.chunks_exact_mut(three_h) {
            row.copy_from_slice(b_hh);
        }
        gemm_into(
            rows,
            three_h,
            hidden,
            &mut gh,
            three_h,
            true,
            &h_prev,
            (1, hidden),
            w_hh,
            (hidden, 1),
        );
        let mut dgi = vec![0f32; rows * three_h];
        let mut dgh = vec![0f32; rows * three_h];
        // ∂L/∂h_{t} carried from step t + 1 (through z ⊙ h and through gh).
        let mut carry = vec![0f32; batch * hidden];
        for s in (0..steps).rev() {
            let step_row = |(bi, ((dgi_seq, dgh_seq), carry_row)): BackwardRow| {
                let at = (bi * steps + s) * three_h;
                let gi_row = &gi[at..][..three_h];
                let gh_row = &gh[at..][..three_h];
                let hp = &h_prev[(bi * steps + s) * hidden..][..hidden];
                let dout_row = &dout[(bi * steps + s) * hidden..][..hidden];
                let dgi_row = &mut dgi_seq[s * three_h..][..three_h];
                let dgh_row = &mut dgh_seq[s * three_h..][..three_h];
                backward_row(gi_row, gh_row, hp, dout_row, carry_row, dgi_row, dgh_row);
            };
            let seq_len = steps * three_h;
            if parallel_gates(batch * hidden) {
                dgi.par_chunks_mut(seq_len)
                    .zip(dgh.par_chunks_mut(seq_len))
                    .zip(carry.par_chunks_mut(hidden))
                    .enumerate()
                    .for_each(step_row);
            } else {
                dgi.chunks_mut(seq_len)
                    .zip(dgh.chunks_mut(seq_len))
                    .zip(carry.chunks_mut(hidden))
                    .enumerate()
                    .for_each(step_row);
            }
            // carry ← z ⊙ ∂h + ∂gh_s·W_hh (∂gh_s: rows of T·3H); not needed before step 0
            // unless h0 wants its gradient.
            if s > 0 || h0.is_some() {
                gemm_into(
                    batch,
                    hidden,
                    three_h,
                    &mut carry,
                    hidden,
                    true,
                    &dgh[s * three_h..],
                    (1, steps * three_h),
                    w_hh,
                    (1, hidden),
                );
            }
        }
        // ∂W_hh = ∂GHᵀ·H_prev over all B·T rows: (3H × B·T)·(B·T × H).
        let mut dw_hh = vec![0f32; three_h * hidden];
        gemm_into(
            three_h,
            hidden,
            rows,
            &mut dw_hh,
            hidden,
            false,
            &dgh,
            (three_h, 1),
            &h_prev,
            (1, hidden),
        );
        let mut db_hh = vec![0f32; three_h];
        for row in dgh.chunks_exact(three_h) {
            for (acc, v) in db_hh.iter_mut().zip(row) {
                *acc += v;
            }
        }
        Grads {
            gi: dgi,
            w_hh: dw_hh,
            b_hh: db_hh,
            h0: h0.map(|_| carry),
        }
    }
}

impl CustomOp3 for Recurrence {
    fn name(&self) -> &'static str {
        "gru_recurrence"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (d, has_h0) = Dims::from_shapes(l1.shape(), l2.shape(), l3.shape())?;
        let gi = contiguous_f32(s1, l1, "gi")?;
        let w_hh = contiguous_f32(s2, l2, "W_hh")?;
        let third = contiguous_f32(s3, l3, "[b_hh, h0]")?;
        let (b_hh, h0) = third.split_at(3 * d.hidden);
        let out = Self::forward(d, gi, w_hh, b_hh, has_h0.then_some(h0));
        Ok((
            CpuStorage::F32(out),
            Shape::from((d.batch, d.steps, d.hidden)),
        ))
    }

    fn bwd(
        &self,
        gi: &Tensor,
        w_hh: &Tensor,
        third: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (d, has_h0) = Dims::from_shapes(gi.shape(), w_hh.shape(), third.shape())?;
        let grad = grad.contiguous()?;
        let res = res.contiguous()?;
        let grads = {
            let gi_v = CpuValues::new(gi, "gi")?;
            let w_v = CpuValues::new(w_hh, "W_hh")?;
            let third_v = CpuValues::new(third, "[b_hh, h0]")?;
            let out_v = CpuValues::new(&res, "output")?;
            let dout_v = CpuValues::new(&grad, "gradient")?;
            let (b_hh, h0) = third_v.slice().split_at(3 * d.hidden);
            Self::backward(
                d,
                gi_v.slice(),
                w_v.slice(),
                b_hh,
                has_h0.then_some(h0),
                out_v.slice(),
                dout_v.slice(),
            )
        };
        let dev = gi.device();
        let dgi = Tensor::from_vec(grads.gi, gi.shape(), dev)?;
        let dw = Tensor::from_vec(grads.w_hh, w_hh.shape(), dev)?;
        let mut d3 = grads.b_hh;
        if let Some(dh0) = grads.h0 {
            d3.extend_from_slice(&dh0);
        }
        let d3 = Tensor::from_vec(d3, third.shape(), dev)?;
        Ok((Some(dgi), Some(dw), Some(d3)))
    }
}
