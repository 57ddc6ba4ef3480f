//! The nets a served model holds — Q, Q′, the GDM and the RP — with the part of the
//! configuration that shapes them, their loading from an exported model or a run, and
//! the nets as the planner's blocks: one GDM + RP step as a [`WorldModel`], Q and Q′ as
//! [`ValueFn`]s. The trainer's agent holds one of these beside its training-only nets.

use super::gdm::{Gdm, GdmConfig};
use super::latent::Absence;
use super::q::QNet;
use super::rp::RewardPredictor;
use super::{draw_noise, one_hot, signed_frames, to_u8_frames, unit_frames, FRAMES, PIX, SIDE};
use crate::ckpt::{self, Checkpoint, CkptError};
use crate::plan::blocks::{BlockResult, RewardPrediction, Transition, ValueFn, WorldModel};
use candle_core::{DType, Device, Result, Tensor, D};
use candle_nn::{VarBuilder, VarMap};
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// What shapes the served nets (a subset of the training config, read from the same
/// `meta.json` field `config`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NetConfig {
    /// GDM base width.
    pub ngf: usize,
    /// The GDM predicts the change from the last frame.
    #[serde(default)]
    pub gdm_residual: bool,
    /// Residual GDM: next = clamp(last + scale · tanh(output)).
    #[serde(default = "one")]
    pub gdm_delta_scale: f32,
    /// Standard deviation of the GDM's noise plane.
    #[serde(default = "one")]
    pub gdm_noise_std: f32,
    /// Residual GDM: changes below this many pixel levels dropped, larger ones shrunk by
    /// it (0: none, as every model before it).
    #[serde(default)]
    pub gdm_delta_shrink: f32,
    /// The serve latent's prior ([`super::latent`]): the chance that a ball hidden from
    /// every frame of a stack shows in the next frame, measured on the training data. 0
    /// (every model before it): no latent.
    #[serde(default)]
    pub gdm_serve_hazard: f32,
    /// The serve latent's chances of the four ways a just-served ball goes, measured on
    /// the training data (all 0: the latent says only whether the ball comes).
    #[serde(default)]
    pub gdm_serve_directions: [f32; 4],
    /// The serve latent's clock ([`super::latent::Clock`]): the chance by how long the
    /// ball has been gone, measured on the training data (all 0: the flat hazard alone).
    #[serde(default)]
    pub gdm_serve_clock: super::latent::Clock,
}

fn one() -> f32 {
    1.0
}

/// Widest GDM a model directory may ask for (the shipped one is 24; 128 is already a
/// 0.5 GB generator).
pub const MAX_NGF: usize = 128;

impl NetConfig {
    /// The GDM's sizes over `num_actions` actions.
    pub fn gdm(&self, num_actions: usize) -> GdmConfig {
        GdmConfig {
            ngf: self.ngf,
            frames: FRAMES,
            num_actions,
            residual: self.gdm_residual,
            delta_scale: self.gdm_delta_scale,
            noise_std: self.gdm_noise_std,
            delta_shrink: self.gdm_delta_shrink,
        }
    }

    /// Refuses what no trained model has: a width of 0 or past [`MAX_NGF`] (checked before
    /// anything is allocated), non-finite or negative scales.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if !(1..=MAX_NGF).contains(&self.ngf) {
            return Err(format!("ngf {} is not in 1..={MAX_NGF}", self.ngf));
        }
        for (name, v) in [
            ("gdm_delta_scale", self.gdm_delta_scale),
            ("gdm_noise_std", self.gdm_noise_std),
            ("gdm_delta_shrink", self.gdm_delta_shrink),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("{name} {v} is not a finite non-negative number"));
            }
        }
        let ways = self.gdm_serve_directions;
        let sum: f32 = ways.iter().sum();
        if !(ways.iter().all(|p| p.is_finite() && *p >= 0.0)
            && (sum == 0.0 || (sum - 1.0).abs() < 1e-3))
        {
            return Err(format!(
                "gdm_serve_directions {ways:?} are not chances summing to 1 (or all 0)"
            ));
        }
        self.gdm_serve_clock.validate()?;
        if self.gdm_serve_hazard > 0.0 && !(self.gdm_serve_hazard < 1.0 && self.gdm_noise_std > 0.0)
        {
            return Err(format!(
                "gdm_serve_hazard {} needs a hazard below 1 and a positive gdm_noise_std",
                self.gdm_serve_hazard
            ));
        }
        Ok(())
    }
}

