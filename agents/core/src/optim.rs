//! Optimisation: Adam, global-norm gradient clipping, Polyak target networks.
//!
//! **Adam.** candle-nn's `AdamW` defaults to `weight_decay = 0.01` (and `AdamW::new_lr` keeps
//! it), so "Adam, lr 1e-4" written with candle's defaults silently decays every weight.
//! [`Adam`] is our own implementation of torch's `Adam` (β₁ 0.9, β₂ 0.999, ε 1e-8, bias
//! correction), with weight decay 0 unless a config asks for it (then decoupled, as AdamW).
//! Its moments live in a [`VarMap`] keyed by the parameter names, so the optimiser state is
//! saved and restored with the checkpoint (candle's AdamW keeps them private). A test checks
//! one step against candle's `AdamW` with `weight_decay: 0.0` and against the hand-computed
//! update.
//!
//! **Polyak targets.** `Tensor::detach` shares storage with the online weights and
//! `Var::set` writes in place, so a "detached copy" target would alias the live network.
//! [`target_copy`] makes a separate [`VarMap`] of real copies, and [`polyak_update`] writes
//! θ′ ← τθ + (1 − τ)θ′ into it.

use std::collections::BTreeMap;

use candle_core::{backprop::GradStore, DType, Result, Tensor, Var};
use candle_nn::VarMap;

/// Adam's hyperparameters (torch defaults; weight decay 0).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdamConfig {
    /// Learning rate (default: 1e-4, the paper's).
    pub lr: f64,
    /// First-moment decay β₁ (default: 0.9).
    pub beta1: f64,
    /// Second-moment decay β₂ (default: 0.999).
    pub beta2: f64,
    /// Denominator term ε (default: 1e-8).
    pub eps: f64,
    /// Decoupled weight decay (default: 0.0, i.e. plain Adam).
    pub weight_decay: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            lr: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        }
    }
}

/// Adam over a fixed, named set of variables.
pub struct Adam {
    config: AdamConfig,
    params: Vec<(String, Var)>,
    /// Moments `m.<name>` and `v.<name>` plus the scalar step count `step`.
    state: VarMap,
    step: usize,
}

impl Adam {
    /// Adam at learning rate `lr` (the other hyperparameters torch's defaults) over every
    /// variable of `varmaps`: the set-up of every planner's optimisers.
    pub fn with_lr(varmaps: &[&VarMap], lr: f64) -> Result<Self> {
        Self::over(
            varmaps,
            AdamConfig {
                lr,
                ..Default::default()
            },
        )
    }

    /// Adam over every variable of `varmap` (sorted by name so the order is fixed).
    pub fn new(varmap: &VarMap, config: AdamConfig) -> Result<Self> {
        let data = varmap.data().lock().unwrap();
        let mut params: Vec<(String, Var)> =
            data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        drop(data);
        Self::from_vars(params, config)
    }

    /// Adam over several maps at once (e.g. an encoder and a head); names are prefixed by the
    /// map's index to stay unique.
    pub fn over(varmaps: &[&VarMap], config: AdamConfig) -> Result<Self> {
        let mut params = Vec::new();
        for (i, vm) in varmaps.iter().enumerate() {
            let data = vm.data().lock().unwrap();
            let mut p: Vec<(String, Var)> = data
                .iter()
                .map(|(k, v)| (format!("{i}/{k}"), v.clone()))
                .collect();
            p.sort_by(|a, b| a.0.cmp(&b.0));
            params.extend(p);
        }
        Self::from_vars(params, config)
    }

