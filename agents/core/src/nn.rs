//! Layers with seeded initialisation: the parameter builder, linear layers, MLPs, Gaussian
//! heads and GRUs.
//!
//! **Why our own builder.** candle's `VarBuilder::from_varmap` creates missing variables with
//! candle's CPU generator, which cannot be seeded. [`ParamBuilder`] creates every variable
//! from our [`AgentRng`] instead, in construction order, so the same seed gives bit-identical
//! weights. It writes into a plain candle [`VarMap`], so checkpoints, optimisers and candle's
//! own layers (built with [`ParamBuilder::candle_vb`] *after* their variables exist) all work.
//!
//! **Layouts.** [`Linear`] stores its weight as `(in, out)` so the forward pass is one
//! `(rows, in) × (in, out)` matmul with no transpose; inputs of rank > 2 are flattened to
//! rows (a free reshape) first. Initialisation follows PyTorch's `nn.Linear` defaults
//! (weight and bias ~ U(±1/√in)), which is what CORL's networks start from. The layer
//! (matmul and bias add as one node) and the ReLU are [`crate::lean`]'s ops: candle's values
//! and gradients bit for bit, with a backward of one pass each and no gradient for a data
//! input (candle's reduction of a bias gradient over the batch alone was 18 % of a CQL
//! update).
//!
//! **GRUs** live in [`crate::gru`] (the recurrence is a fused op there); they are re-exported
//! here so `nn::Gru` and the other GRU paths stay.

use std::cell::RefCell;
use std::rc::Rc;

use candle_core::{DType, Device, Module, Result, Tensor, Var, D};
use candle_nn::VarMap;
use rand::Rng;

use crate::rng::{standard_normal, AgentRng};

pub use crate::gru::{reverse_time, BiGru, Gru, StackedGru};

/// How a variable is initialised.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Init {
    /// Every element equal to the value.
    Const(f32),
    /// U(−bound, bound).
    Uniform(f32),
    /// N(0, std²).
    Normal(f32),
}

/// Creates named variables in a [`VarMap`] from a seeded generator.
///
/// Cloning shares the map and the generator; [`ParamBuilder::pp`] extends the name prefix.
#[derive(Clone)]
pub struct ParamBuilder {
    varmap: VarMap,
    rng: Rc<RefCell<AgentRng>>,
    prefix: String,
    device: Device,
    /// Values the builder may still create, shared by its clones (`None`: up to
    /// [`MAX_VARIABLE_VALUES`] per variable).
    budget: Option<Rc<std::cell::Cell<usize>>>,
}

/// The most values one variable may have (2^28 `f32`, 1 GiB): a shape computed from a corrupt
/// or absurd config (`hidden = [4294967296]`) is an error, not an abort on allocation.
pub const MAX_VARIABLE_VALUES: usize = 1 << 28;

impl ParamBuilder {
    /// A builder that writes into `varmap`, drawing initial values from `rng`.
    pub fn new(varmap: &VarMap, rng: AgentRng, device: &Device) -> Self {
        Self {
            varmap: varmap.clone(),
            rng: Rc::new(RefCell::new(rng)),
            prefix: String::new(),
            device: device.clone(),
            budget: None,
        }
    }

    /// The same builder, allowed to create at most `values` values in all (shared by every
    /// clone and [`ParamBuilder::pp`]): loading a checkpoint builds its networks with the
    /// number of values its weight files can hold, so a config that asks for more fails
    /// before anything large is allocated.
    pub fn with_budget(mut self, values: usize) -> Self {
        self.budget = Some(Rc::new(std::cell::Cell::new(values)));
        self
    }