/// The training figures of a served model's `meta.json` `config` that `info` reports.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ServedConfig {
    /// Planning depth the model was trained at.
    #[serde(default)]
    pub depth: usize,
    /// The nets' shape.
    #[serde(flatten)]
    pub nets: NetConfig,
}

/// What a server reads of a checkpoint's `meta.json` (training runs write more).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ServedMeta {
    /// [`ckpt::FORMAT`].
    pub format: u32,
    /// gats version that wrote it.
    pub gats_version: String,
    /// The shaping part of the run's configuration.
    pub config: ServedConfig,
    /// Number of actions of the nets.
    pub num_actions: usize,
    /// Agent steps trained.
    #[serde(default)]
    pub step: u64,
    /// Model (GDM/RP/Q′) updates done.
    #[serde(default)]
    pub model_updates: u64,
    /// Wall seconds of training.
    #[serde(default)]
    pub wall_s: f64,
    /// Fidelity figures, once `gats-train eval` has run on it.
    #[serde(default)]
    pub fidelity: Option<serde_json::Value>,
}

/// Which Q values the leaves of a plan take.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Leaf {
    /// Q, trained on real frames.
    Q,
    /// Q′, trained on generated frames (the paper's choice for leaves).
    QPrime,
}

impl Leaf {
    /// The name `info` reports (`model.leaves`).
    pub fn name(self) -> &'static str {
        match self {
            Leaf::Q => "q",
            Leaf::QPrime => "q_prime",
        }
    }
}

/// The served nets.
pub struct Nets {
    /// Device of every tensor.
    pub dev: Device,
    /// Number of actions.
    pub num_actions: usize,
    /// Q.
    pub q: QNet,
    /// Q′.
    pub q_prime: QNet,
    /// The generator.
    pub gdm: Gdm,
    /// The reward predictor.
    pub rp: RewardPredictor,
    /// The serve latent's prior (all 0: none).
    serve: super::latent::Prior,
    vars: NetVars,
}

/// The variables of each served net.
#[derive(Clone)]
pub struct NetVars {
    /// Of Q.
    pub q: VarMap,
    /// Of Q′.
    pub q_prime: VarMap,
    /// Of the GDM.
    pub gdm: VarMap,
    /// Of the RP.
    pub rp: VarMap,
}

impl Default for NetVars {
    fn default() -> Self {
        NetVars {
            q: VarMap::new(),
            q_prime: VarMap::new(),
            gdm: VarMap::new(),
            rp: VarMap::new(),
        }
    }
}