    /// Adam over explicit named variables.
    pub fn from_vars(params: Vec<(String, Var)>, config: AdamConfig) -> Result<Self> {
        let state = VarMap::new();
        {
            let mut data = state.data().lock().unwrap();
            for (name, var) in &params {
                data.insert(
                    format!("m.{name}"),
                    Var::zeros(var.shape(), DType::F32, var.device())?,
                );
                data.insert(
                    format!("v.{name}"),
                    Var::zeros(var.shape(), DType::F32, var.device())?,
                );
            }
            if let Some((_, v)) = params.first() {
                data.insert("step".into(), Var::zeros(1, DType::F32, v.device())?);
            }
        }
        Ok(Self {
            config,
            params,
            state,
            step: 0,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &AdamConfig {
        &self.config
    }

    /// Changes the learning rate (schedules).
    pub fn set_lr(&mut self, lr: f64) {
        self.config.lr = lr;
    }

    /// Steps taken.
    pub fn steps(&self) -> usize {
        self.step
    }

    /// The variables being optimised.
    pub fn vars(&self) -> impl Iterator<Item = &Var> + Clone {
        self.params.iter().map(|(_, v)| v)
    }

    /// The optimiser state (moments and step count), for checkpoints.
    pub fn state(&self) -> &VarMap {
        &self.state
    }

    /// Re-reads the step count after [`Adam::state`] was loaded from a checkpoint.
    pub fn sync_step_from_state(&mut self) -> Result<()> {
        if let Some(v) = self.state.data().lock().unwrap().get("step") {
            self.step = v.as_tensor().to_vec1::<f32>()?[0] as usize;
        }
        Ok(())
    }

    /// One update from `grads`; variables without a gradient are left alone.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step += 1;
        let c = self.config;
        let t = self.step as i32;
        let bc1 = 1.0 - c.beta1.powi(t);
        let bc2 = 1.0 - c.beta2.powi(t);
        let data = self.state.data().lock().unwrap();
        for (name, var) in &self.params {
            let Some(g) = grads.get(var) else { continue };
            let m = &data[&format!("m.{name}")];
            let v = &data[&format!("v.{name}")];
            if var.device().is_cpu() {
                let op = AdamCpuStep {
                    b1: c.beta1 as f32,
                    b2: c.beta2 as f32,
                    one_m_b1: (1.0 - c.beta1) as f32,
                    one_m_b2: (1.0 - c.beta2) as f32,
                    lr: c.lr as f32,
                    eps: c.eps as f32,
                    decay: (c.weight_decay != 0.0).then_some((1.0 - c.lr * c.weight_decay) as f32),
                    bc1: bc1 as f32,
                    bc2: bc2 as f32,
                };
                // m and v first (each from g), then θ from the new m and v: three in-place
                // passes, no allocation and no copy of the weights.
                let g = g.contiguous()?;
                m.as_tensor()
                    .inplace_op2(&g, &MomentStep { op, second: false })?;
                v.as_tensor()
                    .inplace_op2(&g, &MomentStep { op, second: true })?;
                var.as_tensor()
                    .inplace_op3(m.as_tensor(), v.as_tensor(), &op)?;
                continue;
            }
            let m_new = ((m.as_tensor() * c.beta1)? + (g * (1.0 - c.beta1))?)?;
            let v_new = ((v.as_tensor() * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
            // θ ← θ − lr · m̂ / (√v̂ + ε), m̂ = m / bc1, v̂ = v / bc2.
            let denom = ((v_new.clone() / bc2)?.sqrt()? + c.eps)?;
            let update = ((m_new.clone() / bc1)? / denom)?;
            let mut theta = var.as_tensor().clone();
            if c.weight_decay != 0.0 {
                theta = (theta * (1.0 - c.lr * c.weight_decay))?;
            }
            var.set(&(theta - (update * c.lr)?)?)?;
            m.set(&m_new)?;
            v.set(&v_new)?;
        }
        if let Some(s) = data.get("step") {
            s.set(&Tensor::new(&[self.step as f32], s.device())?)?;
        }
        Ok(())
    }

    /// `loss.backward()` then [`Adam::step`]; returns the gradients' global norm (before any
    /// clipping). With `max_norm`, gradients are clipped to that global norm first.
    pub fn backward_step(&mut self, loss: &Tensor, max_norm: Option<f64>) -> Result<f64> {
        let mut grads = loss.backward()?;
        let norm = match max_norm {
            Some(max) => clip_grad_norm(&mut grads, self.vars(), max)?,
            None => grad_norm(&grads, self.vars())?,
        };
        self.step(&grads)?;
        Ok(norm)
    }
}

/// Adam's constants for one step on the CPU (see [`Adam::step`]).
#[derive(Clone, Copy)]
struct AdamCpuStep {
    b1: f32,
    b2: f32,
    one_m_b1: f32,
    one_m_b2: f32,
    lr: f32,
    eps: f32,
    /// 1 − lr·weight_decay, when weights decay.
    decay: Option<f32>,
    bc1: f32,
    bc2: f32,
}

/// Subnormal floats are flushed to zero in the moments. Without it a weight whose gradient
/// stays zero (a stem weight of a pixel that is almost never lit) has a first moment that
/// decays by β₁ = 0.9 a step into the subnormal range within ~700 steps, where every multiply
/// and divide on it takes a microcode assist (~100× slower): on the 0.5 M-parameter encoder
/// Adam's pass went from ~2 ms to ~30 ms a step and dominated pre-training. A subnormal moment
/// (< 1.2e-38) changes the weight by less than one ulp, so flushing it changes nothing else.
fn flush_subnormal(x: f32) -> f32 {
    if x.abs() < f32::MIN_POSITIVE {
        0.0
    } else {
        x
    }
}

/// The contiguous f32 slice a layout covers.
fn f32_span<'a>(s: &'a candle_core::CpuStorage, l: &candle_core::Layout) -> Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (candle_core::CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => candle_core::bail!("Adam's CPU step needs contiguous f32 tensors"),
    }
}

/// The contiguous f32 slice a layout covers, mutable.
fn f32_span_mut<'a>(
    s: &'a mut candle_core::CpuStorage,
    l: &candle_core::Layout,
) -> Result<&'a mut [f32]> {
    match (s, l.contiguous_offsets()) {
        (candle_core::CpuStorage::F32(v), Some((a, b))) => Ok(&mut v[a..b]),
        _ => candle_core::bail!("Adam's CPU step needs contiguous f32 tensors"),
    }
}

