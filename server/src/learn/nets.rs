//! The set of networks of one GATS agent, each in its own var map, and the update
//! steps that train them. The served nets (Q, Q′, GDM, RP) are a [`Nets`] the agent
//! holds (and derefs to); the target net and the critic are the trainer's alone.

use super::config::{Config, QPrimeTarget};
use super::optim::Optim;
use super::replay::Replay;
use crate::nets::bundle::{next_stacks, NetVars, Nets};
use crate::nets::critic::Critic;
use crate::nets::q::QNet;
use crate::nets::rp::reward_class;
use crate::nets::sn::SN_SUFFIX;
use crate::nets::{draw_noise, one_hot, seeded_init, signed_frames, to_u8_frames, unit_frames};
pub use crate::nets::{Leaf, FRAMES, PIX, SIDE};
use candle_core::{DType, Device, Result, Tensor, D};
use candle_nn::{VarBuilder, VarMap};
use rand::Rng;
use rand_pcg::Pcg64;

/// Names of the var maps, also their checkpoint file stems.
pub const NET_NAMES: [&str; 6] = ["q", "q_target", "q_prime", "gdm", "critic", "rp"];

/// One optimiser per trained net (the target net is copied, never trained).
pub struct Optimisers {
    /// Q's (the configured kind and lr).
    pub q: Optim,
    /// Q′'s (Adam at the model lr, as below).
    pub q_prime: Optim,
    /// The generator's.
    pub gdm: Optim,
    /// The critic's.
    pub critic: Optim,
    /// The reward predictor's.
    pub rp: Optim,
}

impl Optimisers {
    /// In checkpoint order (their state is saved as `o0`..`o4` in this order).
    pub fn in_order(&self) -> [&Optim; 5] {
        [&self.q, &self.q_prime, &self.gdm, &self.critic, &self.rp]
    }

    /// In checkpoint order, to load into.
    pub fn in_order_mut(&mut self) -> [&mut Optim; 5] {
        [
            &mut self.q,
            &mut self.q_prime,
            &mut self.gdm,
            &mut self.critic,
            &mut self.rp,
        ]
    }
}

/// All networks of an agent.
pub struct Agent {
    /// The served nets: Q, Q′ (trained on generated frames), the GDM, the RP.
    pub nets: Nets,
    /// Var maps by [`NET_NAMES`] order (the served nets' maps are shared with `nets`).
    pub vars: Vec<VarMap>,
    /// Target Q.
    pub q_target: QNet,
    /// The critic.
    pub critic: Critic,
    /// The GDM that teaches this one (`--gdm-teacher`), frozen; set by the model stage.
    pub teacher: Option<crate::nets::gdm::Gdm>,
    /// The moving average of the GDM's weights (`--gdm-ema`), by the GDM's names; empty
    /// until the first generator step with it on (so that it starts from the weights the
    /// training starts from, a warm start's too).
    pub gdm_ema: VarMap,
}

impl std::ops::Deref for Agent {
    type Target = Nets;

    fn deref(&self) -> &Nets {
        &self.nets
    }
}

/// Losses and figures of one model update.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ModelStats {
    /// Mean L1 of the generator over the rollout, in [-1, 1] pixel units.
    pub l1: f32,
    /// Mean L2 likewise.
    pub l2: f32,
    /// Critic's Wasserstein estimate E[D(real)] − E[D(fake)].
    pub w: f32,
    /// RP reward-class accuracy on its minibatch.
    pub rp_acc: f32,
    /// Q′ loss: Huber TD, or the squared error to Q when distilled.
    pub qp_loss: f32,
    /// Mean L1 of the long self-fed chains' step (NaN without chains).
    pub chain_l1: f32,
    /// With `--gdm-best-of K > 1`, the chosen planes' pixel loss over the first draw's,
    /// the mean over the rollout's steps: 1 where the GDM's frames do not depend on its
    /// noise, lower the more it draws different frames from different planes (NaN at
    /// K = 1).
    pub best_of: f32,
}

/// A pool of long self-fed GDM rollouts (see `--chain-batch`): each chain holds a stack
/// the GDM made itself (u8-rounded, as a served dream holds it) and the replay time of
/// the real transition it predicts next. Saved in checkpoints, so a run resumes exactly.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Chains {
    /// Per chain: the time of its stack's newest frame (the next transition's start).
    at: Vec<u64>,
    /// Per chain: steps it has lived, and the steps it lives.
    age: Vec<u32>,
    life: Vec<u32>,
    /// The chains' stacks, `FRAMES·PIX` bytes each.
    #[serde(with = "serde_bytes")]
    stacks: Vec<u8>,
}

impl Chains {
    /// Chains alive.
    pub fn len(&self) -> usize {
        self.at.len()
    }

    /// No chain yet.
    pub fn is_empty(&self) -> bool {
        self.at.is_empty()
    }

    /// The pool as bytes (MessagePack), for a checkpoint.
    pub fn to_bytes(&self) -> Vec<u8> {
        rmp_serde::to_vec(self).expect("chains serialise")
    }

    /// A pool saved by [`Chains::to_bytes`].
    pub fn from_bytes(bytes: &[u8]) -> std::result::Result<Chains, String> {
        let c: Chains = rmp_serde::from_slice(bytes).map_err(|e| format!("chains: {e}"))?;
        let n = c.at.len();
        if c.age.len() != n || c.life.len() != n || c.stacks.len() != n * FRAMES * PIX {
            return Err("chains: inconsistent lengths".into());
        }
        Ok(c)
    }