    /// The same builder with `name` appended to the prefix (`prefix.name`).
    pub fn pp(&self, name: &str) -> Self {
        let prefix = if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        };
        Self {
            prefix,
            ..self.clone()
        }
    }

    /// The full name of `name` under this prefix.
    pub fn path(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }

    /// The device variables live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The map being written.
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// The variable `name` of `shape`, created with `init` if it does not exist yet (an
    /// existing one must have the same shape).
    pub fn get(&self, shape: &[usize], name: &str, init: Init) -> Result<Tensor> {
        let path = self.path(name);
        let mut data = self.varmap.data().lock().unwrap();
        if let Some(var) = data.get(&path) {
            if var.dims() != shape {
                candle_core::bail!(
                    "variable {path}: shape {:?} in the map, {shape:?} asked",
                    var.dims()
                );
            }
            return Ok(var.as_tensor().clone());
        }
        let n = shape
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .filter(|&n| n <= MAX_VARIABLE_VALUES)
            .ok_or_else(|| {
                candle_core::Error::Msg(format!(
                    "variable {path}: shape {shape:?} has more than {MAX_VARIABLE_VALUES} values"
                ))
            })?;
        if let Some(b) = &self.budget {
            if n > b.get() {
                candle_core::bail!(
                    "variable {path}: shape {shape:?} needs {n} values, but the weight files hold only {} more",
                    b.get()
                );
            }
            b.set(b.get() - n);
        }
        let spread = match init {
            Init::Const(v) => v,
            Init::Uniform(b) | Init::Normal(b) => b,
        };
        if !spread.is_finite() || matches!(init, Init::Uniform(b) if b < 0.0) {
            candle_core::bail!("variable {path}: initialisation {init:?} is not a finite spread");
        }
        let mut rng = self.rng.borrow_mut();
        let values: Vec<f32> = match init {
            Init::Const(v) => vec![v; n],
            Init::Uniform(b) => (0..n).map(|_| rng.random_range(-b..=b)).collect(),
            Init::Normal(s) => (0..n).map(|_| s * standard_normal(&mut rng)).collect(),
        };
        let var = Var::from_tensor(&Tensor::from_vec(values, shape, &self.device)?)?;
        let tensor = var.as_tensor().clone();
        data.insert(path, var);
        Ok(tensor)
    }

    /// A candle `VarBuilder` on the same map and prefix, for candle's own layers. Create their
    /// variables with [`ParamBuilder::get`] first: candle would otherwise use its unseeded
    /// generator.
    pub fn candle_vb(&self) -> candle_nn::VarBuilder<'static> {
        let vb = candle_nn::VarBuilder::from_varmap(&self.varmap, DType::F32, &self.device);
        if self.prefix.is_empty() {
            vb
        } else {
            vb.pp(&self.prefix)
        }
    }
}

/// Applies `x → x·W + b` to the last dimension, with `W: (in, out)`.
#[derive(Clone, Debug)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    /// A layer `in_dim → out_dim` initialised as PyTorch's `nn.Linear` (U(±1/√in)).
    pub fn new(pb: &ParamBuilder, in_dim: usize, out_dim: usize) -> Result<Self> {
        let bound = 1.0 / (in_dim as f32).sqrt();
        Self::with_init(
            pb,
            in_dim,
            out_dim,
            Init::Uniform(bound),
            Some(Init::Uniform(bound)),
        )
    }

    /// A layer with explicit weight and bias initialisations (`None`: no bias).
    pub fn with_init(
        pb: &ParamBuilder,
        in_dim: usize,
        out_dim: usize,
        w: Init,
        b: Option<Init>,
    ) -> Result<Self> {
        if in_dim == 0 || out_dim == 0 {
            candle_core::bail!(
                "layer {}: {in_dim} inputs, {out_dim} outputs (a layer needs at least one of each)",
                pb.path("weight")
            );
        }
        let weight = pb.get(&[in_dim, out_dim], "weight", w)?;
        let bias = match b {
            Some(b) => Some(pb.get(&[out_dim], "bias", b)?),
            None => None,
        };
        Ok(Self { weight, bias })
    }

    /// The weight, `(in, out)`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The bias, `(out,)`.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// relu(x·W + b) for rows x: (rows, in) through the fused op ([`crate::fused`]);
    /// `input_grad = false` skips ∂x (x is data).
    pub fn forward_relu(&self, x: &Tensor, input_grad: bool) -> Result<Tensor> {
        match &self.bias {
            Some(b) => crate::fused::dense_relu(x, &self.weight, b, input_grad),
            None => x.matmul(&self.weight)?.relu(),
        }
    }

    /// relu(x·W + b) for a data input kept as its nonzeros (the stem's tokens): the values and
    /// gradients of [`Linear::forward_relu`] with `input_grad = false`, on the CPU.
    pub fn forward_relu_sparse(
        &self,
        x: std::sync::Arc<crate::sparse::SparseRows>,
    ) -> Result<Tensor> {
        match &self.bias {
            Some(b) => crate::fused::sparse_dense_relu(x, &self.weight, b),
            None => {
                let dense =
                    Tensor::from_vec(x.to_dense(), (x.rows(), x.cols()), self.weight.device())?;
                self.forward_relu(&dense, false)
            }
        }
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let in_dim = *dims.last().expect("Linear on a scalar");
        let rows = x.elem_count() / in_dim;
        let x = x.reshape((rows, in_dim))?;
        let y = match &self.bias {
            Some(b) => crate::lean::dense(&x, &self.weight, b)?,
            None => x.matmul(&self.weight)?,
        };
        let mut out = dims;
        *out.last_mut().unwrap() = self.weight.dim(1)?;
        y.reshape(out)
    }
}

