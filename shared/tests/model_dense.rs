//! The hand-differentiated networks (`model::dense`) against the candle networks, whose
//! gradients the finite-difference tests check: same outputs, same gradients of a
//! random linear loss, over graphs with and without edges, for several architectures.

mod common;

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::{coefficients, config, scenes};
use shared::config::Config;
use shared::model::dense::tanh_normal;
use shared::model::dense::{CriticWork, DenseCritic, DensePolicy, FlatParams, PolicyInput, PolicyWork};
use shared::model::features::GraphArrays;
use shared::model::{Critic, Features, Policy};

fn tensors(g: &GraphArrays, f: &Features, frames: usize) -> Result<shared::model::GraphBatch> {
    let (n, dev) = (f.n_agents, &Device::Cpu);
    Ok(shared::model::GraphBatch {
        nodes: Tensor::from_slice(&g.nodes, (frames, n, f.node_dim()), dev)?,
        edges: Tensor::from_slice(&g.edges, (frames, n, n, 5), dev)?,
        mask: Tensor::from_slice(&g.mask, (frames, n, n), dev)?,
        critic_in: Tensor::from_slice(&g.critic_in, (frames, n, f.critic_dim()), dev)?,
    })
}

/// max |a - b| / (1e-3 + max |b|): gradients are compared relative to their scale.
fn rel_err(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0f32, |m, x| m.max(x.abs()));
    a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / (1e-3 + scale)
}

/// The candle gradients of `vm`'s variables, flattened in `p`'s layout (0 where none).
fn candle_grads(vm: &VarMap, p: &FlatParams, grads: &candle_core::backprop::GradStore) -> Result<Vec<f32>> {
    let data = vm.data().lock().expect("varmap lock");
    let mut out = vec![0f32; p.len()];
    for (k, name) in p.names().iter().enumerate() {
        if let Some(g) = grads.get(&data[name]) {
            out[p.range_of(k)].copy_from_slice(&g.flatten_all()?.to_vec1::<f32>()?);
        }
    }
    Ok(out)
}

fn check_policy(cfg: &Config, frames: usize) -> Result<()> {
    let f = Features::new(&cfg.env);
    let lay = sim::Layout::new(&cfg.env, 1);
    let (n_h, n_d) = (cfg.env.agents.n_holonomic as usize, cfg.env.agents.n_diff_drive as usize);
    let vm = VarMap::new();
    let policy =
        Policy::new(&cfg.model, &f, n_h, n_d, lay.act_dim, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))?;
    let params = FlatParams::from_varmap(&vm)?;
    let dense = DensePolicy::new(&cfg.model, &f, n_h, n_d, lay.act_dim, &params)?;
    let g = scenes(cfg, &f, frames, 7);
    assert!(g.mask.iter().filter(|&&m| m == 0).count() > 0, "the scenes must hold non-edges");
    let (loc, scale) = policy.forward(&tensors(&g, &f, frames)?)?;
    let mut work = PolicyWork::default();
    let input = PolicyInput { frames, nodes: &g.nodes, edges: &g.edges, mask: &g.mask };
    dense.forward(&params.data, &input, &mut work);
    let (loc_c, scale_c) = (loc.flatten_all()?.to_vec1::<f32>()?, scale.flatten_all()?.to_vec1::<f32>()?);
    let len = loc_c.len();
    assert!(rel_err(&work.loc[..len], &loc_c) < 1e-5, "loc differs: {}", rel_err(&work.loc[..len], &loc_c));
    assert!(rel_err(&work.scale[..len], &scale_c) < 1e-5, "scale differs");

    let (c_loc, c_scale) = (coefficients(len, 1), coefficients(len, 2));
    let shape = loc.shape().clone();
    let loss = ((loc * Tensor::from_slice(&c_loc, &shape, &Device::Cpu)?)?.sum_all()?
        + (scale * Tensor::from_slice(&c_scale, &shape, &Device::Cpu)?)?.sum_all()?)?;
    let reference = candle_grads(&vm, &params, &loss.backward()?)?;
    let mut grads = vec![0f32; params.len()];
    dense.backward(&params.data, &input, &mut work, &c_loc, &c_scale, &mut grads);
    for (k, name) in params.names().iter().enumerate() {
        let r = params.range_of(k);
        let err = rel_err(&grads[r.clone()], &reference[r]);
        assert!(err < 1e-4, "policy gradient of {name} differs from candle's by {err}");
    }
    Ok(())
}

