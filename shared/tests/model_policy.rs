//! The policy and critic as the system uses them: decentralised execution over the r_c
//! graph, output shapes, parameter counts.

use candle_core::{DType, Device, Result};
use candle_nn::{VarBuilder, VarMap};
use shared::config::{Config, CriticOutput};
use shared::model::{Critic, Features, GraphBatch, Policy};

struct Scene {
    obs: Vec<f32>,
    pos: Vec<f32>,
    vel: Vec<f32>,
    types: Vec<u8>,
}

impl Scene {
    /// The paper team: agents 0, 1 holonomic, 2 diff drive, in a chain along x.
    fn chain(f: &Features) -> Self {
        let n = 3;
        let obs = (0..n * f.obs_dim).map(|k| ((k * 37 % 101) as f32 / 101.0) - 0.3).collect();
        Scene {
            obs,
            pos: vec![-4.0, 0.0, 0.0, 0.0, 4.0, 0.0],
            vel: vec![0.5, 0.0, -0.2, 0.1, 0.3, 0.0],
            types: vec![0, 0, 1],
        }
    }

    fn batch(&self, f: &Features, r_c: f32) -> Result<GraphBatch> {
        let n = 3;
        let mut adj = vec![0u8; n * n];
        for i in 0..n {
            for j in 0..n {
                let d = ((self.pos[2 * i] - self.pos[2 * j]).powi(2)
                    + (self.pos[2 * i + 1] - self.pos[2 * j + 1]).powi(2))
                .sqrt();
                adj[i * n + j] = (i != j && d <= r_c) as u8;
            }
        }
        f.build(1, &self.obs, &self.pos, &self.vel, &adj, &self.types, DType::F32, &Device::Cpu)
    }
}

fn policy(cfg: &Config) -> Result<(Policy, Features, VarMap)> {
    let f = Features::new(&cfg.env);
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let lay = sim::Layout::new(&cfg.env, 1);
    let p = Policy::new(&cfg.model, &f, 2, 1, lay.act_dim, vb)?;
    Ok((p, f, vm))
}

fn agent_dist(p: &Policy, g: &GraphBatch, i: usize) -> Result<Vec<f32>> {
    let (loc, scale) = p.forward(g)?;
    let l = loc.get(0)?.get(i)?.to_vec1::<f32>()?;
    let s = scale.get(0)?.get(i)?.to_vec1::<f32>()?;
    Ok(l.into_iter().chain(s).collect())
}

#[test]
fn an_agent_outside_r_c_does_not_change_my_action_distribution_a_neighbour_does() -> Result<()> {
    let cfg = Config::paper();
    let (p, f, _vm) = policy(&cfg)?;
    let r_c = cfg.env.comm.comm_radius as f32;
    let base = Scene::chain(&f);
    let g = base.batch(&f, r_c)?;
    let mine = agent_dist(&p, &g, 0)?;
    // Agent 2 is 8 m from agent 0 (outside r_c = 4.5) but 4 m from agent 1.
    let mut far = Scene::chain(&f);
    far.pos[4] = 4.3;
    far.pos[5] = 1.0;
    far.vel[4] = -0.9;
    for k in 0..f.obs_dim {
        far.obs[2 * f.obs_dim + k] = 0.77;
    }
    assert_eq!(agent_dist(&p, &far.batch(&f, r_c)?, 0)?, mine, "a non-neighbour moved and changed agent 0's policy");
    assert_ne!(agent_dist(&p, &far.batch(&f, r_c)?, 1)?, agent_dist(&p, &g, 1)?, "agent 1 does see agent 2");
    // The neighbour (agent 1) moving or observing something else changes it.
    let mut near = Scene::chain(&f);
    near.pos[2] = -1.0;
    assert_ne!(agent_dist(&p, &near.batch(&f, r_c)?, 0)?, mine);
    let mut near = Scene::chain(&f);
    near.obs[f.obs_dim] += 0.5;
    assert_ne!(agent_dist(&p, &near.batch(&f, r_c)?, 0)?, mine);
    Ok(())
}

#[test]
fn outputs_have_the_documented_shapes_and_scales_are_positive() -> Result<()> {
    let cfg = Config::paper();
    let (p, f, _vm) = policy(&cfg)?;
    let g = Scene::chain(&f).batch(&f, 4.5)?;
    let (loc, scale) = p.forward(&g)?;
    assert_eq!(loc.dims(), &[1, 3, 18]);
    assert!(scale.flatten_all()?.to_vec1::<f32>()?.iter().all(|&s| s >= 1e-4));
    for output in [CriticOutput::PerAgent, CriticOutput::Shared] {
        let mut c = cfg.clone();
        c.model.critic_output = output;
        let vm = VarMap::new();
        let critic = Critic::new(&c.model, &f, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))?;
        let v = critic.forward(&g.critic_in)?;
        assert_eq!(v.dims(), &[1, 3]);
        let v = v.to_vec2::<f32>()?;
        if output == CriticOutput::Shared {
            assert!(v[0].iter().all(|&x| x == v[0][0]), "the shared critic gives every agent V(s)");
        }
    }
    Ok(())
}

fn count(vm: &VarMap) -> usize {
    vm.all_vars().iter().map(|v| v.elem_count()).sum()
}

#[test]
fn parameter_counts_follow_the_architecture() -> Result<()> {
    let cfg = Config::paper();
    let (_p, f, vm) = policy(&cfg)?;
    let (nd, h) = (f.node_dim(), 128);
    assert_eq!(nd, 39, "LEARNING.md: 37 padded observation values + 2 one-hot");
    let gat = 2 * (nd * h + h) + 5 * h + h + h;
    let head = (h * 256 + 256) + (256 * 256 + 256) + (256 * 36 + 36);
    assert_eq!(count(&vm), gat + 2 * head);
    let cd = f.critic_dim();
    let body = (cd * 128 + 128) + (128 * 128 + 128) + (128 * 256 + 256) + (256 * 256 + 256);
    // The shared V(s) reads rho's output; one value per agent reads rho's and phi_i's.
    for (output, last) in [(CriticOutput::Shared, 256 + 1), (CriticOutput::PerAgent, 256 + 128 + 1)] {
        let mut model = cfg.model.clone();
        model.critic_output = output;
        let cvm = VarMap::new();
        let _c = Critic::new(&model, &f, VarBuilder::from_varmap(&cvm, DType::F32, &Device::Cpu))?;
        assert_eq!(count(&cvm), body + last, "{output:?}");
    }
    Ok(())
}
