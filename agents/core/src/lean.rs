//! Candle's dense layer (matmul + bias add), row-group broadcast add and ReLU as custom ops:
//! the same values bit for bit, forward and backward, with one node and one pass each where
//! candle's CPU backward makes several.
//!
//! Why: a profile of a CQL update (`perf record`, one thread, 2-core AMD EPYC) spent 18 % of
//! its time in candle's reduction of bias gradients and 15 % in elementwise passes, against
//! 49 % in the matrix products. Candle differentiates `x.broadcast_add(b)` through a
//! `Broadcast` node whose gradient is reduced by `sum_keepdim(0)`, and its CPU reduction over a
//! leading dimension computes two integer divisions per element; every intermediate node's
//! gradient also starts as a fresh zero tensor plus an add. Its ReLU backward is three more
//! passes (`ge`, `to_dtype`, `mul`) and a mask tensor.
//!
//! Same bits: each op here computes, per element, the very floating-point operations candle's
//! composed ops do, in the same order.
//! - The dense layer's product is one `gemm` call with candle's arguments (the destination
//!   overwritten, α = 0, β = 1, the operands' own strides), then `+ b` per element; its
//!   backward calls candle's own `matmul` for ∂x = g·Wᵀ and ∂W = xᵀ·g, as candle's matmul
//!   backward does. As one node it also spares the gradient store's zero tensor and add of
//!   the product's and the sum's own nodes, and it skips ∂x when x is data (candle computes the
//!   gradient of both operands of every product, e.g. g·Wᵀ for a first layer fed with features).
//! - The add is `x + y` per element.
//! - A broadcast operand's gradient is the sum of its rows' gradients, started at 0 and taken
//!   in row order (candle's `ReduceSum` folds the contiguous source in memory order into a zeroed
//!   destination: the same sequence of additions per element), vectorised across the row instead
//!   of index arithmetic per element. Candle adds the upstream gradient to a zero tensor before
//!   reducing it, which only turns −0 into +0; a sum that starts at +0 gives the same result
//!   either way (x + (−0) = x for every x, and a running sum from +0 is never −0).
//! - ReLU is `max(x, 0)`; its gradient is `g · m` with m = 1 where x ≥ 0 and 0 elsewhere, the
//!   product candle's backward forms (so NaN and ±0 behave alike).
//!
//! The committed weight digests and the smoke rows (`results/smoke/runs.jsonl`) are the
//! proof: they did not change when the networks switched to these ops. Other devices use
//! candle's composed ops.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

use crate::fused::{gemm_into, op_f32};

/// x·W + b with x: (rows, in), W: (in, out), b: (out,).
struct Dense;

impl CustomOp3 for Dense {
    fn name(&self) -> &'static str {
        "dense"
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
        let x = op_f32(s1, l1, "dense", "x")?;
        let w = op_f32(s2, l2, "dense", "W")?;
        let b = op_f32(s3, l3, "dense", "b")?;
        let (rows, k) = l1.shape().dims2()?;
        let (k2, n) = l2.shape().dims2()?;
        if k != k2 || l3.shape().dims() != [n] {
            candle_core::bail!(
                "dense: shapes {:?} {:?} {:?}",
                l1.shape(),
                l2.shape(),
                l3.shape()
            );
        }
        // candle's matmul arguments (`gemm_into` without accumulation), then the bias.
        let mut dst = vec![0f32; rows * n];
        gemm_into(rows, n, k, &mut dst, n, false, x, (1, k), w, (1, n));
        for row in dst.chunks_exact_mut(n.max(1)) {
            for (v, &bj) in row.iter_mut().zip(b) {
                *v += bj;
            }
        }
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
        let gx = match x.track_op() {
            true => Some(grad.matmul(&w.t()?)?.detach()),
            false => None,
        };
        let gw = match w.track_op() {
            true => Some(x.t()?.matmul(grad)?.detach()),
            false => None,
        };
        let gb = match b.track_op() {
            true => Some(
                grad.contiguous()?
                    .apply_op1_no_bwd(&GroupSum { k: grad.dim(0)? })?
                    .squeeze(0)?,
            ),
            false => None,
        };
        Ok((gx, gw, gb))
    }
}

/// `x + y[r / k]` for every row r of x: (g·k, h), y: (g, h).
struct GroupAdd {
    k: usize,
}