impl NetVars {
    /// The var maps with their checkpoint file stems.
    pub fn named(&self) -> [(&'static str, &VarMap); 4] {
        [
            ("q", &self.q),
            ("q_prime", &self.q_prime),
            ("gdm", &self.gdm),
            ("rp", &self.rp),
        ]
    }
}

/// The stems of the nets a served model needs (a shipped model holds only these).
pub const SERVED_NETS: [&str; 4] = ["q", "q_prime", "gdm", "rp"];

/// The stem of the GDM's moving average a run keeps with `--gdm-ema`.
pub const GDM_EMA: &str = "gdm_ema";

/// The served nets of the checkpoint or export at `dir`, as served: where the run kept
/// a moving average of its GDM ([`GDM_EMA`]), that average is its GDM.
pub fn served_checkpoint<M: serde::Serialize + serde::de::DeserializeOwned>(
    dir: &Path,
) -> std::result::Result<Checkpoint<M>, CkptError> {
    let mut ck = Checkpoint::load_with(dir, &SERVED_NETS, &[GDM_EMA], &[])?;
    average_as_gdm(&mut ck);
    Ok(ck)
}

/// Puts the GDM's moving average of `ck`, where it holds one, in the place of its GDM.
pub fn average_as_gdm<M>(ck: &mut Checkpoint<M>) {
    if let Some(ema) = ck.tensors.remove(GDM_EMA) {
        ck.tensors.insert("gdm".into(), ema);
    }
}

fn invalid(path: &Path, message: impl Into<String>) -> CkptError {
    CkptError::Invalid {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Next stacks: each state's last `FRAMES − 1` frames and its generated frame.
pub fn next_stacks(states: &[u8], frames: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(states.len());
    for (s, f) in states.chunks(FRAMES * PIX).zip(frames.chunks(PIX)) {
        out.extend_from_slice(&s[PIX..]);
        out.extend_from_slice(f);
    }
    out
}

/// Each of `stacks` `k` times in a row, one after another: a tree level's children's
/// parents.
pub fn each_repeated<'a>(stacks: impl Iterator<Item = &'a [u8]>, k: usize) -> Vec<u8> {
    stacks
        .flat_map(|s| std::iter::repeat_n(s, k).flatten().copied())
        .collect()
}

/// The transitions of one GDM + RP step: each state's next stack (its frames shifted,
/// the generated one last) with its reward prediction.
pub fn transitions(
    states: &[u8],
    frames: &[u8],
    preds: Vec<RewardPrediction>,
) -> Vec<Transition<Vec<u8>>> {
    next_stacks(states, frames)
        .chunks(FRAMES * PIX)
        .zip(preds)
        .map(|(next, outcome)| Transition {
            next: next.to_vec(),
            outcome,
        })
        .collect()
}

impl Nets {
    /// The nets of `cfg` over `vars` (their variables created there, at candle's
    /// initialisation; the trainer re-initialises them from its seed).
    pub fn new(cfg: &NetConfig, num_actions: usize, dev: &Device, vars: NetVars) -> Result<Nets> {
        let vb = |v: &VarMap| VarBuilder::from_varmap(v, DType::F32, dev);
        let q = QNet::new(FRAMES, num_actions, vb(&vars.q))?;
        let q_prime = QNet::new(FRAMES, num_actions, vb(&vars.q_prime))?;
        let gdm = Gdm::new(cfg.gdm(num_actions), vb(&vars.gdm))?;
        let rp = RewardPredictor::new(FRAMES, num_actions, vb(&vars.rp))?;
        Ok(Nets {
            dev: dev.clone(),
            num_actions,
            q,
            q_prime,
            gdm,
            rp,
            serve: super::latent::Prior {
                hazard: cfg.gdm_serve_hazard,
                directions: cfg.gdm_serve_directions,
                clock: cfg.gdm_serve_clock,
            },
            vars,
        })
    }

    /// Loads a model directory (exported by `gats-train export`) or a training run;
    /// weights stored as f16 are widened to f32. The config is checked before any net
    /// is built.
    pub fn load(dir: &Path) -> std::result::Result<(Nets, ServedMeta), CkptError> {
        let ck: Checkpoint<ServedMeta> = served_checkpoint(dir)?;
        let meta = ck.meta.clone();
        meta.config
            .nets
            .validate()
            .map_err(|e| invalid(dir, format!("config: {e}")))?;
        if meta.num_actions == 0 {
            return Err(invalid(dir, "num_actions is 0"));
        }
        let nets = Nets::new(
            &meta.config.nets,
            meta.num_actions,
            &Device::Cpu,
            NetVars::default(),
        )
        .map_err(|e| invalid(dir, format!("cannot build the nets of its config: {e}")))?;
        nets.load_from(&ck, dir)?;
        nets.check_finite().map_err(|(net, tensor)| {
            invalid(
                &dir.join(format!("{net}.safetensors")),
                format!("{tensor} holds NaN or infinite weights"),
            )
        })?;
        Ok((nets, meta))
    }

    /// Copies the served nets' weights of `ck` (read from `dir`) into these nets.
    pub fn load_from<M>(
        &self,
        ck: &Checkpoint<M>,
        dir: &Path,
    ) -> std::result::Result<(), CkptError> {
        for (name, vars) in self.vars.named() {
            let tensors = ck
                .tensors
                .get(name)
                .ok_or_else(|| invalid(dir, format!("lacks {name}.safetensors")))?;
            ckpt::load_into(vars, tensors, name)?;
        }
        Ok(())
    }

    /// The first variable holding a NaN or an infinity, as (net, variable), if any: a net
    /// with one answers garbage (a NaN RP makes every dream reward +1).
    pub fn check_finite(&self) -> std::result::Result<(), (&'static str, String)> {
        for (net, vars) in self.vars.named() {
            let data = vars.data().lock().unwrap_or_else(|p| p.into_inner());
            for (name, var) in data.iter() {
                let finite = var
                    .as_tensor()
                    .to_dtype(DType::F32)
                    .and_then(|t| t.flatten_all())
                    .and_then(|t| t.to_vec1::<f32>())
                    .map(|v| v.iter().all(|x| x.is_finite()));
                if !matches!(finite, Ok(true)) {
                    return Err((net, name.clone()));
                }
            }
        }
        Ok(())
    }

    /// What identifies these nets: the MD5 (hex) of every variable's name, shape and f32
    /// values, net by net and name by name (what a server's `model.digest` is made from:
    /// `NetSim` folds in the leaves where they are Q).
    pub fn digest(&self) -> String {
        let mut ctx = md5::Context::new();
        for (net, vars) in self.vars.named() {
            let data = vars.data().lock().unwrap_or_else(|p| p.into_inner());
            let mut names: Vec<&String> = data.keys().collect();
            names.sort();
            for name in names {
                let t = data[name].as_tensor();
                ctx.consume(format!("{net}/{name}{:?}", t.dims()));
                if let Ok(v) = t
                    .to_dtype(DType::F32)
                    .and_then(|t| t.flatten_all())
                    .and_then(|t| t.to_vec1::<f32>())
                {
                    for x in v {
                        ctx.consume(x.to_le_bytes());
                    }
                }
            }
        }
        format!("{:x}", ctx.compute())
    }

    /// The variables, by net.
    pub fn vars(&self) -> &NetVars {
        &self.vars
    }

    /// The Q (or Q′) values of `states` (`n × FRAMES × PIX` bytes).
    pub fn q_values(&self, leaf: Leaf, states: &[u8]) -> Result<Vec<Vec<f32>>> {
        let net = match leaf {
            Leaf::Q => &self.q,
            Leaf::QPrime => &self.q_prime,
        };
        let n = states.len() / (FRAMES * PIX);
        net.forward(&unit_frames(states, n, FRAMES, SIDE, &self.dev)?)?
            .to_vec2::<f32>()
    }

    /// The GDM's next frames (`n × PIX` bytes) of `states` under `actions` with the noise
    /// planes `noise` (`n × PIX` standard normals).
    /// With a serve latent its bit is drawn from each plane's first value, at the flat
    /// hazard (the frames are all there is to go by).
    pub fn generate(&self, states: &[u8], actions: &[usize], noise: Vec<f32>) -> Result<Vec<u8>> {
        self.generate_timed(states, &[], actions, noise)
    }

    /// [`Nets::generate`] knowing how long each state's ball has been gone (one per state,
    /// or none): a serve latent with a clock draws its bit from it.
    pub fn generate_timed(
        &self,
        states: &[u8],
        absences: &[Option<Absence>],
        actions: &[usize],
        noise: Vec<f32>,
    ) -> Result<Vec<u8>> {
        self.generate_planes(states, actions, self.prior(states, absences, noise))
    }

    /// [`Nets::generate`] with the GDM's input planes as given (a serve latent's bits
    /// already in them, or forced: what the GDM makes of each bit).
    pub fn generate_planes(
        &self,
        states: &[u8],
        actions: &[usize],
        planes: Vec<f32>,
    ) -> Result<Vec<u8>> {
        let n = actions.len();
        let x = signed_frames(states, n, FRAMES, SIDE, &self.dev)?;
        let z = Tensor::from_vec(planes, (n, 1, SIDE, SIDE), &self.dev)?;
        let act = one_hot(actions, self.num_actions, &self.dev)?;
        to_u8_frames(&self.gdm.forward(&x, &act, &z)?)
    }

    /// The GDM has the serve latent ([`super::latent`]).
    pub fn has_serve_latent(&self) -> bool {
        self.serve.is_on()
    }

    /// `noise` with the serve latent's bits drawn into it (as it is without a latent).
    fn prior(&self, states: &[u8], absences: &[Option<Absence>], mut noise: Vec<f32>) -> Vec<f32> {
        if self.has_serve_latent() {
            let std = self.gdm.config().noise_std;
            super::latent::draw(states, absences, &mut noise, &self.serve, std);
        }
        noise
    }

    /// Training: `noise` with the serve latent's bits read from the true `next` frames.
    pub fn posterior(&self, states: &[u8], next: &[u8], mut noise: Vec<f32>) -> Vec<f32> {
        if self.has_serve_latent() {
            let std = self.gdm.config().noise_std;
            super::latent::observe(states, next, &mut noise, &self.serve, std);
        }
        noise
    }

    /// Next stacks from the GDM (each state's last 3 frames + its generated frame), the
    /// noise planes drawn from `rng`.
    pub fn generate_stacks(
        &self,
        states: &[u8],
        actions: &[usize],
        rng: &mut Pcg64,
    ) -> Result<Vec<u8>> {
        self.generate_stacks_timed(states, &[], actions, rng)
    }

    /// [`Nets::generate_stacks`] with `absences` as in [`Nets::generate_timed`].
    pub fn generate_stacks_timed(
        &self,
        states: &[u8],
        absences: &[Option<Absence>],
        actions: &[usize],
        rng: &mut Pcg64,
    ) -> Result<Vec<u8>> {
        let noise = draw_noise(rng, actions.len(), SIDE);
        let frames = self.generate_timed(states, absences, actions, noise)?;
        Ok(next_stacks(states, &frames))
    }

    /// The RP's predictions for `states` under `actions` leading to the next `frames`
    /// (`n × PIX` bytes, as the client sees them).
    pub fn predict_rewards(
        &self,
        states: &[u8],
        actions: &[usize],
        frames: &[u8],
    ) -> Result<Vec<RewardPrediction>> {
        let n = actions.len();
        let x = signed_frames(states, n, FRAMES, SIDE, &self.dev)?;
        let next = signed_frames(frames, n, 1, SIDE, &self.dev)?;
        let act = one_hot(actions, self.num_actions, &self.dev)?;
        let (logits, done) = self.rp.forward(&x, &next, &act)?;
        predictions(&logits, &done)
    }

    /// One GDM + RP step: the generated frames and the reward model's predictions on
    /// them, quantised as the client will see them (as in planning).
    pub fn dream(
        &self,
        states: &[u8],
        actions: &[usize],
        noise: Vec<f32>,
    ) -> Result<(Vec<u8>, Vec<RewardPrediction>)> {
        self.dream_timed(states, &[], actions, noise)
    }

    /// [`Nets::dream`] with `absences` as in [`Nets::generate_timed`].
    pub fn dream_timed(
        &self,
        states: &[u8],
        absences: &[Option<Absence>],
        actions: &[usize],
        noise: Vec<f32>,
    ) -> Result<(Vec<u8>, Vec<RewardPrediction>)> {
        let frames = self.generate_timed(states, absences, actions, noise)?;
        let preds = self.predict_rewards(states, actions, &frames)?;
        Ok((frames, preds))
    }

    /// Q or Q′ as a value function.
    pub fn leaves(&self, leaf: Leaf) -> LeafValues<'_> {
        LeafValues { nets: self, leaf }
    }
}

/// The RP's outputs (reward logits `(B, 3)`, termination logits `(B,)`) as predictions.
pub fn predictions(logits: &Tensor, done: &Tensor) -> Result<Vec<RewardPrediction>> {
    let probs: Vec<Vec<f32>> = candle_nn::ops::softmax(logits, D::Minus1)?.to_vec2()?;
    let pt: Vec<f32> = candle_nn::ops::sigmoid(done)?.to_vec1()?;
    Ok(probs
        .iter()
        .zip(pt)
        .map(|(p, t)| RewardPrediction {
            probs: [p[0], p[1], p[2]],
            p_terminal: t,
        })
        .collect())
}

/// The nets as the planner's model over `FRAMES × PIX` byte stacks: the GDM's frame,
/// the RP's prediction on it. Noise planes come from the planner's RNG.
impl WorldModel for Nets {
    type State = Vec<u8>;

