//! Every refusal of a bad config names the field, the value and the rule.

use shared::config::{Config, PAPER_TOML};

fn err(toml: &str) -> String {
    match Config::from_toml_str(toml, "test.toml") {
        Ok(_) => panic!("accepted:\n{toml}"),
        Err(e) => e.to_string(),
    }
}

fn assert_err(toml: &str, want: &[&str]) {
    let e = err(toml);
    for w in want {
        assert!(e.contains(w), "error for\n{toml}\nis\n{e}\nand lacks `{w}`");
    }
}

#[test]
fn paper_config_parses_to_the_defaults_and_round_trips() {
    let cfg = Config::paper();
    assert_eq!(cfg, Config::default(), "configs/paper.toml and the documented defaults agree");
    let again = Config::from_toml_str(&cfg.to_toml().unwrap(), "shown").unwrap();
    assert_eq!(again, cfg);
    // A partial file takes the paper's values for what it leaves out.
    let part = Config::from_toml_str("[env.reward]\nscheme = \"R2\"\n", "part").unwrap();
    assert_eq!(part.env.reward.scheme, sim::RewardScheme::R2);
    assert_eq!(part.env.agents, cfg.env.agents);
    assert!(PAPER_TOML.contains("scheme = \"R4\""));
}

#[test]
fn unknown_field_is_refused_with_its_path() {
    assert_err("[env.sensing]\nn_rayz = 3\n", &["test.toml", "env.sensing", "unknown field `n_rayz`", "n_rays"]);
    assert_err("[envv]\n", &["unknown field `envv`"]);
}

#[test]
fn wrong_type_is_refused_with_its_path() {
    assert_err("[env.sensing]\nn_rays = \"many\"\n", &["env.sensing.n_rays", "invalid type"]);
    assert_err("[env]\ndt = true\n", &["env.dt", "invalid type"]);
}

#[test]
fn out_of_range_values_are_refused_with_field_value_and_rule() {
    assert_err("[env.sensing]\nn_rays = 0\n", &["env.sensing.n_rays = 0: must be >= 1"]);
    assert_err(
        "[env.agents]\nradius_holonomic = -0.5\n",
        &["env.agents.radius_holonomic = -0.5: must be a finite number > 0"],
    );
    assert_err("[env.targets]\nn_targets = 0\n", &["env.targets.n_targets = 0: must be >= 1"]);
    assert_err(
        "[env.agents]\nn_holonomic = 0\nn_diff_drive = 0\n",
        &["env.agents = n_holonomic + n_diff_drive = 0: must be >= 1 agent"],
    );
    assert_err("[env.comm]\ncomm_dim = 0\n", &["env.comm.comm_dim = 0: must be >= 1"]);
    assert_err("[env]\ndt = 0.0\n", &["env.dt = 0: must be a finite number > 0"]);
    assert_err("[env]\nmax_steps = 0\n", &["env.max_steps = 0: must be >= 1"]);
    assert_err("[env.comm]\ncomm_radius = -1.0\n", &["env.comm.comm_radius = -1: must be a finite number >= 0"]);
}

#[test]
fn several_errors_are_reported_together() {
    let e = err("[env.sensing]\nn_rays = 0\n[env.comm]\ncomm_dim = 0\n");
    assert!(e.contains("env.sensing.n_rays = 0") && e.contains("env.comm.comm_dim = 0"), "{e}");
}

#[test]
fn alphas_must_be_non_empty_sorted_and_within_0_1() {
    assert_err("[env.safety]\nalphas = []\n", &["env.safety.alphas = []: must hold at least one scale"]);
    assert_err(
        "[env.safety]\nalphas = [0.5, 1.0]\n",
        &["env.safety.alphas = [0.5, 1.0]: must be sorted strictly decreasing"],
    );
    assert_err("[env.safety]\nalphas = [1.0, 1.0]\n", &["sorted strictly decreasing"]);
    assert_err("[env.safety]\nalphas = [1.5, 0.0]\n", &["env.safety.alphas", "every scale must lie in [0, 1]"]);
}

#[test]
fn unknown_enum_values_are_refused_naming_the_choices() {
    assert_err(
        "[env.safety]\nfilter = \"cbf\"\n",
        &["env.safety.filter", "unknown variant `cbf`", "paper", "braking", "off"],
    );
    assert_err("[env.reward]\nscheme = \"R5\"\n", &["env.reward.scheme", "unknown variant `R5`", "R4"]);
    assert_err("[env]\ndynamics = \"rk4\"\n", &["env.dynamics", "unknown variant"]);
    assert_err("[env.safety]\ninfeasible_fallback = \"stop\"\n", &["env.safety.infeasible_fallback", "brake", "zero"]);
}

