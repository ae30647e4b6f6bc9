//! # IRIS: implicit reinforcement without interaction at scale
//!
//! Mandlekar, Ramos, Boots, Savarese, Fei-Fei, Garg, Fox, "IRIS: Implicit Reinforcement
//! without Interaction at Scale for Learning Control from Offline Robot Manipulation Data",
//! ICRA 2020 (arXiv 1911.05321); robomimic's `IRIS` (= `HBC` + `ValuePlanner`:
//! `algo/{iris,hbc,gl,bcq,bc}.py`, `config/{iris,gl,bcq,bc}_config.py`,
//! `exps/templates/iris.json`); algorithms.md §7. The HsO-VP paper gives IRIS no settings
//! (§V-A), so every choice below is robomimic's unless it says otherwise.
//!
//! IRIS plans in **goal space**: every c steps a high level proposes M goals (states c steps
//! ahead), scores each with a value learned offline and hands the best to a goal-conditioned
//! low level, which drives towards it for c steps. Three parts, each with its own optimiser,
//! trained independently on the row's data (robomimic's "separate" mode):
//!
//! 1. **Goal proposal** p(g|s), a conditional VAE over g = f(s_{t+c}) given f(sₜ): encoder
//!    q(u|g, s) and decoder p(g|u, s), MLPs (300, 400), latent 16, a fixed N(0, I) prior,
//!    loss ‖ĝ − g‖² + `goal_kl_weight`·KL(q ‖ N(0, I)), Adam 1e-4 (robomimic `GL_VAE`).
//! 2. **Value**: BCQ twin critics Q₁, Q₂ (300, 400), lr 1e-3, Polyak 0.005, γ 0.99, with no
//!    perturbation actor (`value.actor.enabled = False`) and a behaviour-model action sampler
//!    (a cVAE over the executed action given f(s), latent 4 = twice the action width as
//!    robomimic's comment says, (300, 400), lr 1e-3). TD target with K′ = 10 sampled next
//!    actions and λ = 0.75: y = r + γ(1 − d)·max_j[λ·min_k Q̄_k(s′, a_j) + (1 − λ)·max_k
//!    Q̄_k(s′, a_j)]. The value of a goal is V(g) = max over K sampled actions of Q₁(g, a)
//!    (robomimic `get_state_value`: the first online critic).
//! 3. **Low level** π(a|sₜ, g): a GRU over concat(f(sₜ), g) and a linear head
//!    ([`agent_core::skills::SkillDecoder`] with the goal as its skill), trained by behaviour
//!    cloning (squared error of the mean, robomimic's deterministic BC-RNN) on c-step windows
//!    whose goal is the window's last next state f(s_{t+c}), as robomimic's `mode =
//!    "separate"`; its hidden state restarts with every goal, as robomimic resets the RNN
//!    every `rnn.horizon` = c steps.
//!
//! **Acting** ([`agent_core::SkillPolicy`], one batched pass for every running episode): at
//! t mod c = 0, M goals are decoded from f(sₜ) and M fixed prior draws, each goal's K
//! actions from the sampler and K fixed draws, and the goal of the highest V(g) is kept;
//! the low level acts at every step.
//!
//! Choices of this port (each also in the config's comments):
//!
//! - **The goal space** is the frozen encoder's feature f(s) (algorithms.md §7.4 option A):
//!   generating 15×192×192 rasters is impractical, and the three parts must agree on one
//!   space. In the `paper` preset (BEV rasters) the low level trains its own encoder end to
//!   end first; it is then frozen, and the goal proposal and the value train on its cached
//!   features.
//! - **Fixed draws at test time.** The M goal latents and the M·K action latents are drawn
//!   once from a fixed seed ([`EVAL_NOISE_SEED`]) and reused at every re-plan: the high level
//!   is then a function of the state, so rows are the same bits at any thread count and a
//!   reloaded policy acts as the trained one (robomimic draws fresh ones each time).
//! - **M = 16 goals, K = 5 actions** per goal (robomimic 100 and 100, 10⁴ critic
//!   evaluations per re-plan), so that re-planning does not dominate evaluation. Measured
//!   with `benchmark eval --agent … --preset smoke --routes 4 --seeds 1 --max-steps 600
//!   --threads 1` (2-core Intel Xeon, another run on the machine; start-up subtracted): IRIS
//!   1.29 ms a simulated step at M = 16, K = 5, 1.08 at M = 8, K = 4 and 2.05–2.13 at M = 32,
//!   K = 10, against IQL's 0.82–1.10 and OPAL's 1.01 (the target is ≤ 1.5× a flat planner's).
//! - **Losses**: both cVAEs' squared errors are summed over the reconstructed dimensions (a
//!   Gaussian likelihood) and the KL over the latent, both averaged over the batch, so that
//!   the KL weight 1 is the ELBO's; with a per-element mean, as a plain MSE would give, the
//!   KL outweighs the reconstruction and the proposal collapses to its mean.
//! - **Low level**: a GRU of 128 units (robomimic: a 2-layer LSTM of 400 with a (1024, 1024)
//!   head) and `actor_steps` updates: the CPU budget (the presets say how many).
//!
//! Seen on the synthetic goal task of the tests (four straight primitives, one per episode,
//! so the action is not a function of the state): the action sampler's KL fell to ~0, i.e.
//! its proposals collapsed to the conditional mean action, where the goal proposal kept its
//! modes (KL ≈ 0.7 nats; 75 % of its proposals within a quarter of the goal distance of a
//! reachable goal). With a collapsed sampler V(g) is Q₁ of the behaviour's mean action, so
//! the planner still ranks goals, but without the max over a spread of actions. The driving
//! data's actions vary far less given the state; `sampler_kl` is logged to see it.
//!
//! Logged metrics: `actor_mse` (low level), `goal_recon`, `goal_kl` (proposal), `q_loss`,
//! `q_mean`, `sampler_recon`, `sampler_kl` (value), each phase's history one after another.
//!
//! **Held-out validation** ([`agent_core::validation`]). Given held-out episodes
//! ([`Algorithm::train_with`]), every phase scores its own part on one fixed sample of them at
//! each of its log steps, beside its training metrics: the low level `val_actor_loss` (its
//! training loss, the squared error of its mean action on held-out windows); the proposal
//! its ELBO terms `val_goal_recon`, `val_goal_kl` and `val_goal_loss`; the value the
//! sampler's `val_sampler_recon`, `val_sampler_kl`, `val_sampler_loss` and the critics'
//! `val_q_td_error` (TD error to the learner's own target) with `val_q_mc_gap` and
//! `val_q_mc_loss` (Q₁ against the held-out episode's discounted return, the critics'
//! objective; see [`agent_core::validation::critic_metrics`]). The three parts
//! train separately and only meet at planning time, so one weak part hides behind the
//! others' training losses; on unseen episodes each part says on its own whether it still
//! generalises (a proposal or a low level that memorises its windows) and whether the
//! critic's values mean anything (a TD loss alone says only that Q is self-consistent). On
//! BEV data the held-out episodes are encoded by the low level's trained encoder before the
//! proposal and the value read them (the same sample: it depends on the episodes' lengths
//! only). What noise the metrics need (the cVAEs' ε, the target's sampled next actions) comes
//! from generators seeded by [`VALIDATION_NOISE_SEED`], never a training generator, so a
//! seed trains to the same bits with or without held-out data.