fn check_critic(cfg: &Config, frames: usize) -> Result<()> {
    let f = Features::new(&cfg.env);
    let vm = VarMap::new();
    let critic = Critic::new(&cfg.model, &f, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))?;
    let params = FlatParams::from_varmap(&vm)?;
    let dense = DenseCritic::new(&cfg.model, &f, &params)?;
    let g = scenes(cfg, &f, frames, 11);
    let values = critic.forward(&tensors(&g, &f, frames)?.critic_in)?;
    let mut work = CriticWork::default();
    dense.forward(&params.data, &g.critic_in, frames, &mut work);
    let v_c = values.flatten_all()?.to_vec1::<f32>()?;
    assert!(rel_err(&work.values[..v_c.len()], &v_c) < 1e-5, "values differ");
    let c = coefficients(v_c.len(), 3);
    let loss = (values * Tensor::from_slice(&c, (frames, f.n_agents), &Device::Cpu)?)?.sum_all()?;
    let reference = candle_grads(&vm, &params, &loss.backward()?)?;
    let mut grads = vec![0f32; params.len()];
    dense.backward(&params.data, &g.critic_in, frames, &mut work, &c, &mut grads);
    for (k, name) in params.names().iter().enumerate() {
        let r = params.range_of(k);
        let err = rel_err(&grads[r.clone()], &reference[r]);
        assert!(err < 1e-4, "critic gradient of {name} differs from candle's by {err}");
    }
    Ok(())
}

#[test]
fn dense_policy_matches_candle_on_the_paper_architecture() -> Result<()> {
    check_policy(&config(&[]), 64)
}

#[test]
fn dense_policy_matches_candle_with_two_heads_and_a_one_type_team() -> Result<()> {
    check_policy(&config(&["model.gat_heads=2", "model.gat_hidden=16", "model.head_hidden=[32]"]), 40)?;
    check_policy(&config(&["env.agents.n_diff_drive=0", "env.agents.n_holonomic=3", "model.gat_hidden=16"]), 40)
}

#[test]
fn dense_critic_matches_candle_per_agent_and_shared() -> Result<()> {
    check_critic(&config(&[]), 64)?;
    check_critic(&config(&["model.critic_output=\"shared\"", "model.critic_rho_hidden=[32, 16]"]), 40)
}

#[test]
fn dense_log_prob_and_its_gradients_match_candle() -> Result<()> {
    let a = 5;
    let (loc, raw, z, eps) = (coefficients(a, 4), coefficients(a, 5), coefficients(a, 6), coefficients(a, 7));
    let scale: Vec<f32> = raw.iter().map(|x| 0.2 + x.abs()).collect();
    let z: Vec<f32> = z.iter().map(|x| 3.0 * x).collect();
    let (lv, sv) =
        (candle_core::Var::from_slice(&loc, a, &Device::Cpu)?, candle_core::Var::from_slice(&scale, a, &Device::Cpu)?);
    let zt = Tensor::from_slice(&z, a, &Device::Cpu)?;
    let lp = shared::model::tanh_normal::log_prob(lv.as_tensor(), sv.as_tensor(), &zt)?;
    assert!((lp.to_scalar::<f32>()? - tanh_normal::log_prob(&loc, &scale, &z)).abs() < 1e-4);
    let g = lp.backward()?;
    let (mut dl, mut ds) = (vec![0f32; a], vec![0f32; a]);
    tanh_normal::log_prob_backward(&loc, &scale, &z, 1.0, &mut dl, &mut ds);
    assert!(rel_err(&dl, &g.get(&lv).expect("loc grad").to_vec1::<f32>()?) < 1e-5);
    assert!(rel_err(&ds, &g.get(&sv).expect("scale grad").to_vec1::<f32>()?) < 1e-5);
    // The reparameterised sample z = loc + scale ε, as the entropy estimate draws it.
    let fresh = (lv.as_tensor() + (sv.as_tensor() * Tensor::from_slice(&eps, a, &Device::Cpu)?)?)?;
    let lp = shared::model::tanh_normal::log_prob(lv.as_tensor(), sv.as_tensor(), &fresh)?;
    assert!((lp.to_scalar::<f32>()? - tanh_normal::log_prob_reparam(&loc, &scale, &eps)).abs() < 1e-4);
    let g = lp.backward()?;
    let (mut dl, mut ds) = (vec![0f32; a], vec![0f32; a]);
    tanh_normal::log_prob_reparam_backward(&loc, &scale, &eps, 1.0, &mut dl, &mut ds);
    assert!(rel_err(&dl, &g.get(&lv).expect("loc grad").to_vec1::<f32>()?) < 1e-4);
    assert!(rel_err(&ds, &g.get(&sv).expect("scale grad").to_vec1::<f32>()?) < 1e-4);
    Ok(())
}