    /// Fills the pool to `n` chains and restarts every chain that has lived its life or
    /// whose next transition is no longer stored (an episode's end, or the replay
    /// overwrote it) from a real stack. A chain lives `len` steps; the first `n` live
    /// 1..=len steps each, so that ages spread evenly over 0..len. `false` when the replay
    /// has no sequence of `len` transitions.
    fn refill(&mut self, replay: &Replay, n: usize, len: usize, rng: &mut Pcg64) -> bool {
        let pix = FRAMES * PIX;
        let fresh = |rng: &mut Pcg64| replay.sample(rng, 1, len, 0.0).map(|t| t[0]);
        for i in 0..self.at.len() {
            let alive = self.age[i] < self.life[i] && replay.valid_sequence(self.at[i], 1);
            if alive {
                continue;
            }
            let Some(t) = fresh(rng) else { return false };
            let mut stack = Vec::with_capacity(pix);
            replay.write_stack(t, &mut stack);
            self.stacks[i * pix..(i + 1) * pix].copy_from_slice(&stack);
            (self.at[i], self.age[i], self.life[i]) = (t, 0, len as u32);
        }
        while self.at.len() < n {
            let Some(t) = fresh(rng) else { return false };
            replay.write_stack(t, &mut self.stacks);
            self.at.push(t);
            self.age.push(0);
            self.life.push(rng.gen_range(1..=len as u32));
        }
        true
    }
}

fn stacks(replay: &Replay, ts: &[u64], offset: u64) -> Vec<u8> {
    let mut out = Vec::with_capacity(ts.len() * FRAMES * PIX);
    for &t in ts {
        let ok = replay.write_stack(t + offset, &mut out);
        debug_assert!(ok, "sampled sequences have complete stacks");
    }
    out
}

/// What the critic judges of one batch of GDM rollouts: the real stacks they started
/// from, the real and the generated frame of the judged step, and the one-hot actions of
/// every step up to it, concatenated.
struct Judged {
    first: Tensor,
    real: Tensor,
    fake: Tensor,
    act: Tensor,
    /// Each step's [`ModelStats::best_of`] ratio (empty at K = 1).
    best_of: Vec<f32>,
}

/// What a model update draws from: the replay, and the times of its serves and of the
/// ball's exits around which `cfg.gdm_serve_fraction` and `cfg.gdm_exit_fraction` of the
/// GDM's rollouts are drawn (none: uniform draws).
#[derive(Debug, Clone, Copy)]
pub struct ModelData<'a> {
    /// The transitions.
    pub replay: &'a Replay,
    /// Times of the serves among them.
    pub serves: &'a [u64],
    /// Times of the ball's exits (it leaves the playfield for a point).
    pub exits: &'a [u64],
}

impl<'a> From<&'a Replay> for ModelData<'a> {
    fn from(replay: &'a Replay) -> Self {
        ModelData {
            replay,
            serves: &[],
            exits: &[],
        }
    }
}

/// Mean binary cross-entropy of `logits` against `targets` in {0, 1}, in the stable form
/// `max(x, 0) − x·t + ln(1 + e^−|x|)`. candle-nn's `binary_cross_entropy_with_logit` takes
/// the log of the sigmoid, which is exactly 1 in f32 from a logit of about 17: its
/// `(1 − t)·ln(1 − p)` is then 0 · −∞ = NaN, and a confident termination head turned the
/// whole RP NaN within a few updates (model stage 11, `models/pong/README.md` step 22).
fn bce_with_logits(logits: &Tensor, targets: &Tensor) -> Result<Tensor> {
    let softplus = (logits.abs()?.neg()?.exp()? + 1.0)?.log()?;
    ((logits.relu()? - (logits * targets)?)? + softplus)?.mean_all()
}

/// The actions taken at `t + offset` for each `t` of `ts` (0 where none is stored).
fn actions_at(replay: &Replay, ts: &[u64], offset: u64) -> Vec<usize> {
    ts.iter()
        .map(|&t| replay.taken(t + offset).map_or(0, |x| x.action as usize))
        .collect()
}

fn frames_at(replay: &Replay, ts: &[u64], offset: u64) -> Vec<u8> {
    ts.iter()
        .flat_map(|&t| replay.frame(t + offset).iter().copied())
        .collect()
}

/// Per-pixel loss weights `1 + extra · [|real − prev| > 1/255]` for frames in [-1, 1]
/// (one pixel level is 2/255 there), `prev` the real frame before (the pixels the true
/// next frame changes) or, with `--motion-against-fed`, the newest frame the GDM was
/// given.
fn motion_weights(real: &Tensor, prev: &Tensor, extra: f32) -> Result<Tensor> {
    let changed = (real - prev)?
        .abs()?
        .gt(1.0 / 255.0)?
        .to_dtype(DType::F32)?;
    (changed * extra as f64)? + 1.0
}

/// The GDM's L1 and L2 of `pred` against `real` (frames in [-1, 1]), each pixel weighted
/// by [`motion_weights`] against `prev` when `motion_weight > 0`.
fn pixel_losses(
    pred: &Tensor,
    real: &Tensor,
    prev: &Tensor,
    motion_weight: f32,
) -> Result<(Tensor, Tensor)> {
    let diff = (pred - real)?;
    if motion_weight > 0.0 {
        let w = motion_weights(real, prev, motion_weight)?;
        let mean_w = w.mean_all()?;
        Ok((
            (&w * diff.abs()?)?.mean_all()?.div(&mean_w)?,
            (&w * diff.sqr()?)?.mean_all()?.div(&mean_w)?,
        ))
    } else {
        Ok((diff.abs()?.mean_all()?, diff.sqr()?.mean_all()?))
    }
}

/// Each sample's pixel losses of `pred` against `real` as `--gdm-best-of` ranks them:
/// λ1·|d| + λ2·d² at every pixel, weighted by `w`, summed over the sample's pixels.
fn sample_scores(
    pred: &Tensor,
    real: &Tensor,
    w: Option<&Tensor>,
    cfg: &Config,
) -> Result<Vec<f32>> {
    let d = (pred - real)?;
    let mut per = ((d.abs()? * cfg.lambda_l1 as f64)? + (d.sqr()? * cfg.lambda_l2 as f64)?)?;
    if let Some(w) = w {
        per = (w * per)?;
    }
    per.flatten_from(1)?.sum(1)?.to_vec1()
}

fn huber(x: &Tensor, delta: f32) -> Result<Tensor> {
    let a = x.abs()?;
    let quad = (x.sqr()? * 0.5)?;
    let lin = ((&a - 0.5 * delta as f64)? * delta as f64)?;
    a.le(delta)?.where_cond(&quad, &lin)?.mean_all()
}

