//! The dense networks with bf16 products (`train.precision = "bf16"`: bf16 operands, f32
//! accumulation through oneDNN) against the same networks in f32: outputs and every
//! parameter's gradient agree within bf16's rounding. Where this machine has no oneDNN
//! bf16 path, a bf16 network must give the f32 results exactly (the fallback).
//!
//! The tolerance, as |bf16 - f32| / |f32| over a whole output or gradient tensor: bf16
//! keeps 8 significant bits, so each operand is rounded by at most 2^-9 (0.2%) relative,
//! with errors of random sign; a chain of a few products then stays near 0.5% (measured
//! 0.04-0.9% for the outputs and most gradients). Outputs and gradients are held to 2%.
//! The gradients of the GATv2's target and edge maps (`gat.w_t`, `gat.w_e`) reach them
//! only through the attention softmax, dl_ij = α_ij (dα_ij - Σ_k α_ik dα_ik): differences
//! of nearly equal terms, which turn the operands' 0.2% into a few percent (measured
//! 2.5-6.4% with the seeded parameters here; up to 12.9% seen with candle's unseeded
//! ones); they are held to 10%. A wrong transpose, leading dimension or accumulate flag
//! gives errors of order 100%.

mod common;

use common::{coefficients, config, scenes};
use shared::config::Precision;
use shared::model::Features;
use shared::model::dense::kernels::effective_precision;
use shared::model::dense::{CriticWork, PolicyInput, PolicyWork, build_critic, build_policy};

/// |a - b| / |b| (Euclidean norms): how far the bf16 vector is from the f32 one, as a
/// share of its length.
fn rel_err(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let norm = |v: &mut dyn Iterator<Item = f64>| v.map(|x| x * x).sum::<f64>().sqrt();
    let diff = norm(&mut a.iter().zip(b).map(|(x, y)| (x - y) as f64));
    (diff / norm(&mut b.iter().map(|&y| y as f64)).max(1e-30)) as f32
}

/// Parameters drawn from a seeded stream, U(-1, 1) / sqrt(fan-in) per tensor (as torch
/// initialises a linear layer): candle's own initialisation is not seeded, and the
/// errors compared here depend on the parameters.
fn seeded(params: &mut shared::model::dense::FlatParams, seed: u64) {
    for k in 0..params.names().len() {
        let fan_in = params.shape_of(k).last().copied().unwrap_or(1).max(1) as f32;
        let r = params.range_of(k);
        let v = coefficients(r.len(), seed + k as u64);
        for (p, x) in params.data[r].iter_mut().zip(v) {
            *p = x / fan_in.sqrt();
        }
    }
}

/// Whether this machine runs bf16 products (else the bf16 networks must equal f32's).
fn bf16_here() -> bool {
    effective_precision(Precision::Bf16) == Precision::Bf16
}

/// Checks `bf16` against `f32` (named `what`) within `tol`; exactly equal without bf16.
fn agree(what: &str, bf16: &[f32], f32: &[f32], tol: f32) {
    let err = rel_err(bf16, f32);
    if std::env::var_os("SKEIN_PRINT_ERRORS").is_some() {
        eprintln!("{what}: {err:.2e}");
    }
    if bf16_here() {
        assert!(err < tol, "{what}: bf16 differs from f32 by {err} (tolerance {tol})");
    } else {
        assert_eq!(bf16, f32, "{what}: the f32 fallback must give the f32 results");
    }
}

fn check_policy(sets: &[&str], frames: usize) {
    let cfg = config(sets);
    let f = Features::new(&cfg.env);
    let (mut params, net) = build_policy(&cfg).unwrap();
    seeded(&mut params, 100);
    let net32 = net.clone().with_precision(Precision::F32);
    let net16 = net.with_precision(effective_precision(Precision::Bf16));
    let g = scenes(&cfg, &f, frames, 7);
    let input = PolicyInput { frames, nodes: &g.nodes, edges: &g.edges, mask: &g.mask };
    let (mut w32, mut w16) = (PolicyWork::default(), PolicyWork::default());
    net32.forward(&params.data, &input, &mut w32);
    net16.forward(&params.data, &input, &mut w16);
    let len = frames * f.n_agents * net32.act_dim();
    agree("loc", &w16.loc[..len], &w32.loc[..len], 2e-2);
    assert!(!bf16_here() || w16.loc[..len] != w32.loc[..len], "the bf16 path did not run");
    agree("scale", &w16.scale[..len], &w32.scale[..len], 2e-2);
    let (c_loc, c_scale) = (coefficients(len, 1), coefficients(len, 2));
    let (mut g32, mut g16) = (vec![0f32; params.len()], vec![0f32; params.len()]);
    net32.backward(&params.data, &input, &mut w32, &c_loc, &c_scale, &mut g32);
    net16.backward(&params.data, &input, &mut w16, &c_loc, &c_scale, &mut g16);
    for (k, name) in params.names().iter().enumerate() {
        let r = params.range_of(k);
        let through_softmax = name.starts_with("gat.w_t") || name.starts_with("gat.w_e");
        let tol = if through_softmax { 1e-1 } else { 2e-2 };
        agree(&format!("policy gradient of {name}"), &g16[r.clone()], &g32[r], tol);
    }
}

fn check_critic(sets: &[&str], frames: usize) {
    let cfg = config(sets);
    let f = Features::new(&cfg.env);
    let (mut params, net) = build_critic(&cfg).unwrap();
    seeded(&mut params, 200);
    let net32 = net.clone().with_precision(Precision::F32);
    let net16 = net.with_precision(effective_precision(Precision::Bf16));
    let g = scenes(&cfg, &f, frames, 11);
    let (mut w32, mut w16) = (CriticWork::default(), CriticWork::default());
    net32.forward(&params.data, &g.critic_in, frames, &mut w32);
    net16.forward(&params.data, &g.critic_in, frames, &mut w16);
    let n = frames * f.n_agents;
    agree("values", &w16.values[..n], &w32.values[..n], 2e-2);
    assert!(!bf16_here() || w16.values[..n] != w32.values[..n], "the bf16 path did not run");
    let c = coefficients(n, 3);
    let (mut g32, mut g16) = (vec![0f32; params.len()], vec![0f32; params.len()]);
    net32.backward(&params.data, &g.critic_in, frames, &mut w32, &c, &mut g32);
    net16.backward(&params.data, &g.critic_in, frames, &mut w16, &c, &mut g16);
    for (k, name) in params.names().iter().enumerate() {
        let r = params.range_of(k);
        agree(&format!("critic gradient of {name}"), &g16[r.clone()], &g32[r], 2e-2);
    }
}

#[test]
fn bf16_policy_outputs_and_gradients_agree_with_f32_on_the_paper_architecture() {
    check_policy(&[], 300);
}

#[test]
fn bf16_policy_agrees_with_f32_with_two_heads() {
    check_policy(&["model.gat_heads=2", "model.gat_hidden=32"], 200);
}

#[test]
fn bf16_critic_agrees_with_f32_per_agent_and_shared() {
    check_critic(&[], 300);
    check_critic(&["model.critic_output=\"shared\""], 200);
}
