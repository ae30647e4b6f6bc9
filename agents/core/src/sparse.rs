//! Products whose data operand is mostly zeros, with gemm's bits: the encoder's stem.
//!
//! # Why
//!
//! The stem's input is the BEV cut into tokens (4×4 patches of 15 channels, 240 values), and a
//! BEV is mostly empty: in the smoke and default data 3–5 % of its values are nonzero, a token
//! holds 7–11 nonzero values of 240 on average, and half of the tokens hold none. The stem's
//! forward product and its weight gradient (xᵀ·g) are 40 % of the encoder's arithmetic in
//! training and half of it in evaluation, and ~95 % of that multiplies zeros.
//!
//! # Why the bits are gemm's
//!
//! gemm's x86-64 kernel (AVX2 + FMA, [`crate::numerics`]) computes every element of a product
//! as one chain of fused multiply-adds in increasing order of the reduction index, from +0,
//! within reduction blocks of a fixed depth ([`crate::numerics::matmul_reduction_depth`];
//! upstream's 512 when m ≤ 64 and n ≤ 64), and adds each block's chain to the destination with
//! one more fused multiply-add (β = 1). The kernels here run the same chains, in the same
//! order, over the nonzero terms only. A zero term leaves a chain's value unchanged:
//! fma(+0, w, acc) = acc for every acc except −0, and a chain from +0 never holds −0 (an exact
//! cancellation rounds to +0) unless a product of a positive input with a negative subnormal
//! weight underflows to −0, where the two results could differ in the sign of a zero and in
//! nothing else. The inputs here are rasters / 255 (no infinities, no NaN). So the sparse and
//! the dense products are equal bit for bit (tested against gemm on stem-shaped data, with
//! several reduction blocks).
//!
//! Only CPUs of the [`NumericsClass::X86Fma`] class take these kernels (their fused
//! multiply-adds are gemm's); elsewhere, and for operands with more than
//! [`SPARSE_MAX_DENSITY`] nonzeros, the callers use gemm.
//!
//! # Where it is used, and what it saves
//!
//! [`crate::StateEncoder::forward_u8`] builds the nonzeros straight from the u8 rasters
//! ([`crate::PatchLayout::sparse_tokens`]: no f32 token matrix, which cost as much as the stem's
//! product in evaluation) and runs the stem as [`crate::fused::sparse_dense_relu`]; training,
//! feature caching and evaluation all go through it. Measured on the smoke data's downtown
//! rasters with the default preset's encoder (widths 32-64-128-256, random weights), the same
//! binary with the kernels on and off, three alternations, AMD EPYC (Zen 3, 2 vCPUs): the
//! forward pass of a batch of 24 on one thread (an evaluation step) 0.27–0.30 → 0.16–0.23 ms an
//! image; a training step (batch 64, forward, backward, Adam) 25.6–31.5 → 21.4–23.7 ms on two
//! threads and 36.2–37.7 → 25.6–28.1 ms on one.

use rayon::prelude::*;

use crate::numerics::{matmul_reduction_depth, NumericsClass};

/// The largest share of nonzero values for which the sparse kernels are used: above it a dense
/// gemm is as fast (gemm runs at ~45 GFLOP/s on one Zen 3 core; the sparse loop pays a scan
/// and an indexed load per nonzero).
pub const SPARSE_MAX_DENSITY: f64 = 0.25;

/// Whether this machine's gemm computes with the fused multiply-adds the sparse kernels use.
pub fn available() -> bool {
    static AVAILABLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *AVAILABLE.get_or_init(|| NumericsClass::detect() == NumericsClass::X86Fma)
}

/// Some consecutive rows of a [`SparseRows`]: their row starts (from 0, one more than the rows)
/// and their (column, value) entries.
pub type RowsPart = (Vec<usize>, Vec<(u32, f32)>);

/// A row-major matrix kept as its nonzero entries, row by row, in column order.
#[derive(Clone, Debug, Default)]
pub struct SparseRows {
    /// Columns of the matrix.
    cols: usize,
    /// Entry range of each row: row r is `entries[starts[r]..starts[r + 1]]`.
    starts: Vec<usize>,
    /// (column, value) of the nonzero entries.
    entries: Vec<(u32, f32)>,
}

impl SparseRows {
    /// The nonzero entries of `x` (rows × cols, row-major), or `None` when more than
    /// `max_density` of its values are nonzero (a plain scan: the encoder builds its input
    /// from the rasters instead, [`crate::PatchLayout::sparse_tokens`]).
    pub fn from_dense(x: &[f32], cols: usize, max_density: f64) -> Option<Self> {
        assert!(
            cols > 0 && x.len() % cols == 0,
            "sparse rows: {} values, {cols} columns",
            x.len()
        );
        let rows = x.len() / cols;
        let budget = (max_density * x.len() as f64) as usize;
        let mut starts = Vec::with_capacity(rows + 1);
        let mut entries = Vec::with_capacity(budget.min(x.len()) + 1);
        starts.push(0);
        for row in x.chunks_exact(cols) {
            for (c, &v) in row.iter().enumerate() {
                if v != 0.0 {
                    entries.push((c as u32, v));
                }
            }
            if entries.len() > budget {
                return None;
            }
            starts.push(entries.len());
        }
        Some(Self {
            cols,
            starts,
            entries,
        })
    }