use std::path::Path;

use agent_core::candle_core::{DType, Device, Module, Result as CandleResult, Tensor};
use agent_core::candle_nn::VarMap;
use agent_core::checkpoint::{load_config, load_parts, weight_budget};
use agent_core::dist::{gaussian_kl_standard, td_target};
use agent_core::rng::{derive_seed, normal_tensor};
use agent_core::skills::{
    gaussian_split, window_actions_tensor, window_features, HighChoice, HighLevelFn, LowLevelFn,
    SkillDecoder,
};
use agent_core::train::scalar;
use agent_core::validation::{critic_metrics, values, CriticPrediction, ValidationSet};
use agent_core::{
    agent_rng, config_from_toml, fit, fit_windows, polyak_update, target_copy, ActionSource,
    Activation, Adam, Algorithm, BatchSource, CachedFeatures, EncoderConfig, Featuriser,
    LearnedPolicy, Learner, Metrics, Mlp, ParamBuilder, ProgressFn, SkillPolicy, SkillShape,
    StateBatch, StateInput, Trained, TransitionBatch, TwinQ, WindowBatch, WindowLearner,
    ACTION_DIM,
};
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

/// The algorithm's id.
pub const NAME: &str = "iris";

/// The seed of the fixed goal and action draws the high level scores at test time.
pub const EVAL_NOISE_SEED: u64 = 0x1415;

/// The seed of the fixed draws of [`GoalLearner`]'s and [`ValueLearner`]'s held-out
/// metrics (the cVAEs' reparameterisation noise and the TD target's sampled next actions):
/// a constant, so every log step and every seed reads the same draws, and never a training
/// generator.
pub const VALIDATION_NOISE_SEED: u64 = 0x1415_7661;

/// The most goals, actions per goal, target actions or latent entries a config may ask for
/// (a bound on the test-time draws, which are made before any weight is read).
pub const MAX_SAMPLES: usize = 4096;

/// The range of both cVAEs' posterior log σ.
const LATENT_LOG_STD_RANGE: (f32, f32) = (-10.0, 2.0);

/// IRIS's hyperparameters (robomimic's unless the comment says otherwise; see the module
/// docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IrisConfig {
    /// Goal horizon c in steps: the goal is the state c steps ahead, and the high level
    /// re-plans every c steps (default: 10, robomimic's `subgoal_horizon` and the paper's c).
    pub skill_len: usize,
    /// Latent width of the goal proposal (default: 16, robomimic `GL_VAE`).
    pub goal_latent_dim: usize,
    /// Hidden widths of the goal proposal's encoder and decoder (default: [300, 400]).
    pub goal_hidden: Vec<usize>,
    /// KL weight of the goal proposal (default: 1).
    pub goal_kl_weight: f64,
    /// Adam learning rate of the goal proposal (default: 1e-4).
    pub goal_lr: f64,
    /// Gradient updates of the goal proposal, on windows (default: 5000).
    pub goal_steps: usize,
    /// Hidden widths of the twin critics (default: [300, 400], robomimic BCQ).
    pub critic_hidden: Vec<usize>,
    /// Adam learning rate of the critics (default: 1e-3).
    pub critic_lr: f64,
    /// Discount of the critics' TD target (default: 0.99).
    pub gamma: f64,
    /// Polyak rate of the target critics (default: 0.005).
    pub tau: f64,
    /// λ of the target's ensemble mix, λ·min + (1 − λ)·max over the two critics (default:
    /// 0.75, robomimic `ensemble.weight`).
    pub ensemble_lambda: f64,
    /// Next actions sampled per state in the TD target (default: 10, `num_action_samples`).
    pub target_action_samples: usize,
    /// Latent width of the behaviour-model action sampler (default: 4, twice the action
    /// width as robomimic's comment says; its 14 is for 7-d actions).
    pub sampler_latent_dim: usize,
    /// Hidden widths of the sampler's encoder and decoder (default: [300, 400]).
    pub sampler_hidden: Vec<usize>,
    /// KL weight of the sampler (default: 1).
    pub sampler_kl_weight: f64,
    /// Adam learning rate of the sampler (default: 1e-3).
    pub sampler_lr: f64,
    /// Goals proposed per re-plan M (default: 16; robomimic 100, see the module docs).
    pub goals: usize,
    /// Sampled actions per goal in its value K (default: 5; robomimic 100).
    pub goal_actions: usize,
    /// Hidden units of the low level's GRU (default: 128; robomimic a 2-layer LSTM of 400).
    pub gru_hidden: usize,
    /// Adam learning rate of the low level (default: 1e-4).
    pub actor_lr: f64,
    /// Gradient updates of the low level, on windows (default: 3000).
    pub actor_steps: usize,
    /// Which action the low level imitates (default: label; the sampler and the critics read
    /// the executed one, as every critic here).
    pub imitate: ActionSource,
    /// Transitions (critics) or windows (goal proposal, low level) per update (default: 64,
    /// the paper's; robomimic 100).
    pub batch: usize,
    /// Gradient updates of the value (sampler and critics) (default: 20000).
    pub steps: usize,
    /// Metrics are averaged and reported every this many updates (default: 500).
    pub log_every: usize,
    /// The low level's encoder, trained end to end on BEV data (`paper` preset).
    pub encoder: EncoderConfig,
}

