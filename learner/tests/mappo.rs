//! MAPPO end to end in one process: the PPO invariants on real collected batches, and
//! learning on a small problem.

use actor::Collector;
use learner::algo::mappo::{Batch, Contribution, Mappo, ShardChain, ShardSum, SumRef};
use shared::config::{Config, Precision};
use shared::model::dense::PolicyRef;
use shared::rollout::Chunk;
use sim::scripted::RandomPolicy;
use sim::{StepOutput, VecEnv};
use std::path::Path;

/// A fresh learner of `cfg` and a batch its policy collected in 8 envs x 20 steps.
fn learner_and_batch(cfg: &Config) -> (Mappo, Batch) {
    let mut collector = Collector::new(cfg, 0..8, 20).unwrap();
    let mut mappo = Mappo::new(cfg).unwrap();
    let layout = collector.chunk_layout();
    let mut chunk = vec![0f32; layout.len()];
    collector.collect(mappo.policy(), &mut chunk).unwrap();
    let batch = mappo.prepare(&[Chunk { layout, data: &chunk, sampled_in: mappo.precision(), lag: 0 }]).unwrap();
    (mappo, batch)
}

fn small_paper(sets: &[&str]) -> Config {
    let mut all =
        vec!["train.n_envs=8".to_string(), "train.frames_per_batch=160".into(), "mappo.minibatch_size=40".into()];
    all.extend(sets.iter().map(|s| s.to_string()));
    Config::resolve(None, &all).unwrap()
}

#[test]
fn first_minibatch_of_an_iteration_has_ratio_one_and_no_clipping() {
    first_minibatch_is_on_policy(&small_paper(&["mappo.epochs=2", "train.precision=\"f32\""]));
}

/// Under bf16 products too: the collector's log π (blocked inference) and the update's
/// first pass (minibatch shapes) run the same bf16 products, and a row's result does not
/// depend on how many rows the product has, so the first ratio is 1 to f32 rounding.
#[test]
fn first_minibatch_under_bf16_has_ratio_one_and_no_clipping() {
    first_minibatch_is_on_policy(&small_paper(&["mappo.epochs=2", "train.precision=\"bf16\""]));
}

fn first_minibatch_is_on_policy(cfg: &Config) {
    let tol = 1e-5;
    let cfg = cfg.clone();
    let mut collector = Collector::new(&cfg, 0..8, 20).unwrap();
    let mut mappo = Mappo::new(&cfg).unwrap();
    let layout = collector.chunk_layout();
    let mut chunk = vec![0f32; layout.len()];
    for iteration in 0..2 {
        collector.collect(mappo.policy(), &mut chunk).unwrap();
        let batch = mappo.prepare(&[Chunk { layout, data: &chunk, sampled_in: mappo.precision(), lag: 0 }]).unwrap();
        let (mean, first) = mappo.update(&batch).unwrap();
        assert!((first.ratio_mean - 1.0).abs() < tol, "iteration {iteration}: first ratio {}", first.ratio_mean);
        assert_eq!(first.clip_fraction, 0.0, "iteration {iteration}");
        assert!(first.approx_kl.abs() < tol, "iteration {iteration}: first approx KL {}", first.approx_kl);
        // Later minibatches do move the policy.
        assert!(mean.ratio_mean != 1.0 || mean.approx_kl != 0.0);
    }
}