    fn num_actions(&self) -> usize {
        self.num_actions
    }

    fn expand(
        &self,
        states: &[Vec<u8>],
        actions: &[usize],
        rng: &mut Pcg64,
    ) -> BlockResult<Vec<Transition<Vec<u8>>>> {
        let flat = states.concat();
        let noise = draw_noise(rng, actions.len(), SIDE);
        let (frames, preds) = self.dream(&flat, actions, noise)?;
        Ok(transitions(&flat, &frames, preds))
    }

    /// One encoder pass per parent serves all of its children (the encoder never sees
    /// the action), with one noise plane per parent, shared by its children; from two
    /// parents on, the decoder's shares of the skips and the actions are computed once
    /// per parent and once per action too ([`Gdm::decode_children`]).
    fn expand_children(
        &self,
        parents: &[Vec<u8>],
        actions: &[usize],
        rng: &mut Pcg64,
    ) -> BlockResult<Vec<Transition<Vec<u8>>>> {
        let flat = parents.concat();
        let noise = draw_noise(rng, parents.len(), SIDE);
        let (frames, preds) = self.children_timed(&flat, &[], actions, noise)?;
        let states = each_repeated(parents.iter().map(Vec::as_slice), actions.len());
        Ok(transitions(&states, &frames, preds))
    }
}

impl Nets {
    /// Every one of `actions` from each of the frame stacks `parents` (`p` of them, one
    /// after another), parent by parent: the `p · k` generated frames and the RP's
    /// predictions, with the encoder run once per parent (on its noise plane: `noise` is
    /// `p` planes, a parent's children share it) and the decoder's shares split
    /// ([`crate::nets::gdm::Gdm::decode_children`]) from two parents on. `absences` as in
    /// [`Nets::generate_timed`], one per parent. What a tree level asks, in process and
    /// on the server's model worker.
    pub fn children_timed(
        &self,
        parents: &[u8],
        absences: &[Option<Absence>],
        actions: &[usize],
        noise: Vec<f32>,
    ) -> Result<(Vec<u8>, Vec<RewardPrediction>)> {
        let (p, k) = (parents.len() / (FRAMES * PIX), actions.len());
        let dev = &self.dev;
        let x = signed_frames(parents, p, FRAMES, SIDE, dev)?;
        let planes = self.prior(parents, absences, noise);
        let z = Tensor::from_vec(planes, (p, 1, SIDE, SIDE), dev)?;
        let encoded = self.gdm.encode(&x, &z)?;
        let acts: Vec<usize> = (0..p).flat_map(|_| actions.iter().copied()).collect();
        // The children's decoder pays for its split sums from a level of 2 states on
        // (`model_speed`'s decoder rows; server/README.md, "A tree level's work").
        let next = if p > 1 {
            self.gdm.decode_children(&encoded, actions)?
        } else {
            let onehot = one_hot(&acts, self.num_actions, dev)?;
            self.gdm.decode(&encoded.repeat_each(k)?, &onehot)?
        };
        let frames = to_u8_frames(&next)?;
        let states = each_repeated(parents.chunks(FRAMES * PIX), k);
        let preds = self.predict_rewards(&states, &acts, &frames)?;
        Ok((frames, preds))
    }
}

/// Q or Q′ of [`Nets`] as a [`ValueFn`].
pub struct LeafValues<'a> {
    nets: &'a Nets,
    leaf: Leaf,
}

