//! The state encoder: BEV raster + measurement vector → one feature vector f(s) ∈ R^256.
//!
//! # Architecture: a patch-merge network written as matmuls
//!
//! The BEV (C×S×S u8, 15×64×64 by default) is cut into non-overlapping P×P patches (P = 4:
//! 16×16 tokens of C·P² = 240 values), and then
//!
//! | layer | op | rows (per image) × in → out (defaults) |
//! |---|---|---|
//! | stem | patch P×P, stride P (`Linear` on each token) + ReLU | 256 × 240 → 32 |
//! | merge 1 | 2×2 patch-merge, stride 2 + ReLU | 64 × 128 → 64 |
//! | merge 2 | 2×2 patch-merge, stride 2 + ReLU | 16 × 256 → 64 |
//! | merge 3 | 2×2 patch-merge, stride 2 + ReLU | 4 × 256 → 64 |
//! | flatten | G×G×w → image feature + ReLU | 1 × 256 → 256 |
//! | measurements | MLP M → 64 → 64, ReLU | |
//! | fusion | concat(256, 64) → 256 + ReLU | |
//!
//! Every layer is a convolution whose kernel equals its stride (a "patchify" / 2×2 stride-2
//! conv with no overlap), i.e. the same receptive-field pyramid as a 4-layer stride-2 CNN,
//! and each is **one `(B·rows, in) × (in, out)` matmul**. The trick that makes it fast is the
//! token order: [`PatchLayout`] writes the tokens of each image in a hierarchical Z-order
//! (Morton order inside each cell of the final G×G grid), so the four children of every 2×2
//! merge are four *consecutive* rows. A merge is then a free `reshape((rows/4, 4·w))` of a
//! contiguous tensor: the whole forward and backward pass has no `permute`, no `contiguous`
//! copy, no im2col and no conv kernel, only matmuls, bias adds and ReLUs. The reordering of
//! the input happens once, on the host, fused with the u8 → f32/255 conversion (one gathered
//! pass over the batch), and the stem's input needs no gradient.
//!
//! The BEV is mostly zeros (3–5 % of its values nonzero), so on the machines whose matmuls the
//! project reproduces, [`StateEncoder::forward_u8`] skips the token matrix altogether: it reads
//! the rasters' nonzeros ([`PatchLayout::sparse_tokens`]) and the stem multiplies only those
//! ([`crate::sparse`]), with the dense path's bits.
//!
//! Sizes other than 64 work when S = P · 2^L · G for L = `widths.len() − 1` merges and some
//! final grid G (192 px with P = 4 and four widths gives G = 6).
//!
//! # Measured speed
//!
//! Training step = u8 batch → tokens, forward, MSE loss on a linear head to 2 actions,
//! backward, Adam; 15×64×64, batch 64, this machine class (2 vCPUs), release build, from
//! `perf train --json` and `cargo run --release -p agent-core --example encoder_alternatives`:
//!
//! Measured 2025-12-16 with `RAYON_NUM_THREADS=2 benchmark perf train --json` (release,
//! `CANDLE_NUM_THREADS=1`), on the shared 2-vCPU development machine while other engineers'
//! builds were running: the figures swing by 2.5× with the load average, so read the best run as
//! the closest to a quiet machine and the spread as noise, not as a property of the code.
//!
//! | run | load avg (1 min) | images/s | step ms | convert | forward | backward | Adam |
//! |---|---|---|---|---|---|---|---|
//! | per-byte index gather (before) | ≈ 6 | 890 | 71.9 | 14.1 | 18.9 | 37.0 | 1.9 |
//! | row gather (current) | ≈ 5 | 618 | 103.6 | 18.2 | 29.1 | 54.4 | 1.9 |
//! | row gather | 2.6 → 4.7 | 1009 | 63.4 | 10.9 | 17.2 | 33.5 | 1.8 |
//! | row gather | ≈ 1 → rising | 595 | 107.5 | 18.1 | 25.1 | 61.4 | 2.9 |
//! | row gather | 1.8 | **1498** | 42.7 | 7.9 | 10.6 | 22.5 | 1.7 |
//! | row gather | 1.6 | 965 | 66.4 | 12.2 | 15.3 | 36.7 | 2.2 |
//!
//! 201,954 parameters. The best run clears the 1,000 images/s target (DESIGN §9: candle's stock
//! conv2d CNN 70–130 images/s, PyTorch 1,600–1,950 on this machine class); loaded runs do not.
//! The row gather (per token, C·P runs of P contiguous pixels instead of one scattered index per
//! value) replaced the per-byte index table; its gain could not be separated from the load
//! noise here. Re-measure on a quiet machine before quoting a single figure.
//!
//! # Threads
//!
//! candle's CPU matmul (the `gemm` crate) runs on rayon's global pool with
//! `RAYON_NUM_THREADS` threads (else the physical core count); `CANDLE_NUM_THREADS` only sizes
//! candle's separate barrier pool, used by quantised kernels, not by f32 training. Elementwise
//! ops are single-threaded. The host-side token gather uses rayon too.

