//! The run config: TOML, `deny_unknown_fields`, every field defaulting to the paper's
//! value (`configs/paper.toml`, embedded in the binary), validated as a whole.

use serde::{Deserialize, Serialize};
use sim::config::{ConfigError, ConfigErrors, EnvConfig, FieldChecker};
use std::path::Path;

/// The paper config (Table 1 and ENVIRONMENT.md), as shipped in `configs/paper.toml`.
pub const PAPER_TOML: &str = include_str!("../../configs/paper.toml");

/// A whole run's config. Later sections (MAPPO, workers) join these.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// The environment (`[env]`, defined in `sim`).
    pub env: EnvConfig,
    /// The networks (`[model]`, LEARNING.md).
    pub model: ModelConfig,
    /// Collection and the run (`[train]`).
    pub train: TrainConfig,
    /// The MAPPO update (`[mappo]`, LEARNING.md).
    pub mappo: MappoConfig,
}

/// `[train]`: how much is collected per iteration and for how long the run goes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Parallel envs. Default 600.
    pub n_envs: usize,
    /// Frames (env steps, every agent acting) per iteration; a multiple of n_envs.
    /// Default 12000 (20 steps per env).
    pub frames_per_batch: usize,
    /// Iterations of collect + update. Default 834 (10M frames).
    pub iterations: u64,
    /// Seed of envs, network initialisation and sampling. Default 0.
    pub seed: u64,
    /// Write a checkpoint every this many iterations (and at the end). Default 50.
    pub checkpoint_every: u64,
    /// Periodic checkpoints kept: each one removes all but the newest this many (0 keeps
    /// all). The final checkpoint (end of the run, or Ctrl-C) is written in addition to
    /// them and never removed by its own session. Default 5.
    pub keep_checkpoints: usize,
    /// Threads of the MAPPO update (0: all cores). They compute the gradients of the
    /// minibatch's shards (`learner_shards`), one shard at a time each. Default 2:
    /// `skein bench learner-step` on 2 cores, 8-14 ms per step against 14-16 ms on one
    /// thread.
    pub learner_threads: usize,
    /// Shards of every minibatch (0: one per learner thread): contiguous, equal shares
    /// whose gradients are computed apart and summed in shard order. The result depends
    /// on this number (the sum runs in another order), not on the threads, or processes,
    /// that compute the shards: the same shards on 1 thread or 4 give the same weights
    /// bit for bit. Default 0.
    pub learner_shards: usize,
    /// Frames per policy forward while collecting: a worker's envs go through the
    /// network in blocks of this many, the last one zero-padded, so every product has
    /// the same shape and an env's actions do not depend on how the envs are split
    /// between workers (gemm's blocking, and with it the rounding, follows the matrix
    /// sizes). Best as a divisor of each worker's share of n_envs. Default 150:
    /// `skein bench collect` 11.2-11.6 us per frame against 12.2-13.6 with 50.
    pub inference_block: usize,
    /// `sync` (default): every chunk of an iteration is collected with the newest
    /// weights, exactly on-policy. `async`: workers never wait for weights (they collect
    /// one chunk ahead of the learner, with the weights they hold); chunks whose policy
    /// lag exceeds `max_policy_lag` are dropped.
    pub mode: TrainMode,
    /// Most policy versions a chunk may lag behind in `async` mode. Default 1.
    pub max_policy_lag: u64,
    /// Seconds without a chunk or heartbeat after which a live worker (its process still
    /// in the node list: stopped, deadlocked, swapped out) is declared hung and its envs
    /// go to the others. 0 (default): derived from the chunk times the workers report,
    /// 5 s + 3 x the slowest seen (60 s before the first), so a slow chunk under load is
    /// not taken for a hang.
    pub worker_timeout_s: f64,
    /// The networks' matrix products: `bf16` (default): bf16 operands with f32
    /// accumulation and output through oneDNN (on AMX where the CPU has it), f32 master
    /// weights, Adam and element-wise math; or `f32`. `bf16` falls back to f32, saying so
    /// once, where oneDNN or a bf16 path is missing. Workers and the learner use the same.
    /// The default: the first 60 paper iterations learn alike in both (2 seeds), 1.5x
    /// faster in bf16 here.
    pub precision: Precision,
}