impl Agent {
    /// Fresh nets, initialised from `seed`.
    pub fn new(cfg: &Config, num_actions: usize, dev: &Device, rng: &mut Pcg64) -> Result<Agent> {
        let served = NetVars::default();
        let (q_target_vars, critic_vars) = (VarMap::new(), VarMap::new());
        // Every var map by its checkpoint name, in NET_NAMES order (the init order).
        let vars: Vec<VarMap> = NET_NAMES
            .iter()
            .map(|name| match *name {
                "q_target" => q_target_vars.clone(),
                "critic" => critic_vars.clone(),
                served_name => served
                    .named()
                    .into_iter()
                    .find(|(n, _)| *n == served_name)
                    .map(|(_, v)| v.clone())
                    .expect("NET_NAMES are the served nets, q_target and critic"),
            })
            .collect();
        let vb = |v: &VarMap| VarBuilder::from_varmap(v, DType::F32, dev);
        let q_target = QNet::new(FRAMES, num_actions, vb(&q_target_vars))?;
        let critic_actions = num_actions * cfg.critic_steps();
        let critic = Critic::new(cfg.ngf, FRAMES, critic_actions, vb(&critic_vars))?;
        let nets = Nets::new(&cfg.net_config(), num_actions, dev, served.clone())?;
        for v in &vars {
            seeded_init(v, rng)?;
        }
        if cfg.gdm_residual {
            // A residual GDM starts as "the next frame is the last one".
            let data = served
                .gdm
                .data()
                .lock()
                .map_err(|_| candle_core::Error::Msg("poisoned".into()))?;
            for name in ["d0.weight", "d0.bias"] {
                if let Some(v) = data.get(name) {
                    v.set(&v.as_tensor().zeros_like()?)?;
                }
            }
        }
        let agent = Agent {
            nets,
            vars,
            q_target,
            critic,
            teacher: None,
            gdm_ema: VarMap::new(),
        };
        agent.sync_target()?;
        Ok(agent)
    }

    /// The var map of a net by name.
    pub fn var_map(&self, name: &str) -> Option<&VarMap> {
        NET_NAMES
            .iter()
            .position(|n| *n == name)
            .map(|i| &self.vars[i])
    }

    /// Copies Q into the target net.
    pub fn sync_target(&self) -> Result<()> {
        self.copy_net("q", "q_target")
    }