#[test]
fn an_arena_too_small_for_the_gaps_fails_fast_with_a_clear_error() {
    let t = std::time::Instant::now();
    let e = err("[env]\narena_size = 4.0\n");
    assert!(e.contains("env.spawn") && e.contains("could not place 3 agents and 3 targets in a 4 m arena"), "{e}");
    assert!(e.contains("enlarge env.arena_size"), "{e}");
    // Bodies that do not fit at all are named directly.
    assert_err("[env]\narena_size = 0.8\n", &["env.agents.radius_holonomic = 0.5: must be < arena_size / 2 = 0.4"]);
    // Bounded work, not a search that loops forever (generous bound for a debug build).
    assert!(t.elapsed().as_secs_f64() < 30.0);
}

#[test]
fn malformed_toml_is_refused_with_its_location() {
    assert_err("[env\ndt = 0.1\n", &["test.toml", "not valid TOML", "line 1"]);
}

#[test]
fn learning_sections_are_validated_with_their_paths() {
    assert_err("[mappo]\ngamma = 1.5\n", &["mappo.gamma = 1.5: must lie in [0, 1]"]);
    assert_err("[mappo]\nlr = -1e-4\n", &["mappo.lr = -0.0001: must be a finite number > 0"]);
    assert_err(
        "[train]\nn_envs = 7\n",
        &["train.frames_per_batch = 12000: must be a positive multiple of train.n_envs = 7"],
    );
    assert_err("[mappo]\nminibatch_size = 7000\n", &["must be a multiple of mappo.minibatch_size = 7000"]);
    assert_err("[model]\nhead_hidden = []\n", &["model.head_hidden = []: must hold at least one width"]);
    assert_err("[model]\ncritic_output = \"pooled\"\n", &["model.critic_output", "per_agent", "shared"]);
    assert_err("[train]\nseeds = 3\n", &["unknown field `seeds`"]);
}

/// A run's config that does not name `train.precision` was written before the field
/// existed, when every product was f32: it reads as f32, not as today's default (bf16);
/// one that names it keeps it; a user's partial config takes the paper's default.
#[test]
fn a_run_config_from_before_train_precision_reads_as_f32() {
    use shared::config::Precision;
    let mut old = Config::paper().to_toml().unwrap();
    let line = old.lines().find(|l| l.trim_start().starts_with("precision")).unwrap().to_string();
    old = old.replace(&format!("{line}\n"), "");
    assert!(!old.contains("precision"), "{old}");
    assert_eq!(Config::from_run_toml_with(&old, "old run", &[]).unwrap().train.precision, Precision::F32);
    let new = Config::paper().to_toml().unwrap();
    assert_eq!(Config::from_run_toml_with(&new, "new run", &[]).unwrap().train.precision, Precision::Bf16);
    let sets = ["train.precision=\"bf16\"".to_string()];
    assert_eq!(Config::from_run_toml_with(&old, "old run", &sets).unwrap().train.precision, Precision::Bf16);
    assert_eq!(
        Config::from_toml_str("[train]\nn_envs = 60\nframes_per_batch = 1200\n", "partial").unwrap().train.precision,
        Precision::Bf16
    );
}

/// A bad field that a `--set` wrote is that flag's fault: the error names the flag, not
/// the file, also where the flag made an unknown table (`foo` of `foo.bar`).
#[test]
fn a_field_a_set_wrote_is_blamed_on_the_set() {
    let with = |set: &str| {
        Config::from_toml_str_with("[env.reward]\nscheme = \"R2\"\n", "file.toml", &[set.to_string()])
            .expect_err("refused")
            .to_string()
    };
    for set in ["foo.bar=3", "train=3", "train.seedz=1", "env.sensing.n_rayz=3"] {
        let e = with(set);
        assert!(e.contains(&format!("--set {set}")) && !e.contains("file.toml"), "{set}: {e}");
    }
    let file = Config::from_toml_str_with("[train]\nseedz = 1\n", "file.toml", &["train.seed=1".into()])
        .expect_err("refused")
        .to_string();
    assert!(file.contains("file.toml") && file.contains("seedz"), "{file}");
}