/// `f(x, y)` for every element x of the in-place op's destination and y of its source (both
/// contiguous f32 of one size), compiled for AVX2 where the CPU has it
/// ([`crate::numerics::vectorised`]); `names` (op, destination, source) word the size error.
fn zip_in_place(
    dst: &mut candle_core::CpuStorage,
    dst_l: &candle_core::Layout,
    src: &candle_core::CpuStorage,
    src_l: &candle_core::Layout,
    names: (&str, &str, &str),
    f: impl Fn(&mut f32, f32),
) -> Result<()> {
    let (d, s) = (f32_span_mut(dst, dst_l)?, f32_span(src, src_l)?);
    if d.len() != s.len() {
        let (op, to, from) = names;
        candle_core::bail!("{op}: {to} of {} values, {from} of {}", d.len(), s.len());
    }
    crate::numerics::vectorised(move || {
        for (x, &y) in d.iter_mut().zip(s) {
            f(x, y);
        }
    });
    Ok(())
}

/// m ← β₁m + (1 − β₁)g, or v ← β₂v + (1 − β₂)g², in place.
struct MomentStep {
    op: AdamCpuStep,
    second: bool,
}

impl candle_core::InplaceOp2 for MomentStep {
    fn name(&self) -> &'static str {
        "adam-moment"
    }

    fn cpu_fwd(
        &self,
        dst: &mut candle_core::CpuStorage,
        dst_l: &candle_core::Layout,
        g: &candle_core::CpuStorage,
        g_l: &candle_core::Layout,
    ) -> Result<()> {
        // The constants are copied into the closures: read through `self`, they would be
        // reloaded per element and the loop stay scalar.
        let o = self.op;
        let names = ("Adam", "moment", "gradient");
        if self.second {
            zip_in_place(dst, dst_l, g, g_l, names, move |x, gi| {
                *x = flush_subnormal(o.b2 * *x + o.one_m_b2 * gi * gi)
            })
        } else {
            zip_in_place(dst, dst_l, g, g_l, names, move |x, gi| {
                *x = flush_subnormal(o.b1 * *x + o.one_m_b1 * gi)
            })
        }
    }
}

/// θ ← θ·decay − lr · (m / bc1) / (√(v / bc2) + ε), in place.
impl candle_core::InplaceOp3 for AdamCpuStep {
    fn name(&self) -> &'static str {
        "adam-update"
    }

    fn cpu_fwd(
        &self,
        dst: &mut candle_core::CpuStorage,
        dst_l: &candle_core::Layout,
        m: &candle_core::CpuStorage,
        m_l: &candle_core::Layout,
        v: &candle_core::CpuStorage,
        v_l: &candle_core::Layout,
    ) -> Result<()> {
        let (th, m, v) = (
            f32_span_mut(dst, dst_l)?,
            f32_span(m, m_l)?,
            f32_span(v, v_l)?,
        );
        if th.len() != m.len() || th.len() != v.len() {
            candle_core::bail!("Adam: weights, moments and gradient differ in size");
        }
        let o = *self;
        crate::numerics::vectorised(move || {
            for ((t, &mi), &vi) in th.iter_mut().zip(m).zip(v) {
                let update = (mi / o.bc1) / ((vi / o.bc2).sqrt() + o.eps);
                let decayed = match o.decay {
                    Some(d) => *t * d,
                    None => *t,
                };
                *t = decayed - o.lr * update;
            }
        });
        Ok(())
    }
}

/// The learning rate of update `step` (0-based) of `total` under cosine decay from `lr` to 0:
/// lr · ½ (1 + cos(π · min(step / total, 1))), as the IQL references' actor schedule.
pub fn cosine_decay_lr(lr: f64, step: usize, total: usize) -> f64 {
    let t = (step as f64 / total.max(1) as f64).min(1.0);
    lr * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
}

