//! Stops a training whose policy stopped being a number. The env replaces a non-finite
//! action by zero and counts it (`invalid_actions`), which keeps the simulation sound
//! but would let a diverged policy train on silently. The learner checks, every
//! iteration, the actions and log-probabilities it was sent (a policy whose `loc` or
//! `scale` is NaN or infinite writes them so) and its parameters after the update, and
//! fails with the iteration, the agent type and what broke.

use crate::algo::mappo::Batch;
use shared::model::dense::FlatParams;

/// The agent type a policy parameter belongs to, from its name (`head_holonomic.*`,
/// `head_diff_drive.*`, or the GATv2 both types share).
fn agent_type_of(name: &str) -> &'static str {
    if name.starts_with("head_holonomic") {
        "holonomic"
    } else if name.starts_with("head_diff_drive") {
        "diff-drive"
    } else {
        "holonomic and diff-drive (the shared GATv2)"
    }
}

/// The type of agent `agent` (holonomic ones come first).
fn type_of_agent(agent: usize, n_holonomic: usize) -> &'static str {
    if agent < n_holonomic { "holonomic" } else { "diff-drive" }
}

/// The name of the first parameter of `params` that holds a NaN or an infinity.
pub fn first_non_finite(params: &FlatParams) -> Option<&str> {
    (0..params.names().len())
        .find(|&k| params.data[params.range_of(k)].iter().any(|x| !x.is_finite()))
        .map(|k| params.names()[k].as_str())
}

/// Refuses a batch whose stored actions z or log-probabilities are not finite: the
/// policy that collected iteration `iteration` produced a non-finite loc or scale.
/// `z` is `[F, N, A]`, `logp_old` `[F, N]`.
pub fn check_batch(iteration: u64, batch: &Batch, n_agents: usize, n_holonomic: usize) -> anyhow::Result<()> {
    let act = batch.z.len().checked_div(batch.logp_old.len()).unwrap_or(0);
    let bad = batch
        .logp_old
        .iter()
        .enumerate()
        .find(|&(k, lp)| !lp.is_finite() || batch.z[k * act..(k + 1) * act].iter().any(|x| !x.is_finite()));
    if let Some((k, _)) = bad {
        let agent = k % n_agents.max(1);
        anyhow::bail!(
            "iteration {iteration}: the policy of the {} agents produced a non-finite action (its loc or scale is NaN \
             or infinite; agent {agent}, frame {}): training stops here. Its last good checkpoint is in the run's \
             checkpoints/; a lower mappo.lr or max_grad_norm may keep it finite",
            type_of_agent(agent, n_holonomic),
            k / n_agents.max(1)
        );
    }
    Ok(())
}

/// Refuses parameters that the update of `iteration` made non-finite.
pub fn check_parameters(iteration: u64, network: &str, params: &FlatParams) -> anyhow::Result<()> {
    if let Some(name) = first_non_finite(params) {
        let who = if network == "policy" { agent_type_of(name) } else { "the critic of both types" };
        anyhow::bail!(
            "iteration {iteration}: the MAPPO update made the {network}'s parameter {name} non-finite (agent type: \
             {who}): training stops here, before these weights reach a checkpoint or a worker. A lower mappo.lr or \
             max_grad_norm may keep it finite"
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parameter_names_map_to_agent_types() {
        assert_eq!(agent_type_of("head_holonomic.0.weight"), "holonomic");
        assert_eq!(agent_type_of("head_diff_drive.1.bias"), "diff-drive");
        assert!(agent_type_of("gat.w_l").contains("shared"));
        assert_eq!(type_of_agent(1, 2), "holonomic");
        assert_eq!(type_of_agent(2, 2), "diff-drive");
    }
}