/// The arithmetic of the networks' matrix products (`train.precision`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    /// f32 operands and accumulation (the `gemm` crate).
    #[default]
    F32,
    /// bf16 operands, f32 accumulation and output (oneDNN): `train.precision`'s default.
    Bf16,
}

impl Precision {
    /// The name `train.precision` spells it with.
    pub const fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }
}

/// How collection and learning take turns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrainMode {
    /// Workers collect with weights version k; the learner trains on exactly those.
    Sync,
    /// Workers collect while the learner trains (one chunk ahead of it); the learner
    /// takes chunks up to `max_policy_lag` old.
    Async,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            n_envs: 600,
            frames_per_batch: 12000,
            iterations: 834,
            seed: 0,
            checkpoint_every: 50,
            keep_checkpoints: 5,
            learner_threads: 2,
            learner_shards: 0,
            inference_block: 150,
            mode: TrainMode::Sync,
            max_policy_lag: 1,
            worker_timeout_s: 0.0,
            precision: Precision::Bf16,
        }
    }
}

/// `[mappo]`: BenchMARL's MAPPO defaults unless noted (LEARNING.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MappoConfig {
    /// Discount γ. Default 0.99.
    pub gamma: f64,
    /// GAE λ. Default 0.9.
    pub gae_lambda: f64,
    /// PPO clip ε. Default 0.2.
    pub clip_epsilon: f64,
    /// Weight of the value MSE. Default 1.0.
    pub critic_coef: f64,
    /// Weight of the entropy bonus. Default 0.0.
    pub entropy_coef: f64,
    /// Passes over the batch per iteration. Default 45.
    pub epochs: usize,
    /// Frames per minibatch. Default 400.
    pub minibatch_size: usize,
    /// Adam learning rate (actor and critic). Default 5e-5.
    pub lr: f64,
    /// Adam ε. Default 1e-6.
    pub adam_eps: f64,
    /// Global gradient-norm clip of each network. Default 5.0.
    pub max_grad_norm: f64,
    /// Normalise advantages per minibatch. Default false (BenchMARL).
    pub normalize_advantage: bool,
}

impl Default for MappoConfig {
    fn default() -> Self {
        MappoConfig {
            gamma: 0.99,
            gae_lambda: 0.9,
            clip_epsilon: 0.2,
            critic_coef: 1.0,
            entropy_coef: 0.0,
            epochs: 45,
            minibatch_size: 400,
            lr: 5e-5,
            adam_eps: 1e-6,
            max_grad_norm: 5.0,
            normalize_advantage: false,
        }
    }
}

/// The longest `train.worker_timeout_s`, s (~116 days): past it a deadline overflows the
/// clock.
pub const MAX_WORKER_TIMEOUT_S: f64 = 1e7;

impl TrainConfig {
    /// Checks every value, paths under `train.`.
    pub fn validate(&self, mappo: &MappoConfig) -> Vec<ConfigError> {
        let mut c = FieldChecker::new("train.");
        c.count("n_envs", self.n_envs, 1, 1_000_000);
        if self.frames_per_batch == 0 || (self.n_envs > 0 && !self.frames_per_batch.is_multiple_of(self.n_envs)) {
            c.fail(
                "frames_per_batch",
                self.frames_per_batch,
                format!("must be a positive multiple of train.n_envs = {}", self.n_envs),
            );
        }
        if mappo.minibatch_size > 0 && !self.frames_per_batch.is_multiple_of(mappo.minibatch_size) {
            c.fail(
                "frames_per_batch",
                self.frames_per_batch,
                format!("must be a multiple of mappo.minibatch_size = {}", mappo.minibatch_size),
            );
        }
        c.count("iterations", self.iterations, 1, u64::MAX);
        c.count("checkpoint_every", self.checkpoint_every, 1, u64::MAX);
        c.count("keep_checkpoints", self.keep_checkpoints, 0, 1_000_000);
        c.count("learner_threads", self.learner_threads, 0, 1024);
        c.count("learner_shards", self.learner_shards, 0, 1024);
        c.count("inference_block", self.inference_block, 1, 1 << 20);
        c.non_negative("worker_timeout_s", self.worker_timeout_s);
        if self.worker_timeout_s > MAX_WORKER_TIMEOUT_S {
            c.fail(
                "worker_timeout_s",
                self.worker_timeout_s,
                format!("must be at most {MAX_WORKER_TIMEOUT_S:e} s (0 derives it from the workers' chunk times)"),
            );
        }
        // The plan and the update count an iteration's frames and steps in u32.
        c.count("frames_per_batch", self.frames_per_batch, 0, u32::MAX as usize);
        c.into_errors()
    }
}