use std::mem::MaybeUninit;
use std::sync::Arc;
use std::time::Instant;

use candle_core::{Device, Module, Result, Tensor};
use candle_nn::VarMap;
use rayon::prelude::*;

use crate::nn::{Activation, Linear, Mlp, ParamBuilder};
use crate::optim::{Adam, AdamConfig};
use crate::rng::{agent_rng, AgentRng};
use crate::sparse::{self, RowsPart, SparseRows, SPARSE_MAX_DENSITY};

/// The encoder's shape.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EncoderConfig {
    /// BEV channels C (default: 15, Roach's layout).
    pub channels: usize,
    /// BEV side S [px] (default: 64, the CPU default; the paper's is 192).
    pub size: usize,
    /// Stem patch side P [px] (default: 4).
    pub patch: usize,
    /// Output widths of the stem and of each 2×2 merge (default: [32, 64, 64, 64]).
    pub widths: Vec<usize>,
    /// Width of the image feature after the flatten layer (default: 256).
    pub image_feature: usize,
    /// Length M of the measurement vector (default: 6, Roach's throttle, steer, brake, gear,
    /// vx, vy); 0 disables the measurement branch.
    pub measurement_dim: usize,
    /// The entries of the measurement vector the measurement MLP reads, by index (default:
    /// empty, all M). The benchmark's presets read only the speed (`[4, 5]` of Roach's
    /// vector): a policy that also sees its previous action learns to copy it and never
    /// leaves a standstill (the "copycat" form of causal confusion; de Haan et al. 2019,
    /// Wen et al. 2020).
    pub measurement_inputs: Vec<usize>,
    /// Hidden width of the measurement MLP (default: 64).
    pub measurement_hidden: usize,
    /// Width of the output feature f(s) (default: 256).
    pub feature: usize,
}

impl EncoderConfig {
    /// Width of the measurement MLP's input: the selected entries, or all M.
    pub fn measurement_width(&self) -> usize {
        if self.measurement_inputs.is_empty() {
            self.measurement_dim
        } else {
            self.measurement_inputs.len()
        }
    }

    /// The selected entries of `n` measurement rows of M values (all of them when no
    /// selection is set), row after row.
    pub fn select_measurements(&self, rows: &[f32], n: usize) -> Result<Vec<f32>> {
        let m = self.measurement_dim;
        if rows.len() != n * m {
            candle_core::bail!("{} measurement values are not {n} rows of {m}", rows.len());
        }
        if let Some(&bad) = self.measurement_inputs.iter().find(|&&i| i >= m) {
            candle_core::bail!("measurement_inputs names entry {bad} of a {m}-entry vector");
        }
        if self.measurement_inputs.is_empty() {
            return Ok(rows.to_vec());
        }
        let mut out = Vec::with_capacity(n * self.measurement_inputs.len());
        for r in rows.chunks(m.max(1)).take(n) {
            out.extend(self.measurement_inputs.iter().map(|&i| r[i]));
        }
        Ok(out)
    }
}

impl Default for EncoderConfig {
    fn default() -> Self {
        Self {
            channels: 15,
            size: 64,
            patch: 4,
            widths: vec![32, 64, 64, 64],
            image_feature: 256,
            measurement_dim: 6,
            measurement_inputs: Vec::new(),
            measurement_hidden: 64,
            feature: 256,
        }
    }
}

/// Where each input pixel goes in the token matrix: the hierarchical Z-order described in the
/// module docs, plus the u8 → f32 conversion.
#[derive(Clone, Debug)]
pub struct PatchLayout {
    channels: usize,
    size: usize,
    patch: usize,
    levels: usize,
    grid: usize,
    /// For the patch at (ty, tx) of the raster's grid of patches (row-major), its token's
    /// index r in the image's token order (the hierarchical Z-order).
    token_of_patch: Vec<u32>,
}

