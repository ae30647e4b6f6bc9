//! Fused dense layers for the encoder: y = relu(x·W + b) as one candle custom op.
//!
//! Why: candle's autograd computes the gradient of *both* matmul operands even when one is
//! plain data (the stem's input tokens: a (B·256, 240) `grad · Wᵀ` matmul plus a zero tensor
//! and an add, all thrown away), accumulates every node's gradient through `zeros_like` +
//! `add`, reduces the bias gradient with a strided `sum_keepdim(0)` (2.5 ms for a
//! (16384, 32) gradient, against 0.08 ms as a `ones · g` matmul), and runs the ReLU backward
//! as three passes (`ge`, `to_dtype`, `mul`). Measured on the stem, the composed
//! matmul + bias + ReLU forward and backward took 38 ms a batch; this op takes about a third.
//!
//! Forward (CPU): dst ← broadcast b; dst ← dst + x·W (one `gemm` call, bias folded in as the
//! accumulator); ReLU in place. Backward: g = grad ⊙ 1[y > 0] in one pass (the output,
//! not the input, decides the mask: y > 0 ⇔ x·W + b > 0), ∂W = xᵀ·g, ∂b = 1ᵀ·g, and
//! ∂x = g·Wᵀ only when the layer is told its input needs a gradient. Other devices fall back
//! to candle's composed ops (same maths).
//!
//! The stem's tokens are mostly zeros, so its layer has a second form, [`sparse_dense_relu`]:
//! the same layer on the tokens' nonzeros ([`crate::sparse`]), with the same bits.

use std::sync::Arc;

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor,
};

use crate::sparse::{self, SparseRows};

/// relu(x·W + b) with W: (in, out), b: (out,), x: (rows, in).
struct DenseRelu {
    input_grad: bool,
}

/// The values of operand `what` of custom op `op`: contiguous f32 CPU storage, else an error
/// naming both (shared by the fused ops here and in [`crate::gru`]).
pub(crate) fn op_f32<'a>(s: &'a CpuStorage, l: &Layout, op: &str, what: &str) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(v) => v.as_slice(),
        _ => candle_core::bail!("{op}: {what} must be f32"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{op}: {what} must be contiguous"),
    }
}

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    op_f32(s, l, "dense_relu", what)
}

/// Threads for a product of m·n·k multiply-adds: one below 2^20, where a rayon hand-off
/// costs more than it saves (shared with [`crate::gru`]).
pub(crate) fn parallelism(work: usize) -> gemm::Parallelism {
    let threads = candle_core::utils::get_num_threads();
    // Small products are faster on one thread than after a rayon hand-off.
    if threads > 1 && work >= 1 << 20 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    }
}

/// dst (m × n, row stride `dst_rs`) ← (dst if `accumulate`) + a·b, with a: m × k and b: k × n
/// given by their (column, row) strides: the one safe `gemm` call of this crate's ops (the
/// fused layers here, [`crate::lean`], [`crate::gru`]). Without `accumulate` it passes
/// candle's own matmul arguments (gemm ignores α when it does not read dst), so a product
/// gives candle's bits.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_into(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    a: &[f32],
    (a_cs, a_rs): (usize, usize),
    b: &[f32],
    (b_cs, b_rs): (usize, usize),
) {
    if m == 0 || n == 0 {
        return;
    }
    // Every element read or written lies inside the slices.
    assert!(dst.len() > (m - 1) * dst_rs + (n - 1));
    if k > 0 {
        assert!(a.len() > (m - 1) * a_rs + (k - 1) * a_cs);
        assert!(b.len() > (k - 1) * b_rs + (n - 1) * b_cs);
    }
    // SAFETY: the asserts above keep every access of the strided views inside the slices, and
    // dst does not alias a or b (it is borrowed mutably).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            a.as_ptr(),
            a_cs as isize,
            a_rs as isize,
            b.as_ptr(),
            b_cs as isize,
            b_rs as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            parallelism(m * n * k),
        );
    }
}

