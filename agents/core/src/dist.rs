//! Distributions and losses (algorithms.md §2), each a few tensor ops on candle's autograd.
//!
//! Conventions: the action / latent dimension is the last one and is summed over; batch
//! dimensions are kept (log-probs and KLs of a (B, D) input are (B,)). Losses return scalars.
//! candle has no softplus or atanh; they are written here in their numerically stable forms.
//! Trap: `candle_nn::ops::softmax_last_dim` has no backward pass; use `ops::softmax`.

use candle_core::{Result, Tensor, D};

/// ½ log 2π.
pub const HALF_LOG_2PI: f64 = 0.918_938_533_204_672_7;

/// The clamp applied to dataset actions before atanh: |a| ≤ 1 − ε.
pub const ATANH_EPS: f64 = 1e-6;

/// softplus(x) = log(1 + eˣ), computed as relu(x) + log(1 + e^−|x|) (no overflow).
pub fn softplus(x: &Tensor) -> Result<Tensor> {
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// atanh(clamp(a, −1 + ε, 1 − ε)) with ε = [`ATANH_EPS`]: ½ (log(1 + a) − log(1 − a)).
pub fn atanh_clamped(a: &Tensor) -> Result<Tensor> {
    let a = a.clamp(-1.0 + ATANH_EPS, 1.0 - ATANH_EPS)?;
    ((&a + 1.0)?.log()? - (a.neg()? + 1.0)?.log()?)? * 0.5
}

/// log N(x; μ, σ) of a diagonal Gaussian, summed over the last dimension:
/// Σ_d −½((x − μ)/σ)² − log σ − ½ log 2π.
pub fn gaussian_log_prob(x: &Tensor, mean: &Tensor, log_std: &Tensor) -> Result<Tensor> {
    let z = ((x - mean)? / log_std.exp()?)?;
    let per_dim = ((z.sqr()? * -0.5)? - log_std)?;
    (per_dim - HALF_LOG_2PI)?.sum(D::Minus1)
}

/// log(1 − tanh²u) = 2 (log 2 − u − softplus(−2u)), the stable tanh Jacobian.
pub fn log1m_tanh_sq(u: &Tensor) -> Result<Tensor> {
    ((softplus(&(u * -2.0)?)? + u)?.neg()? + std::f64::consts::LN_2)? * 2.0
}

/// log π(tanh u) for a pre-squash value `u` of N(μ, σ):
/// log N(u; μ, σ) − Σ_d log(1 − tanh² u_d).
pub fn tanh_gaussian_log_prob_pre(u: &Tensor, mean: &Tensor, log_std: &Tensor) -> Result<Tensor> {
    gaussian_log_prob(u, mean, log_std)? - log1m_tanh_sq(u)?.sum(D::Minus1)?
}

/// log π(a) of an action `a` ∈ [−1, 1] under tanh(N(μ, σ)), with u = atanh(clamp(a)).
pub fn tanh_gaussian_log_prob(a: &Tensor, mean: &Tensor, log_std: &Tensor) -> Result<Tensor> {
    tanh_gaussian_log_prob_pre(&atanh_clamped(a)?, mean, log_std)
}

/// KL(N(μ_q, σ_q) ‖ N(μ_p, σ_p)) of diagonal Gaussians, summed over the last dimension:
/// Σ_d log σ_p − log σ_q + (σ_q² + (μ_q − μ_p)²) / (2σ_p²) − ½. Posterior first.
pub fn gaussian_kl(
    mean_q: &Tensor,
    log_std_q: &Tensor,
    mean_p: &Tensor,
    log_std_p: &Tensor,
) -> Result<Tensor> {
    gaussian_kl_terms(mean_q, log_std_q, mean_p, log_std_p)?.sum(D::Minus1)
}

/// The per-dimension terms of [`gaussian_kl`] (same shape as the inputs): the KL of each
/// coordinate's Gaussians, which sum to the whole KL.
pub fn gaussian_kl_terms(
    mean_q: &Tensor,
    log_std_q: &Tensor,
    mean_p: &Tensor,
    log_std_p: &Tensor,
) -> Result<Tensor> {
    let var_q = (log_std_q * 2.0)?.exp()?;
    let var_p = (log_std_p * 2.0)?.exp()?;
    let num = (var_q + (mean_q - mean_p)?.sqr()?)?;
    ((log_std_p - log_std_q)? + (num / (var_p * 2.0)?)?)? - 0.5
}

/// KL(N(μ, σ) ‖ N(0, I)) = Σ_d ½(σ² + μ² − 1) − log σ.
pub fn gaussian_kl_standard(mean: &Tensor, log_std: &Tensor) -> Result<Tensor> {
    let per_dim = ((((log_std * 2.0)?.exp()? + mean.sqr()?)? - 1.0)? * 0.5)? - log_std;
    per_dim?.sum(D::Minus1)
}

/// KL(q ‖ p) of categoricals given by logits over the last dimension:
/// Σ_k q_k (log q_k − log p_k), with log_softmax (no log(softmax + ε)).
pub fn categorical_kl(logits_q: &Tensor, logits_p: &Tensor) -> Result<Tensor> {
    let log_q = candle_nn::ops::log_softmax(logits_q, D::Minus1)?;
    let log_p = candle_nn::ops::log_softmax(logits_p, D::Minus1)?;
    (log_q.exp()? * (&log_q - log_p)?)?.sum(D::Minus1)
}

/// The expectile loss mean(|τ − 1[u < 0]| · u²) of residuals `u` (IQL's value loss with
/// u = Q − V). τ = 0.5 gives ½ MSE.
pub fn expectile_loss(u: &Tensor, tau: f64) -> Result<Tensor> {
    let negative = u.lt(0.0)?.to_dtype(u.dtype())?; // 1 where u < 0
                                                    // |τ − 1[u<0]| = τ + (1 − 2τ)·1[u<0]
    let weight = ((negative * (1.0 - 2.0 * tau))? + tau)?;
    (weight * u.sqr()?)?.mean_all()
}

/// A Gumbel-softmax (Concrete) sample over the last dimension: softmax((ℓ + g) / τ) for
/// standard Gumbel noise `g` (from [`crate::rng::gumbel_tensor`]). With `hard`, the
/// straight-through variant: the forward value is exactly one-hot(argmax), the gradient is
/// that of the soft sample (onehot − sg(y_soft) + y_soft).
pub fn gumbel_softmax(
    logits: &Tensor,
    gumbel: &Tensor,
    temperature: f64,
    hard: bool,
) -> Result<Tensor> {
    // Not `candle_nn::ops::softmax_last_dim`: that fused kernel has no backward (it is applied
    // with `apply_op1_no_bwd`) and would silently cut the gradient. `ops::softmax` is
    // max-subtracted and differentiable.
    let soft = candle_nn::ops::softmax(&((logits + gumbel)? / temperature)?, D::Minus1)?;
    if !hard {
        return Ok(soft);
    }
    let hard = one_hot_argmax(&soft)?;
    // (hard − soft).detach() + soft: forward equals `hard` up to rounding of (h − s) + s, so
    // compute it as hard + (soft − sg(soft)), whose forward part is an exact zero.
    hard + (&soft - soft.detach())?
}

/// One-hot of the argmax over the last dimension, same shape and dtype (no gradient).
pub fn one_hot_argmax(x: &Tensor) -> Result<Tensor> {
    Ok(argmax_one_hot(x)?.1)
}

/// The argmax over the last dimension (the leading dimensions, u32) and its one-hot (same
/// shape and dtype as `x`, no gradient), from one argmax.
pub fn argmax_one_hot(x: &Tensor) -> Result<(Tensor, Tensor)> {
    let k = x.dim(D::Minus1)?;
    let idx = x.argmax_keepdim(D::Minus1)?; // (…, 1) u32
    let range = Tensor::arange(0u32, k as u32, x.device())?;
    let one_hot = idx
        .broadcast_eq(
            &range.reshape(
                vec![1; x.rank() - 1]
                    .into_iter()
                    .chain([k])
                    .collect::<Vec<_>>(),
            )?,
        )?
        .to_dtype(x.dtype())?;
    Ok((idx.squeeze(D::Minus1)?, one_hot))
}

/// The one-step TD target y = r + γ·(1 − terminal)·next_value of a batch (all (B,)): a
/// terminal transition does not bootstrap, a timeout does (its next state is real; official
/// IQL and CORL). Shared by every critic.
pub fn td_target(
    rewards: &[f32],
    terminals: &[f32],
    next_value: &Tensor,
    gamma: f64,
) -> Result<Tensor> {
    let n = rewards.len();
    if terminals.len() != n || next_value.elem_count() != n {
        candle_core::bail!(
            "td_target: {n} rewards, {} terminals and {} next values",
            terminals.len(),
            next_value.elem_count()
        );
    }
    let dev = next_value.device();
    let r = Tensor::from_vec(rewards.to_vec(), n, dev)?;
    let mask = (Tensor::from_vec(terminals.to_vec(), n, dev)?.neg()? + 1.0)?;
    r + (mask.mul(next_value)? * gamma)?
}

/// Advantage weights min(exp(scale·sg(adv)), cap), same shape as `adv`: IQL's AWR weights
/// (scale β) and MARWIL's (scale β/(√c² + 1e-8)). The exponent is clamped at ln(cap) before
/// the exp, so nothing overflows on the way to the cap.
pub fn capped_exp_weights(adv: &Tensor, scale: f64, cap: f64) -> Result<Tensor> {
    (adv.detach() * scale)?
        .clamp(f64::NEG_INFINITY, cap.ln())?
        .exp()
}

/// Mean squared error over all elements.
pub fn mse(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    (pred - target)?.sqr()?.mean_all()
}

/// Mean squared error of (N, D) rows with the squared error of column d scaled by
/// `weights[d]`: mean over n and d of w_d (pred − target)². All weights 1 is [`mse`].
pub fn weighted_mse(pred: &Tensor, target: &Tensor, weights: &[f64]) -> Result<Tensor> {
    let (_, d) = pred.dims2()?;
    if weights.len() != d {
        candle_core::bail!("{} loss weights for {} action dimensions", weights.len(), d);
    }
    let w: Vec<f32> = weights.iter().map(|&x| x as f32).collect();
    let w = Tensor::from_vec(w, (1, d), pred.device())?.to_dtype(pred.dtype())?;
    (pred - target)?.sqr()?.broadcast_mul(&w)?.mean_all()
}