    /// The rows of `parts` one after another, for matrices built in parallel pieces.
    pub fn concat(cols: usize, parts: Vec<RowsPart>) -> Self {
        let total = parts.iter().map(|(_, e)| e.len()).sum();
        let rows = parts.iter().map(|(s, _)| s.len() - 1).sum::<usize>();
        let mut starts = Vec::with_capacity(rows + 1);
        let mut entries = Vec::with_capacity(total);
        starts.push(0);
        for (part_starts, part_entries) in parts {
            let base = entries.len();
            debug_assert!(part_entries.iter().all(|&(c, _)| (c as usize) < cols));
            starts.extend(part_starts[1..].iter().map(|&s| base + s));
            entries.extend(part_entries);
        }
        Self {
            cols,
            starts,
            entries,
        }
    }

    /// Rows of the matrix.
    pub fn rows(&self) -> usize {
        self.starts.len() - 1
    }

    /// Columns of the matrix.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Share of nonzero values.
    pub fn density(&self) -> f64 {
        self.entries.len() as f64 / (self.rows() * self.cols).max(1) as f64
    }

    /// The matrix with its zeros, row-major.
    pub fn to_dense(&self) -> Vec<f32> {
        let mut x = vec![0f32; self.rows() * self.cols];
        for r in 0..self.rows() {
            for &(c, v) in self.row(r) {
                x[r * self.cols + c as usize] = v;
            }
        }
        x
    }

    fn row(&self, r: usize) -> &[(u32, f32)] {
        &self.entries[self.starts[r]..self.starts[r + 1]]
    }
}

/// The depth of gemm's reduction blocks for an (m × k)·(k × n) f32 product.
fn reduction_block(m: usize, n: usize, k: usize) -> usize {
    if m <= 64 && n <= 64 {
        k.min(512)
    } else {
        matmul_reduction_depth(m, n, k)
    }
}

/// Whether gemm computes an (m × k)·(k × n) product with its blocked kernel (the only path
/// whose order the kernels here follow): not its horizontal kernel for tiny outputs, not its
/// k ≤ 2 and matrix-vector special cases.
fn blocked_kernel_path(m: usize, n: usize, k: usize) -> bool {
    m > 1 && n > 1 && k > 2 && m * n > 16 * 16
}

/// Threads for `work` fused multiply-adds: candle's thread count from 2^20 up (where a rayon
/// hand-off pays), else one. The split never changes an element's order of summation.
fn threads_for(work: usize) -> usize {
    let threads = candle_core::utils::get_num_threads();
    if threads > 1 && work >= 1 << 20 {
        threads
    } else {
        1
    }
}

/// dst (rows × n, row-major) ← dst + x·W, with gemm's bits for `gemm_into(.., accumulate =
/// true, ..)`: x sparse (rows × k), W dense (k × n, row-major). `None` (dst untouched) when
/// this machine or shape does not take the sparse kernel. Rows are split across threads.
pub fn accumulate_product(x: &SparseRows, w: &[f32], n: usize, dst: &mut [f32]) -> Option<()> {
    let (rows, k) = (x.rows(), x.cols());
    if !available() || !blocked_kernel_path(rows, n, k) {
        return None;
    }
    assert_eq!(w.len(), k * n, "sparse product: W is not {k} × {n}");
    assert_eq!(
        dst.len(),
        rows * n,
        "sparse product: dst is not {rows} × {n}"
    );
    let block = reduction_block(rows, n, k);
    let threads = threads_for(x.entries.len() * n);
    let chunk = rows.div_ceil(threads).max(1);
    dst.par_chunks_mut(chunk * n)
        .enumerate()
        .for_each(|(i, out)| {
            // SAFETY: `available()` checked that the CPU has AVX2 and FMA.
            unsafe { fma::accumulate_product(x, i * chunk, w, n, block, out) }
        });
    Some(())
}