/// A worker on a host without oneDNN samples in f32 while the learner runs bf16: the
/// learner recomputes the log π of its chunk (made with the current weights), so the
/// first minibatch is on-policy again; a chunk made with older weights (async) keeps its
/// stored log π. Without oneDNN here both run f32 and nothing is recomputed.
#[test]
fn a_chunk_sampled_in_f32_gets_its_log_pi_recomputed_by_a_bf16_learner() {
    let cfg = small_paper(&["mappo.epochs=2", "train.precision=\"bf16\""]);
    let mut mappo = Mappo::new(&cfg).unwrap();
    let mut f32_cfg = cfg.clone();
    f32_cfg.train.precision = Precision::F32;
    let (_, f32_net) = shared::model::dense::build_policy(&f32_cfg).unwrap();
    let mut collector = Collector::new(&cfg, 0..8, 20).unwrap();
    let layout = collector.chunk_layout();
    let mut chunk = vec![0f32; layout.len()];
    collector.collect(PolicyRef { net: &f32_net, params: &mappo.actor.data }, &mut chunk).unwrap();
    let view = |sampled_in, lag| Chunk { layout, data: &chunk, sampled_in, lag };
    let frames = layout.n_steps * layout.n_envs;
    let as_sent = mappo.prepare(&[view(Precision::F32, 0)]).unwrap();
    let stored = mappo.prepare(&[view(mappo.precision(), 0)]).unwrap();
    let lagged = mappo.prepare(&[view(Precision::F32, 1)]).unwrap();
    assert_eq!(stored.logp_recomputed + stored.logp_foreign, 0);
    assert_eq!(lagged.logp_old, stored.logp_old, "a lagged chunk keeps the log π it came with");
    let max_change = as_sent.logp_old.iter().zip(&stored.logp_old).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    if mappo.precision() == Precision::Bf16 {
        assert_eq!((as_sent.logp_recomputed, as_sent.logp_foreign), (frames, 0));
        assert_eq!((lagged.logp_recomputed, lagged.logp_foreign), (0, frames));
        // bf16 rounding moves log π by far more than the first minibatch's bound.
        assert!(max_change > 1e-3, "recomputing changed log π by at most {max_change}");
    } else {
        eprintln!("no bf16 products on this machine: both sides run f32");
        assert_eq!(as_sent.logp_recomputed + lagged.logp_foreign, 0);
        assert_eq!(max_change, 0.0);
    }
    let (_, first) = mappo.update(&as_sent).unwrap();
    assert!((first.ratio_mean - 1.0).abs() < 1e-5, "first ratio {}", first.ratio_mean);
    assert_eq!(first.clip_fraction, 0.0);
    assert!(first.approx_kl.abs() < 1e-5, "first approx KL {}", first.approx_kl);
}

/// Without the entropy bonus the entropy estimate is a statistic only: a step that skips
/// it trains exactly as one that makes it and reports NaN; with the bonus every step makes
/// it (its gradient needs it); an update reports the mean of the epochs' estimates.
#[test]
fn the_entropy_estimate_is_skipped_only_where_it_changes_nothing() {
    let step = |sets: &[&str], estimate: bool| {
        let (mut mappo, batch) = learner_and_batch(&small_paper(sets));
        let idx: Vec<u32> = (0..40).collect();
        let s = mappo.minibatch_step(&batch, &idx, estimate).unwrap();
        (s, mappo.actor.data.clone(), mappo)
    };
    let (with, actor_with, _) = step(&["mappo.entropy_coef=0.0"], true);
    let (without, actor_without, mappo) = step(&["mappo.entropy_coef=0.0"], false);
    assert!(with.entropy.iter().all(|e| e.is_finite()), "{:?}", with.entropy);
    assert!(without.entropy.iter().all(|e| e.is_nan()), "{:?}", without.entropy);
    assert_eq!(actor_with, actor_without, "skipping the estimate changed the update");
    assert_eq!((with.policy_loss, with.grad_norm), (without.policy_loss, without.grad_norm));
    assert!(mappo.estimates_entropy(0) && !mappo.estimates_entropy(1));
    // With the bonus the estimate is made even when not asked for, and it moves the update.
    let (bonus, actor_bonus, mappo) = step(&["mappo.entropy_coef=0.1"], false);
    assert!(bonus.entropy.iter().all(|e| e.is_finite()), "{:?}", bonus.entropy);
    assert_ne!(actor_bonus, actor_with);
    assert!(mappo.estimates_entropy(1));
    // A whole update (2 epochs of 4 steps) reports a finite mean of its estimates.
    let cfg = small_paper(&["mappo.epochs=2", "mappo.entropy_coef=0.0"]);
    let (mut mappo, batch) = learner_and_batch(&cfg);
    let (mean, first) = mappo.update(&batch).unwrap();
    assert!(mean.entropy.iter().chain(&first.entropy).all(|e| e.is_finite()), "{mean:?} {first:?}");
}

#[test]
fn repeated_steps_on_a_fixed_batch_lower_both_losses() {
    let cfg = small_paper(&["mappo.lr=1e-3"]);
    let (mut mappo, batch) = learner_and_batch(&cfg);
    let idx: Vec<u32> = (0..batch.frames as u32).collect();
    let first = mappo.minibatch_step(&batch, &idx, true).unwrap();
    let mut last = first;
    for _ in 0..30 {
        last = mappo.minibatch_step(&batch, &idx, true).unwrap();
    }
    assert!(last.value_loss < 0.5 * first.value_loss, "value loss {} -> {}", first.value_loss, last.value_loss);
    assert!(last.policy_loss < first.policy_loss, "surrogate loss {} -> {}", first.policy_loss, last.policy_loss);
}