/// The hidden-layer nonlinearity of an [`Mlp`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    /// max(x, 0).
    Relu,
    /// tanh(x).
    Tanh,
}

impl Activation {
    /// Applies the nonlinearity.
    pub fn apply(self, x: &Tensor) -> Result<Tensor> {
        match self {
            Activation::Relu => crate::lean::relu(x),
            Activation::Tanh => x.tanh(),
        }
    }
}

/// A multi-layer perceptron: `Linear → act → … → Linear` (no activation on the output).
#[derive(Clone, Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
    activation: Activation,
}

impl Mlp {
    /// An MLP `in_dim → hidden[0] → … → out_dim`; layers are named `l0`, `l1`, ….
    pub fn new(
        pb: &ParamBuilder,
        in_dim: usize,
        hidden: &[usize],
        out_dim: usize,
        activation: Activation,
    ) -> Result<Self> {
        let mut dims = vec![in_dim];
        dims.extend_from_slice(hidden);
        dims.push(out_dim);
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| Linear::new(&pb.pp(&format!("l{i}")), w[0], w[1]))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { layers, activation })
    }

    /// Replaces the last layer's initialisation by U(±scale/√in) weights and zero bias, the
    /// usual small-output trick for policy and value heads. Call right after [`Mlp::new`]
    /// with the same builder.
    pub fn small_output(mut self, pb: &ParamBuilder, scale: f32) -> Result<Self> {
        let last = self.layers.len() - 1;
        let (i, o) = self.layers[last].weight.dims2()?;
        let name = format!("l{last}");
        let bound = scale / (i as f32).sqrt();
        let w = crate::rng::uniform_values(&mut pb.rng.borrow_mut(), i * o, bound);
        set_var(
            pb.varmap(),
            &pb.pp(&name).path("weight"),
            &Tensor::from_vec(w, (i, o), pb.device())?,
        )?;
        set_var(
            pb.varmap(),
            &pb.pp(&name).path("bias"),
            &Tensor::zeros(o, DType::F32, pb.device())?,
        )?;
        self.layers[last] = Linear::new(&pb.pp(&name), i, o)?;
        Ok(self)
    }
}

impl Mlp {
    /// The MLP on concat(repeat_rows(state, k), extra) without building the repeat: the first
    /// layer's state part, state·W_state, is computed once per state and broadcast over its k
    /// rows of `extra` (row i·k + j pairs state i with extra row i·k + j). Critics that score
    /// many actions per state (CQL: 3N per state) use it; same maths as the concat.
    pub fn forward_repeated(&self, state: &Tensor, extra: &Tensor, k: usize) -> Result<Tensor> {
        let first = &self.layers[0];
        let (n, fdim) = state.dims2()?;
        let (rows, edim) = extra.dims2()?;
        let w = first.weight();
        let w_in = w.dim(0)?;
        if rows != n * k || w_in != fdim + edim {
            candle_core::bail!(
                "forward_repeated: {n} states × {k} vs {rows} rows, widths {fdim} + {edim} vs {w_in}"
            );
        }
        let hs = state.matmul(&w.narrow(0, 0, fdim)?)?;
        let he = extra.matmul(&w.narrow(0, fdim, edim)?)?;
        let mut h = crate::lean::add_grouped(&he, &hs, k)?;
        if let Some(b) = first.bias() {
            h = crate::lean::add_bias(&h, b)?;
        }
        for layer in &self.layers[1..] {
            h = layer.forward(&self.activation.apply(&h)?)?;
        }
        Ok(h)
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer.forward(&h)?;
            if i + 1 < self.layers.len() {
                h = self.activation.apply(&h)?;
            }
        }
        Ok(h)
    }
}