impl Default for IrisConfig {
    fn default() -> Self {
        Self {
            skill_len: agent_core::skills::SKILL_LEN,
            goal_latent_dim: 16,
            goal_hidden: vec![300, 400],
            goal_kl_weight: 1.0,
            goal_lr: 1e-4,
            goal_steps: 5000,
            critic_hidden: vec![300, 400],
            critic_lr: 1e-3,
            gamma: 0.99,
            tau: 0.005,
            ensemble_lambda: 0.75,
            target_action_samples: 10,
            sampler_latent_dim: 4,
            sampler_hidden: vec![300, 400],
            sampler_kl_weight: 1.0,
            sampler_lr: 1e-3,
            goals: 16,
            goal_actions: 5,
            gru_hidden: 128,
            actor_lr: 1e-4,
            actor_steps: 3000,
            imitate: ActionSource::Label,
            batch: 64,
            steps: 20_000,
            log_every: 500,
            encoder: EncoderConfig::default(),
        }
    }
}

impl IrisConfig {
    fn check(&self) -> Result<()> {
        anyhow::ensure!(self.skill_len >= 1, "skill_len must be at least 1");
        anyhow::ensure!(
            self.goal_latent_dim >= 1 && self.sampler_latent_dim >= 1 && self.gru_hidden >= 1,
            "goal_latent_dim, sampler_latent_dim and gru_hidden must be at least 1"
        );
        anyhow::ensure!(
            self.goals >= 1 && self.goal_actions >= 1 && self.target_action_samples >= 1,
            "goals, goal_actions and target_action_samples must be at least 1"
        );
        anyhow::ensure!(
            self.goals <= MAX_SAMPLES
                && self.goal_actions <= MAX_SAMPLES
                && self.target_action_samples <= MAX_SAMPLES
                && self.goals * self.goal_actions <= MAX_SAMPLES * 16,
            "goals ({}), goal_actions ({}) and target_action_samples ({}) must each be at most \
             {MAX_SAMPLES}, and goals × goal_actions at most {}",
            self.goals,
            self.goal_actions,
            self.target_action_samples,
            MAX_SAMPLES * 16
        );
        anyhow::ensure!(
            self.goal_latent_dim <= MAX_SAMPLES && self.sampler_latent_dim <= MAX_SAMPLES,
            "goal_latent_dim and sampler_latent_dim must be at most {MAX_SAMPLES}"
        );
        anyhow::ensure!(self.batch >= 1, "batch must be at least 1");
        anyhow::ensure!(
            (0.0..=1.0).contains(&self.ensemble_lambda),
            "ensemble_lambda must lie in [0, 1], got {}",
            self.ensemble_lambda
        );
        anyhow::ensure!(
            self.goal_kl_weight >= 0.0 && self.sampler_kl_weight >= 0.0,
            "the KL weights must be non-negative"
        );
        Ok(())
    }
}

// ALGO LOGIC: networks.

/// A conditional VAE over x given a condition c (the goal proposal: x = f(s_{t+c}), c =
/// f(sₜ); the action sampler: x = a, c = f(s)), with a fixed N(0, I) prior: encoder
/// q(u|x, c) and decoder p(x|u, c), MLPs on the concatenations (condition first).
#[derive(Clone, Debug)]
pub struct Cvae {
    encoder: Mlp,
    decoder: Mlp,
    latent_dim: usize,
    squash: bool,
}

impl Cvae {
    /// A cVAE for conditions of width `cond`, data of width `x`, latents of width `latent`,
    /// `hidden` widths in both MLPs; with `squash` the decoder's output goes through tanh
    /// (actions in [−1, 1]).
    pub fn new(
        pb: &ParamBuilder,
        cond: usize,
        x: usize,
        latent: usize,
        hidden: &[usize],
        squash: bool,
    ) -> Result<Self> {
        Ok(Self {
            encoder: Mlp::new(
                &pb.pp("encoder"),
                cond + x,
                hidden,
                2 * latent,
                Activation::Relu,
            )?,
            decoder: Mlp::new(
                &pb.pp("decoder"),
                cond + latent,
                hidden,
                x,
                Activation::Relu,
            )?,
            latent_dim: latent,
            squash,
        })
    }

    /// The decoder on k latents per condition: `cond` (n, C), `u` (n·k, L) with row i·k + j
    /// for condition i → (n·k, X); the condition's share of the first layer once per row.
    pub fn decode_repeated(&self, cond: &Tensor, u: &Tensor, k: usize) -> CandleResult<Tensor> {
        let x = self.decoder.forward_repeated(cond, u, k)?;
        Ok(if self.squash { x.tanh()? } else { x })
    }

    /// (reconstruction, KL) of the batch: Σ_dims (x̂ − x)² and KL(q(u|x, c) ‖ N(0, I)) summed
    /// over the latent, each averaged over the batch, with u = μ + σ·ε (ε (n, L)).
    pub fn losses(
        &self,
        cond: &Tensor,
        x: &Tensor,
        eps: &Tensor,
    ) -> CandleResult<(Tensor, Tensor)> {
        let out = self.encoder.forward(&Tensor::cat(&[cond, x], 1)?)?;
        let (mu, log_std) = gaussian_split(&out, self.latent_dim, LATENT_LOG_STD_RANGE)?;
        let u = (&mu + log_std.exp()?.mul(eps)?)?;
        let x_hat = self.decode_repeated(cond, &u, 1)?;
        let recon = (x_hat - x)?.sqr()?.sum(1)?.mean_all()?;
        let kl = gaussian_kl_standard(&mu, &log_std)?.mean_all()?;
        Ok((recon, kl))
    }