/// dst (k × n, row-major) ← xᵀ·g with gemm's bits for a product that does not read dst: x
/// sparse (rows × k), g dense (rows × n, row-major). `None` when this machine or shape does not
/// take the sparse kernel. Output columns are split across threads (every thread meets every
/// nonzero of x, whose columns cluster: the BEV's road channel holds most of them).
pub fn transposed_product(x: &SparseRows, g: &[f32], n: usize) -> Option<Vec<f32>> {
    let (rows, k) = (x.rows(), x.cols());
    if !available() || !blocked_kernel_path(k, n, rows) {
        return None;
    }
    assert_eq!(g.len(), rows * n, "sparse product: g is not {rows} × {n}");
    let block = reduction_block(k, n, rows);
    let threads = threads_for(x.entries.len() * n).min(n.div_ceil(8));
    let width = n.div_ceil(threads);
    let mut parts: Vec<(usize, Vec<f32>)> = (0..n.div_ceil(width))
        .into_par_iter()
        .map(|i| {
            let cols = i * width..((i + 1) * width).min(n);
            let mut part = vec![0f32; k * cols.len()];
            // SAFETY: `available()` checked that the CPU has AVX2 and FMA.
            unsafe { fma::transposed_product(x, g, n, cols.clone(), block, &mut part) };
            (cols.start, part)
        })
        .collect();
    if parts.len() == 1 {
        return parts.pop().map(|(_, all)| all);
    }
    let mut dst = vec![0f32; k * n];
    for (start, part) in &parts {
        let w = part.len() / k.max(1);
        for (d, p) in dst.chunks_exact_mut(n).zip(part.chunks_exact(w)) {
            d[*start..*start + w].copy_from_slice(p);
        }
    }
    Some(dst)
}

#[cfg(target_arch = "x86_64")]
mod fma {
    //! The kernels, compiled with FMA so that `mul_add` is one `vfmadd` (as gemm's kernel).

    use super::SparseRows;

    /// acc ← fma(a, x, acc) element by element, eight lanes at a time.
    #[inline(always)]
    fn axpy(acc: &mut [f32], a: f32, x: &[f32]) {
        let mut lanes = acc.chunks_exact_mut(8);
        let mut values = x.chunks_exact(8);
        for (o, v) in (&mut lanes).zip(&mut values) {
            for (o, &v) in o.iter_mut().zip(v) {
                *o = a.mul_add(v, *o);
            }
        }
        for (o, &v) in lanes.into_remainder().iter_mut().zip(values.remainder()) {
            *o = a.mul_add(v, *o);
        }
    }

    /// dst ← fma(1, acc, dst) element by element: gemm's write-back of a block with β = 1.
    #[inline(always)]
    fn add_block(dst: &mut [f32], acc: &[f32]) {
        for (d, &a) in dst.iter_mut().zip(acc) {
            *d = 1f32.mul_add(a, *d);
        }
    }

    /// Rows `first ..` of dst ← dst + x·W (dst holds whole rows of n values).
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn accumulate_product(
        x: &SparseRows,
        first: usize,
        w: &[f32],
        n: usize,
        block: usize,
        dst: &mut [f32],
    ) {
        let mut acc = vec![0f32; n];
        for (r, out) in dst.chunks_exact_mut(n).enumerate() {
            let entries = x.row(first + r);
            let mut e = 0;
            let mut depth = 0;
            while depth < x.cols() {
                let end = (depth + block).min(x.cols()) as u32;
                acc.fill(0.0);
                while e < entries.len() && entries[e].0 < end {
                    let (c, v) = entries[e];
                    let c = c as usize;
                    axpy(&mut acc, v, &w[c * n..(c + 1) * n]);
                    e += 1;
                }
                // Also for a block of zeros: gemm adds its +0 chain too (which turns a −0 in
                // dst into +0).
                add_block(out, &acc);
                depth += block;
            }
        }
    }

    /// Columns `cols` of xᵀ·g into dst (k × cols.len(), row-major).
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn transposed_product(
        x: &SparseRows,
        g: &[f32],
        n: usize,
        cols: std::ops::Range<usize>,
        block: usize,
        dst: &mut [f32],
    ) {
        let width = cols.len();
        let rows = x.rows();
        let mut acc = vec![0f32; dst.len()];
        let mut start = 0;
        while start < rows {
            let end = (start + block).min(rows);
            for r in start..end {
                let gr = &g[r * n + cols.start..r * n + cols.end];
                for &(c, v) in x.row(r) {
                    let c = c as usize;
                    axpy(&mut acc[c * width..(c + 1) * width], v, gr);
                }
            }
            // gemm writes the first block as β·acc (exact for β = 1) and adds each later one
            // with one fused multiply-add.
            if start == 0 {
                dst.copy_from_slice(&acc);
            } else {
                add_block(dst, &acc);
            }
            acc.fill(0.0);
            start = end;
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod fma {
    //! Never called: [`super::available`] is false off x86-64.

    use super::SparseRows;

    pub(super) unsafe fn accumulate_product(
        _: &SparseRows,
        _: usize,
        _: &[f32],
        _: usize,
        _: usize,
        _: &mut [f32],
    ) {
        unreachable!("sparse kernels need x86-64 FMA")
    }

    pub(super) unsafe fn transposed_product(
        _: &SparseRows,
        _: &[f32],
        _: usize,
        _: std::ops::Range<usize>,
        _: usize,
        _: &mut [f32],
    ) {
        unreachable!("sparse kernels need x86-64 FMA")
    }
}
