//! Observation → tensor helpers.
//!
//! Learned agents see an [`Observation`]: the BEV raster (u8, C×S×S, channel-major, Roach's
//! layout: 0 empty, 255 full) and the measurement vector. Rasters become f32 by dividing by
//! 255; measurements are standardised with a [`Normaliser`] whose mean and std are computed
//! on the training set and stored in the checkpoint, so evaluation normalises exactly as
//! training did.

use candle_core::{Device, Result, Tensor};

/// What a learned policy reads at one step.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Observation {
    /// BEV raster, C·S·S u8, channel-major.
    pub bev: Vec<u8>,
    /// Raw (unnormalised) measurement vector.
    pub measurements: Vec<f32>,
}

/// Rasters (n·C·H·W u8) → (n, C, H, W) f32 in [0, 1] (value / 255), the layout convolutions
/// read. The patch encoder has its own fused conversion ([`crate::PatchLayout::batch_tensor`]).
pub fn bev_to_tensor(
    bevs: &[u8],
    channels: usize,
    height: usize,
    width: usize,
    device: &Device,
) -> Result<Tensor> {
    let per = channels * height * width;
    if per == 0 || bevs.len() % per != 0 {
        candle_core::bail!(
            "{} bytes are not a whole number of {channels}×{height}×{width} rasters",
            bevs.len()
        );
    }
    let data: Vec<f32> = bevs.iter().map(|&v| v as f32 / 255.0).collect();
    Tensor::from_vec(data, (bevs.len() / per, channels, height, width), device)
}

/// The smallest std a [`Normaliser`] divides by (constant features stay finite).
pub const MIN_STD: f32 = 1e-6;

/// Per-dimension standardisation x → (x − mean) / std.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normaliser {
    /// Per-dimension mean.
    pub mean: Vec<f32>,
    /// Per-dimension standard deviation (≥ [`MIN_STD`]).
    pub std: Vec<f32>,
}

impl Normaliser {
    /// The identity on `dim` dimensions.
    pub fn identity(dim: usize) -> Self {
        Self {
            mean: vec![0.0; dim],
            std: vec![1.0; dim],
        }
    }

    /// Mean and (population) std of `rows` (n·dim values, row after row), in f64.
    pub fn fit(rows: &[f32], dim: usize) -> Self {
        if dim == 0 || rows.is_empty() {
            return Self::identity(dim);
        }
        let n = (rows.len() / dim) as f64;
        let mut mean = vec![0f64; dim];
        for r in rows.chunks(dim) {
            for (m, &x) in mean.iter_mut().zip(r) {
                *m += x as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n);
        let mut var = vec![0f64; dim];
        for r in rows.chunks(dim) {
            for ((v, &x), m) in var.iter_mut().zip(r).zip(&mean) {
                *v += (x as f64 - m).powi(2);
            }
        }
        Self {
            mean: mean.iter().map(|&m| m as f32).collect(),
            std: var
                .iter()
                .map(|&v| ((v / n).sqrt() as f32).max(MIN_STD))
                .collect(),
        }
    }

    /// Dimensions.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Normalises rows (n·dim values) in place.
    pub fn apply_in_place(&self, rows: &mut [f32]) {
        let d = self.dim();
        if d == 0 {
            return;
        }
        for r in rows.chunks_mut(d) {
            for ((x, m), s) in r.iter_mut().zip(&self.mean).zip(&self.std) {
                *x = (*x - m) / s;
            }
        }
    }

    /// `n` normalised rows (n·dim values) as an (n, dim) tensor.
    pub fn tensor(&self, rows: &[f32], n: usize, device: &Device) -> Result<Tensor> {
        let d = self.dim();
        if rows.len() != n * d {
            candle_core::bail!("{} measurement values are not {n} rows of {d}", rows.len());
        }
        let mut v = rows.to_vec();
        self.apply_in_place(&mut v);
        Tensor::from_vec(v, (n, d), device)
    }
}