/// Overwrites the variable `name` of `varmap` with `value` (same shape).
pub fn set_var(varmap: &VarMap, name: &str, value: &Tensor) -> Result<()> {
    let data = varmap.data().lock().unwrap();
    match data.get(name) {
        Some(var) => var.set(value),
        None => candle_core::bail!("no variable {name}"),
    }
}

/// Copies every variable of `from` whose name starts with `from_prefix` into `to`, under the
/// same name with `to_prefix` in its place (the target must exist with the same shape):
/// initialising one network from another's trained layers (HsO-VP's policy from its priors).
/// Returns how many were copied; an error if none were.
pub fn copy_prefixed(
    from: &VarMap,
    from_prefix: &str,
    to: &VarMap,
    to_prefix: &str,
) -> Result<usize> {
    let src: Vec<(String, Tensor)> = {
        let data = from.data().lock().unwrap();
        let mut v: Vec<(String, Tensor)> = data
            .iter()
            .filter(|(k, _)| k.starts_with(from_prefix))
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    if src.is_empty() {
        candle_core::bail!("no variable named {from_prefix}* to copy");
    }
    for (name, value) in &src {
        let target = format!("{to_prefix}{}", &name[from_prefix.len()..]);
        set_var(to, &target, value)?;
    }
    Ok(src.len())
}

/// The smallest and largest log σ a [`GaussianHead`] emits (CORL's SAC-style clamp,
/// [−20, 2]); an agent with another documented range passes its own to [`clamp_log_std`].
pub const LOG_STD_RANGE: (f32, f32) = (-20.0, 2.0);

/// log σ clamped to `range` (lowest, highest): the one place every Gaussian policy bounds its
/// spread.
pub fn clamp_log_std(log_std: &Tensor, range: (f32, f32)) -> Result<Tensor> {
    log_std.clamp(range.0, range.1)
}

/// Twin critics Q₁, Q₂ on concat(f, a) (CQL, IQL, TD3+BC), variables `q1.l{i}`, `q2.l{i}`.
#[derive(Clone, Debug)]
pub struct TwinQ {
    q1: Mlp,
    q2: Mlp,
}

impl TwinQ {
    /// Two MLPs `state_dim + action_dim → hidden → 1`, Q₁ first; with `small_output`, each
    /// last layer starts at U(±scale/√in) and zero bias ([`Mlp::small_output`]).
    pub fn new(
        pb: &ParamBuilder,
        state_dim: usize,
        action_dim: usize,
        hidden: &[usize],
        small_output: Option<f32>,
    ) -> Result<Self> {
        let q = |name: &str| -> Result<Mlp> {
            let p = pb.pp(name);
            let mlp = Mlp::new(&p, state_dim + action_dim, hidden, 1, Activation::Relu)?;
            match small_output {
                Some(scale) => mlp.small_output(&p, scale),
                None => Ok(mlp),
            }
        };
        Ok(Self {
            q1: q("q1")?,
            q2: q("q2")?,
        })
    }

    /// (Q₁, Q₂)(f, a), each (n,).
    pub fn both(&self, f: &Tensor, a: &Tensor) -> Result<(Tensor, Tensor)> {
        let x = Tensor::cat(&[f, a], 1)?;
        Ok((
            self.q1.forward(&x)?.squeeze(1)?,
            self.q2.forward(&x)?.squeeze(1)?,
        ))
    }

    /// min(Q₁, Q₂)(f, a), (n,).
    pub fn min(&self, f: &Tensor, a: &Tensor) -> Result<Tensor> {
        let (q1, q2) = self.both(f, a)?;
        q1.minimum(&q2)
    }

    /// Q₁ alone of k actions per state, (n, k), laid out as [`TwinQ::many`] (a value read
    /// from the first critic, as BCQ's state value at test time).
    pub fn first_many(&self, f: &Tensor, a: &Tensor, k: usize) -> Result<Tensor> {
        let n = f.dim(0)?;
        self.q1.forward_repeated(f, a, k)?.reshape((n, k))
    }

    /// (Q₁, Q₂) of k actions per state, each (n, k): `a` is (n·k, |A|), row i·k + j for
    /// state i; the states' share of the first layer is computed once per state
    /// ([`Mlp::forward_repeated`]).
    pub fn many(&self, f: &Tensor, a: &Tensor, k: usize) -> Result<(Tensor, Tensor)> {
        let n = f.dim(0)?;
        Ok((
            self.q1.forward_repeated(f, a, k)?.reshape((n, k))?,
            self.q2.forward_repeated(f, a, k)?.reshape((n, k))?,
        ))
    }
}

/// A diagonal-Gaussian head: features → (μ, log σ), with log σ clamped to [`LOG_STD_RANGE`].
///
/// With `state_dependent_std = false` log σ is one free vector (CORL IQL's `GaussianPolicy`);
/// otherwise the MLP emits it beside μ (SAC / CQL).
#[derive(Clone, Debug)]
pub struct GaussianHead {
    mlp: Mlp,
    log_std: Option<Tensor>,
    dim: usize,
}

impl GaussianHead {
    /// A head `in_dim → hidden → (μ, log σ)` of action dimension `dim`.
    pub fn new(
        pb: &ParamBuilder,
        in_dim: usize,
        hidden: &[usize],
        dim: usize,
        state_dependent_std: bool,
    ) -> Result<Self> {
        let out = if state_dependent_std { 2 * dim } else { dim };
        let mlp = Mlp::new(&pb.pp("mlp"), in_dim, hidden, out, Activation::Relu)?;
        let log_std = if state_dependent_std {
            None
        } else {
            Some(pb.get(&[dim], "log_std", Init::Const(0.0))?)
        };
        Ok(Self { mlp, log_std, dim })
    }

    /// (μ, log σ), both (B, dim).
    pub fn forward(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let out = self.mlp.forward(x)?;
        let (mean, log_std) = match &self.log_std {
            Some(ls) => (
                out.clone(),
                ls.unsqueeze(0)?.broadcast_as(out.shape())?.contiguous()?,
            ),
            None => (
                out.narrow(D::Minus1, 0, self.dim)?,
                out.narrow(D::Minus1, self.dim, self.dim)?,
            ),
        };
        Ok((mean, clamp_log_std(&log_std, LOG_STD_RANGE)?))
    }

    /// log N(x; μ, σ) summed over the last dimension, (B,).
    pub fn log_prob(&self, features: &Tensor, x: &Tensor) -> Result<Tensor> {
        let (mean, log_std) = self.forward(features)?;
        crate::dist::gaussian_log_prob(x, &mean, &log_std)
    }
}

/// A tanh-squashed Gaussian head (SAC / CQL actor): a = tanh(μ + σ·ε).
#[derive(Clone, Debug)]
pub struct TanhGaussianHead {
    inner: GaussianHead,
}

impl TanhGaussianHead {
    /// A head with a state-dependent σ.
    pub fn new(pb: &ParamBuilder, in_dim: usize, hidden: &[usize], dim: usize) -> Result<Self> {
        Ok(Self {
            inner: GaussianHead::new(pb, in_dim, hidden, dim, true)?,
        })
    }

    /// (μ, log σ) of the pre-squash Gaussian.
    pub fn forward(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        self.inner.forward(x)
    }

    /// A reparameterised sample and its log-probability: (a = tanh u, log π(a)) with
    /// u = μ + σ·ε for the given standard-normal `eps` (draw it with
    /// [`crate::rng::normal_tensor`]).
    pub fn sample(&self, x: &Tensor, eps: &Tensor) -> Result<(Tensor, Tensor)> {
        let (mean, log_std) = self.forward(x)?;
        let u = (&mean + log_std.exp()?.mul(eps)?)?;
        let log_prob = crate::dist::tanh_gaussian_log_prob_pre(&u, &mean, &log_std)?;
        Ok((u.tanh()?, log_prob))
    }

    /// The deterministic action tanh(μ).
    pub fn mode(&self, x: &Tensor) -> Result<Tensor> {
        self.forward(x)?.0.tanh()
    }

    /// log π(a) of dataset actions `a` ∈ [−1, 1] (atanh with a clamp, since recorded actions
    /// often sit at exactly ±1).
    pub fn log_prob(&self, x: &Tensor, a: &Tensor) -> Result<Tensor> {
        let (mean, log_std) = self.forward(x)?;
        crate::dist::tanh_gaussian_log_prob(a, &mean, &log_std)
    }
}