impl ValueFn<Vec<u8>> for LeafValues<'_> {
    fn values(&self, states: &[Vec<u8>]) -> BlockResult<Vec<Vec<f32>>> {
        Ok(self.nets.q_values(self.leaf, &states.concat())?)
    }
}

#[cfg(test)]
impl Nets {
    /// The config of [`Nets::seeded_small`].
    pub(crate) const SMALL: NetConfig = NetConfig {
        ngf: 8,
        gdm_residual: true,
        gdm_delta_scale: 2.0,
        gdm_noise_std: 0.1,
        gdm_delta_shrink: 0.0,
        gdm_serve_hazard: 0.0,
        gdm_serve_directions: [0.0; 4],
        gdm_serve_clock: super::latent::Clock {
            after_point: [0.0; super::latent::CLOCK_LEN],
            after_reset: [0.0; super::latent::CLOCK_LEN],
        },
    };

    /// Small nets ([`Nets::SMALL`]) with weights drawn from `seed`, for tests.
    pub(crate) fn seeded_small(seed: u64) -> Nets {
        Self::seeded_small_latent(seed, 0.0)
    }

    /// [`Nets::seeded_small`] with a serve latent of prior `hazard` (0: none).
    pub(crate) fn seeded_small_latent(seed: u64, hazard: f32) -> Nets {
        Self::seeded_small_with(
            seed,
            &NetConfig {
                gdm_serve_hazard: hazard,
                ..Self::SMALL
            },
        )
    }