impl MappoConfig {
    /// Checks every value, paths under `mappo.`.
    pub fn validate(&self) -> Vec<ConfigError> {
        let mut c = FieldChecker::new("mappo.");
        for (field, v) in [("gamma", self.gamma), ("gae_lambda", self.gae_lambda)] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                c.fail(field, v, "must lie in [0, 1]");
            }
        }
        c.positive("clip_epsilon", self.clip_epsilon);
        c.positive("lr", self.lr);
        c.positive("adam_eps", self.adam_eps);
        c.positive("max_grad_norm", self.max_grad_norm);
        c.non_negative("critic_coef", self.critic_coef);
        c.non_negative("entropy_coef", self.entropy_coef);
        c.count("epochs", self.epochs, 1, usize::MAX);
        c.count("minibatch_size", self.minibatch_size, 1, usize::MAX);
        c.into_errors()
    }
}

/// What the critic outputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CriticOutput {
    /// One value per agent: V_i = w^T [rho(mean_j phi_j); phi_i] + b.
    PerAgent,
    /// The paper's V(s) = w^T rho(mean_j phi_j) + b, broadcast to every agent.
    Shared,
}

/// `[model]`: the networks of LEARNING.md.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// Hidden width of the GATv2 layer per head. Default 128.
    pub gat_hidden: usize,
    /// GATv2 attention heads (concatenated). Default 1.
    pub gat_heads: usize,
    /// Negative slope of the LeakyReLU inside the attention. Default 0.2.
    pub gat_negative_slope: f64,
    /// Hidden widths of each agent type's head (ELU). Default [256, 256].
    pub head_hidden: Vec<usize>,
    /// Widths of the critic's per-agent phi (ELU). Default [128, 128].
    pub critic_phi_hidden: Vec<usize>,
    /// Widths of the critic's pooled rho (ELU). Default [256, 256].
    pub critic_rho_hidden: Vec<usize>,
    /// `"shared"` (one V(s) for every agent: BenchMARL's `share_param_critic`, the
    /// paper's "shared centralized critic") or `"per_agent"`. Default `"shared"` (departs
    /// from LEARNING.md's `per_agent` default: the paper's experiments ran BenchMARL's).
    pub critic_output: CriticOutput,
    /// softplus(x + b) = this at x = 0: BenchMARL's "biased_softplus_1.0". Default 1.0.
    pub scale_softplus_at_zero: f64,
    /// Floor of the TanhNormal scale. Default 1e-4.
    pub scale_min: f64,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            gat_hidden: 128,
            gat_heads: 1,
            gat_negative_slope: 0.2,
            head_hidden: vec![256, 256],
            critic_phi_hidden: vec![128, 128],
            critic_rho_hidden: vec![256, 256],
            critic_output: CriticOutput::Shared,
            scale_softplus_at_zero: 1.0,
            scale_min: 1e-4,
        }
    }
}

impl ModelConfig {
    /// Checks every value, paths under `model.`.
    pub fn validate(&self) -> Vec<ConfigError> {
        let mut c = FieldChecker::new("model.");
        c.count("gat_hidden", self.gat_hidden, 1, 65536);
        c.count("gat_heads", self.gat_heads, 1, 65536);
        if !(self.gat_negative_slope.is_finite() && (0.0..1.0).contains(&self.gat_negative_slope)) {
            c.fail("gat_negative_slope", self.gat_negative_slope, "must lie in [0, 1)");
        }
        for (field, v) in [
            ("head_hidden", &self.head_hidden),
            ("critic_phi_hidden", &self.critic_phi_hidden),
            ("critic_rho_hidden", &self.critic_rho_hidden),
        ] {
            if v.is_empty() || v.iter().any(|&w| w == 0 || w > 65536) {
                c.fail(field, format!("{v:?}"), "must hold at least one width, each in 1..=65536");
            }
        }
        c.positive("scale_softplus_at_zero", self.scale_softplus_at_zero);
        c.positive("scale_min", self.scale_min);
        c.into_errors()
    }
}