    /// The latent width.
    pub fn latent_dim(&self) -> usize {
        self.latent_dim
    }
}

/// The value's networks: twin critics (`critic.q1.*`, `critic.q2.*` in
/// `critic.safetensors`) and the behaviour-model action sampler (`sampler.*` in
/// `sampler.safetensors`).
#[derive(Clone, Debug)]
pub struct ValueNets {
    critic: TwinQ,
    sampler: Cvae,
}

impl ValueNets {
    /// The networks of `cfg` for features of width `fdim`: the critics from `critic`, the
    /// sampler from `sampler`.
    pub fn new(
        critic: &ParamBuilder,
        sampler: &ParamBuilder,
        fdim: usize,
        cfg: &IrisConfig,
    ) -> Result<Self> {
        Ok(Self {
            critic: TwinQ::new(
                &critic.pp("critic"),
                fdim,
                ACTION_DIM,
                &cfg.critic_hidden,
                None,
            )?,
            sampler: Cvae::new(
                &sampler.pp("sampler"),
                fdim,
                ACTION_DIM,
                cfg.sampler_latent_dim,
                &cfg.sampler_hidden,
                true,
            )?,
        })
    }

    /// The twin critics.
    pub fn critic(&self) -> &TwinQ {
        &self.critic
    }

    /// V(x) = max over the actions the sampler decodes from `u` (n·k, L_a; k per state) of
    /// Q₁(x, a), for states (n, F): (n,).
    pub fn state_value(&self, x: &Tensor, u: &Tensor, k: usize) -> CandleResult<Tensor> {
        let a = self.sampler.decode_repeated(x, u, k)?;
        self.critic.first_many(x, &a, k)?.max(1)
    }
}

/// The goal proposal (variables `goals.*` in `goals.safetensors`).
#[derive(Clone, Debug)]
pub struct GoalNets {
    vae: Cvae,
}

impl GoalNets {
    /// The proposal of `cfg` for features of width `fdim`.
    pub fn new(pb: &ParamBuilder, fdim: usize, cfg: &IrisConfig) -> Result<Self> {
        Ok(Self {
            vae: Cvae::new(
                &pb.pp("goals"),
                fdim,
                fdim,
                cfg.goal_latent_dim,
                &cfg.goal_hidden,
                false,
            )?,
        })
    }

    /// M goals per state from the prior draws `u` (n·M, L_g), row i·M + m: (n·M, F).
    pub fn propose(&self, f: &Tensor, u: &Tensor, m: usize) -> CandleResult<Tensor> {
        self.vae.decode_repeated(f, u, m)
    }
}

/// The trained planner's networks, as the high level runs them.
#[derive(Clone, Debug)]
pub struct Planner {
    goals: GoalNets,
    value: ValueNets,
    goal_noise: Tensor,
    action_noise: Tensor,
    m: usize,
    k: usize,
}

impl Planner {
    /// The planner of `cfg`, with its fixed test-time draws ([`EVAL_NOISE_SEED`]).
    pub fn new(goals: GoalNets, value: ValueNets, cfg: &IrisConfig) -> Result<Self> {
        let (m, k) = (cfg.goals, cfg.goal_actions);
        let mut rng = agent_rng(EVAL_NOISE_SEED);
        let dev = Device::Cpu;
        let goal_noise = normal_tensor(&mut rng, (m, cfg.goal_latent_dim), &dev)?;
        let action_noise = normal_tensor(&mut rng, (m * k, cfg.sampler_latent_dim), &dev)?;
        Ok(Self {
            goals,
            value,
            goal_noise,
            action_noise,
            m,
            k,
        })
    }

    /// The M proposed goals of each state (n·M, F) and their values (n, M).
    pub fn scored_goals(&self, f: &Tensor) -> CandleResult<(Tensor, Tensor)> {
        let n = f.dim(0)?;
        let goals = self
            .goals
            .propose(f, &self.goal_noise.repeat((n, 1))?, self.m)?;
        let v = self
            .value
            .state_value(&goals, &self.action_noise.repeat((n, 1))?, self.k)?;
        Ok((goals, v.reshape((n, self.m))?))
    }

    /// V(g) of given goals (n, F), each from the sampler's actions at the first K fixed
    /// draws (those of the first proposal in [`Planner::scored_goals`]).
    pub fn goal_values(&self, g: &Tensor) -> CandleResult<Vec<f32>> {
        let n = g.dim(0)?;
        let u = self.action_noise.narrow(0, 0, self.k)?.repeat((n, 1))?;
        self.value.state_value(g, &u, self.k)?.to_vec1::<f32>()
    }

    /// The chosen goal of each state, (n, F): the proposal of the highest value (the first
    /// on a tie).
    pub fn plan(&self, f: &Tensor) -> CandleResult<Tensor> {
        let n = f.dim(0)?;
        let (goals, v) = self.scored_goals(f)?;
        let best = v.argmax(1)?.to_vec1::<u32>()?;
        let rows: Vec<u32> = best
            .iter()
            .enumerate()
            .map(|(i, &j)| (i * self.m) as u32 + j)
            .collect();
        goals.index_select(&Tensor::from_vec(rows, n, f.device())?, 0)
    }
}

// ALGO LOGIC: the three learners.

/// The low level's learner: goal-conditioned behaviour cloning on windows (and the encoder,
/// end to end, on BEV data).
pub struct ActorLearner {
    config: IrisConfig,
    input: StateInput,
    vm: VarMap,
    decoder: SkillDecoder,
    adam: Adam,
}

