//! Optimisers whose state can be saved and restored exactly (candle's own keep it
//! private, which would break `--resume`): RMSprop as in DQN, and Adam.

use candle_core::{backprop::GradStore, Result, Tensor, Var};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// Which optimiser, with its hyperparameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, clap::ValueEnum)]
pub enum OptimKind {
    /// RMSprop (α 0.95, ε 0.01 as the DQN paper's centred-free variant uses).
    Rmsprop,
    /// Adam (β 0.9, 0.999, ε 1.5e-4 as Dopamine uses for DQN).
    Adam,
}

impl OptimKind {
    /// ε of the Q network's optimisers: 0.01 for RMSprop, 1.5e-4 for Adam (DQN values;
    /// the model nets' Adam uses `--model-adam-eps` instead).
    pub fn default_eps(self) -> f64 {
        match self {
            OptimKind::Rmsprop => 0.01,
            OptimKind::Adam => 1.5e-4,
        }
    }
}

/// A named set of variables with their optimiser state.
pub struct Optim {
    kind: OptimKind,
    lr: f64,
    /// The denominator's ε (see [`OptimKind::default_eps`]).
    eps: f64,
    vars: Vec<(String, Var)>,
    /// Per variable: first and second moment (RMSprop uses only the second).
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: u64,
}

impl Optim {
    /// An optimiser over `vars` (name, var), skipping names for which `skip` is true.
    pub fn new(
        kind: OptimKind,
        lr: f64,
        vars: &HashMap<String, Var>,
        skip: impl Fn(&str) -> bool,
    ) -> Result<Self> {
        let mut vars: Vec<(String, Var)> = vars
            .iter()
            .filter(|(k, _)| !skip(k))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let zeros = |v: &Var| v.as_tensor().zeros_like();
        let m = vars.iter().map(|(_, v)| zeros(v)).collect::<Result<_>>()?;
        let v = vars.iter().map(|(_, v)| zeros(v)).collect::<Result<_>>()?;
        Ok(Optim {
            kind,
            lr,
            eps: kind.default_eps(),
            vars,
            m,
            v,
            step: 0,
        })
    }

    /// The same optimiser with another ε.
    pub fn with_eps(mut self, eps: f64) -> Self {
        self.eps = eps;
        self
    }