/// Why a config could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigLoadError {
    /// The file could not be read.
    #[error("cannot read config {path}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// Not TOML.
    #[error("{origin}: not valid TOML: {message}")]
    Syntax { origin: String, message: String },
    /// A field that does not exist or has the wrong type.
    #[error("{origin}: {path}: {message}")]
    Field { origin: String, path: String, message: String },
    /// A `--set` that is not `key.path=value`.
    #[error("--set {0}: expected key.path=value, e.g. env.safety.filter=braking")]
    Override(String),
    /// Values that break a rule.
    #[error("{origin}: invalid config:\n{errors}")]
    Invalid { origin: String, errors: ConfigErrors },
    /// Larger than any config.
    #[error("{path}: larger than {limit} bytes: not a config file")]
    TooLarge { path: String, limit: u64 },
    /// The resolved config could not be written as TOML.
    #[error("cannot write config as TOML: {0}")]
    Serialize(String),
}

impl Config {
    /// The embedded paper config.
    pub fn paper() -> Self {
        Self::from_toml_str(PAPER_TOML, "configs/paper.toml (embedded)").expect("the embedded paper config is valid")
    }

    /// Parses and validates TOML text; `origin` names it in errors (a path, "inline").
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigLoadError> {
        Self::from_toml_str_with(text, origin, &[])
    }

    /// Like [`Config::from_toml_str`], with `key.path=value` overrides applied on top
    /// (the value is TOML: `8`, `0.5`, `true`, `"braking"`, `[1.0, 0.0]`; a bare word is
    /// taken as a string).
    pub fn from_toml_str_with(text: &str, origin: &str, sets: &[String]) -> Result<Self, ConfigLoadError> {
        let mut value: toml::Value = toml::from_str(text).map_err(|e| ConfigLoadError::Syntax {
            origin: origin.to_string(),
            message: e.to_string().trim_end().to_string(),
        })?;
        for set in sets {
            apply_override(&mut value, set)?;
        }
        let cfg: Config = serde_path_to_error::deserialize(value).map_err(|e| {
            let path = e.path().to_string();
            // A field a `--set` wrote is that flag's fault, not the file's.
            // (A key under the field counts: `--set foo.bar=3` made the unknown `foo`.)
            let wrote = |k: &str| k == path || k.strip_prefix(path.as_str()).is_some_and(|rest| rest.starts_with('.'));
            let by_set = sets.iter().find(|s| s.split_once('=').is_some_and(|(k, _)| wrote(k.trim())));
            ConfigLoadError::Field {
                origin: by_set.map_or_else(|| origin.to_string(), |s| format!("--set {s}")),
                path,
                message: strip_location(&e.inner().to_string()),
            }
        })?;
        cfg.validate().map_err(|errors| ConfigLoadError::Invalid {
            origin: if sets.is_empty() {
                origin.to_string()
            } else {
                format!("{origin} with --set {}", sets.join(" --set "))
            },
            errors,
        })?;
        Ok(cfg)
    }

    /// A run's own config (its `config.toml`, a checkpoint's copy), with `sets` applied.
    /// skein writes every field there; one without `train.precision` was written before
    /// that field existed, when the products were f32, and reads as `f32` (not as
    /// today's default) so that the run resumes and evaluates in its own arithmetic.
    pub fn from_run_toml_with(text: &str, origin: &str, sets: &[String]) -> Result<Self, ConfigLoadError> {
        let parsed: Option<toml::Table> = toml::from_str(text).ok();
        let named = parsed
            .as_ref()
            .and_then(|t| t.get("train"))
            .and_then(|t| t.as_table())
            .is_some_and(|t| t.contains_key("precision"));
        if parsed.is_some() && !named {
            let mut sets_with = vec!["train.precision=\"f32\"".to_string()];
            sets_with.extend_from_slice(sets);
            return Self::from_toml_str_with(text, origin, &sets_with);
        }
        Self::from_toml_str_with(text, origin, sets)
    }