impl ActorLearner {
    /// A fresh low level for `data`, weights from `seed`.
    pub fn new(config: &IrisConfig, data: &dyn BatchSource, seed: u64) -> Result<Self> {
        let input = StateInput::for_source(data, &config.encoder, derive_seed(seed, 1))?;
        let vm = VarMap::new();
        let pb = ParamBuilder::new(&vm, agent_rng(derive_seed(seed, 2)), &Device::Cpu);
        let fdim = input.dim();
        let decoder = SkillDecoder::new(&pb, fdim, fdim, config.gru_hidden)?;
        Ok(Self {
            adam: input.adam_with_encoder(&[&vm], config.actor_lr)?,
            config: config.clone(),
            input,
            vm,
            decoder,
        })
    }

    /// The low level.
    pub fn decoder(&self) -> &SkillDecoder {
        &self.decoder
    }
}

impl ActorLearner {
    /// The training loss of a batch of windows: the mean squared error of the low level's
    /// mean action (over the window's steps, from a zero hidden state, towards the window's
    /// last next state as its goal) against the imitated actions.
    fn loss(&self, b: &WindowBatch) -> Result<Tensor> {
        let f = window_features(&self.input, b)?;
        let goal = self.input.features(&b.next_obs, b.len)?;
        let a = window_actions_tensor(b, self.config.imitate)?;
        let (mu, _) = self.decoder.decode(&f, &goal)?;
        Ok(agent_core::dist::mse(&mu, &a)?)
    }
}

impl WindowLearner for ActorLearner {
    fn update(&mut self, b: &WindowBatch) -> Result<Metrics> {
        let loss = self.loss(b)?;
        let grads = loss.backward()?;
        self.adam.step(&grads)?;
        Ok(Metrics::from([("actor_mse".to_string(), scalar(&loss)?)]))
    }

    fn varmaps(&self) -> Vec<(&str, &VarMap)> {
        self.input.with_encoder(vec![("actor", &self.vm)])
    }

    /// `actor_loss`: the training loss (`actor_mse`'s squared error of the mean action
    /// against the imitated, by default the label, actions, unweighted) on the held-out
    /// windows of c steps. Deterministic: the low level's mean, no draw.
    fn validate(&self, validation: &ValidationSet<'_>) -> Result<Metrics> {
        validation.mean_over_windows(self.config.skill_len, &mut |b| {
            Ok(Metrics::from([(
                "actor_loss".to_string(),
                scalar(&self.loss(b)?)?,
            )]))
        })
    }
}

/// The goal proposal's learner, on windows of cached features: (f(s₀), f(s_c)) pairs.
pub struct GoalLearner {
    config: IrisConfig,
    input: StateInput,
    vm: VarMap,
    nets: GoalNets,
    adam: Adam,
    rng: agent_core::AgentRng,
}

impl GoalLearner {
    /// A fresh proposal for `data` (features), weights and noise from `seed`.
    pub fn new(config: &IrisConfig, data: &dyn BatchSource, seed: u64) -> Result<Self> {
        let input = StateInput::for_source(data, &config.encoder, derive_seed(seed, 3))?;
        anyhow::ensure!(
            input.trainable().is_none(),
            "IRIS's goal proposal trains on features; encode BEV data first"
        );
        let vm = VarMap::new();
        let pb = ParamBuilder::new(&vm, agent_rng(derive_seed(seed, 4)), &Device::Cpu);
        let nets = GoalNets::new(&pb, input.dim(), config)?;
        Ok(Self {
            adam: Adam::with_lr(&[&vm], config.goal_lr)?,
            config: config.clone(),
            input,
            vm,
            nets,
            rng: agent_rng(derive_seed(seed, 5)),
        })
    }

    /// The proposal.
    pub fn nets(&self) -> &GoalNets {
        &self.nets
    }
}

impl GoalLearner {
    /// (reconstruction, KL, loss) of the proposal on a batch of windows, the pairs (f(s₀),
    /// f(s_c)), with reparameterisation noise `eps` (n, L_g).
    fn losses(&self, b: &WindowBatch, eps: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let f0 = window_features(&self.input, b)?
            .narrow(1, 0, 1)?
            .squeeze(1)?;
        let goal = self.input.features(&b.next_obs, b.len)?;
        let (recon, kl) = self.nets.vae.losses(&f0, &goal, eps)?;
        let loss = (&recon + (&kl * self.config.goal_kl_weight)?)?;
        Ok((recon, kl, loss))
    }
}

impl WindowLearner for GoalLearner {
    fn update(&mut self, b: &WindowBatch) -> Result<Metrics> {
        let eps = normal_tensor(
            &mut self.rng,
            (b.len, self.config.goal_latent_dim),
            &Device::Cpu,
        )?;
        let (recon, kl, loss) = self.losses(b, &eps)?;
        let grads = loss.backward()?;
        self.adam.step(&grads)?;
        Ok(Metrics::from([
            ("goal_recon".to_string(), scalar(&recon)?),
            ("goal_kl".to_string(), scalar(&kl)?),
        ]))
    }

    fn varmaps(&self) -> Vec<(&str, &VarMap)> {
        vec![("goals", &self.vm)]
    }

    /// The proposal's ELBO terms on the held-out windows of c steps, as training computes
    /// them: `goal_recon` (Σ over the feature of (ĝ − g)²), `goal_kl` (KL(q(u|g, s) ‖ N(0,
    /// I))) and `goal_loss` = recon + `goal_kl_weight`·KL (the objective). The ε of the
    /// reconstruction are drawn from a generator local to this call, seeded by
    /// [`VALIDATION_NOISE_SEED`]: a one-draw estimate of the same expectation as the
    /// training curve's, the same draws at every log step.
    fn validate(&self, validation: &ValidationSet<'_>) -> Result<Metrics> {
        let mut rng = agent_rng(VALIDATION_NOISE_SEED);
        validation.mean_over_windows(self.config.skill_len, &mut |b| {
            let eps = normal_tensor(&mut rng, (b.len, self.config.goal_latent_dim), &Device::Cpu)?;
            let (recon, kl, loss) = self.losses(b, &eps)?;
            Ok(Metrics::from([
                ("goal_recon".to_string(), scalar(&recon)?),
                ("goal_kl".to_string(), scalar(&kl)?),
                ("goal_loss".to_string(), scalar(&loss)?),
            ]))
        })
    }
}