    /// Updates the variables from `grads`.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var) else { continue };
            if self.fused(i, var, g, t)? {
                continue;
            }
            match self.kind {
                OptimKind::Rmsprop => {
                    let (alpha, eps) = (0.95, self.eps);
                    let v = ((&self.v[i] * alpha)? + (g.sqr()? * (1.0 - alpha))?)?;
                    let upd = (g / (v.sqrt()? + eps)?)?;
                    var.set(&(var.as_tensor() - (upd * self.lr)?)?)?;
                    self.v[i] = v;
                }
                OptimKind::Adam => {
                    let (b1, b2, eps) = (0.9f64, 0.999f64, self.eps);
                    let m = ((&self.m[i] * b1)? + (g * (1.0 - b1))?)?;
                    let v = ((&self.v[i] * b2)? + (g.sqr()? * (1.0 - b2))?)?;
                    let mh = (&m / (1.0 - b1.powi(t)))?;
                    let vh = (&v / (1.0 - b2.powi(t)))?;
                    let upd = (mh / (vh.sqrt()? + eps)?)?;
                    var.set(&(var.as_tensor() - (upd * self.lr)?)?)?;
                    self.m[i] = m;
                    self.v[i] = v;
                }
            }
        }
        Ok(())
    }

    /// The same update as the tensor code in [`Optim::step`], as one in-place pass on the
    /// CPU (gats-kernels); `false` where it does not apply.
    fn fused(&self, i: usize, var: &Var, g: &Tensor, t: i32) -> Result<bool> {
        let (lr, eps) = (self.lr as f32, self.eps as f32);
        let (p, m, v) = (var.as_tensor(), &self.m[i], &self.v[i]);
        match self.kind {
            OptimKind::Rmsprop => {
                let alpha = 0.95f32;
                gats_kernels::update_in_place(p, m, v, g, |p, _m, v, g| {
                    *v = *v * alpha + g * g * (1.0 - alpha);
                    *p -= lr * (g / (v.sqrt() + eps));
                })
            }
            OptimKind::Adam => {
                let (b1, b2) = (0.9f32, 0.999f32);
                let (c1, c2) = (1.0 - 0.9f64.powi(t), 1.0 - 0.999f64.powi(t));
                // lr·m̂ / (√v̂ + ε) with the bias corrections folded into two constants: one
                // division and one square root per element.
                let (step, inv_sqrt_c2) = ((lr as f64 / c1) as f32, (1.0 / c2.sqrt()) as f32);
                gats_kernels::update_in_place(p, m, v, g, |p, m, v, g| {
                    *m = *m * b1 + g * (1.0 - b1);
                    *v = *v * b2 + g * g * (1.0 - b2);
                    *p -= step * *m / (v.sqrt() * inv_sqrt_c2 + eps);
                })
            }
        }
    }

    /// Backward pass of `loss`, then a step.
    pub fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        let grads = loss.backward()?;
        self.step(&grads)
    }

    /// The state as named tensors (for safetensors), and the step count.
    pub fn state(&self, prefix: &str) -> (HashMap<String, Tensor>, u64) {
        let mut out = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            // RMSprop keeps no first moment.
            if self.kind == OptimKind::Adam {
                out.insert(format!("{prefix}.m.{name}"), self.m[i].clone());
            }
            out.insert(format!("{prefix}.v.{name}"), self.v[i].clone());
        }
        (out, self.step)
    }

    /// Restores [`Optim::state`].
    pub fn load_state(
        &mut self,
        prefix: &str,
        tensors: &HashMap<String, Tensor>,
        step: u64,
    ) -> Result<()> {
        for (i, (name, _)) in self.vars.iter().enumerate() {
            let get = |k: String| {
                tensors
                    .get(&k)
                    .cloned()
                    .ok_or_else(|| candle_core::Error::Msg(format!("optimiser state lacks {k}")))
            };
            if self.kind == OptimKind::Adam {
                self.m[i] = get(format!("{prefix}.m.{name}"))?;
            }
            self.v[i] = get(format!("{prefix}.v.{name}"))?;
        }
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn both_optimisers_minimise_a_quadratic() -> Result<()> {
        for kind in [OptimKind::Rmsprop, OptimKind::Adam] {
            let x = Var::from_tensor(&Tensor::new(&[3f32, -2.0], &Device::Cpu)?)?;
            let vars: HashMap<String, Var> = [("x".to_string(), x.clone())].into();
            let mut opt = Optim::new(kind, 0.05, &vars, |_| false)?;
            for _ in 0..400 {
                let loss = x.as_tensor().sqr()?.sum_all()?;
                opt.backward_step(&loss)?;
            }
            let left = x.as_tensor().sqr()?.sum_all()?.to_scalar::<f32>()?;
            assert!(left < 0.05, "{kind:?} left {left}");
            let (state, step) = opt.state("o");
            assert_eq!(step, 400);
            assert_eq!(state["o.v.x"].dtype(), DType::F32);
        }
        Ok(())
    }

    /// The fused in-place update (gats-kernels) and the tensor-op update take the same
    /// steps. (The only test in this binary that switches the kernels off.)
    #[test]
    fn fused_update_matches_the_tensor_ops() -> Result<()> {
        for kind in [OptimKind::Rmsprop, OptimKind::Adam] {
            let run = |fast: bool| -> Result<Vec<f32>> {
                let x = Var::from_tensor(&Tensor::new(&[3f32, -2.0, 0.5, 7.0], &Device::Cpu)?)?;
                let vars: HashMap<String, Var> = [("x".to_string(), x.clone())].into();
                let mut opt = Optim::new(kind, 0.05, &vars, |_| false)?;
                gats_kernels::set_enabled(fast);
                for _ in 0..50 {
                    let loss = (x.as_tensor().sqr()?.sum_all()? + x.as_tensor().sum_all()?)?;
                    opt.backward_step(&loss)?;
                }
                gats_kernels::set_enabled(true);
                x.as_tensor().to_vec1()
            };
            let (a, b) = (run(true)?, run(false)?);
            for (x, y) in a.iter().zip(&b) {
                assert!(
                    (x - y).abs() <= 1e-4 * y.abs().max(1.0),
                    "{kind:?}: {a:?} vs {b:?}"
                );
            }
        }
        Ok(())
    }
}