impl PatchLayout {
    /// The layout for C×S×S rasters, P×P patches and `levels` 2×2 merges.
    pub fn new(channels: usize, size: usize, patch: usize, levels: usize) -> Result<Self> {
        let cells = 1usize << levels;
        if patch == 0 || size % (patch * cells) != 0 {
            candle_core::bail!("BEV size {size} is not a multiple of patch {patch} × 2^{levels}");
        }
        let side = size / patch; // tokens per side
        let grid = side / cells;
        let per_cell = cells * cells;
        let mut token_of_patch = vec![0u32; side * side];
        for r in 0..side * side {
            let (g, m) = (r / per_cell, r % per_cell);
            let (gy, gx) = (g / grid, g % grid);
            let (mut ly, mut lx) = (0, 0);
            for j in 0..levels {
                ly |= ((m >> (2 * j + 1)) & 1) << j;
                lx |= ((m >> (2 * j)) & 1) << j;
            }
            let (ty, tx) = (gy * cells + ly, gx * cells + lx);
            token_of_patch[ty * side + tx] = r as u32;
        }
        Ok(Self {
            channels,
            size,
            patch,
            levels,
            grid,
            token_of_patch,
        })
    }

    /// The layout an encoder config implies.
    pub fn for_config(cfg: &EncoderConfig) -> Result<Self> {
        if cfg.widths.is_empty() {
            candle_core::bail!("encoder needs at least the stem width");
        }
        Self::new(cfg.channels, cfg.size, cfg.patch, cfg.widths.len() - 1)
    }

    /// Values per raster, C·S·S.
    pub fn image_len(&self) -> usize {
        self.channels * self.size * self.size
    }

    /// Tokens per image, (S/P)².
    pub fn tokens(&self) -> usize {
        let s = self.size / self.patch;
        s * s
    }

    /// Values per token, C·P².
    pub fn token_dim(&self) -> usize {
        self.channels * self.patch * self.patch
    }

    /// The side G of the grid left after all merges.
    pub fn grid(&self) -> usize {
        self.grid
    }

    /// Number of 2×2 merges.
    pub fn levels(&self) -> usize {
        self.levels
    }

    /// Writes one raster (C·S·S u8, channel-major) as tokens/255 into `out`.
    pub fn write_image(&self, bev: &[u8], out: &mut [f32]) {
        // SAFETY: `MaybeUninit<f32>` has f32's layout, and only initialised values are written
        // through the cast, so `out` stays initialised.
        let out = unsafe { &mut *(out as *mut [f32] as *mut [MaybeUninit<f32>]) };
        self.write_image_uninit(bev, out);
    }

    /// [`PatchLayout::write_image`] into memory that need not be initialised: every one of
    /// the C·S·S values of `out` is written exactly once (the token order is a permutation of
    /// the raster's patches and each patch's C·P² values are its C·P rows of P pixels).
    fn write_image_uninit(&self, bev: &[u8], out: &mut [MaybeUninit<f32>]) {
        assert_eq!(bev.len(), self.image_len(), "raster length");
        assert_eq!(out.len(), self.image_len(), "token buffer length");
        // The common patch sides get a copy of the loop with P a constant (its runs become
        // fixed-size moves): 31 µs a 15×64×64 image against 43–46 µs for the per-token gather
        // through a lookup table this replaced (2-core AMD EPYC, one thread).
        match self.patch {
            2 => self.write_runs(bev, out, 2),
            4 => self.write_runs(bev, out, 4),
            8 => self.write_runs(bev, out, 8),
            p => self.write_runs(bev, out, p),
        }
    }

    /// [`PatchLayout::write_image`]'s loop: row by row, each raster row cut into its S/P runs
    /// of P pixels, each run converted (`v as f32 / 255.0`) straight into its token (row y of
    /// channel c lands at offset c·P² + (y mod P)·P of the tokens of patch row y / P), so
    /// the reads are contiguous. Inlined into each call so that a constant P specialises it.
    #[inline(always)]
    fn write_runs(&self, bev: &[u8], out: &mut [MaybeUninit<f32>], p: usize) {
        let s = self.size;
        let (k, side) = (self.token_dim(), s / p);
        for (c, channel) in bev.chunks_exact(s * s).enumerate() {
            for (y, row) in channel.chunks_exact(s).enumerate() {
                let at = c * p * p + (y % p) * p;
                let tokens = &self.token_of_patch[(y / p) * side..][..side];
                for (run, &r) in row.chunks_exact(p).zip(tokens) {
                    let dst = &mut out[r as usize * k + at..][..p];
                    for (d, &v) in dst.iter_mut().zip(run) {
                        d.write(v as f32 / 255.0);
                    }
                }
            }
        }
    }