/// The value's learner on transitions of cached features: the sampler's cVAE step and the
/// critics' BCQ step (no perturbation actor).
pub struct ValueLearner {
    config: IrisConfig,
    input: StateInput,
    critic_vm: VarMap,
    sampler_vm: VarMap,
    target_vm: VarMap,
    nets: ValueNets,
    target: TwinQ,
    critic_adam: Adam,
    sampler_adam: Adam,
    rng: agent_core::AgentRng,
}

impl ValueLearner {
    /// A fresh value for `data` (features), weights and noise from `seed`.
    pub fn new(config: &IrisConfig, data: &dyn BatchSource, seed: u64) -> Result<Self> {
        let input = StateInput::for_source(data, &config.encoder, derive_seed(seed, 6))?;
        anyhow::ensure!(
            input.trainable().is_none(),
            "IRIS's value trains on features; encode BEV data first"
        );
        let dev = Device::Cpu;
        let (critic_vm, sampler_vm) = (VarMap::new(), VarMap::new());
        let fdim = input.dim();
        let nets = ValueNets::new(
            &ParamBuilder::new(&critic_vm, agent_rng(derive_seed(seed, 7)), &dev),
            &ParamBuilder::new(&sampler_vm, agent_rng(derive_seed(seed, 9)), &dev),
            fdim,
            config,
        )?;
        let target_vm = target_copy(&critic_vm)?;
        let tpb = ParamBuilder::new(&target_vm, agent_rng(0), &dev);
        let target = TwinQ::new(
            &tpb.pp("critic"),
            fdim,
            ACTION_DIM,
            &config.critic_hidden,
            None,
        )?;
        Ok(Self {
            critic_adam: Adam::with_lr(&[&critic_vm], config.critic_lr)?,
            sampler_adam: Adam::with_lr(&[&sampler_vm], config.sampler_lr)?,
            config: config.clone(),
            input,
            critic_vm,
            sampler_vm,
            target_vm,
            nets,
            target,
            rng: agent_rng(derive_seed(seed, 8)),
        })
    }

    /// The networks.
    pub fn nets(&self) -> &ValueNets {
        &self.nets
    }
}

impl ValueLearner {
    /// The behaviour model's (reconstruction, KL, loss) at features `f` (n, F) and executed
    /// actions `a` (n, 2), with reparameterisation noise `eps` (n, L_a).
    fn sampler_losses(
        &self,
        f: &Tensor,
        a: &Tensor,
        eps: &Tensor,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let (recon, kl) = self.nets.sampler.losses(f, a, eps)?;
        let loss = (&recon + (&kl * self.config.sampler_kl_weight)?)?;
        Ok((recon, kl, loss))
    }

    /// The critics' TD target of a batch (n,): the λ-mix of the target pair, maximised over
    /// the K′ next actions the sampler decodes at f(s′) (`f_next`, (n, F)) from `u` (n·K′,
    /// L_a; row i·K′ + j for state i).
    fn td_target_of(&self, b: &TransitionBatch, f_next: &Tensor, u: &Tensor) -> Result<Tensor> {
        let c = &self.config;
        let k = c.target_action_samples;
        let a_next = self.nets.sampler.decode_repeated(f_next, u, k)?.detach();
        let (t1, t2) = self.target.many(f_next, &a_next, k)?;
        let mix = ((t1.minimum(&t2)? * c.ensemble_lambda)?
            + (t1.maximum(&t2)? * (1.0 - c.ensemble_lambda))?)?;
        let next_v = mix.max(1)?.detach();
        Ok(td_target(&b.rewards, &b.terminals, &next_v, c.gamma)?)
    }
}

impl Learner for ValueLearner {
    fn update(&mut self, b: &TransitionBatch, _indices: &[usize]) -> Result<Metrics> {
        let dev = Device::Cpu;
        let n = b.len;
        let (latent, k) = (
            self.config.sampler_latent_dim,
            self.config.target_action_samples,
        );
        let f = self.input.features(&b.obs, n)?;
        let f_next = self.input.features(&b.next_obs, n)?;
        let a = b.executed_tensor(&dev)?;

        // The behaviour model: a cVAE over the executed action.
        let eps = normal_tensor(&mut self.rng, (n, latent), &dev)?;
        let (recon, kl, sampler_loss) = self.sampler_losses(&f, &a, &eps)?;

        // The critics: TD to the λ-mix of the target pair, maximised over K′ sampled actions.
        let u = normal_tensor(&mut self.rng, (n * k, latent), &dev)?;
        let y = self.td_target_of(b, &f_next, &u)?;
        let (q1, q2) = self.nets.critic.both(&f, &a)?;
        let q_loss = (agent_core::dist::mse(&q1, &y)? + agent_core::dist::mse(&q2, &y)?)?;

        let gs = sampler_loss.backward()?;
        let gq = q_loss.backward()?;
        self.sampler_adam.step(&gs)?;
        self.critic_adam.step(&gq)?;
        polyak_update(&self.critic_vm, &self.target_vm, self.config.tau)?;
        Ok(Metrics::from([
            ("q_loss".to_string(), scalar(&q_loss)?),
            ("q_mean".to_string(), scalar(&q1)?),
            ("sampler_recon".to_string(), scalar(&recon)?),
            ("sampler_kl".to_string(), scalar(&kl)?),
        ]))
    }

    /// The sampler's mode (its decoder at u = 0): the behaviour model's action.
    fn act(&self, states: &StateBatch, n: usize) -> Result<Tensor> {
        let f = self.input.features(states, n)?;
        let u = Tensor::zeros(
            (n, self.config.sampler_latent_dim),
            DType::F32,
            &Device::Cpu,
        )?;
        Ok(self.nets.sampler.decode_repeated(&f, &u, 1)?)
    }

    fn varmaps(&self) -> Vec<(&str, &VarMap)> {
        vec![
            ("critic", &self.critic_vm),
            ("sampler", &self.sampler_vm),
            ("critic_target", &self.target_vm),
        ]
    }