/// Mean episode return of the uniform random policy on `cfg`'s envs and seed.
fn random_return(cfg: &Config, episodes_per_env: usize) -> (f64, f64) {
    let mut envs = VecEnv::new(&cfg.env, cfg.train.n_envs, cfg.train.seed).unwrap();
    let mut out = StepOutput::new(envs.layout());
    let mut policy = RandomPolicy::for_vec_env(cfg.train.seed, &envs);
    let mut actions = vec![0.0; envs.layout().actions_len()];
    let (mut ret, mut targets, mut n) = (0.0, 0.0, 0.0);
    for _ in 0..episodes_per_env * cfg.env.max_steps as usize {
        policy.act(&mut actions);
        envs.step(&actions, out.buffers()).unwrap();
        for e in 0..cfg.train.n_envs {
            if out.done[e] == 1 {
                let ep = envs.last_episode(e);
                ret += ep.returns.iter().sum::<f64>() / ep.returns.len() as f64;
                targets += ep.targets_acquired as f64;
                n += 1.0;
            }
        }
    }
    (ret / n, targets / n)
}

#[test]
fn training_on_a_small_problem_clearly_beats_the_random_policy() {
    learns_the_small_problem(shared::config::Precision::F32);
}

/// The same bar with bf16 products (f32 where this machine has no bf16 path).
#[test]
fn training_under_bf16_clearly_beats_the_random_policy() {
    learns_the_small_problem(shared::config::Precision::Bf16);
}

fn learns_the_small_problem(precision: shared::config::Precision) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/tests/learn_single.toml");
    let mut cfg = Config::load(&path).unwrap();
    cfg.train.precision = precision;
    let (random_ret, random_targets) = random_return(&cfg, 5);
    let mut collector =
        Collector::new(&cfg, 0..cfg.train.n_envs as u64, cfg.train.frames_per_batch / cfg.train.n_envs).unwrap();
    let mut mappo = Mappo::new(&cfg).unwrap();
    let layout = collector.chunk_layout();
    let mut chunk = vec![0f32; layout.len()];
    let mut history = Vec::new();
    for _ in 0..cfg.train.iterations {
        let ep = collector.collect(mappo.policy(), &mut chunk).unwrap();
        history.push((ep.mean(ep.return_sum), ep.mean(ep.targets)));
        let batch = mappo.prepare(&[Chunk { layout, data: &chunk, sampled_in: mappo.precision(), lag: 0 }]).unwrap();
        mappo.update(&batch).unwrap();
    }
    let tail = &history[history.len() - 6..];
    let ret = tail.iter().map(|h| h.0).sum::<f64>() / tail.len() as f64;
    let targets = tail.iter().map(|h| h.1).sum::<f64>() / tail.len() as f64;
    eprintln!(
        "random policy: return {random_ret:.3}, targets {random_targets:.3}; trained (last 6 iterations): return {ret:.3}, targets {targets:.3}; history {history:?}"
    );
    assert!(ret > random_ret + 0.8, "trained return {ret:.3} vs random {random_ret:.3}");
    assert!(targets > 2.0 * random_targets.max(0.02), "targets {targets:.3} vs random {random_targets:.3}");
}

/// A policy whose diff-drive head turned NaN: the env replaces its actions by zero and
/// counts them, and the learner refuses the batch naming the iteration and agent type.
#[test]
fn a_nan_policy_is_counted_by_the_env_and_stops_the_learner_with_its_agent_type() {
    let cfg = small_paper(&["env.max_steps=20"]);
    let mut collector = Collector::new(&cfg, 0..8, 20).unwrap();
    let mut mappo = Mappo::new(&cfg).unwrap();
    let k = mappo.actor.names().iter().position(|n| n.starts_with("head_diff_drive")).unwrap();
    let range = mappo.actor.range_of(k);
    mappo.actor.data[range].fill(f32::NAN);
    let layout = collector.chunk_layout();
    let mut chunk = vec![0f32; layout.len()];
    let episodes = collector.collect(mappo.policy(), &mut chunk).unwrap();
    // max_steps = 20: every env finished one episode, each with 20 invalid actions of
    // its one diff-drive agent.
    assert_eq!(episodes.episodes, 8);
    assert_eq!(episodes.invalid_actions, 8.0 * 20.0);
    let batch = mappo.prepare(&[Chunk { layout, data: &chunk, sampled_in: mappo.precision(), lag: 0 }]).unwrap();
    let (n, n_h) = mappo.agent_counts();
    let e = learner::algo::divergence::check_batch(7, &batch, n, n_h).unwrap_err().to_string();
    assert!(e.contains("iteration 7") && e.contains("diff-drive agents") && e.contains("non-finite"), "{e}");
    // Parameters that went NaN are named, with the agent type.
    let e = learner::algo::divergence::check_parameters(7, "policy", &mappo.actor).unwrap_err().to_string();
    assert!(e.contains("head_diff_drive") && e.contains("agent type: diff-drive"), "{e}");
    let fresh = Mappo::new(&cfg).unwrap();
    assert!(learner::algo::divergence::check_parameters(1, "policy", &fresh.actor).is_ok());
}

