//! The learned model as the server hosts it: loaded from a checkpoint or an exported
//! model directory, run by one worker thread that micro-batches every request in flight
//! (dream steps and planner levels from all clients) into shared model calls.

use crate::blocks::{BlockError, BlockResult, Dynamics, RewardModel, RewardPrediction, ValueFn};
use crate::ckpt::{self, Checkpoint, CkptError, Meta};
use crate::learn::nets::{Agent, FRAMES, PIX, SIDE};
use crate::nets::{one_hot, signed_frames, standard_normal, to_u8_frames};
use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_pcg::Pcg64;
use std::cell::RefCell;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::time::Duration;

/// The nets a served model needs (a shipped model holds only these).
pub const SERVED_NETS: [&str; 4] = ["q", "q_prime", "gdm", "rp"];

/// A trained model: the agent's nets and the checkpoint's metadata.
pub struct ServedModel {
    /// The nets (critic and target net stay at their initial values: unused here).
    pub agent: Agent,
    /// Training metadata.
    pub meta: Meta,
    /// Where it was loaded from.
    pub path: PathBuf,
}

fn invalid(path: &Path, message: impl Into<String>) -> CkptError {
    CkptError::Invalid {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Copies the [`SERVED_NETS`] of `ck` (loaded from `dir`) into `agent`, f16 weights
/// widened to the nets' f32 (`ckpt::load_into`).
pub fn load_served_nets(agent: &Agent, ck: &Checkpoint, dir: &Path) -> Result<(), CkptError> {
    for name in SERVED_NETS {
        let vars = agent
            .var_map(name)
            .ok_or_else(|| invalid(dir, format!("no net {name}")))?;
        let tensors = ck
            .tensors
            .get(name)
            .ok_or_else(|| invalid(dir, format!("lacks {name}.safetensors")))?;
        ckpt::load_into(vars, tensors, name)?;
    }
    Ok(())
}

impl ServedModel {
    /// A model from nets in memory (tests, benchmarks).
    pub fn new(agent: Agent, meta: Meta, path: PathBuf) -> Self {
        ServedModel { agent, meta, path }
    }

    /// Loads a model directory (exported by `gats-train export`) or a training run.
    /// Weights stored as f16 are widened to f32.
    pub fn load(dir: &Path) -> Result<Self, CkptError> {
        let ck = Checkpoint::load(dir, &SERVED_NETS, &[])?;
        let mut rng = Pcg64::seed_from_u64(0);
        let agent = Agent::new(&ck.meta.config, ck.meta.num_actions, &Device::Cpu, &mut rng)
            .map_err(|e| invalid(dir, format!("cannot build the nets of its config: {e}")))?;
        load_served_nets(&agent, &ck, dir)?;
        Ok(ServedModel {
            agent,
            meta: ck.meta,
            path: dir.to_path_buf(),
        })
    }

    /// Actions of the nets.
    pub fn num_actions(&self) -> usize {
        self.agent.num_actions
    }

    /// One GDM + RP step for each `(states[i], actions[i])` with the given noise planes:
    /// the generated frames (`n × PIX`) and the reward model's predictions on them.
    pub fn dream(
        &self,
        states: &[u8],
        actions: &[usize],
        noise: Vec<f32>,
    ) -> candle_core::Result<(Vec<u8>, Vec<RewardPrediction>)> {
        let a = &self.agent;
        let n = actions.len();
        let dev = &a.dev;
        let x = signed_frames(states, n, FRAMES, SIDE, dev)?;
        let z = Tensor::from_vec(noise, (n, 1, SIDE, SIDE), dev)?;
        let act = one_hot(actions, a.num_actions, dev)?;
        let frames = to_u8_frames(&a.gdm.forward(&x, &act, &z)?)?;
        // The reward model sees the frame as the client will (quantised), as in planning.
        let next = signed_frames(&frames, n, 1, SIDE, dev)?;
        let (logits, done) = a.rp.forward(&x, &next, &act)?;
        let preds = crate::learn::nets::predictions(&logits, &done)?;
        Ok((frames, preds))
    }
}

/// Noise planes for `n` dream steps, drawn from `rng` (so a seed fixes a dream).
pub fn draw_noise(rng: &mut Pcg64, n: usize) -> Vec<f32> {
    (0..n * PIX).map(|_| standard_normal(rng)).collect()
}

/// Input of dream steps: frame stacks, actions, noise planes.
pub struct DreamIn {
    /// `n × FRAMES × PIX` bytes.
    pub states: Vec<u8>,
    /// `n` actions.
    pub actions: Vec<usize>,
    /// `n × PIX` standard normals.
    pub noise: Vec<f32>,
}

/// Output of dream steps.
pub struct DreamOut {
    /// `n × PIX` generated frames.
    pub frames: Vec<u8>,
    /// `n` reward predictions.
    pub preds: Vec<RewardPrediction>,
}

type ValuesTx = Sender<Result<Vec<Vec<f32>>, String>>;

enum Job {
    Dream(DreamIn, Sender<Result<DreamOut, String>>),
    Values(Vec<u8>, bool, ValuesTx),
}

/// Transitions a dynamics step made, with their reward predictions.
type StepCache = Option<(Vec<Vec<u8>>, Vec<RewardPrediction>)>;

/// Most states put into one batched call.
const MAX_BATCH: usize = 256;

/// A handle on the model worker; cheap to share between request threads.
pub struct ModelHandle {
    tx: Sender<Job>,
    num_actions: usize,
    batches: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

impl ModelHandle {
    /// Starts the worker thread that owns `model`.
    pub fn spawn(model: ServedModel) -> std::io::Result<Self> {
        let (tx, rx) = mpsc::channel();
        let num_actions = model.num_actions();
        let batches = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        let counter = batches.clone();
        std::thread::Builder::new()
            .name("gats-model".into())
            .spawn(move || worker(&model, &rx, &counter))?;
        Ok(ModelHandle {
            tx,
            num_actions,
            batches,
        })
    }

    /// Batched model calls made so far (one per group of jobs served together).
    pub fn batches(&self) -> u64 {
        self.batches.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Actions of the model.
    pub fn num_actions(&self) -> usize {
        self.num_actions
    }

    /// Dream steps, batched with whatever else is in flight.
    pub fn dream(&self, input: DreamIn) -> Result<DreamOut, String> {
        self.ask(|tx| Job::Dream(input, tx))
    }

    /// Queues the job `make` builds around a reply channel, and waits for the reply.
    fn ask<T>(&self, make: impl FnOnce(Sender<Result<T, String>>) -> Job) -> Result<T, String> {
        const STOPPED: &str = "model worker stopped";
        let (tx, rx) = mpsc::channel();
        self.tx.send(make(tx)).map_err(|_| STOPPED.to_string())?;
        rx.recv().map_err(|_| STOPPED.to_string())?
    }

    /// Q (or Q′) values of frame stacks, batched with whatever else is in flight.
    pub fn values(&self, states: Vec<u8>, q_prime: bool) -> Result<Vec<Vec<f32>>, String> {
        self.ask(|tx| Job::Values(states, q_prime, tx))
    }
}

fn job_states(j: &Job) -> usize {
    match j {
        Job::Dream(d, _) => d.actions.len(),
        Job::Values(s, _, _) => s.len() / (FRAMES * PIX),
    }
}

/// Takes every job in flight (up to [`MAX_BATCH`] states), runs the dream jobs as one
/// GDM+RP call and the value jobs as one call per net, and answers each.
fn worker(model: &ServedModel, rx: &Receiver<Job>, batches: &std::sync::atomic::AtomicU64) {
    while let Ok(first) = rx.recv() {
        let mut n = job_states(&first);
        let mut jobs = vec![first];
        // Drain what is queued; when others are arriving, give stragglers a moment.
        let mut linger = Duration::ZERO;
        while n < MAX_BATCH {
            match rx.recv_timeout(linger) {
                Ok(j) => {
                    n += job_states(&j);
                    jobs.push(j);
                    linger = Duration::from_micros(100);
                }
                Err(RecvTimeoutError::Timeout) => break,
                Err(RecvTimeoutError::Disconnected) => break,
            }
        }
        batches.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        // A panic inside candle drops this batch's reply channels (those callers get an
        // error) but must not stop the worker for everyone else.
        let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| run_batch(model, jobs)));
    }
}

fn run_batch(model: &ServedModel, jobs: Vec<Job>) {
    let mut dreams = Vec::new();
    let mut values: [Vec<(Vec<u8>, ValuesTx)>; 2] = [vec![], vec![]];
    for j in jobs {
        match j {
            Job::Dream(d, tx) => dreams.push((d, tx)),
            Job::Values(s, qp, tx) => values[usize::from(qp)].push((s, tx)),
        }
    }
    if !dreams.is_empty() {
        let mut states = Vec::new();
        let mut actions = Vec::new();
        let mut noise = Vec::new();
        for (d, _) in &dreams {
            states.extend_from_slice(&d.states);
            actions.extend_from_slice(&d.actions);
            noise.extend_from_slice(&d.noise);
        }
        match model.dream(&states, &actions, noise) {
            Ok((frames, preds)) => {
                let mut at = 0;
                for (d, tx) in dreams {
                    let k = d.actions.len();
                    let _ = tx.send(Ok(DreamOut {
                        frames: frames[at * PIX..(at + k) * PIX].to_vec(),
                        preds: preds[at..at + k].to_vec(),
                    }));
                    at += k;
                }
            }
            Err(e) => {
                for (_, tx) in dreams {
                    let _ = tx.send(Err(format!("model: {e}")));
                }
            }
        }
    }
    for (qp, group) in values.into_iter().enumerate() {
        if group.is_empty() {
            continue;
        }
        let a = &model.agent;
        let net = if qp == 1 { &a.q_prime } else { &a.q };
        let states: Vec<u8> = group.iter().flat_map(|(s, _)| s.iter().copied()).collect();
        match a.q_values(net, &states) {
            Ok(all) => {
                let mut at = 0;
                for (s, tx) in group {
                    let k = s.len() / (FRAMES * PIX);
                    let _ = tx.send(Ok(all[at..at + k].to_vec()));
                    at += k;
                }
            }
            Err(e) => {
                for (_, tx) in group {
                    let _ = tx.send(Err(format!("model: {e}")));
                }
            }
        }
    }
}

/// The served model as planning blocks over `FRAMES × PIX` stacks, every call going
/// through the worker. `next_states` computes the rewards too; `predict` hands them out.
pub struct Remote<'a> {
    handle: &'a ModelHandle,
    cache: RefCell<StepCache>,
    q_prime: bool,
}

impl<'a> Remote<'a> {
    /// Blocks on `handle`; leaves valued by Q′ when `q_prime`.
    pub fn new(handle: &'a ModelHandle, q_prime: bool) -> Self {
        Remote {
            handle,
            cache: RefCell::new(None),
            q_prime,
        }
    }

    /// The reward half, sharing this dynamics' cache.
    pub fn rewards(&self) -> RemoteRewards<'_, 'a> {
        RemoteRewards(self)
    }
}

fn model_err(e: String) -> BlockError {
    BlockError::Shape(e)
}

impl Dynamics for &Remote<'_> {
    type State = Vec<u8>;

    fn num_actions(&self) -> usize {
        self.handle.num_actions()
    }

    fn next_states(
        &mut self,
        states: &[Vec<u8>],
        actions: &[usize],
        rng: &mut Pcg64,
    ) -> BlockResult<Vec<Vec<u8>>> {
        let n = states.len();
        let out = self
            .handle
            .dream(DreamIn {
                states: states.concat(),
                actions: actions.to_vec(),
                noise: draw_noise(rng, n),
            })
            .map_err(model_err)?;
        let next: Vec<Vec<u8>> = states
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let mut v = s[PIX..].to_vec();
                v.extend_from_slice(&out.frames[i * PIX..(i + 1) * PIX]);
                v
            })
            .collect();
        *self.cache.borrow_mut() = Some((next.clone(), out.preds));
        Ok(next)
    }
}