    /// The value's losses on the held-out transitions, as training computes them:
    ///
    /// - the behaviour model's ELBO terms `sampler_recon`, `sampler_kl` and `sampler_loss` =
    ///   recon + `sampler_kl_weight`·KL (an objective);
    /// - the critics through [`critic_metrics`]: `q_td_error`, the sum over Q₁ and Q₂ of the
    ///   mean squared TD error (training's `q_loss`), and `q_mc_gap`, `q_mc_loss` (the objective),
    ///   Q₁ (the critic V(g) reads) at the executed action against the held-out episode's
    ///   discounted Monte-Carlo return.
    ///
    /// The TD target is the learner's own (the target pair's λ-mix maximised over K′ sampled
    /// next actions), its K′ sampler latents, like the cVAE's ε, drawn from generators local
    /// to this call seeded by [`VALIDATION_NOISE_SEED`] (not the sampler's mode: K′ = 1 at
    /// u = 0 would be another target than the one the critics regress on); every log step
    /// reads the same draws.
    fn validate(&self, validation: &ValidationSet<'_>) -> Result<Metrics> {
        let dev = Device::Cpu;
        let (latent, k) = (
            self.config.sampler_latent_dim,
            self.config.target_action_samples,
        );
        let mut rng = agent_rng(VALIDATION_NOISE_SEED);
        let mut out = validation.mean_over_transitions(&mut |b, _| {
            let f = self.input.features(&b.obs, b.len)?;
            let a = b.executed_tensor(&dev)?;
            let eps = normal_tensor(&mut rng, (b.len, latent), &dev)?;
            let (recon, kl, loss) = self.sampler_losses(&f, &a, &eps)?;
            Ok(Metrics::from([
                ("sampler_recon".to_string(), scalar(&recon)?),
                ("sampler_kl".to_string(), scalar(&kl)?),
                ("sampler_loss".to_string(), scalar(&loss)?),
            ]))
        })?;
        let mut rng = agent_rng(derive_seed(VALIDATION_NOISE_SEED, 1));
        // Σ (Q₂ − y)² over the sample (critic_metrics scores Q₁).
        let mut q2_sq = 0f64;
        let critic = critic_metrics(validation, self.config.gamma, &mut |b| {
            let f = self.input.features(&b.obs, b.len)?;
            let f_next = self.input.features(&b.next_obs, b.len)?;
            let a = b.executed_tensor(&dev)?;
            let u = normal_tensor(&mut rng, (b.len * k, latent), &dev)?;
            let y = values(&self.td_target_of(b, &f_next, &u)?)?;
            let (q1, q2) = self.nets.critic.both(&f, &a)?;
            q2_sq += values(&q2)?
                .iter()
                .zip(&y)
                .map(|(&q, &t)| ((q - t) as f64).powi(2))
                .sum::<f64>();
            Ok(CriticPrediction {
                q: values(&q1)?,
                target: y,
            })
        })?;
        if let Some(td) = critic.get("td_error") {
            let n = validation.indices().len().max(1) as f64;
            out.insert("q_td_error".into(), td + q2_sq / n);
        }
        for key in ["mc_gap", "mc_loss"] {
            if let Some(v) = critic.get(key) {
                out.insert(format!("q_{key}"), *v);
            }
        }
        Ok(out)
    }
}

/// IRIS as an [`Algorithm`].
#[derive(Clone, Debug)]
pub struct Iris {
    /// The config.
    pub config: IrisConfig,
}

/// The policy of trained (or loaded) networks.
fn policy_from(
    config: &IrisConfig,
    featuriser: Featuriser,
    planner: Planner,
    decoder: SkillDecoder,
    parts: Vec<(String, VarMap)>,
) -> Result<SkillPolicy> {
    let shape = SkillShape {
        skill_len: config.skill_len,
        latent_dim: featuriser.feature_dim(),
        hidden_dim: config.gru_hidden,
    };
    let high: HighLevelFn = Box::new(move |f| planner.plan(f).map(HighChoice::from));
    let low: LowLevelFn = Box::new(move |f, g, h| decoder.step(f, g, h));
    Ok(SkillPolicy::new(
        NAME,
        featuriser,
        shape,
        high,
        low,
        parts,
        serde_json::to_value(config)?,
    )
    .with_skill_noun("goal"))
}

/// Concatenates phase histories, each phase's steps after the previous phase's last.
fn chain_histories(phases: Vec<Vec<(usize, Metrics)>>) -> Vec<(usize, Metrics)> {
    let mut out = Vec::new();
    let mut offset = 0;
    for h in phases {
        let last = h.last().map_or(0, |(s, _)| *s);
        out.extend(h.into_iter().map(|(s, m)| (s + offset, m)));
        offset += last;
    }
    out
}