    /// Small nets of config `cfg` with weights drawn from `seed`, for tests.
    pub(crate) fn seeded_small_with(seed: u64, cfg: &NetConfig) -> Nets {
        use rand::SeedableRng;
        let nets = Nets::new(cfg, 6, &Device::Cpu, NetVars::default()).expect("small nets");
        let mut rng = Pcg64::seed_from_u64(seed);
        for (_, v) in nets.vars().named() {
            crate::nets::seeded_init(v, &mut rng).expect("init");
        }
        nets
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// The shared-encoder expansion is the plain one with each parent's noise plane
    /// given to all of its children: frames within one quantisation level (batched GEMMs
    /// round differently), reward predictions within 1e-4.
    /// With a serve latent too (the third parent, an empty playfield, hides the ball):
    /// both paths draw its bit from the same plane. With one parent (the plain decoder on
    /// the shared encoding) and three (the children's decoder).
    #[test]
    fn children_share_their_parent_encoding_and_noise() {
        for hazard in [0.0, 0.5] {
            for n in [1, 3] {
                children_share_their_parents(&Nets::seeded_small_latent(3, hazard), n);
            }
        }
    }

    fn children_share_their_parents(nets: &Nets, n: usize) {
        let mut parents: Vec<Vec<u8>> = (0..2)
            .map(|p| {
                (0..FRAMES * PIX)
                    .map(|i| ((i * 7 + p * 91) % 256) as u8)
                    .collect()
            })
            .collect();
        parents.push(vec![crate::env::objects::BACKGROUND; FRAMES * PIX]);
        parents.truncate(n);
        let actions = [0, 2, 3];
        let shared = nets
            .expand_children(&parents, &actions, &mut Pcg64::seed_from_u64(9))
            .unwrap();
        // The same noise, drawn per parent and repeated per child, through the whole net.
        let planes = draw_noise(&mut Pcg64::seed_from_u64(9), parents.len(), SIDE);
        let mut states = Vec::new();
        let mut noise = Vec::new();
        let mut acts = Vec::new();
        for (p, parent) in parents.iter().enumerate() {
            for &a in &actions {
                states.extend_from_slice(parent);
                noise.extend_from_slice(&planes[p * PIX..(p + 1) * PIX]);
                acts.push(a);
            }
        }
        let (frames, preds) = nets.dream(&states, &acts, noise).unwrap();
        let plain = transitions(&states, &frames, preds);
        assert_eq!(shared.len(), 3 * n);
        for (s, q) in shared.iter().zip(&plain) {
            let off = s
                .next
                .iter()
                .zip(&q.next)
                .filter(|(x, y)| x.abs_diff(**y) > 1)
                .count();
            assert_eq!(off, 0);
            for (x, y) in s.outcome.probs.iter().zip(q.outcome.probs) {
                assert!((x - y).abs() < 1e-4);
            }
        }
    }

    /// A latent GDM is the plain one fed the bit as an offset of the noise plane: ±1
    /// after the plane's scaling, +1 where the plane's first value falls under the
    /// prior's quantile; a stack that shows the ball takes none.
    #[test]
    fn the_served_latent_feeds_the_drawn_bit_to_the_gdm() {
        let (latent, plain) = (
            Nets::seeded_small_latent(5, 0.5),
            Nets::seeded_small_latent(5, 0.0),
        );
        let hidden = vec![crate::env::objects::BACKGROUND; FRAMES * PIX];
        let plane = |first: f32| {
            let mut p = draw_noise(&mut Pcg64::seed_from_u64(2), 1, SIDE);
            p[0] = first;
            p
        };
        let shifted = |p: Vec<f32>, by: f32| p.iter().map(|x| x + by / 0.1).collect();
        let comes = latent.generate(&hidden, &[1], plane(-3.0)).unwrap();
        let waits = latent.generate(&hidden, &[1], plane(3.0)).unwrap();
        assert_eq!(
            comes,
            plain
                .generate(&hidden, &[1], shifted(plane(-3.0), 1.0))
                .unwrap()
        );
        assert_eq!(
            waits,
            plain
                .generate(&hidden, &[1], shifted(plane(3.0), -1.0))
                .unwrap()
        );
        assert_ne!(comes, waits, "the bit reaches the frame");
        let mut shown = hidden.clone();
        shown[(FRAMES - 1) * PIX + 40 * SIDE + 40] = 236;
        assert_eq!(
            latent.generate(&shown, &[1], plane(-3.0)).unwrap(),
            plain.generate(&shown, &[1], plane(-3.0)).unwrap()
        );
    }
}