    /// Copies the weights of net `from` into net `to` (two nets of one architecture).
    pub fn copy_net(&self, from: &str, to: &str) -> Result<()> {
        let (Some(from), Some(to)) = (self.var_map(from), self.var_map(to)) else {
            return Err(candle_core::Error::Msg(format!("no nets {from} and {to}")));
        };
        let src = from
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("poisoned".into()))?;
        let dst = to
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("poisoned".into()))?;
        for (k, v) in src.iter() {
            if let Some(t) = dst.get(k) {
                t.set(v.as_tensor())?;
            }
        }
        Ok(())
    }

    /// The GDM's moving average: with `Some(decay)`, one step of it,
    /// `ema ← decay · ema + (1 − decay) · gdm`; with `None`, the GDM's weights copied into
    /// an average that is still empty (before the first step, so that the average starts
    /// from the weights the training starts from).
    pub fn average_gdm(&self, decay: Option<f64>) -> Result<()> {
        let poisoned = || candle_core::Error::Msg("poisoned".into());
        let gdm = self.nets.vars().gdm.data().lock().map_err(|_| poisoned())?;
        let mut ema = self.gdm_ema.data().lock().map_err(|_| poisoned())?;
        for (k, v) in gdm.iter() {
            let w = v.as_tensor();
            match (ema.get(k), decay) {
                (Some(e), Some(d)) => e.set(&((e.as_tensor() * d)? + (w * (1.0 - d))?)?)?,
                (Some(_), None) => {}
                (None, _) => {
                    ema.insert(k.clone(), candle_core::Var::from_tensor(&w.copy()?)?);
                }
            }
        }
        Ok(())
    }

    /// Optimisers: Q with the configured kind and lr; the model nets with Adam at the model lr.
    pub fn optimisers(&self, cfg: &Config) -> Result<Optimisers> {
        let make = |vars: &VarMap, kind, lr| {
            let data = vars
                .data()
                .lock()
                .map_err(|_| candle_core::Error::Msg("poisoned".into()))?;
            Optim::new(kind, lr, &data, |k| k.ends_with(SN_SUFFIX))
        };
        use super::optim::OptimKind::Adam;
        let model_at = |vars: &VarMap, lr| {
            Ok::<_, candle_core::Error>(make(vars, Adam, lr)?.with_eps(cfg.model_adam_eps))
        };
        let model = |vars: &VarMap| model_at(vars, cfg.model_lr);
        let v = self.nets.vars();
        let critic = self.var_map("critic").expect("the agent has a critic");
        Ok(Optimisers {
            q: make(&v.q, cfg.optimizer, cfg.lr)?,
            q_prime: model(&v.q_prime)?,
            gdm: model(&v.gdm)?,
            critic: model_at(critic, cfg.critic_lr.unwrap_or(cfg.model_lr))?,
            rp: model(&v.rp)?,
        })
    }

    /// One Double-DQN update; returns the loss.
    pub fn q_update(
        &self,
        opt: &mut Optim,
        replay: &Replay,
        cfg: &Config,
        rng: &mut Pcg64,
    ) -> Result<Option<f32>> {
        let Some(ts) = replay.sample(rng, cfg.batch_size, 1, 0.0) else {
            return Ok(None);
        };
        let loss = self.td_loss(&self.q, &stacks(replay, &ts, 0), replay, &ts, cfg)?;
        opt.backward_step(&loss)?;
        Ok(Some(loss.to_scalar::<f32>()?))
    }

    /// Huber TD loss of `net` on states `s` for the transitions at `ts`, toward the
    /// Double-DQN target with `--n-step` returns:
    /// Σ_{i<m} γ^i r_{t+i} + γ^m (1 − d) Q_target(s_{t+m}, argmax_a Q(s_{t+m}, a)),
    /// m = n or fewer where the episode or the buffer ends first (n = 1: r + γ (1 − d) …).
    fn td_loss(
        &self,
        net: &QNet,
        s: &[u8],
        replay: &Replay,
        ts: &[u64],
        cfg: &Config,
    ) -> Result<Tensor> {
        let n = ts.len();
        let taken: Vec<_> = ts
            .iter()
            .map(|&t| replay.taken(t).expect("sampled transitions exist"))
            .collect();
        let parts: Vec<_> = ts
            .iter()
            .map(|&t| replay.n_step_return(t, cfg.n_step, cfg.gamma))
            .collect();
        let mut next = Vec::with_capacity(n * FRAMES * PIX);
        for (&t, &(_, m, _)) in ts.iter().zip(&parts) {
            let ok = replay.write_stack(t + m, &mut next);
            debug_assert!(ok, "bootstrap states of sampled transitions are complete");
        }
        let s_next = unit_frames(&next, n, FRAMES, SIDE, &self.dev)?;
        let a_star = self.q.forward(&s_next)?.argmax(D::Minus1)?;
        let q_next = self
            .q_target
            .forward(&s_next)?
            .gather(&a_star.unsqueeze(1)?, 1)?
            .squeeze(1)?;
        let (r, bootstrap): (Vec<f32>, Vec<f32>) = parts
            .iter()
            .map(|&(sum, m, done)| {
                let keep = if done { 0.0 } else { 1.0 };
                (sum, keep * cfg.gamma.powi(m as i32))
            })
            .unzip();
        let r = Tensor::from_vec(r, n, &self.dev)?;
        let bootstrap = Tensor::from_vec(bootstrap, n, &self.dev)?;
        let y = (r + (q_next * bootstrap)?)?.detach();
        let a = Tensor::from_vec(
            taken.iter().map(|t| t.action as u32).collect::<Vec<_>>(),
            (n, 1),
            &self.dev,
        )?;
        let q = net
            .forward(&unit_frames(s, n, FRAMES, SIDE, &self.dev)?)?
            .gather(&a, 1)?
            .squeeze(1)?;
        huber(&(q - y)?, cfg.huber_delta)
    }

    /// One update of GDM (multi-step, scheduled sampling, and the long `chains` when
    /// `cfg.chain_batch > 0`), critic, RP and Q′ on `data`.
    pub fn model_update(
        &self,
        opts: &mut Optimisers,
        chains: &mut Chains,
        data: ModelData<'_>,
        cfg: &Config,
        updates: u64,
        rng: &mut Pcg64,
    ) -> Result<Option<ModelStats>> {
        let ModelData {
            replay,
            serves,
            exits,
        } = data;
        if cfg.q_prime_only {
            let Some(qp_loss) = self.q_prime_update(&mut opts.q_prime, replay, cfg, rng)? else {
                return Ok(None);
            };
            let nan = f32::NAN;
            return Ok(Some(ModelStats {
                l1: nan,
                l2: nan,
                w: nan,
                rp_acc: nan,
                qp_loss,
                chain_l1: nan,
                best_of: nan,
            }));
        }
        let l = cfg.rollout_len;
        let groups = [
            (serves, cfg.gdm_serve_fraction),
            (exits, cfg.gdm_exit_fraction),
        ];
        let sampled = replay.sample_around(rng, cfg.gan_batch, l, &groups);
        let Some(ts) = sampled else {
            return Ok(None);
        };
        let dev = &self.dev;
        let (mut l1, mut l2) = (
            Tensor::zeros((), DType::F32, dev)?,
            Tensor::zeros((), DType::F32, dev)?,
        );
        let p_self = cfg.self_feed(updates);
        let judged = self.rollout(
            replay,
            &ts,
            l,
            p_self,
            cfg,
            rng,
            |pred, real, prev, inputs| {
                let (e1, e2) = self.gdm_losses(pred, real, prev, inputs, cfg)?;
                l1 = (&l1 + e1)?;
                l2 = (&l2 + e2)?;
                Ok(())
            },
        )?;
        let (l1, l2) = ((l1 / l as f64)?, (l2 / l as f64)?);
        let w = self.critic_step(&mut opts.critic, &judged)?;

        // Generator: adversarial + λ1 L1 + λ2 L2 (of the rollout, and of the chains' step).
        let adv = self
            .critic
            .forward_t(&judged.first, &judged.fake, &judged.act, false)?
            .mean_all()?
            .neg()?;
        let mut g_loss = ((adv * cfg.lambda_adv as f64)?
            + (&l1 * cfg.lambda_l1 as f64)?
            + (&l2 * cfg.lambda_l2 as f64)?)?;
        let mut chain_l1 = f32::NAN;
        if let Some((c1, c2)) = self.chain_step(chains, replay, cfg, rng)? {
            chain_l1 = c1.to_scalar()?;
            let w = cfg.chain_weight as f64;
            g_loss = ((g_loss + (c1 * (cfg.lambda_l1 as f64 * w))?)?
                + (c2 * (cfg.lambda_l2 as f64 * w))?)?;
        }
        if cfg.gdm_ema > 0.0 {
            self.average_gdm(None)?;
        }
        opts.gdm.backward_step(&g_loss)?;
        if cfg.gdm_ema > 0.0 {
            self.average_gdm(Some(cfg.gdm_ema))?;
        }

        let mut rp_acc = None;
        for _ in 0..cfg.rp_updates {
            rp_acc = self.rp_update(&mut opts.rp, replay, cfg, rng)?;
        }
        let qp_loss = self.q_prime_update(&mut opts.q_prime, replay, cfg, rng)?;
        Ok(Some(ModelStats {
            l1: l1.to_scalar()?,
            l2: l2.to_scalar()?,
            w: w.to_scalar()?,
            rp_acc: rp_acc.unwrap_or(f32::NAN),
            qp_loss: qp_loss.unwrap_or(f32::NAN),
            chain_l1,
            best_of: match judged.best_of.len() {
                0 => f32::NAN,
                n => judged.best_of.iter().sum::<f32>() / n as f32,
            },
        }))
    }

    /// A self-fed GDM rollout of `len` steps from the stacks at `ts` with the actions
    /// taken there: each step's prediction is fed back with probability `p_self` (the real
    /// frame otherwise), and handed to `each` with the real frame, the frame the motion
    /// weights count against and the GDM's inputs (stacks, one-hot actions, noise planes).
    /// The gradient runs through every fed prediction. Returns what the critic judges
    /// (`cfg.critic_step`).
    #[allow(clippy::too_many_arguments)]
    fn rollout(
        &self,
        replay: &Replay,
        ts: &[u64],
        len: usize,
        p_self: f64,
        cfg: &Config,
        rng: &mut Pcg64,
        mut each: impl FnMut(&Tensor, &Tensor, &Tensor, (&Tensor, &Tensor, &Tensor)) -> Result<()>,
    ) -> Result<Judged> {
        let (n, dev) = (ts.len(), &self.dev);
        let start = stacks(replay, ts, 0);
        let mut cur = signed_frames(&start, n, FRAMES, SIDE, dev)?;
        let first = cur.clone();
        let mut prev = first.narrow(1, FRAMES - 1, 1)?;
        // The stacks as bytes, for the serve latent's bits (kept only with a latent).
        let latent = self.has_serve_latent();
        let mut cur_bytes = if latent { start } else { Vec::new() };
        let judged_at = cfg.critic_steps().min(len) - 1;
        let (mut acts, mut judged, mut best_of) = (Vec::new(), None, Vec::new());
        for k in 0..len {
            let real_bytes = frames_at(replay, ts, k as u64 + 1);
            let real = signed_frames(&real_bytes, n, 1, SIDE, dev)?;
            let act = one_hot(&actions_at(replay, ts, k as u64), self.num_actions, dev)?;
            let (z, ratio) = self.step_noise((&cur, &act), (&real, &prev), cfg, rng, |noise| {
                self.posterior(&cur_bytes, &real_bytes, noise)
            })?;
            best_of.extend(ratio);
            let pred = self.gdm.forward(&cur, &act, &z)?;
            each(&pred, &real, &prev, (&cur, &act, &z))?;
            if k <= judged_at {
                acts.push(act);
            }
            if k == judged_at {
                judged = Some((pred.clone(), real.clone()));
            }
            let fed = if rng.gen_bool(p_self) {
                pred
            } else {
                real.clone()
            };
            if latent {
                let fed_bytes = to_u8_frames(&fed.detach())?;
                cur_bytes = next_stacks(&cur_bytes, &fed_bytes);
            }
            prev = if cfg.motion_against_fed {
                fed.detach()
            } else {
                real
            };
            cur = Tensor::cat(&[&cur.narrow(1, 1, FRAMES - 1)?, &fed], 1)?;
        }
        let (fake, real) = judged.expect("rollouts take at least one step");
        Ok(Judged {
            first,
            real,
            fake,
            act: Tensor::cat(&acts, 1)?,
            best_of,
        })
    }

    /// One critic update: maximise D(real) − D(fake) on `judged` (spectral norm keeps it
    /// Lipschitz); returns that Wasserstein estimate.
    fn critic_step(&self, opt: &mut Optim, judged: &Judged) -> Result<Tensor> {
        let Judged {
            first,
            real,
            fake,
            act,
            ..
        } = judged;
        let d_real = self.critic.forward_t(first, real, act, true)?.mean_all()?;
        let d_fake = self
            .critic
            .forward_t(first, &fake.detach(), act, true)?
            .mean_all()?;
        let w = (&d_real - &d_fake)?;
        opt.backward_step(&w.neg()?)?;
        Ok(w)
    }

    /// A critic-only update (`--critic-warmup`): `cfg.gan_batch` real sequences, the
    /// GDM's own frames of the judged step from their stacks (`cfg.critic_step`: one
    /// step, or a fully self-fed rollout); returns the Wasserstein estimate, `None` if the
    /// replay has no such sequence yet.
    pub fn critic_update(
        &self,
        opt: &mut Optim,
        replay: &Replay,
        cfg: &Config,
        rng: &mut Pcg64,
    ) -> Result<Option<f32>> {
        let len = cfg.critic_steps();
        let Some(ts) = replay.sample(rng, cfg.gan_batch, len, 0.0) else {
            return Ok(None);
        };
        let judged = self.rollout(replay, &ts, len, 1.0, cfg, rng, |_, _, _, _| Ok(()))?;
        let w = self.critic_step(opt, &judged)?;
        Ok(Some(w.to_scalar()?))
    }

    /// The GDM's L1 and L2 ([`pixel_losses`]) of `pred`, made from `inputs` (stacks, one-hot
    /// actions, noise planes), against the true frame `real`; with a teacher, against the
    /// teacher's frame from the same inputs too, `--gdm-teacher-weight` between them.
    fn gdm_losses(
        &self,
        pred: &Tensor,
        real: &Tensor,
        prev: &Tensor,
        inputs: (&Tensor, &Tensor, &Tensor),
        cfg: &Config,
    ) -> Result<(Tensor, Tensor)> {
        let own = pixel_losses(pred, real, prev, cfg.motion_weight)?;
        let Some(teacher) = &self.teacher else {
            return Ok(own);
        };
        let (cur, act, z) = inputs;
        let taught = teacher.forward(&cur.detach(), act, z)?.detach();
        let theirs = pixel_losses(pred, &taught, prev, cfg.motion_weight)?;
        let w = cfg.gdm_teacher_weight as f64;
        let mix = |a: Tensor, b: Tensor| (a * (1.0 - w))? + (b * w)?;
        Ok((mix(own.0, theirs.0)?, mix(own.1, theirs.1)?))
    }

    /// The noise planes of one GDM step from the stacks `cur` under the one-hot actions
    /// `act`, toward the `real` next frames (`prev`: what the motion weights count
    /// against). `planes` makes a batch's planes from its noise (the serve latent's bits
    /// written in). One draw; with `--gdm-best-of K`, K draws, and per sample the plane
    /// whose frame (a forward pass without gradient) scores lowest by the pixel losses'
    /// own weights. The first draw is the one a single draw takes, so K = 1 draws the
    /// same numbers as before. Returns the planes and, with K > 1, the chosen planes' loss
    /// over the first draw's ([`ModelStats::best_of`]).
    fn step_noise(
        &self,
        (cur, act): (&Tensor, &Tensor),
        (real, prev): (&Tensor, &Tensor),
        cfg: &Config,
        rng: &mut Pcg64,
        planes: impl Fn(Vec<f32>) -> Vec<f32>,
    ) -> Result<(Tensor, Option<f32>)> {
        let (n, dev) = (real.dim(0)?, &self.dev);
        let shape = (n, 1, SIDE, SIDE);
        let mut best = planes(draw_noise(rng, n, SIDE));
        if cfg.gdm_best_of == 1 {
            return Ok((Tensor::from_vec(best, shape, dev)?, None));
        }
        let w = (cfg.motion_weight > 0.0)
            .then(|| motion_weights(real, prev, cfg.motion_weight))
            .transpose()?;
        let cur = cur.detach();
        let score = |z: &[f32]| -> Result<Vec<f32>> {
            let z = Tensor::from_slice(z, shape, dev)?;
            sample_scores(
                &self.gdm.forward(&cur, act, &z)?.detach(),
                real,
                w.as_ref(),
                cfg,
            )
        };
        let mut best_score = score(&best)?;
        let first: f32 = best_score.iter().sum();
        for _ in 1..cfg.gdm_best_of {
            let cand = planes(draw_noise(rng, n, SIDE));
            for (i, s) in score(&cand)?.into_iter().enumerate() {
                if s < best_score[i] {
                    best_score[i] = s;
                    best[i * PIX..(i + 1) * PIX].copy_from_slice(&cand[i * PIX..(i + 1) * PIX]);
                }
            }
        }
        let ratio = best_score.iter().sum::<f32>() / first;
        tracing::trace!(target: "gats::best_of", "chosen / first draw's score {ratio:.4}");
        Ok((Tensor::from_vec(best, shape, dev)?, Some(ratio)))
    }

    /// Advances every chain one step: the GDM's next frame from each chain's stack and
    /// the real action, its losses against the real next frame (returned, for the
    /// generator's loss), and the frame rounded to u8 and pushed onto the chain's stack
    /// (no gradient flows back through a chain). `None` without chains.
    fn chain_step(
        &self,
        chains: &mut Chains,
        replay: &Replay,
        cfg: &Config,
        rng: &mut Pcg64,
    ) -> Result<Option<(Tensor, Tensor)>> {
        let n = cfg.chain_batch;
        if n == 0 || !chains.refill(replay, n, cfg.chain_len, rng) {
            return Ok(None);
        }
        let dev = &self.dev;
        let cur = signed_frames(&chains.stacks, n, FRAMES, SIDE, dev)?;
        let acts = actions_at(replay, &chains.at, 0);
        let real_bytes = frames_at(replay, &chains.at, 1);
        let real = signed_frames(&real_bytes, n, 1, SIDE, dev)?;
        let prev = if cfg.motion_against_fed {
            cur.narrow(1, FRAMES - 1, 1)?
        } else {
            signed_frames(&frames_at(replay, &chains.at, 0), n, 1, SIDE, dev)?
        };
        let act = one_hot(&acts, self.num_actions, dev)?;
        let (z, _) = self.step_noise((&cur, &act), (&real, &prev), cfg, rng, |noise| {
            self.posterior(&chains.stacks, &real_bytes, noise)
        })?;
        let pred = self.gdm.forward(&cur, &act, &z)?;
        let losses = self.gdm_losses(&pred, &real, &prev, (&cur, &act, &z), cfg)?;
        let frames = to_u8_frames(&pred.detach())?;
        chains.stacks = next_stacks(&chains.stacks, &frames);
        for i in 0..n {
            chains.at[i] += 1;
            chains.age[i] += 1;
        }
        Ok(Some(losses))
    }

    /// RP update on real transitions, oversampling nonzero rewards; returns accuracy.
    fn rp_update(
        &self,
        opt: &mut Optim,
        replay: &Replay,
        cfg: &Config,
        rng: &mut Pcg64,
    ) -> Result<Option<f32>> {
        let (f, successors) = (cfg.rp_nonzero_fraction, cfg.rp_hard_negatives);
        let Some(ts) = replay.sample_rewards(rng, cfg.gan_batch, f, successors) else {
            return Ok(None);
        };
        let n = ts.len();
        let dev = &self.dev;
        let taken: Vec<_> = ts
            .iter()
            .map(|&t| replay.taken(t).expect("sampled"))
            .collect();
        let s = signed_frames(&stacks(replay, &ts, 0), n, FRAMES, SIDE, dev)?;
        let next = signed_frames(&frames_at(replay, &ts, 1), n, 1, SIDE, dev)?;
        let a = one_hot(
            &taken.iter().map(|t| t.action as usize).collect::<Vec<_>>(),
            self.num_actions,
            dev,
        )?;
        let (logits, done) = self.rp.forward(&s, &next, &a)?;
        let trained = if cfg.rp_prior_correction {
            let shift = replay.sampling_log_ratio(f, successors);
            logits.broadcast_add(&Tensor::from_slice(&shift, (1, 3), dev)?)?
        } else {
            logits.clone()
        };
        let classes: Vec<u32> = taken
            .iter()
            .map(|t| reward_class(t.reward) as u32)
            .collect();
        let target = Tensor::from_vec(classes.clone(), n, dev)?;
        let ce = candle_nn::loss::cross_entropy(&trained, &target)?;
        let dt = Tensor::from_vec(
            taken
                .iter()
                .map(|t| t.terminal as u8 as f32)
                .collect::<Vec<_>>(),
            n,
            dev,
        )?;
        let bce = bce_with_logits(&done, &dt)?;
        opt.backward_step(&(ce + bce)?)?;
        let pred: Vec<u32> = logits.argmax(D::Minus1)?.to_vec1()?;
        Ok(Some(
            pred.iter().zip(&classes).filter(|(p, c)| p == c).count() as f32 / n as f32,
        ))
    }

    /// Q′ update on ŝ′ = (s frames 2..4, GDM(s, a)): toward the Double-DQN target of the
    /// real transition taken from s′ (paper, Appendix C), or toward Q(s′, ·) itself
    /// (`cfg.q_prime_target`).
    fn q_prime_update(
        &self,
        opt: &mut Optim,
        replay: &Replay,
        cfg: &Config,
        rng: &mut Pcg64,
    ) -> Result<Option<f32>> {
        let Some(ts) = replay.sample(rng, cfg.batch_size, 2, 0.0) else {
            return Ok(None);
        };
        let s = stacks(replay, &ts, 0);
        let acts = actions_at(replay, &ts, 0);
        let gen = self.generate_stacks(&s, &acts, rng)?;
        let loss = match cfg.q_prime_target {
            QPrimeTarget::Td => {
                let next_ts: Vec<u64> = ts.iter().map(|t| t + 1).collect();
                self.td_loss(&self.q_prime, &gen, replay, &next_ts, cfg)?
            }
            QPrimeTarget::Distill => {
                let n = ts.len();
                let real = unit_frames(&stacks(replay, &ts, 1), n, FRAMES, SIDE, &self.dev)?;
                let target = self.q.forward(&real)?.detach();
                let q = self
                    .q_prime
                    .forward(&unit_frames(&gen, n, FRAMES, SIDE, &self.dev)?)?;
                (q - target)?.sqr()?.mean_all()?
            }
        };
        opt.backward_step(&loss)?;
        Ok(Some(loss.to_scalar::<f32>()?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::replay::Taken;
    use rand::SeedableRng;

    /// The termination loss stays finite, with finite gradients, for logits far past
    /// the sigmoid's f32 saturation, and matches the textbook value where both are fine.
    #[test]
    fn the_termination_loss_is_finite_for_confident_logits() -> Result<()> {
        let dev = Device::Cpu;
        let x = candle_core::Var::from_vec(vec![40f32, -40.0, 30.0, 0.5], 4, &dev)?;
        let t = Tensor::from_vec(vec![1f32, 0.0, 0.0, 1.0], 4, &dev)?;
        let loss = bce_with_logits(x.as_tensor(), &t)?;
        let v = loss.to_scalar::<f32>()?;
        // (0 + 0 + 30 + ln(1 + e^−0.5)) / 4
        let want = (30.0 + (1.0 + (-0.5f32).exp()).ln()) / 4.0;
        assert!((v - want).abs() < 1e-4, "{v} against {want}");
        let grads = loss.backward()?;
        let g: Vec<f32> = grads.get(x.as_tensor()).expect("grad").to_vec1()?;
        assert!(g.iter().all(|x| x.is_finite()), "{g:?}");
        let naive = candle_nn::loss::binary_cross_entropy_with_logit(x.as_tensor(), &t)?;
        assert!(
            !naive.to_scalar::<f32>()?.is_finite(),
            "candle's form saturates here"
        );
        Ok(())
    }

    /// Two episodes of 12 transitions; frame t is filled with the value t.
    fn replay() -> Replay {
        let mut r = Replay::new(2000, SIDE, FRAMES);
        for episode in 0..2u8 {
            let base = episode * 13;
            r.push_start(&[base; PIX]);
            for i in 1..=12u8 {
                let taken = Taken {
                    action: i % 6,
                    reward: 0.0,
                    terminal: i == 12,
                };
                r.push_step(taken, &[base + i; PIX]);
            }
        }
        r
    }

    fn real_stack(r: &Replay, t: u64) -> Vec<u8> {
        let mut s = Vec::new();
        assert!(r.write_stack(t, &mut s));
        s
    }

    /// A run's config from `gats-train`'s flags.
    fn config(flags: &[&str]) -> Config {
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            config: Config,
        }
        use clap::Parser;
        Cli::parse_from(std::iter::once("gats-train").chain(flags.iter().copied())).config
    }

    /// `--gdm-best-of K`: each sample of a GDM step is trained with the one of K noise
    /// draws whose frame scores lowest by the weighted pixel losses; K = 1 is the single
    /// draw of before.
    #[test]
    fn best_of_k_trains_each_sample_with_its_closest_draw() -> Result<()> {
        let r = replay();
        let ts = [2u64, 5, 8, 15, 19, 22];
        let n = ts.len();
        let dev = Device::Cpu;
        let cur = signed_frames(&stacks(&r, &ts, 0), n, FRAMES, SIDE, &dev)?;
        let real = signed_frames(&frames_at(&r, &ts, 1), n, 1, SIDE, &dev)?;
        let prev = cur.narrow(1, FRAMES - 1, 1)?;
        let single = config(&["--ngf", "4"]);
        let agent = Agent::new(&single, 6, &dev, &mut Pcg64::seed_from_u64(3))?;
        let act = one_hot(&actions_at(&r, &ts, 0), 6, &dev)?;
        // The planes step_noise picks under `cfg`, its draws from seed 9.
        let picked = |cfg: &Config| -> Result<(Vec<f32>, Option<f32>)> {
            let mut rng = Pcg64::seed_from_u64(9);
            let (z, ratio) =
                agent.step_noise((&cur, &act), (&real, &prev), cfg, &mut rng, |v| v)?;
            Ok((z.flatten_all()?.to_vec1()?, ratio))
        };
        let want = draw_noise(&mut Pcg64::seed_from_u64(9), n, SIDE);
        assert_eq!(picked(&single)?, (want, None), "K = 1 is one draw");

        let k = 4;
        let cfg = config(&["--ngf", "4", "--gdm-best-of", "4", "--motion-weight", "5"]);
        let mut rng = Pcg64::seed_from_u64(9);
        let draws: Vec<Vec<f32>> = (0..k).map(|_| draw_noise(&mut rng, n, SIDE)).collect();
        let (got, ratio) = picked(&cfg)?;
        // Each draw's score per sample, its frame from the GDM.
        let w = motion_weights(&real, &prev, 5.0)?;
        let scores: Vec<Vec<f32>> = draws
            .iter()
            .map(|d| {
                let z = Tensor::from_slice(d, (n, 1, SIDE, SIDE), &dev)?;
                sample_scores(&agent.gdm.forward(&cur, &act, &z)?, &real, Some(&w), &cfg)
            })
            .collect::<Result<_>>()?;
        let mut not_first = 0;
        for i in 0..n {
            let best = (0..k)
                .min_by(|&a, &b| scores[a][i].total_cmp(&scores[b][i]))
                .expect("k > 0");
            not_first += (best != 0) as usize;
            assert_eq!(
                got[i * PIX..(i + 1) * PIX],
                draws[best][i * PIX..(i + 1) * PIX],
                "sample {i}: draw {best} scores {:?}",
                (0..k).map(|j| scores[j][i]).collect::<Vec<_>>()
            );
        }
        assert!(
            not_first > 0,
            "the draws differ, so some sample takes a later one"
        );
        // The ratio a metrics row reports: the chosen scores' sum over the first draw's.
        let chosen: f32 = (0..n)
            .map(|i| (0..k).map(|j| scores[j][i]).fold(f32::INFINITY, f32::min))
            .sum();
        let first: f32 = scores[0].iter().sum();
        let ratio = ratio.expect("K > 1 reports its ratio");
        assert!(
            (ratio - chosen / first).abs() < 1e-5 && ratio < 1.0,
            "ratio {ratio}, want {}",
            chosen / first
        );
        Ok(())
    }

    /// `--critic-step`: the critic judges the first generated frame with its action, or
    /// the self-fed rollout's last frame with every action of the rollout; its action
    /// input is sized for it, and one critic update runs on either.
    #[test]
    fn the_critic_judges_the_frame_its_step_names_with_the_actions_up_to_it() -> Result<()> {
        let r = replay();
        let (t, len) = (3u64, 3usize);
        for (step, judged_k) in [("first", 0usize), ("last", len - 1)] {
            let cfg = config(&["--ngf", "4", "--rollout-len", "3", "--critic-step", step]);
            let mut rng = Pcg64::seed_from_u64(5);
            let agent = Agent::new(&cfg, 6, &Device::Cpu, &mut rng)?;
            let mut preds = Vec::new();
            let judged = agent.rollout(&r, &[t], len, 1.0, &cfg, &mut rng, |p, _, _, _| {
                preds.push(p.flatten_all()?.to_vec1::<f32>()?);
                Ok(())
            })?;
            assert_eq!(preds.len(), len, "{step}: the rollout runs all its steps");
            let got: Vec<f32> = judged.fake.flatten_all()?.to_vec1()?;
            assert_eq!(got, preds[judged_k], "{step}: the judged frame");
            let want = signed_frames(r.frame(t + judged_k as u64 + 1), 1, 1, SIDE, &agent.dev)?;
            let real: Vec<f32> = judged.real.flatten_all()?.to_vec1()?;
            assert_eq!(
                real,
                want.flatten_all()?.to_vec1::<f32>()?,
                "{step}: its real frame"
            );
            let first = signed_frames(&real_stack(&r, t), 1, FRAMES, SIDE, &agent.dev)?;
            assert_eq!(
                judged.first.flatten_all()?.to_vec1::<f32>()?,
                first.flatten_all()?.to_vec1::<f32>()?,
                "{step}: conditioned on the real stack the rollout starts from"
            );
            // One-hot actions of steps 0..=judged_k, side by side.
            let act: Vec<f32> = judged.act.flatten_all()?.to_vec1()?;
            let mut want_act = vec![0f32; 6 * (judged_k + 1)];
            for k in 0..=judged_k {
                let a = r.taken(t + k as u64).expect("stored").action as usize;
                want_act[6 * k + a] = 1.0;
            }
            assert_eq!(act, want_act, "{step}: the actions");
            let mut opts = agent.optimisers(&cfg)?;
            let w = agent.critic_step(&mut opts.critic, &judged)?;
            assert!(w.to_scalar::<f32>()?.is_finite(), "{step}");
        }
        Ok(())
    }

    #[test]
    fn chains_start_real_stay_in_their_episode_and_spread_their_ages() {
        let r = replay();
        let mut rng = Pcg64::seed_from_u64(1);
        let mut c = Chains::default();
        assert!(c.refill(&r, 16, 4, &mut rng));
        assert_eq!(c.len(), 16);
        let pix = FRAMES * PIX;
        for i in 0..c.len() {
            assert_eq!(c.stacks[i * pix..(i + 1) * pix], real_stack(&r, c.at[i]));
            assert_eq!(c.age[i], 0);
        }
        assert!(c.life.iter().all(|l| (1..=4).contains(l)));
        assert!(
            c.life.iter().any(|&l| l < 4),
            "first lives spread: {:?}",
            c.life
        );
        // Advance as chain_step does (the stacks as the GDM would leave them: all 200).
        let mut ages = [0usize; 4];
        for _ in 0..40 {
            assert!(c.refill(&r, 16, 4, &mut rng));
            for i in 0..c.len() {
                assert!(r.valid_sequence(c.at[i], 1), "chain {i} at {}", c.at[i]);
                assert!(c.age[i] < 4);
                ages[c.age[i] as usize] += 1;
                if c.age[i] == 0 {
                    assert_eq!(c.stacks[i * pix..(i + 1) * pix], real_stack(&r, c.at[i]));
                }
            }
            c.stacks.fill(200);
            for i in 0..c.len() {
                c.at[i] += 1;
                c.age[i] += 1;
            }
        }
        assert!(
            ages.iter().all(|&n| n > 80),
            "ages 0..4 all common: {ages:?}"
        );
        // A chain whose next transition is gone (an episode's end) restarts.
        c.at[0] = 12;
        c.age[0] = 1;
        assert!(c.refill(&r, 16, 4, &mut rng));
        assert_eq!(c.age[0], 0);
        assert_ne!(c.at[0], 12);
        // Saved and read back whole; a damaged pool is refused.
        assert_eq!(Chains::from_bytes(&c.to_bytes()).unwrap(), c);
        let mut bad = c.clone();
        bad.stacks.truncate(10);
        assert!(Chains::from_bytes(&bad.to_bytes()).is_err());
        assert!(Chains::from_bytes(b"junk").is_err());
        // No sequence of the chains' length: no chains.
        assert!(!Chains::default().refill(&r, 2, 40, &mut rng));
    }
}