    /// A run's `config.toml` (see [`Config::from_run_toml_with`]).
    pub fn load_run(path: &Path) -> Result<Self, ConfigLoadError> {
        let text = read_limited(path)?;
        Self::from_run_toml_with(&text, &path.display().to_string(), &[])
    }

    /// Reads, parses and validates a TOML file.
    pub fn load(path: &Path) -> Result<Self, ConfigLoadError> {
        Self::resolve(Some(path), &[])
    }

    /// The config of `path` (default: the embedded paper config) with `sets` applied.
    pub fn resolve(path: Option<&Path>, sets: &[String]) -> Result<Self, ConfigLoadError> {
        match path {
            Some(path) => {
                let text = read_limited(path)?;
                Self::from_toml_str_with(&text, &path.display().to_string(), sets)
            }
            None => Self::from_toml_str_with(PAPER_TOML, "configs/paper.toml (embedded)", sets),
        }
    }

    /// Checks every value of every section.
    pub fn validate(&self) -> Result<(), ConfigErrors> {
        let mut errors = match self.env.validate("env.") {
            Ok(()) => Vec::new(),
            Err(ConfigErrors(e)) => e,
        };
        errors.extend(self.model.validate());
        errors.extend(self.train.validate(&self.mappo));
        errors.extend(self.mappo.validate());
        if errors.is_empty() { Ok(()) } else { Err(ConfigErrors(errors)) }
    }

    /// The config as TOML, every field written out.
    pub fn to_toml(&self) -> Result<String, ConfigLoadError> {
        toml::to_string(self).map_err(|e| ConfigLoadError::Serialize(e.to_string()))
    }
}

/// The largest config file read, bytes (the paper config is ~5 KB): a bigger file, or a
/// device like /dev/zero, is refused instead of read until memory runs out.
pub const MAX_CONFIG_FILE_BYTES: u64 = 1 << 20;

/// Reads a config file of at most [`MAX_CONFIG_FILE_BYTES`].
fn read_limited(path: &Path) -> Result<String, ConfigLoadError> {
    use std::io::Read;
    let io = |source| ConfigLoadError::Io { path: path.display().to_string(), source };
    let mut bytes = Vec::new();
    std::fs::File::open(path).map_err(io)?.take(MAX_CONFIG_FILE_BYTES + 1).read_to_end(&mut bytes).map_err(io)?;
    if bytes.len() as u64 > MAX_CONFIG_FILE_BYTES {
        return Err(ConfigLoadError::TooLarge { path: path.display().to_string(), limit: MAX_CONFIG_FILE_BYTES });
    }
    String::from_utf8(bytes)
        .map_err(|_| ConfigLoadError::Syntax { origin: path.display().to_string(), message: "not UTF-8 text".into() })
}

/// toml's value deserializer appends "\nin `path`"; the path is already in our message.
fn strip_location(message: &str) -> String {
    match message.rsplit_once("\nin `") {
        Some((head, _)) => head.trim_end().to_string(),
        None => message.trim_end().to_string(),
    }
}

/// Applies one `key.path=value` override to a parsed TOML document.
fn apply_override(doc: &mut toml::Value, set: &str) -> Result<(), ConfigLoadError> {
    let (key, raw) = set.split_once('=').ok_or_else(|| ConfigLoadError::Override(set.to_string()))?;
    let path: Vec<&str> = key.trim().split('.').collect();
    if path.iter().any(|p| p.is_empty()) {
        return Err(ConfigLoadError::Override(set.to_string()));
    }
    let raw = raw.trim();
    let value = match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
        Ok(mut t) => t.remove("v").expect("parsed key"),
        Err(_) => toml::Value::String(raw.to_string()),
    };
    let mut node = doc;
    for part in &path[..path.len() - 1] {
        let table = node.as_table_mut().ok_or_else(|| ConfigLoadError::Override(set.to_string()))?;
        node = table.entry(part.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
    }
    let table = node.as_table_mut().ok_or_else(|| ConfigLoadError::Override(set.to_string()))?;
    table.insert(path[path.len() - 1].to_string(), value);
    Ok(())
}