    /// A batch of rasters (n·C·S·S u8, image after image) as the nonzero values of the stem's
    /// input (the rows and values of [`PatchLayout::batch_tensor`], zeros left out), or `None`
    /// when more than [`SPARSE_MAX_DENSITY`] of them are nonzero. A BEV is mostly empty (3–5 %
    /// nonzero in the presets' data), so this skips both the f32 conversion of every zero and
    /// the stem's products with them; images are converted in parallel.
    pub fn sparse_tokens(&self, bevs: &[u8]) -> Result<Option<SparseRows>> {
        let len = self.image_len();
        if bevs.len() % len != 0 {
            candle_core::bail!(
                "batch of {} bytes is not a whole number of {len}-byte rasters",
                bevs.len()
            );
        }
        let budget = (SPARSE_MAX_DENSITY * len as f64) as usize;
        let parts: Option<Vec<_>> = bevs
            .par_chunks(len)
            .map(|bev| self.image_nonzeros(bev, budget))
            .collect();
        Ok(parts.map(|parts| SparseRows::concat(self.token_dim(), parts)))
    }

    /// One raster's tokens as (row starts, (column, value) entries), or `None` past `budget`
    /// entries. Column c·P² + dy·P + dx of token r holds pixel (dy, dx) of channel c of r's
    /// patch, as in [`PatchLayout::write_image`], and the value is `v as f32 / 255.0`. Two
    /// passes over the raster (count per token, then place); a token's entries come in column
    /// order because the placing pass reads the raster channel by channel and row by row. Both
    /// passes read 8-byte words with bit tricks instead of a branch per byte or word (the count
    /// pass where [`PatchLayout::has_word_runs`], else through the placing pass's scan):
    /// 48–56 µs a 15×64×64 BEV in cache against
    /// 58–65 µs for the byte loop that skipped zero words, 58–60 against 70–81 µs read from
    /// memory (one thread, AMD EPYC, smoke-preset rasters, alternated).
    fn image_nonzeros(&self, bev: &[u8], budget: usize) -> Option<RowsPart> {
        static LEVELS: std::sync::OnceLock<[f32; 256]> = std::sync::OnceLock::new();
        let levels = LEVELS.get_or_init(|| std::array::from_fn(|v| v as f32 / 255.0));
        assert_eq!(bev.len(), self.image_len(), "raster length");
        let tokens = self.tokens();
        let mut starts = vec![0usize; tokens + 1];
        if self.has_word_runs() {
            self.count_by_words(bev, &mut starts[1..]);
        } else {
            self.each_nonzero(bev, |token, _, _| starts[token + 1] += 1);
        }
        for t in 0..tokens {
            starts[t + 1] += starts[t];
        }
        if starts[tokens] > budget {
            return None;
        }
        let mut entries = vec![(0u32, 0f32); starts[tokens]];
        let mut next = starts[..tokens].to_vec();
        self.each_nonzero(bev, |token, col, v| {
            entries[next[token]] = (col, levels[v as usize]);
            next[token] += 1;
        });
        Some((starts, entries))
    }

    /// Whether [`PatchLayout::count_by_words`] serves this layout: patch side 4, rows of whole
    /// 8-byte words (two 4-pixel runs, one token each) and tokens of at most 255 values
    /// (C ≤ 15: it sums a token's nonzeros in one byte).
    fn has_word_runs(&self) -> bool {
        self.patch == 4 && self.size % 8 == 0 && self.token_dim() < 256
    }

