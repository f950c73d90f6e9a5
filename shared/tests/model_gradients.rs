//! Finite-difference checks of the networks' gradients, in f64: the GATv2 layer (edge
//! features and masking included), the TanhNormal log-probability, and the whole policy
//! and critic.

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use shared::model::gatv2::GatV2;
use shared::model::tanh_normal::{log_prob, scale_from, softplus_bias};

const EPS: f64 = 1e-6;

/// Compares the autograd gradient of `loss` w.r.t. `var` with central differences at
/// up to `samples` entries.
fn check(name: &str, var: &Var, loss: &dyn Fn() -> Result<Tensor>, samples: usize) -> Result<()> {
    let grads = loss()?.backward()?;
    let g = grads.get(var).unwrap_or_else(|| panic!("{name}: no gradient")).flatten_all()?.to_vec1::<f64>()?;
    let base = var.as_tensor().flatten_all()?.to_vec1::<f64>()?;
    let shape = var.shape().clone();
    let n = base.len();
    let step = (n / samples).max(1);
    let mut worst = 0.0f64;
    for k in (0..n).step_by(step) {
        let mut v = base.clone();
        v[k] += EPS;
        var.set(&Tensor::from_vec(v.clone(), shape.clone(), &Device::Cpu)?)?;
        let up = loss()?.to_scalar::<f64>()?;
        v[k] -= 2.0 * EPS;
        var.set(&Tensor::from_vec(v, shape.clone(), &Device::Cpu)?)?;
        let down = loss()?.to_scalar::<f64>()?;
        var.set(&Tensor::from_vec(base.clone(), shape.clone(), &Device::Cpu)?)?;
        let fd = (up - down) / (2.0 * EPS);
        let err = (fd - g[k]).abs() / (1.0 + fd.abs().max(g[k].abs()));
        worst = worst.max(err);
        assert!(err < 1e-6, "{name}[{k}]: finite difference {fd} vs autograd {}", g[k]);
    }
    assert!(worst.is_finite());
    Ok(())
}