impl CustomOp3 for DenseRelu {
    fn name(&self) -> &'static str {
        "dense_relu"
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
        let (rows, k) = l1.shape().dims2()?;
        let (k2, n) = l2.shape().dims2()?;
        if k != k2 || l3.shape().dims() != [n] {
            candle_core::bail!(
                "dense_relu: shapes {:?} {:?} {:?}",
                l1.shape(),
                l2.shape(),
                l3.shape()
            );
        }
        let x = contiguous_f32(s1, l1, "x")?;
        let w = contiguous_f32(s2, l2, "W")?;
        let b = contiguous_f32(s3, l3, "b")?;
        let mut dst = bias_rows(b, rows);
        gemm_into(rows, n, k, &mut dst, n, true, x, (1, k), w, (1, n));
        relu_output(dst, rows, n)
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = relu_mask(res, grad)?;
        let x = x.contiguous()?;
        let gw = x.apply_op2_no_bwd(
            &g,
            &MatMulT {
                transpose_lhs: true,
                transpose_rhs: false,
            },
        )?;
        let gb = bias_grad(&g)?;
        let gx = if self.input_grad {
            Some(g.apply_op2_no_bwd(
                &w.contiguous()?,
                &MatMulT {
                    transpose_lhs: false,
                    transpose_rhs: true,
                },
            )?)
        } else {
            None
        };
        Ok((gx, Some(gw), Some(gb)))
    }
}

/// op(a)·op(b) of contiguous row-major matrices, op = transpose where flagged: one `gemm`
/// call on the operands' own memory (no transposed copy), threads only for large products.
struct MatMulT {
    transpose_lhs: bool,
    transpose_rhs: bool,
}

impl CustomOp2 for MatMulT {
    fn name(&self) -> &'static str {
        "matmul_t"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let a = contiguous_f32(s1, l1, "lhs")?;
        let b = contiguous_f32(s2, l2, "rhs")?;
        let (ar, ac) = l1.shape().dims2()?;
        let (br, bc) = l2.shape().dims2()?;
        // op(a): m×k with (column, row) strides; op(b): k×n.
        let (m, k, a_cs, a_rs) = if self.transpose_lhs {
            (ac, ar, ac, 1)
        } else {
            (ar, ac, 1, ac)
        };
        let (k2, n, b_cs, b_rs) = if self.transpose_rhs {
            (bc, br, bc, 1)
        } else {
            (br, bc, 1, bc)
        };
        if k != k2 {
            candle_core::bail!("matmul_t: inner dimensions {k} and {k2}");
        }
        let mut dst = vec![0f32; m * n];
        gemm_into(
            m,
            n,
            k,
            &mut dst,
            n,
            false,
            a,
            (a_cs, a_rs),
            b,
            (b_cs, b_rs),
        );
        Ok((CpuStorage::F32(dst), Shape::from((m, n))))
    }
}

/// relu(x·W + b) for a data input x kept as its nonzeros (the stem's tokens, built straight
/// from the u8 rasters by [`crate::PatchLayout::sparse_tokens`]), W: (in, out), b: (out,):
/// [`DenseRelu`]'s values and gradients (∂W, ∂b; x has none), computed by the
/// [`crate::sparse`] kernels with gemm's bits.
struct SparseDenseRelu(Arc<SparseRows>);

impl CustomOp2 for SparseDenseRelu {
    fn name(&self) -> &'static str {
        "sparse_dense_relu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = &self.0;
        let (rows, k) = (x.rows(), x.cols());
        let (k2, n) = l1.shape().dims2()?;
        if k != k2 || l2.shape().dims() != [n] {
            candle_core::bail!(
                "sparse_dense_relu: {rows} × {k} input, W {:?}, b {:?}",
                l1.shape(),
                l2.shape()
            );
        }
        let w = contiguous_f32(s1, l1, "W")?;
        let b = contiguous_f32(s2, l2, "b")?;
        let mut dst = bias_rows(b, rows);
        if sparse::accumulate_product(x, w, n, &mut dst).is_none() {
            // A machine or shape the sparse kernel does not follow: DenseRelu's gemm call.
            let x = x.to_dense();
            gemm_into(rows, n, k, &mut dst, n, true, &x, (1, k), w, (1, n));
        }
        relu_output(dst, rows, n)
    }

    fn bwd(
        &self,
        _w: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = relu_mask(res, grad)?;
        let gw = g.apply_op1_no_bwd(&SparseWeightGrad(self.0.clone()))?;
        let gb = bias_grad(&g)?;
        Ok((Some(gw), Some(gb)))
    }
}