    /// Adds each token's number of nonzero values to `counts[token]`, without a branch on the
    /// raster's contents (a zero test mispredicts often on a BEV): patch row by patch row, the
    /// 0/1 nonzero flags of its 4·C raster rows summed per pixel column in the bytes of one
    /// u64 per word, then each word's two 4-byte halves summed into their tokens.
    fn count_by_words(&self, bev: &[u8], counts: &mut [usize]) {
        const P: usize = 4;
        let s = self.size;
        let side = s / P;
        let mut sums = vec![0u64; s / 8];
        for py in 0..side {
            sums.fill(0);
            for channel in bev.chunks_exact(s * s) {
                for row in channel[py * P * s..][..P * s].chunks_exact(s) {
                    for (sum, word) in sums.iter_mut().zip(row.chunks_exact(8)) {
                        *sum += nonzero_bytes(word) >> 7;
                    }
                }
            }
            let tokens = &self.token_of_patch[py * side..][..side];
            for (pair, &sum) in tokens.chunks_exact(2).zip(&sums) {
                // The four bytes of a half summed into its top byte: no partial sum carries
                // out of its byte, as the whole is a token's count, ≤ 16·C < 256.
                let bytes = |half: u32| (half.wrapping_mul(0x0101_0101) >> 24) as usize;
                counts[pair[0] as usize] += bytes(sum as u32);
                counts[pair[1] as usize] += bytes((sum >> 32) as u32);
            }
        }
    }

    /// Calls `f(token, column, value)` for every nonzero byte of a raster, in memory order:
    /// each raster row's (up to) 64-pixel segments as a bit mask of their nonzero pixels (8-byte
    /// words through [`nonzero_bytes`], a tail shorter than a word byte by byte; one branch per
    /// segment, not per byte), then its set bits. The common patch side 4 gets its own copy of
    /// the loop, without divisions.
    #[inline(always)]
    fn each_nonzero(&self, bev: &[u8], f: impl FnMut(usize, u32, u8)) {
        match self.patch {
            4 => self.each_nonzero_with(bev, 4, f),
            p => self.each_nonzero_with(bev, p, f),
        }
    }

    /// [`PatchLayout::each_nonzero`]'s loop for patch side `p`.
    #[inline(always)]
    fn each_nonzero_with(&self, bev: &[u8], p: usize, mut f: impl FnMut(usize, u32, u8)) {
        let s = self.size;
        let side = s / p;
        for (c, channel) in bev.chunks_exact(s * s).enumerate() {
            for (y, row) in channel.chunks_exact(s).enumerate() {
                let col = ((c * p + y % p) * p) as u32;
                let tokens = &self.token_of_patch[(y / p) * side..][..side];
                for (k, segment) in row.chunks(64).enumerate() {
                    let words = segment.chunks_exact(8);
                    let tail = words.remainder();
                    let mut mask = 0u64;
                    for (w, word) in words.enumerate() {
                        // The word's high bits gathered into one byte (bit i: pixel i).
                        let bits = nonzero_bytes(word).wrapping_mul(0x0002_0408_1020_4081) >> 56;
                        mask |= bits << (8 * w);
                    }
                    let at = segment.len() - tail.len();
                    for (i, &v) in tail.iter().enumerate() {
                        mask |= u64::from(v != 0) << (at + i);
                    }
                    while mask != 0 {
                        let x = 64 * k + mask.trailing_zeros() as usize;
                        f(tokens[x / p] as usize, col + (x % p) as u32, row[x]);
                        mask &= mask - 1;
                    }
                }
            }
        }
    }

    /// A batch of rasters (n·C·S·S u8, image after image) as the stem's input tensor
    /// (n·tokens, token_dim), images converted in parallel.
    pub fn batch_tensor(&self, bevs: &[u8], device: &Device) -> Result<Tensor> {
        let len = self.image_len();
        if bevs.len() % len != 0 {
            candle_core::bail!(
                "batch of {} bytes is not a whole number of {len}-byte rasters",
                bevs.len()
            );
        }
        let n = bevs.len() / len;
        // No zero fill first (a memset of the whole batch, ~4 % of an evaluation step's
        // profile): every value is written once by `write_image_uninit`.
        let mut out: Vec<f32> = Vec::with_capacity(bevs.len());
        out.spare_capacity_mut()[..bevs.len()]
            .par_chunks_mut(len)
            .zip(bevs.par_chunks(len))
            .for_each(|(o, b)| self.write_image_uninit(b, o));
        // SAFETY: the n images' `write_image_uninit` calls above wrote all n·len values.
        unsafe { out.set_len(bevs.len()) };
        Tensor::from_vec(out, (n * self.tokens(), self.token_dim()), device)
    }
}