fn randn(shape: &[usize], seed: u64) -> Tensor {
    // A fixed pseudo-random fill (no dependence on candle's global RNG).
    let n: usize = shape.iter().product();
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let v: Vec<f64> = (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// Sets every variable of `vm` to fixed pseudo-random values (x `scale`): candle's
/// initialisation draws from an unseeded RNG, and a random draw now and then puts a
/// pre-activation within EPS of a kink (leaky ReLU, ELU), where central differences are
/// wrong.
fn fix_weights(vm: &VarMap, seed: u64, scale: f64) -> Result<()> {
    let data = vm.data().lock().unwrap();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for (k, name) in names.into_iter().enumerate() {
        let var = &data[name];
        var.set(&(randn(var.dims(), seed + k as u64) * scale)?)?;
    }
    Ok(())
}

#[test]
fn gatv2_gradients_match_finite_differences_with_edges_and_masking() -> Result<()> {
    let (b, n, f, e, h, k) = (2, 3, 4, 5, 3, 2);
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let layer = GatV2::new(f, e, h, k, 0.2, vb)?;
    fix_weights(&vm, 50, 0.5)?;
    let x = Var::from_tensor(&randn(&[b, n, f], 1))?;
    let edges = Var::from_tensor(&randn(&[b, n, n, e], 2))?;
    // Env 0: a chain 0 - 1 - 2; env 1: agent 2 isolated. Self-loops everywhere.
    let m: Vec<u8> = vec![1, 1, 0, 1, 1, 1, 0, 1, 1, 1, 1, 0, 1, 1, 0, 0, 0, 1];
    let mask = Tensor::from_vec(m, (b, n, n), &Device::Cpu)?;
    let weights = randn(&[b, n, h * k], 3);
    let loss = || (layer.forward(x.as_tensor(), edges.as_tensor(), &mask)?.elu(1.0)? * &weights)?.sum_all();
    check("x", &x, &loss, 24)?;
    check("edges", &edges, &loss, 40)?;
    for (name, var) in vm.data().lock().unwrap().iter() {
        check(name, var, &loss, 24)?;
    }
    // Masked edges carry no gradient: their features do not matter.
    let g = loss()?.backward()?;
    let ge4 = g.get(edges.as_tensor()).unwrap().flatten_all()?.to_vec1::<f64>()?;
    // Edge (i = 0, j = 2) of env 0 is masked.
    let idx = 2 * e;
    assert!(ge4[idx..idx + e].iter().all(|&v| v == 0.0), "a masked edge got gradient");
    Ok(())
}

#[test]
fn tanh_normal_log_prob_has_the_closed_form_value_and_gradients() -> Result<()> {
    let loc = Var::from_tensor(&randn(&[4, 3, 6], 4))?;
    let raw = Var::from_tensor(&randn(&[4, 3, 6], 5))?;
    let z = Var::from_tensor(&(randn(&[4, 3, 6], 6) * 3.0)?)?;
    let b = softplus_bias(1.0);
    assert!((b.exp().ln_1p() - 1.0).abs() < 1e-12, "softplus(b) = 1");
    let lp = || -> Result<Tensor> {
        let scale = scale_from(raw.as_tensor(), b, 1e-4)?;
        log_prob(loc.as_tensor(), &scale, z.as_tensor())?.sum_all()
    };
    // Value: the naive formula, fine at these moderate z.
    let (l, r, zz) = (
        loc.flatten_all()?.to_vec1::<f64>()?,
        raw.flatten_all()?.to_vec1::<f64>()?,
        z.flatten_all()?.to_vec1::<f64>()?,
    );
    let mut want = 0.0;
    for i in 0..l.len() {
        let s = (r[i] + b).exp().ln_1p().max(1e-4);
        let normal = -0.5 * ((zz[i] - l[i]) / s).powi(2) - s.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
        want += normal - (1.0 - zz[i].tanh().powi(2)).ln();
    }
    let got = lp()?.to_scalar::<f64>()?;
    assert!((got - want).abs() < 1e-9 * want.abs().max(1.0), "{got} vs {want}");
    check("loc", &loc, &lp, 30)?;
    check("raw_scale", &raw, &lp, 30)?;
    check("z", &z, &lp, 30)?;
    // Stable where tanh(z) rounds to ±1: finite, and the Jacobian term grows like 2|z|.
    let big = Tensor::new(&[[40.0f64, -40.0]], &Device::Cpu)?;
    let zero = big.zeros_like()?;
    let one = big.ones_like()?;
    let v = log_prob(&zero, &one, &big)?.to_vec1::<f64>()?;
    let per = -800.0 - 0.5 * (2.0 * std::f64::consts::PI).ln() + 2.0 * (40.0 - std::f64::consts::LN_2);
    assert!((v[0] - 2.0 * per).abs() < 1e-9, "{v:?} vs {}", 2.0 * per);
    Ok(())
}

#[test]
fn fused_elu_matches_candle_and_its_gradient_matches_finite_differences() -> Result<()> {
    let x = Var::from_tensor(&(randn(&[7, 11], 9) * 3.0)?)?;
    let ours = shared::model::elu::elu(x.as_tensor())?.flatten_all()?.to_vec1::<f64>()?;
    let theirs = x.as_tensor().elu(1.0)?.flatten_all()?.to_vec1::<f64>()?;
    for (a, b) in ours.iter().zip(&theirs) {
        assert!((a - b).abs() < 1e-12);
    }
    let w = randn(&[7, 11], 10);
    let loss = || (shared::model::elu::elu(x.as_tensor())? * &w)?.sum_all();
    check("elu input", &x, &loss, 77)
}

#[test]
fn critic_and_policy_gradients_match_finite_differences() -> Result<()> {
    use shared::config::Config;
    use shared::model::{Critic, Features, Policy};
    let mut cfg = Config::paper();
    cfg.model.gat_hidden = 8;
    cfg.model.head_hidden = vec![6];
    cfg.model.critic_phi_hidden = vec![5];
    cfg.model.critic_rho_hidden = vec![4];
    let f = Features::new(&cfg.env);
    let obs: Vec<f32> = (0..2 * 3 * f.obs_dim).map(|k| ((k * 31 % 17) as f32) / 17.0 - 0.4).collect();
    let pos = vec![0.0f32, 0.0, 2.0, 1.0, -1.0, 3.0, 1.0, 1.0, 4.0, 4.0, -3.0, 0.0];
    let vel = vec![0.1f32; 12];
    let adj = vec![0u8, 1, 1, 1, 0, 1, 1, 1, 0, 0, 1, 0, 1, 0, 0, 0, 0, 0];
    let g = f.build(2, &obs, &pos, &vel, &adj, &[0, 0, 1, 0, 0, 1], DType::F64, &Device::Cpu)?;
    let vm = VarMap::new();
    let policy = Policy::new(&cfg.model, &f, 2, 1, 18, VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu).pp("p"))?;
    let critic = Critic::new(&cfg.model, &f, VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu).pp("c"))?;
    fix_weights(&vm, 100, 0.5)?;
    let z = randn(&[2, 3, 18], 11);
    let loss = || -> Result<Tensor> {
        let (loc, scale) = policy.forward(&g)?;
        let lp = log_prob(&loc, &scale, &z)?.sum_all()?;
        let v = critic.forward(&g.critic_in)?.sqr()?.sum_all()?;
        lp + v
    };
    for (name, var) in vm.data().lock().unwrap().iter() {
        check(name, var, &loss, 12)?;
    }
    Ok(())
}
