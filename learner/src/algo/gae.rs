//! Generalised advantage estimation (Schulman et al. 2016), per agent, over a batch laid
//! out `[t][env][agent]`, as LEARNING.md specifies: bootstrap from V of the next state
//! on truncation and at the batch end, never past a termination.

/// Shapes of a GAE batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GaeShape {
    /// Steps per env, T.
    pub steps: usize,
    /// Envs, E.
    pub envs: usize,
    /// Agents per env, N.
    pub agents: usize,
}

/// Inputs per (t, env, agent) unless noted.
pub struct GaeInputs<'a> {
    /// r_t.
    pub reward: &'a [f32],
    /// V(s_t).
    pub value: &'a [f32],
    /// V of the state after step t: V(s_{t+1}), or V(final state) where the episode was
    /// truncated at t, or V(s_T) at t = T - 1 (the bootstrap at the batch end).
    pub next_value: &'a [f32],
    /// 1 where every target was acquired at step t, `[t][env]`: no bootstrap.
    pub terminated: &'a [f32],
    /// 1 where the episode ended at step t (terminated or truncated), `[t][env]`: the
    /// advantage recursion stops there.
    pub done: &'a [f32],
}

/// Writes advantages A_t and returns A_t + V(s_t):
/// δ_t = r_t + γ (1 - term_t) V_next(t) - V(s_t); A_t = δ_t + γ λ (1 - done_t) A_{t+1}.
pub fn gae(shape: GaeShape, x: &GaeInputs<'_>, gamma: f64, lambda: f64, advantages: &mut [f32], returns: &mut [f32]) {
    let GaeShape { steps, envs, agents } = shape;
    let n = steps * envs * agents;
    assert!(
        [x.reward.len(), x.value.len(), x.next_value.len(), advantages.len(), returns.len()].iter().all(|&l| l == n)
            && x.terminated.len() == steps * envs
            && x.done.len() == steps * envs,
        "GAE buffers do not match the shape {shape:?}"
    );
    for e in 0..envs {
        for i in 0..agents {
            let mut a = 0.0f64;
            for t in (0..steps).rev() {
                let k = (t * envs + e) * agents + i;
                let te = t * envs + e;
                let bootstrap = (1.0 - x.terminated[te] as f64) * x.next_value[k] as f64;
                let delta = x.reward[k] as f64 + gamma * bootstrap - x.value[k] as f64;
                a = delta + gamma * lambda * (1.0 - x.done[te] as f64) * a;
                advantages[k] = a as f32;
                returns[k] = (a + x.value[k] as f64) as f32;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One env, one agent, T = 5 with a termination at t = 1 and a truncation at t = 3,
    /// computed by hand.
    #[test]
    fn matches_a_hand_computed_reference_with_terminations_and_truncations() {
        let (g, l) = (0.9f64, 0.5f64);
        let reward = [1.0f32, 2.0, 0.5, -1.0, 3.0];
        let value = [0.5f32, 1.0, 0.2, 0.3, 0.4];
        // next_value: V(s_1); t = 1 terminated (ignored); V(s_3); V(final) = 7 at the
        // truncation; V(s_5) = 2 bootstrap at the batch end.
        let next_value = [1.0f32, 99.0, 0.3, 7.0, 2.0];
        let terminated = [0.0f32, 1.0, 0.0, 0.0, 0.0];
        let done = [0.0f32, 1.0, 0.0, 1.0, 0.0];
        let mut adv = [0.0f32; 5];
        let mut ret = [0.0f32; 5];
        let shape = GaeShape { steps: 5, envs: 1, agents: 1 };
        gae(
            shape,
            &GaeInputs {
                reward: &reward,
                value: &value,
                next_value: &next_value,
                terminated: &terminated,
                done: &done,
            },
            g,
            l,
            &mut adv,
            &mut ret,
        );
        let d4 = 3.0 + g * 2.0 - 0.4; // bootstrap at the batch end
        let a4 = d4;
        let d3 = -1.0 + g * 7.0 - 0.3; // truncated: bootstrap from the final state, stop
        let a3 = d3;
        let d2 = 0.5 + g * 0.3 - 0.2;
        let a2 = d2 + g * l * a3;
        let d1 = 2.0 - 1.0; // terminated: no bootstrap
        let a1 = d1;
        let d0 = 1.0 + g * 1.0 - 0.5;
        let a0 = d0 + g * l * a1;
        let want = [a0, a1, a2, a3, a4];
        for t in 0..5 {
            assert!((adv[t] as f64 - want[t]).abs() < 1e-6, "t={t}: {} vs {}", adv[t], want[t]);
            assert!((ret[t] as f64 - (want[t] + value[t] as f64)).abs() < 1e-6);
        }
    }

    #[test]
    fn envs_and_agents_are_independent() {
        // Two envs x two agents: the same per-agent series at different positions gives
        // the same advantages as alone.
        let shape = GaeShape { steps: 3, envs: 2, agents: 2 };
        let n = 12;
        let reward: Vec<f32> = (0..n).map(|k| k as f32 * 0.1).collect();
        let value: Vec<f32> = (0..n).map(|k| 1.0 - k as f32 * 0.05).collect();
        let next_value: Vec<f32> = (0..n).map(|k| 0.5 + k as f32 * 0.01).collect();
        let terminated = vec![0.0f32, 1.0, 0.0, 0.0, 0.0, 0.0];
        let done = vec![0.0f32, 1.0, 0.0, 0.0, 1.0, 0.0];
        let (mut adv, mut ret) = (vec![0.0; n], vec![0.0; n]);
        let x =
            GaeInputs { reward: &reward, value: &value, next_value: &next_value, terminated: &terminated, done: &done };
        gae(shape, &x, 0.99, 0.9, &mut adv, &mut ret);
        for e in 0..2 {
            for i in 0..2 {
                let pick = |v: &[f32]| (0..3).map(|t| v[(t * 2 + e) * 2 + i]).collect::<Vec<_>>();
                let pick_env = |v: &[f32]| (0..3).map(|t| v[t * 2 + e]).collect::<Vec<_>>();
                let (mut a1, mut r1) = (vec![0.0; 3], vec![0.0; 3]);
                let (r, v, nv, te, d) =
                    (pick(&reward), pick(&value), pick(&next_value), pick_env(&terminated), pick_env(&done));
                let x1 = GaeInputs { reward: &r, value: &v, next_value: &nv, terminated: &te, done: &d };
                gae(GaeShape { steps: 3, envs: 1, agents: 1 }, &x1, 0.99, 0.9, &mut a1, &mut r1);
                assert_eq!(pick(&adv), a1);
            }
        }
    }
}