/// The global L2 norm √(Σ_vars ‖g‖²) of the gradients of `vars`.
pub fn grad_norm<'a>(grads: &GradStore, vars: impl IntoIterator<Item = &'a Var>) -> Result<f64> {
    let mut total = 0f64;
    for var in vars {
        if let Some(g) = grads.get(var) {
            total += g
                .sqr()?
                .sum_all()?
                .to_dtype(DType::F64)?
                .to_scalar::<f64>()?;
        }
    }
    Ok(total.sqrt())
}

/// Global-norm clipping: if the norm n of the gradients of `vars` exceeds `max_norm`, scales
/// every gradient by `max_norm / n` in `grads`. Returns n (before clipping), as torch's
/// `clip_grad_norm_` does.
pub fn clip_grad_norm<'a>(
    grads: &mut GradStore,
    vars: impl IntoIterator<Item = &'a Var> + Clone,
    max_norm: f64,
) -> Result<f64> {
    let norm = grad_norm(grads, vars.clone())?;
    if norm > max_norm {
        let scale = max_norm / (norm + 1e-12);
        for var in vars {
            if let Some(g) = grads.remove(var) {
                grads.insert(var, (g * scale)?);
            }
        }
    }
    Ok(norm)
}

/// A target network: a separate [`VarMap`] holding real copies of every variable of
/// `online` (never `detach`, which would alias the live weights).
pub fn target_copy(online: &VarMap) -> Result<VarMap> {
    let target = VarMap::new();
    {
        let src = online.data().lock().unwrap();
        let mut dst = target.data().lock().unwrap();
        for (name, var) in src.iter() {
            dst.insert(name.clone(), Var::from_tensor(&var.as_tensor().copy()?)?);
        }
    }
    Ok(target)
}

/// Polyak averaging θ′ ← τ·θ + (1 − τ)·θ′ for every variable of `target`, matched by name in
/// `online` (both maps must have the same names and shapes).
pub fn polyak_update(online: &VarMap, target: &VarMap, tau: f64) -> Result<()> {
    let src = online.data().lock().unwrap();
    let dst = target.data().lock().unwrap();
    for (name, t) in dst.iter() {
        let Some(o) = src.get(name) else {
            candle_core::bail!("polyak: {name} missing from the online map")
        };
        let (ot, tt) = (o.as_tensor(), t.as_tensor());
        let plain_f32 = |x: &Tensor| x.dtype() == DType::F32 && x.is_contiguous();
        if t.device().is_cpu() && o.dims() == t.dims() && plain_f32(ot) && plain_f32(tt) {
            tt.inplace_op2(
                ot,
                &PolyakStep {
                    take: tau as f32,
                    keep: (1.0 - tau) as f32,
                },
            )?;
            continue;
        }
        t.set(&((ot * tau)? + (tt * (1.0 - tau))?)?)?;
    }
    Ok(())
}

/// θ′ ← τθ + (1 − τ)θ′ in place on the CPU, one pass: the bits of candle's composed
/// `(θ * τ) + (θ′ * (1 − τ))`, whose scalings are affine maps x·a + 0 (the + 0 turns a −0 into
/// +0, so it is kept), without its three fresh tensors and the copy back.
struct PolyakStep {
    /// τ as candle rounds it (f64 → f32).
    take: f32,
    /// 1 − τ, computed in f64 and rounded, as candle does.
    keep: f32,
}

impl candle_core::InplaceOp2 for PolyakStep {
    fn name(&self) -> &'static str {
        "polyak"
    }

    fn cpu_fwd(
        &self,
        dst: &mut candle_core::CpuStorage,
        dst_l: &candle_core::Layout,
        src: &candle_core::CpuStorage,
        src_l: &candle_core::Layout,
    ) -> Result<()> {
        let (take, keep) = (self.take, self.keep);
        zip_in_place(
            dst,
            dst_l,
            src,
            src_l,
            ("polyak", "target", "online"),
            move |t, o| *t = (o * take + 0.0) + (*t * keep + 0.0),
        )
    }
}

/// The variables of a map by name (sorted), for digests and comparisons.
pub fn named_tensors(varmap: &VarMap) -> BTreeMap<String, Tensor> {
    varmap
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect()
}

/// A digest of every weight of `varmap` (FNV-1a over sorted names and the f32 bit patterns):
/// equal digests mean bit-identical weights.
pub fn weight_digest(varmap: &VarMap) -> Result<u64> {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for b in bytes {
            h ^= *b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    for (name, t) in named_tensors(varmap) {
        eat(name.as_bytes());
        for x in t.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()? {
            eat(&x.to_bits().to_le_bytes());
        }
    }
    Ok(h)
}