/// The 8 bytes of `word` as a little-endian u64 (byte i at bits 8i..8i + 8) with only the high
/// bit of every nonzero byte set: (b & 0x7F) + 0x7F carries into bit 7 exactly when
/// b & 0x7F ≠ 0, and `| x` adds b = 0x80; no sum leaves its byte.
fn nonzero_bytes(word: &[u8]) -> u64 {
    const LOW7: u64 = 0x7F7F_7F7F_7F7F_7F7F;
    let x = u64::from_le_bytes(word.try_into().expect("an 8-byte word"));
    (((x & LOW7) + LOW7) | x) & !LOW7
}

/// BEV encoder + measurement MLP → feature (see the module docs).
#[derive(Clone, Debug)]
pub struct StateEncoder {
    config: EncoderConfig,
    layout: Arc<PatchLayout>,
    stem: Linear,
    merges: Vec<Linear>,
    flatten: Linear,
    measurements: Option<Mlp>,
    fusion: Linear,
}

impl StateEncoder {
    /// Builds the encoder; variables are `stem`, `merge{i}`, `flatten`, `meas`, `fusion`.
    pub fn new(pb: &ParamBuilder, config: &EncoderConfig) -> Result<Self> {
        let layout = Arc::new(PatchLayout::for_config(config)?);
        let w = &config.widths;
        let stem = Linear::new(&pb.pp("stem"), layout.token_dim(), w[0])?;
        let merges = (1..w.len())
            .map(|i| Linear::new(&pb.pp(&format!("merge{i}")), 4 * w[i - 1], w[i]))
            .collect::<Result<Vec<_>>>()?;
        let g = layout.grid();
        let flatten = Linear::new(
            &pb.pp("flatten"),
            g * g * w[w.len() - 1],
            config.image_feature,
        )?;
        if let Some(&bad) = config
            .measurement_inputs
            .iter()
            .find(|&&i| i >= config.measurement_dim)
        {
            candle_core::bail!(
                "measurement_inputs names entry {bad} of a {}-entry measurement vector",
                config.measurement_dim
            );
        }
        let (measurements, fused_in) = if config.measurement_width() > 0 {
            let h = config.measurement_hidden;
            let mlp = Mlp::new(
                &pb.pp("meas"),
                config.measurement_width(),
                &[h],
                h,
                Activation::Relu,
            )?;
            (Some(mlp), config.image_feature + h)
        } else {
            (None, config.image_feature)
        };
        let fusion = Linear::new(&pb.pp("fusion"), fused_in, config.feature)?;
        Ok(Self {
            config: config.clone(),
            layout,
            stem,
            merges,
            flatten,
            measurements,
            fusion,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &EncoderConfig {
        &self.config
    }

    /// The token layout its input must have.
    pub fn layout(&self) -> &PatchLayout {
        &self.layout
    }

    /// Width of the output feature.
    pub fn feature_dim(&self) -> usize {
        self.config.feature
    }

    /// The image branch alone: tokens (B·tokens, token_dim) → (B, image_feature).
    pub fn encode_image(&self, tokens: &Tensor) -> Result<Tensor> {
        // The tokens are data: no gradient for the stem's input.
        self.encode_from_stem(self.stem.forward_relu(tokens, false)?)
    }

    /// The image branch after the stem: the merges and the flatten layer.
    fn encode_from_stem(&self, mut h: Tensor) -> Result<Tensor> {
        for m in &self.merges {
            let (rows, w) = h.dims2()?;
            h = m.forward_relu(&h.reshape((rows / 4, 4 * w))?, true)?;
        }
        let (rows, w) = h.dims2()?;
        let g2 = self.layout.grid() * self.layout.grid();
        self.flatten
            .forward_relu(&h.reshape((rows / g2, g2 * w))?, true)
    }

    /// f(s): tokens (B·tokens, token_dim) from [`PatchLayout::batch_tensor`] and normalised
    /// measurements (B, M) → (B, feature).
    pub fn forward(&self, tokens: &Tensor, measurements: &Tensor) -> Result<Tensor> {
        self.fuse(self.encode_image(tokens)?, measurements)
    }

    /// The measurement branch and the fusion layer on the image feature.
    fn fuse(&self, img: Tensor, measurements: &Tensor) -> Result<Tensor> {
        let fused = match &self.measurements {
            Some(mlp) => Tensor::cat(&[img, mlp.forward(measurements)?.relu()?], 1)?,
            None => img,
        };
        self.fusion.forward_relu(&fused, true)
    }

    /// f(s) straight from u8 rasters (B·C·S·S) and measurements (B, M). On a CPU that runs
    /// the [`crate::sparse`] kernels the stem reads the rasters' nonzeros
    /// ([`PatchLayout::sparse_tokens`]) and gives the same bits as the dense path.
    pub fn forward_u8(&self, bevs: &[u8], measurements: &Tensor) -> Result<Tensor> {
        if measurements.device().is_cpu() && sparse::available() {
            if let Some(tokens) = self.layout.sparse_tokens(bevs)? {
                let h = self.stem.forward_relu_sparse(Arc::new(tokens))?;
                return self.fuse(self.encode_from_stem(h)?, measurements);
            }
        }
        let tokens = self.layout.batch_tensor(bevs, measurements.device())?;
        self.forward(&tokens, measurements)
    }
}

/// The result of [`encoder_train_throughput`].
#[derive(Clone, Debug, serde::Serialize)]
pub struct Throughput {
    /// Images per second over the timed steps.
    pub images_per_sec: f64,
    /// Mean milliseconds per step.
    pub step_ms: f64,
    /// Mean milliseconds in the u8 → token conversion.
    pub convert_ms: f64,
    /// Mean milliseconds in the forward pass (with the loss).
    pub forward_ms: f64,
    /// Mean milliseconds in `backward`.
    pub backward_ms: f64,
    /// Mean milliseconds in the Adam step.
    pub adam_ms: f64,
    /// Trainable parameters.
    pub parameters: usize,
}

/// Times the encoder's training step: `warmup` untimed then `steps` timed steps of (u8 batch
/// → tokens, forward, MSE on a linear head to 2 actions, backward, Adam) at batch `batch`,
/// on random rasters and targets drawn from `seed`.
pub fn encoder_train_throughput(
    config: &EncoderConfig,
    batch: usize,
    warmup: usize,
    steps: usize,
    seed: u64,
) -> Result<Throughput> {
    let device = Device::Cpu;
    let vm = VarMap::new();
    let pb = ParamBuilder::new(&vm, agent_rng(seed), &device);
    let enc = StateEncoder::new(&pb.pp("encoder"), config)?;
    let head = Linear::new(&pb.pp("head"), config.feature, 2)?;
    let mut adam = Adam::new(&vm, AdamConfig::default())?;
    let parameters = vm.all_vars().iter().map(|v| v.elem_count()).sum();

    let mut rng: AgentRng = agent_rng(seed ^ 1);
    let pool = 4;
    let image_len = enc.layout().image_len();
    let bevs: Vec<Vec<u8>> = (0..pool)
        .map(|_| {
            use rand::Rng;
            // Sparse rasters like real BEVs: mostly 0, some 255 / 120 / 80.
            (0..batch * image_len)
                .map(|_| [0u8, 0, 0, 0, 80, 120, 255, 255][rng.random_range(0..8)])
                .collect()
        })
        .collect();
    let meas = crate::rng::normal_tensor(&mut rng, (batch, config.measurement_width()), &device)?;
    let target = crate::rng::uniform_tensor(&mut rng, (batch, 2), -1.0, 1.0, &device)?;

    let (mut convert, mut fwd, mut bwd, mut opt) = (0f64, 0f64, 0f64, 0f64);
    let mut total = 0f64;
    for i in 0..warmup + steps {
        let t0 = Instant::now();
        let tokens = enc.layout().batch_tensor(&bevs[i % pool], &device)?;
        let t1 = Instant::now();
        let pred = head.forward(&enc.forward(&tokens, &meas)?)?.tanh()?;
        let loss = crate::dist::mse(&pred, &target)?;
        let t2 = Instant::now();
        let grads = loss.backward()?;
        let t3 = Instant::now();
        adam.step(&grads)?;
        let t4 = Instant::now();
        if i >= warmup {
            convert += (t1 - t0).as_secs_f64();
            fwd += (t2 - t1).as_secs_f64();
            bwd += (t3 - t2).as_secs_f64();
            opt += (t4 - t3).as_secs_f64();
            total += (t4 - t0).as_secs_f64();
        }
    }
    let n = steps.max(1) as f64;
    Ok(Throughput {
        images_per_sec: (steps * batch) as f64 / total.max(1e-12),
        step_ms: 1e3 * total / n,
        convert_ms: 1e3 * convert / n,
        forward_ms: 1e3 * fwd / n,
        backward_ms: 1e3 * bwd / n,
        adam_ms: 1e3 * opt / n,
        parameters,
    })
}