/// The reward half of [`Remote`].
pub struct RemoteRewards<'r, 'a>(&'r Remote<'a>);

impl RewardModel<Vec<u8>> for RemoteRewards<'_, '_> {
    fn predict(
        &mut self,
        _states: &[Vec<u8>],
        _actions: &[usize],
        next: &[Vec<u8>],
    ) -> BlockResult<Vec<RewardPrediction>> {
        match self.0.cache.borrow_mut().take() {
            Some((cached, preds)) if cached.as_slice() == next => Ok(preds),
            _ => Err(BlockError::Shape(
                "rewards are predicted with the dynamics step that made the states".into(),
            )),
        }
    }
}

impl ValueFn<Vec<u8>> for &Remote<'_> {
    fn values(&mut self, states: &[Vec<u8>]) -> BlockResult<Vec<Vec<f32>>> {
        self.handle
            .values(states.concat(), self.q_prime)
            .map_err(model_err)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::Config;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        config: Config,
    }

    fn small_model() -> ServedModel {
        let config = Cli::parse_from(["t", "--ngf", "8"]).config;
        let mut rng = Pcg64::seed_from_u64(5);
        let agent = Agent::new(&config, 6, &Device::Cpu, &mut rng).unwrap();
        let meta = Meta {
            format: ckpt::FORMAT,
            gats_version: "test".into(),
            config,
            num_actions: 6,
            step: 0,
            episodes: 0,
            model_updates: 0,
            episode_return: 0.0,
            episode_len: 0,
            rng,
            optim_steps: vec![],
            wall_s: 0.0,
            fidelity: None,
        };
        ServedModel::new(agent, meta, PathBuf::from("memory"))
    }

    fn input(i: usize) -> DreamIn {
        let mut rng = Pcg64::seed_from_u64(i as u64);
        DreamIn {
            states: (0..FRAMES * PIX)
                .map(|j| ((i * 31 + j * 7) % 256) as u8)
                .collect(),
            actions: vec![i % 6],
            noise: draw_noise(&mut rng, 1),
        }
    }

    /// Concurrent requests share model calls, and sharing changes no answer: each
    /// request's frame and reward prediction are those it gets alone.
    #[test]
    fn concurrent_dream_steps_are_batched_without_changing_results() {
        let handle = ModelHandle::spawn(small_model()).unwrap();
        let alone: Vec<DreamOut> = (0..12).map(|i| handle.dream(input(i)).unwrap()).collect();
        assert_eq!(handle.batches(), 12);
        let barrier = std::sync::Barrier::new(12);
        let together: Vec<DreamOut> = std::thread::scope(|s| {
            let hs: Vec<_> = (0..12)
                .map(|i| {
                    let (h, b) = (&handle, &barrier);
                    s.spawn(move || {
                        b.wait();
                        h.dream(input(i)).unwrap()
                    })
                })
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        let shared = handle.batches() - 12;
        assert!(
            shared < 12,
            "12 concurrent requests took {shared} model calls"
        );
        for (a, b) in alone.iter().zip(&together) {
            // Batched GEMMs may round differently; frames are u8, so allow one level.
            let off = a
                .frames
                .iter()
                .zip(&b.frames)
                .filter(|(x, y)| x.abs_diff(**y) > 1)
                .count();
            assert_eq!(off, 0, "frames differ by more than one level");
            for (p, q) in a.preds[0].probs.iter().zip(b.preds[0].probs) {
                assert!((p - q).abs() < 1e-3, "{:?} vs {:?}", a.preds, b.preds);
            }
        }
        // Values go through the same worker.
        let v = handle.values(input(0).states, true).unwrap();
        assert_eq!((v.len(), v[0].len()), (1, 6));
    }
}