impl Iris {
    /// Trains the three parts on `data` (see the module docs), each scored at every log step
    /// on the held-out source `validation` when given; returns the policy, its last metrics
    /// and the phases' histories.
    fn fit_all(
        &self,
        data: &dyn BatchSource,
        validation: Option<&dyn BatchSource>,
        seed: u64,
        progress: &mut ProgressFn<'_>,
    ) -> Result<Trained> {
        let c = &self.config;
        if let Some(v) = validation {
            anyhow::ensure!(
                v.spec() == data.spec(),
                "IRIS's held-out data serves {:?}, its training data {:?}",
                v.spec(),
                data.spec()
            );
        }
        // 1. The low level (and, on BEV data, the encoder every part then reads).
        let mut actor = ActorLearner::new(c, data, seed)?;
        let raw_validation = validation.map(ValidationSet::new);
        let (actor_metrics, actor_history) = fit_windows(
            &mut actor,
            data,
            raw_validation.as_ref(),
            &mut agent_rng(derive_seed(seed, 20)),
            c.actor_steps,
            c.batch,
            c.skill_len,
            c.log_every,
            "actor",
            progress,
        )?;
        let (encoded, encoded_validation);
        let (features, validation_features): (&dyn BatchSource, Option<&dyn BatchSource>) =
            match &actor.input {
                StateInput::EndToEnd(f) => {
                    encoded = CachedFeatures::build(data, f.clone(), 256)?;
                    encoded_validation = validation
                        .map(|v| CachedFeatures::build(v, f.clone(), 256))
                        .transpose()?;
                    (
                        &encoded,
                        encoded_validation.as_ref().map(|v| v as &dyn BatchSource),
                    )
                }
                StateInput::Cached { .. } => (data, validation),
            };
        // The same held-out sample (it depends on the source's shape only), on features.
        let validation = validation_features.map(ValidationSet::new);
        let featuriser = actor.input.featuriser()?;
        // 2. The goal proposal.
        let mut goals = GoalLearner::new(c, features, seed)?;
        let (goal_metrics, goal_history) = fit_windows(
            &mut goals,
            features,
            validation.as_ref(),
            &mut agent_rng(derive_seed(seed, 21)),
            c.goal_steps,
            c.batch,
            c.skill_len,
            c.log_every,
            "goals",
            progress,
        )?;
        // 3. The value.
        let mut value = ValueLearner::new(c, features, seed)?;
        let (value_metrics, value_history) = fit(
            &mut value,
            features,
            validation.as_ref(),
            &mut agent_rng(derive_seed(seed, 22)),
            c.steps,
            c.batch,
            c.log_every,
            "value",
            progress,
        )?;
        let mut metrics = value_metrics;
        for (k, v) in actor_metrics.iter().chain(&goal_metrics) {
            let name = k.strip_prefix("val_").unwrap_or(k);
            if name.starts_with("actor_") || name.starts_with("goal_") {
                metrics.insert(k.clone(), *v);
            }
        }
        for key in ["updates", "train_seconds", "validation_seconds"] {
            let earlier: Vec<f64> = [&actor_metrics, &goal_metrics]
                .iter()
                .filter_map(|m| m.get(key).copied())
                .collect();
            if !earlier.is_empty() {
                *metrics.entry(key.into()).or_default() += earlier.iter().sum::<f64>();
            }
        }
        let planner = Planner::new(goals.nets.clone(), value.nets.clone(), c)?;
        let parts = vec![
            ("actor".to_string(), actor.vm.clone()),
            ("goals".to_string(), goals.vm.clone()),
            ("critic".to_string(), value.critic_vm.clone()),
            ("sampler".to_string(), value.sampler_vm.clone()),
        ];
        let policy = policy_from(c, featuriser, planner, actor.decoder.clone(), parts)?;
        Ok(Trained {
            policy: Box::new(policy),
            metrics,
            history: chain_histories(vec![actor_history, goal_history, value_history]),
        })
    }
}

impl Algorithm for Iris {
    fn name(&self) -> &'static str {
        NAME
    }

    fn config_json(&self) -> serde_json::Value {
        serde_json::to_value(&self.config).expect("config serialises")
    }

    fn train_with(
        &self,
        data: &dyn BatchSource,
        validation: Option<&dyn BatchSource>,
        seed: u64,
        progress: &mut ProgressFn<'_>,
    ) -> Result<Trained> {
        anyhow::ensure!(
            data.num_windows(self.config.skill_len) > 0,
            "IRIS needs windows of {} steps: every episode of the data is shorter",
            self.config.skill_len
        );
        self.fit_all(data, validation, seed, progress)
    }

    fn load(&self, dir: &Path) -> Result<Box<dyn LearnedPolicy>> {
        let config: IrisConfig = load_config(dir)?;
        config.check().with_context(|| {
            format!(
                "loading {}",
                dir.join(agent_core::checkpoint::CONFIG_FILE).display()
            )
        })?;
        let featuriser = Featuriser::load(&dir.join("encoder"))?;
        let fdim = featuriser.feature_dim();
        let dev = Device::Cpu;
        let file = |part: &str| dir.join(format!("{part}.safetensors"));
        let built = |part: &str| {
            format!(
                "building IRIS's {part} of {} for {}",
                dir.join(agent_core::checkpoint::CONFIG_FILE).display(),
                file(part).display()
            )
        };
        let mut actor_vm = VarMap::new();
        let apb = ParamBuilder::new(&actor_vm, agent_rng(0), &dev)
            .with_budget(weight_budget(&file("actor"))?);
        let decoder = SkillDecoder::new(&apb, fdim, fdim, config.gru_hidden)
            .with_context(|| built("actor"))?;
        let mut goals_vm = VarMap::new();
        let gpb = ParamBuilder::new(&goals_vm, agent_rng(0), &dev)
            .with_budget(weight_budget(&file("goals"))?);
        let goals = GoalNets::new(&gpb, fdim, &config).with_context(|| built("goals"))?;
        let (mut critic_vm, mut sampler_vm) = (VarMap::new(), VarMap::new());
        let value = ValueNets::new(
            &ParamBuilder::new(&critic_vm, agent_rng(0), &dev)
                .with_budget(weight_budget(&file("critic"))?),
            &ParamBuilder::new(&sampler_vm, agent_rng(0), &dev)
                .with_budget(weight_budget(&file("sampler"))?),
            fdim,
            &config,
        )
        .with_context(|| built("value"))?;
        load_parts(
            dir,
            &mut [
                ("actor", &mut actor_vm),
                ("goals", &mut goals_vm),
                ("critic", &mut critic_vm),
                ("sampler", &mut sampler_vm),
            ],
        )?;
        let planner = Planner::new(goals, value, &config)?;
        let parts = vec![
            ("actor".to_string(), actor_vm),
            ("goals".to_string(), goals_vm),
            ("critic".to_string(), critic_vm),
            ("sampler".to_string(), sampler_vm),
        ];
        Ok(Box::new(policy_from(
            &config, featuriser, planner, decoder, parts,
        )?))
    }
}

/// The registry entry: `cfg` is a partial TOML table (unknown keys are an error).
pub fn algorithm(cfg: &toml::Table) -> Result<Box<dyn Algorithm>> {
    let config: IrisConfig = config_from_toml(cfg)?;
    config.check()?;
    Ok(Box::new(Iris { config }))
}