impl CustomOp2 for GroupAdd {
    fn name(&self) -> &'static str {
        "group_add"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = op_f32(s1, l1, "group_add", "x")?;
        let y = op_f32(s2, l2, "group_add", "y")?;
        let (rows, h) = l1.shape().dims2()?;
        let (g, h2) = l2.shape().dims2()?;
        if h != h2 || rows != g * self.k {
            candle_core::bail!(
                "group_add: {:?} rows are not {} groups of {} rows of {:?}",
                l1.shape(),
                g,
                self.k,
                l2.shape()
            );
        }
        let mut out = Vec::with_capacity(rows * h);
        for (r, xr) in x.chunks_exact(h.max(1)).enumerate() {
            let yr = &y[(r / self.k) * h..][..h];
            out.extend(xr.iter().zip(yr).map(|(a, b)| a + b));
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        _y: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let gy = grad
            .contiguous()?
            .apply_op1_no_bwd(&GroupSum { k: self.k })?;
        Ok((Some(grad.clone()), Some(gy)))
    }
}

/// Σ over each group of k consecutive rows, in row order from 0: (g·k, h) → (g, h).
struct GroupSum {
    k: usize,
}

impl CustomOp1 for GroupSum {
    fn name(&self) -> &'static str {
        "group_sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = op_f32(s, l, "group_sum", "gradient")?;
        let (rows, h) = l.shape().dims2()?;
        if self.k == 0 || rows % self.k != 0 {
            candle_core::bail!("group_sum: {rows} rows are not groups of {}", self.k);
        }
        let g = rows / self.k;
        let mut out = vec![0f32; g * h];
        for (r, xr) in x.chunks_exact(h.max(1)).enumerate() {
            let acc = &mut out[(r / self.k) * h..][..h];
            for (a, &v) in acc.iter_mut().zip(xr) {
                *a += v;
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((g, h))))
    }
}

/// max(x, 0), with candle's gradient g · 1[x ≥ 0].
struct Relu;

impl CustomOp1 for Relu {
    fn name(&self) -> &'static str {
        "relu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = op_f32(s, l, "relu", "x")?;
        let out: Vec<f32> = x.iter().map(|v| v.max(0f32)).collect();
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(
            arg.contiguous()?
                .apply_op2_no_bwd(&grad.contiguous()?, &ReluGrad)?,
        ))
    }
}

/// g · (1 where x ≥ 0, else 0), one pass (no backward of its own).
struct ReluGrad;

impl CustomOp2 for ReluGrad {
    fn name(&self) -> &'static str {
        "relu_grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = op_f32(s1, l1, "relu_grad", "input")?;
        let g = op_f32(s2, l2, "relu_grad", "gradient")?;
        if x.len() != g.len() {
            candle_core::bail!("relu_grad: {:?} against {:?}", l1.shape(), l2.shape());
        }
        let out: Vec<f32> = x
            .iter()
            .zip(g)
            .map(|(&x, &g)| g * if x >= 0.0 { 1.0 } else { 0.0 })
            .collect();
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

fn is_cpu_f32(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == candle_core::DType::F32
}

/// x·W + b for rows x: (rows, in), W: (in, out) and b: (out,), as one node; the same values
/// and gradients as `x.matmul(W)?.broadcast_add(b)`.
pub fn dense(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    if !(is_cpu_f32(x) && is_cpu_f32(w) && is_cpu_f32(b)) {
        return x.matmul(w)?.broadcast_add(b);
    }
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, Dense)
}

/// x + b for rows x: (rows, h) and a bias b: (h,); the same values and gradients as
/// `x.broadcast_add(b)`.
pub fn add_bias(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    if !(is_cpu_f32(x) && is_cpu_f32(b)) {
        return x.broadcast_add(b);
    }
    let rows = x.dim(0)?;
    let h = b.dim(0)?;
    x.contiguous()?
        .apply_op2(&b.reshape((1, h))?.contiguous()?, GroupAdd { k: rows })
}

/// x + repeat_rows(y, k): row r of x: (g·k, h) gets row r / k of y: (g, h); the same values
/// and gradients as `x.reshape((g, k, h)).broadcast_add(y.unsqueeze(1))` reshaped back.
pub fn add_grouped(x: &Tensor, y: &Tensor, k: usize) -> Result<Tensor> {
    if !(is_cpu_f32(x) && is_cpu_f32(y)) {
        let (g, h) = y.dims2()?;
        return x
            .reshape((g, k, h))?
            .broadcast_add(&y.unsqueeze(1)?)?
            .reshape((g * k, h));
    }
    x.contiguous()?.apply_op2(&y.contiguous()?, GroupAdd { k })
}

/// max(x, 0); the same values and gradients as `x.relu()`.
pub fn relu(x: &Tensor) -> Result<Tensor> {
    if !is_cpu_f32(x) {
        return x.relu();
    }
    x.contiguous()?.apply_op1(Relu)
}