/// xᵀ·g for a sparse data input x (the stem's weight gradient), with gemm's bits.
struct SparseWeightGrad(Arc<SparseRows>);

impl CustomOp1 for SparseWeightGrad {
    fn name(&self) -> &'static str {
        "sparse_weight_grad"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = contiguous_f32(s, l, "gradient")?;
        let x = &self.0;
        let (rows, n) = l.shape().dims2()?;
        if rows != x.rows() {
            candle_core::bail!(
                "sparse_weight_grad: {rows} gradient rows for {} input rows",
                x.rows()
            );
        }
        let k = x.cols();
        let dst = match sparse::transposed_product(x, g, n) {
            Some(dst) => dst,
            None => {
                // MatMulT's gemm call for xᵀ·g.
                let mut dst = vec![0f32; k * n];
                gemm_into(
                    k,
                    n,
                    rows,
                    &mut dst,
                    n,
                    false,
                    &x.to_dense(),
                    (k, 1),
                    g,
                    (1, n),
                );
                dst
            }
        };
        Ok((CpuStorage::F32(dst), Shape::from((k, n))))
    }
}

/// `rows` copies of the bias, the fused layers' accumulator.
fn bias_rows(b: &[f32], rows: usize) -> Vec<f32> {
    let mut dst = Vec::with_capacity(rows * b.len());
    for _ in 0..rows {
        dst.extend_from_slice(b);
    }
    dst
}

/// relu of a fused layer's (rows × n) pre-activation, in place, as the op's output.
fn relu_output(mut dst: Vec<f32>, rows: usize, n: usize) -> Result<(CpuStorage, Shape)> {
    for v in dst.iter_mut() {
        *v = v.max(0.0);
    }
    Ok((CpuStorage::F32(dst), Shape::from((rows, n))))
}

/// ∂b = 1ᵀ·g of a fused layer (one gemm call).
fn bias_grad(g: &Tensor) -> Result<Tensor> {
    let ones = Tensor::ones((1, g.dim(0)?), g.dtype(), g.device())?;
    ones.apply_op2_no_bwd(
        g,
        &MatMulT {
            transpose_lhs: false,
            transpose_rhs: false,
        },
    )?
    .squeeze(0)
}

/// grad ⊙ 1[res > 0] in one pass (no backward of its own).
struct ReluMask;

impl CustomOp2 for ReluMask {
    fn name(&self) -> &'static str {
        "relu_mask"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let y = contiguous_f32(s1, l1, "output")?;
        let g = contiguous_f32(s2, l2, "gradient")?;
        let out: Vec<f32> = y
            .iter()
            .zip(g)
            .map(|(&y, &g)| if y > 0.0 { g } else { 0.0 })
            .collect();
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

fn relu_mask(res: &Tensor, grad: &Tensor) -> Result<Tensor> {
    if res.device().is_cpu() {
        res.apply_op2_no_bwd(&grad.contiguous()?, &ReluMask)
    } else {
        grad.mul(&res.gt(0.0)?.to_dtype(grad.dtype())?)
    }
}

/// relu(x·W + b) for a sparse data input x: (rows, in) (see [`SparseDenseRelu`]), W: (in, out),
/// b: (out,), on the CPU. The backward pass computes ∂W and ∂b.
pub fn sparse_dense_relu(x: Arc<SparseRows>, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    if !w.device().is_cpu() || w.dtype() != DType::F32 {
        candle_core::bail!("sparse_dense_relu: f32 weights on the CPU only");
    }
    w.apply_op2(b, SparseDenseRelu(x))
}

/// relu(x·W + b) for x: (rows, in), W: (in, out), b: (out,). With `input_grad = false` the
/// backward pass does not compute ∂x (use it when x is data, e.g. the stem's tokens).
pub fn dense_relu(x: &Tensor, w: &Tensor, b: &Tensor, input_grad: bool) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == DType::F32 {
        x.contiguous()?.apply_op3(w, b, DenseRelu { input_grad })
    } else {
        x.matmul(w)?.broadcast_add(b)?.relu()
    }
}