/// The shards of a minibatch set the result, not the threads that compute them: a
/// learner of 4 shards updates to the same weights, bit for bit, on 1 thread and on 3
/// (the ground a learner group of several processes stands on: each takes some of the
/// same shards). Another shard count sums in another order, and differs.
#[test]
fn the_same_shards_on_any_number_of_threads_give_the_same_weights() {
    let update = |shards: usize, threads: usize| {
        let cfg = small_paper(&[&format!("train.learner_shards={shards}"), "mappo.epochs=2"]);
        let (mut mappo, batch) = learner_and_batch(&cfg);
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| mappo.update(&batch)).unwrap();
        (mappo.actor.data.clone(), mappo.critic.data.clone())
    };
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
    let (a1, c1) = update(4, 1);
    let (a3, c3) = update(4, 3);
    assert!(bits(&a1) == bits(&a3), "the actor's weights differ between 1 and 3 threads");
    assert!(bits(&c1) == bits(&c3), "the critic's weights differ between 1 and 3 threads");
    let (a2, _) = update(2, 1);
    assert!(bits(&a2) != bits(&a1), "2 shards sum in another order than 4: the weights must differ");
}

/// One rank of a learner group of two in this process, its neighbour reached through
/// channels: rank 0 computes the first half of the shards and sends its sum on, rank 1
/// folds the second half onto it and sends the total back.
struct TwoRanks {
    rank: usize,
    to_other: std::sync::mpsc::Sender<ShardSum>,
    from_other: std::sync::mpsc::Receiver<ShardSum>,
    total: ShardSum,
}

impl ShardChain for TwoRanks {
    fn shards(&self, n: usize) -> std::ops::Range<usize> {
        if self.rank == 0 { 0..n / 2 } else { n / 2..n }
    }

    fn chain(&mut self, mine: &Contribution<'_>) -> anyhow::Result<Option<SumRef<'_>>> {
        if self.rank == 0 {
            mine.fold_onto(None, &mut self.total);
            self.to_other.send(self.total.clone())?;
            self.total = self.from_other.recv()?;
        } else {
            let prefix = self.from_other.recv()?;
            mine.fold_onto(Some(prefix.view()), &mut self.total);
            self.to_other.send(self.total.clone())?;
        }
        Ok(Some(self.total.view()))
    }
}

/// A learner group's arithmetic: two replicas, each computing half of the 4 shards of
/// every minibatch and summing them in shard order through the chain, end an update with
/// the weights and Adam moments one learner of 4 shards ends with, bit for bit.
#[test]
fn two_ranks_of_a_learner_group_update_as_one_learner() {
    let cfg = small_paper(&["train.learner_shards=4", "mappo.epochs=2", "train.learner_threads=1"]);
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
    let (mut one, batch) = learner_and_batch(&cfg);
    let (stats_one, _) = one.update(&batch).unwrap();
    let (tx01, rx01) = std::sync::mpsc::channel();
    let (tx10, rx10) = std::sync::mpsc::channel();
    let ends = [(0, tx01, rx10), (1, tx10, rx01)];
    let ranks: Vec<_> = std::thread::scope(|s| {
        let handles: Vec<_> = ends
            .into_iter()
            .map(|(rank, to_other, from_other)| {
                let cfg = &cfg;
                s.spawn(move || {
                    let (mut m, batch) = learner_and_batch(cfg);
                    let (na, nc) = m.parameter_counts();
                    let mut chain = TwoRanks { rank, to_other, from_other, total: ShardSum::zeros(na, nc) };
                    let (stats, _) = m.update_in(&batch.rows(), &mut chain).unwrap();
                    (m, stats)
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for (rank, (m, stats)) in ranks.iter().enumerate() {
        assert!(bits(&m.actor.data) == bits(&one.actor.data), "rank {rank}: the actor's weights differ");
        assert!(bits(&m.critic.data) == bits(&one.critic.data), "rank {rank}: the critic's weights differ");
        assert!(m.actor_opt == one.actor_opt && m.critic_opt == one.critic_opt, "rank {rank}: Adam's moments differ");
        assert_eq!(stats.policy_loss.to_bits(), stats_one.policy_loss.to_bits(), "rank {rank}: the loss differs");
        assert_eq!(stats.value_loss.to_bits(), stats_one.value_loss.to_bits(), "rank {rank}: the value loss differs");
    }
}
