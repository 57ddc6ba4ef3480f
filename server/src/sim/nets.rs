//! The learned nets as the served simulator: one worker thread owns the [`Nets`] and
//! micro-batches every request in flight (dream steps and planner levels from all
//! clients) into shared model calls.

use super::{stack_of, Simulator};
use crate::env::objects::Absence;
use crate::env::AtariEnv;
use crate::nets::bundle::{each_repeated, transitions};
use crate::nets::{draw_noise, Leaf, Nets, ServedMeta, FRAMES, PIX, SIDE};
use crate::plan::blocks::{BlockError, BlockResult, RewardPrediction, Transition, WorldModel};
use gats_schemas::ModelInfo;
use rand_pcg::Pcg64;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// How long a job may wait in the worker's queue by default: a client's default timeout.
pub const DEFAULT_JOB_TIMEOUT: Duration = Duration::from_secs(10);

/// Input of dream steps: frame stacks, actions, noise planes.
pub struct DreamIn {
    /// `n × FRAMES × PIX` bytes.
    pub states: Vec<u8>,
    /// How long each state's ball has been gone, where known: `n` of them, or none.
    pub absences: Vec<Option<Absence>>,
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

/// Why a job got no answer from the nets.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JobError {
    /// The worker thread is gone.
    #[error("model worker stopped")]
    Stopped,
    /// The job waited in the queue past its deadline and was dropped unrun.
    #[error("the model is overloaded: the job was dropped {0:?} past its deadline")]
    Expired(Duration),
    /// The nets failed.
    #[error("model: {0}")]
    Model(String),
}

impl From<JobError> for BlockError {
    fn from(e: JobError) -> BlockError {
        match e {
            JobError::Expired(_) => BlockError::Overloaded(e.to_string()),
            _ => BlockError::Worker(e.to_string()),
        }
    }
}

type Reply<T> = Sender<Result<T, JobError>>;
type ValuesTx = Reply<Vec<Vec<f32>>>;

/// Value jobs of one net: their stacks and reply channels.
type ValueJobs = Vec<(Vec<u8>, ValuesTx)>;

enum Work {
    Dream(DreamIn, Reply<DreamOut>),
    /// A tree level ([`Nets::children_timed`]): `states` and `absences` are the parents,
    /// `actions` what each of them takes, `noise` one plane per parent.
    Children(DreamIn, Reply<DreamOut>),
    Values(Vec<u8>, Leaf, ValuesTx),
}

/// A job and when it stops being worth running.
struct Job {
    work: Work,
    deadline: Instant,
}

/// Most states put into one batched call.
const MAX_BATCH: usize = 256;

/// How long the worker waits for another job before it runs what it has.
const LINGER: Duration = Duration::from_micros(100);

/// How long it waits by default for the next of the steps a batch request announced.
pub const DEFAULT_ANNOUNCED_WAIT: Duration = Duration::from_millis(5);

/// What the worker knows of announced steps: how many are still to come, and how long
/// to wait for each.
struct Announced {
    steps: AtomicUsize,
    wait_us: AtomicU64,
}

impl Announced {
    /// Counts a dream job's steps off the announced ones.
    fn take(&self, job: &Job) {
        if let Work::Dream(d, _) = &job.work {
            let k = d.actions.len();
            let _ = self
                .steps
                .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |e| {
                    Some(e.saturating_sub(k))
                });
        }
    }

    /// How long to wait for the next job, if steps are still announced.
    fn wait(&self) -> Option<Duration> {
        (self.steps.load(Ordering::Relaxed) > 0)
            .then(|| Duration::from_micros(self.wait_us.load(Ordering::Relaxed)))
    }
}

/// The served nets: a handle on their worker thread, shared by every request thread.
pub struct NetSim {
    // The sender is behind a lock: `mpsc::Sender` is `Sync` only since Rust 1.72, and
    // the lock is held for a queue push.
    tx: Mutex<Sender<Job>>,
    job_timeout: Duration,
    num_actions: usize,
    batches: Arc<AtomicU64>,
    /// Dream steps announced by batch requests ([`Simulator::expect`]) and not yet taken,
    /// shared with the worker.
    announced: Arc<Announced>,
    meta: ServedMeta,
    path: PathBuf,
    /// The nets' digest ([`Nets::digest`]).
    nets_digest: String,
    /// What a plan's leaves take ([`NetSim::with_leaves`]).
    leaves: Leaf,
}

impl NetSim {
    /// Starts the worker thread that owns `nets` (trained as `meta` says, loaded from
    /// `path`).
    pub fn spawn(nets: Nets, meta: ServedMeta, path: &Path) -> std::io::Result<Self> {
        let digest = nets.digest();
        let (tx, rx) = mpsc::channel();
        let num_actions = nets.num_actions;
        let batches = Arc::new(AtomicU64::new(0));
        let announced = Arc::new(Announced {
            steps: AtomicUsize::new(0),
            wait_us: AtomicU64::new(DEFAULT_ANNOUNCED_WAIT.as_micros() as u64),
        });
        let (counter, to_come) = (batches.clone(), announced.clone());
        std::thread::Builder::new()
            .name("gats-model".into())
            .spawn(move || worker(&nets, &rx, &counter, &to_come))?;
        Ok(NetSim {
            tx: Mutex::new(tx),
            job_timeout: DEFAULT_JOB_TIMEOUT,
            num_actions,
            batches,
            announced,
            meta,
            path: path.to_path_buf(),
            nets_digest: digest,
            leaves: Leaf::Q,
        })
    }

    /// The values a plan's leaves take: Q (the default, as `gats-serve`'s) or Q′ (the
    /// paper's; server/README.md has why Q is the default).
    pub fn with_leaves(mut self, leaves: Leaf) -> Self {
        self.leaves = leaves;
        self
    }

    /// What identifies how this model plans: the nets' digest, with Q′ at the leaves (as
    /// every server's before the choice); a digest of it and the leaves' name with Q (the
    /// same nets plan otherwise then).
    fn digest(&self) -> String {
        match self.leaves {
            Leaf::QPrime => self.nets_digest.clone(),
            other => format!(
                "{:x}",
                md5::compute(format!("{} leaves {}", self.nets_digest, other.name()))
            ),
        }
    }

    /// Loads a model directory or a training run ([`Nets::load`]) and starts its worker.
    pub fn load(dir: &Path) -> anyhow::Result<Self> {
        let (nets, meta) = Nets::load(dir)?;
        Ok(NetSim::spawn(nets, meta, dir)?)
    }

    /// Jobs queued longer than `timeout` are dropped unrun (their callers get
    /// [`JobError::Expired`]): under overload, work whose client has given up is not done.
    pub fn with_job_timeout(mut self, timeout: Duration) -> Self {
        self.job_timeout = timeout;
        self
    }

    /// How long the worker waits for each next step a batch request announced before it
    /// runs what it has ([`DEFAULT_ANNOUNCED_WAIT`]); a step that never comes costs this
    /// once.
    pub fn with_announced_wait(self, wait: Duration) -> Self {
        self.announced
            .wait_us
            .store(wait.as_micros() as u64, Ordering::Relaxed);
        self
    }

    /// What the model's `meta.json` says.
    pub fn meta(&self) -> &ServedMeta {
        &self.meta
    }

    /// Batched model calls made so far (one per group of jobs served together).
    pub fn batches(&self) -> u64 {
        self.batches.load(Ordering::Relaxed)
    }

    /// Dream steps, batched with whatever else is in flight.
    pub fn dream(&self, input: DreamIn) -> Result<DreamOut, JobError> {
        self.ask(|tx| Work::Dream(input, tx))
    }

    /// Queues the work `make` builds around a reply channel, and waits for the reply.
    fn ask<T>(&self, make: impl FnOnce(Reply<T>) -> Work) -> Result<T, JobError> {
        let (tx, rx) = mpsc::channel();
        let job = Job {
            work: make(tx),
            deadline: Instant::now() + self.job_timeout,
        };
        self.tx
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .send(job)
            .map_err(|_| JobError::Stopped)?;
        rx.recv().map_err(|_| JobError::Stopped)?
    }

    /// Q (or Q′) values of frame stacks, batched with whatever else is in flight.
    pub fn values(&self, states: Vec<u8>, leaf: Leaf) -> Result<Vec<Vec<f32>>, JobError> {
        self.ask(|tx| Work::Values(states, leaf, tx))
    }
}

fn job_states(j: &Job) -> usize {
    match &j.work {
        Work::Dream(d, _) => d.actions.len(),
        Work::Children(c, _) => c.states.len() / (FRAMES * PIX) * c.actions.len(),
        Work::Values(s, _, _) => s.len() / (FRAMES * PIX),
    }
}

/// Takes every job in flight (up to [`MAX_BATCH`] states), runs the dream jobs as one
/// GDM+RP call and the value jobs as one call per net, and answers each.
fn worker(nets: &Nets, rx: &Receiver<Job>, batches: &AtomicU64, announced: &Announced) {
    while let Ok(first) = rx.recv() {
        let arrived = Instant::now();
        let mut n = job_states(&first);
        announced.take(&first);
        let mut jobs = vec![first];
        // Drain what is queued; when others are arriving, give stragglers a moment, and
        // wait longer for steps a batch request announced: its threads reach the queue
        // over a millisecond or more on a loaded machine, and a 32-env vector step used to
        // run as model calls of 31 and 1, or 28 and 4.
        let mut linger = Duration::ZERO;
        while n < MAX_BATCH {
            let awaited = announced.wait();
            match rx.recv_timeout(awaited.unwrap_or(linger)) {
                Ok(j) => {
                    n += job_states(&j);
                    announced.take(&j);
                    jobs.push(j);
                    linger = LINGER;
                }
                Err(RecvTimeoutError::Timeout) => {
                    // Announced steps that never came (an op refused before the model).
                    if awaited.is_some() {
                        announced.steps.store(0, Ordering::Relaxed);
                    }
                    break;
                }
                Err(RecvTimeoutError::Disconnected) => break,
            }
        }
        batches.fetch_add(1, Ordering::Relaxed);
        let (jobs_n, gathered) = (jobs.len(), arrived.elapsed());
        // A panic inside candle drops this batch's reply channels (those callers get an
        // error) but must not stop the worker for everyone else.
        let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| run_batch(nets, jobs)));
        tracing::debug!(
            jobs = jobs_n,
            states = n,
            gathered_us = gathered.as_micros() as u64,
            ran_us = arrived.elapsed().saturating_sub(gathered).as_micros() as u64,
            "model call"
        );
    }
}

fn run_batch(nets: &Nets, jobs: Vec<Job>) {
    let mut dreams = Vec::new();
    let mut values: Vec<(Leaf, ValueJobs)> = vec![(Leaf::Q, vec![]), (Leaf::QPrime, vec![])];
    let now = Instant::now();
    for j in jobs {
        if j.deadline < now {
            let late = JobError::Expired(now.saturating_duration_since(j.deadline));
            match j.work {
                Work::Dream(_, tx) | Work::Children(_, tx) => drop(tx.send(Err(late))),
                Work::Values(_, _, tx) => drop(tx.send(Err(late))),
            }
            continue;
        }
        match j.work {
            Work::Dream(d, tx) => dreams.push((d, tx)),
            Work::Children(c, tx) => {
                let out = nets
                    .children_timed(&c.states, &c.absences, &c.actions, c.noise)
                    .map(|(frames, preds)| DreamOut { frames, preds })
                    .map_err(|e| JobError::Model(e.to_string()));
                let _ = tx.send(out);
            }
            Work::Values(s, leaf, tx) => {
                if let Some((_, group)) = values.iter_mut().find(|(l, _)| *l == leaf) {
                    group.push((s, tx));
                }
            }
        }
    }
    if !dreams.is_empty() {
        let mut states = Vec::new();
        let mut absences = Vec::new();
        let mut actions = Vec::new();
        let mut noise = Vec::new();
        for (d, _) in &dreams {
            states.extend_from_slice(&d.states);
            let n = d.actions.len();
            absences.extend(
                d.absences
                    .iter()
                    .copied()
                    .chain(std::iter::repeat(None))
                    .take(n),
            );
            actions.extend_from_slice(&d.actions);
            noise.extend_from_slice(&d.noise);
        }
        match nets.dream_timed(&states, &absences, &actions, noise) {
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
                    let _ = tx.send(Err(JobError::Model(e.to_string())));
                }
            }
        }
    }
    for (leaf, group) in values {
        if group.is_empty() {
            continue;
        }
        let states: Vec<u8> = group.iter().flat_map(|(s, _)| s.iter().copied()).collect();
        match nets.q_values(leaf, &states) {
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
                    let _ = tx.send(Err(JobError::Model(e.to_string())));
                }
            }
        }
    }
}

/// A state of the nets' dream: its frames, and how long the ball has been gone where the
/// dream knows it (from the real env it started from, then from its own frames): the
/// serve latent's clock reads it.
#[derive(Debug, Clone, PartialEq)]
pub struct NetState {
    /// `FRAMES × PIX` bytes, oldest frame first.
    pub stack: Vec<u8>,
    /// How long the ball has been gone.
    pub absence: Option<Absence>,
}

impl NetState {
    /// The state a frame stack stands for: how long the ball has been gone is known
    /// only where one of its frames shows it.
    pub fn of_frames(stack: Vec<u8>) -> NetState {
        NetState {
            absence: Absence::of_stack(&stack),
            stack,
        }
    }
}

/// The states' frame stacks, one after another.
fn stacks(states: &[NetState]) -> Vec<u8> {
    let mut out = Vec::with_capacity(states.len() * FRAMES * PIX);
    for s in states {
        out.extend_from_slice(&s.stack);
    }
    out
}

impl WorldModel for NetSim {
    type State = NetState;

    fn num_actions(&self) -> usize {
        self.num_actions
    }

    fn expand(
        &self,
        states: &[NetState],
        actions: &[usize],
        rng: &mut Pcg64,
    ) -> BlockResult<Vec<Transition<NetState>>> {
        // Jobs of at most MAX_BATCH states: one huge plan level never becomes one huge
        // model call (and allocation) on the worker.
        let mut out = Vec::with_capacity(states.len());
        for (chunk, acts) in states.chunks(MAX_BATCH).zip(actions.chunks(MAX_BATCH)) {
            let flat = stacks(chunk);
            let step = self.dream(DreamIn {
                states: flat.clone(),
                absences: chunk.iter().map(|s| s.absence).collect(),
                actions: acts.to_vec(),
                noise: draw_noise(rng, chunk.len(), SIDE),
            })?;
            let next = transitions(&flat, &step.frames, step.preds);
            out.extend(
                next.into_iter()
                    .zip(chunk)
                    .map(|(t, parent)| child(parent, t)),
            );
        }
        Ok(out)
    }

    /// One job per level (of at most [`MAX_BATCH`] children) through
    /// [`Nets::children_timed`]: the GDM's encoder runs once per parent, as in process,
    /// where the plain [`WorldModel::expand_children`] would run the whole GDM per child.
    /// A parent's children share its noise plane.
    fn expand_children(
        &self,
        parents: &[NetState],
        actions: &[usize],
        rng: &mut Pcg64,
    ) -> BlockResult<Vec<Transition<NetState>>> {
        let k = actions.len();
        let mut out = Vec::with_capacity(parents.len() * k);
        if k == 0 {
            return Ok(out);
        }
        for chunk in parents.chunks((MAX_BATCH / k).max(1)) {
            let flat = stacks(chunk);
            let level = DreamIn {
                states: flat,
                absences: chunk.iter().map(|s| s.absence).collect(),
                actions: actions.to_vec(),
                noise: draw_noise(rng, chunk.len(), SIDE),
            };
            let step = self.ask(|tx| Work::Children(level, tx))?;
            let states = each_repeated(chunk.iter().map(|s| s.stack.as_slice()), k);
            let next = transitions(&states, &step.frames, step.preds);
            out.extend(
                next.into_iter()
                    .enumerate()
                    .map(|(i, t)| child(&chunk[i / k], t)),
            );
        }
        Ok(out)
    }
}

/// A dream transition from `parent`, with the child's clock: counted on from the
/// parent's where it knew one, else read from the child's own frames.
fn child(parent: &NetState, t: Transition<Vec<u8>>) -> Transition<NetState> {
    let frame = &t.next[(FRAMES - 1) * PIX..];
    let absence = match parent.absence {
        Some(a) => Some(a.then(frame)),
        None => Absence::of_stack(&t.next),
    };
    Transition {
        next: NetState {
            stack: t.next,
            absence,
        },
        outcome: t.outcome,
    }
}

impl Simulator for NetSim {
    fn expect(&self, steps: usize) {
        self.announced.steps.fetch_add(steps, Ordering::Relaxed);
    }

    fn describe(&self) -> ModelInfo {
        let m = &self.meta;
        ModelInfo {
            kind: "nets".into(),
            // The directory's name: its place on the server's disk is not the clients'.
            path: self
                .path
                .file_name()
                .map_or_else(|| "model".into(), |n| n.to_string_lossy().into_owned()),
            digest: self.digest(),
            gats_version: m.gats_version.clone(),
            train_steps: m.step,
            model_updates: m.model_updates,
            wall_s: m.wall_s,
            train_depth: m.config.depth as u32,
            ngf: m.config.nets.ngf as u32,
            max_plan_depth: 0,
            precision: crate::nets::Precision::current().name().into(),
            leaves: self.leaves.name().into(),
            fidelity: m.fidelity.as_ref().map(flat_figures),
        }
    }

    fn state_of(&self, env: &mut AtariEnv) -> NetState {
        let stack = env.observation();
        match env.ball_absence() {
            Some(a) => NetState {
                stack,
                absence: Some(a),
            },
            None => NetState::of_frames(stack),
        }
    }

    fn state_from_frames(&self, frames: &[u8]) -> Result<NetState, String> {
        stack_of(frames).map(NetState::of_frames)
    }

    fn frames(&self, state: &NetState) -> Vec<u8> {
        state.stack.clone()
    }

    /// Q (the default) or Q′ (the paper's leaf values, trained on generated frames), as
    /// [`NetSim::with_leaves`] set.
    fn leaf_values(&self, states: &[NetState]) -> BlockResult<Vec<Vec<f32>>> {
        let mut out = Vec::with_capacity(states.len());
        for chunk in states.chunks(MAX_BATCH) {
            out.extend(self.values(stacks(chunk), self.leaves)?);
        }
        Ok(out)
    }
}

/// Fidelity figures as `info` carries them: numbers as they are, lists as key_1,
/// key_2, … (per rollout step).
fn flat_figures(f: &serde_json::Value) -> std::collections::BTreeMap<String, f64> {
    let mut out = std::collections::BTreeMap::new();
    for (k, v) in f.as_object().into_iter().flatten() {
        if let Some(x) = v.as_f64() {
            out.insert(k.clone(), x);
        } else if let Some(list) = v.as_array() {
            for (i, x) in list.iter().enumerate() {
                if let Some(x) = x.as_f64() {
                    out.insert(format!("{k}_{}", i + 1), x);
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::ServedConfig;
    use rand::SeedableRng;

    fn small_model() -> NetSim {
        small_model_of(Nets::seeded_small(5))
    }

    fn small_model_of(nets: Nets) -> NetSim {
        let meta = ServedMeta {
            format: crate::ckpt::FORMAT,
            gats_version: "test".into(),
            config: ServedConfig {
                depth: 0,
                nets: Nets::SMALL,
            },
            num_actions: 6,
            step: 0,
            model_updates: 0,
            wall_s: 0.0,
            fidelity: None,
        };
        NetSim::spawn(nets, meta, Path::new("memory")).unwrap()
    }

    fn input(i: usize) -> DreamIn {
        let mut rng = Pcg64::seed_from_u64(i as u64);
        DreamIn {
            states: (0..FRAMES * PIX)
                .map(|j| ((i * 31 + j * 7) % 256) as u8)
                .collect(),
            absences: Vec::new(),
            actions: vec![i % 6],
            noise: draw_noise(&mut rng, 1, SIDE),
        }
    }

    /// A dream state that knows how long its ball has been gone draws the serve from the
    /// clock (here: never before 20 frames, then at once), and its child counts on; a
    /// state from frames alone draws from the flat hazard.
    #[test]
    fn the_dream_serves_by_the_clock_where_it_knows_the_wait() {
        use crate::env::objects::BACKGROUND;
        use crate::nets::latent::{Clock, CLOCK_LEN};
        let mut after_point = [0.0; CLOCK_LEN];
        after_point[20..].fill(1.0);
        let cfg = crate::nets::NetConfig {
            gdm_serve_hazard: 0.5,
            gdm_serve_clock: Clock {
                after_point,
                after_reset: after_point,
            },
            ..Nets::SMALL
        };
        let (nets, twin) = (
            Nets::seeded_small_with(6, &cfg),
            Nets::seeded_small_with(6, &cfg),
        );
        let sim = small_model_of(nets);
        let hidden = vec![BACKGROUND; FRAMES * PIX];
        let gone = |frames| NetState {
            stack: hidden.clone(),
            absence: Some(Absence {
                frames,
                since_reset: false,
            }),
        };
        let std = cfg.gdm_noise_std;
        for (frames, bit) in [(12u16, -1.0f32), (25, 1.0)] {
            for seed in 0..4 {
                let step = |s: NetState| {
                    let mut rng = Pcg64::seed_from_u64(seed);
                    sim.expand(&[s], &[0], &mut rng).unwrap().remove(0)
                };
                let got = step(gone(frames));
                let mut rng = Pcg64::seed_from_u64(seed);
                let forced: Vec<f32> = draw_noise(&mut rng, 1, SIDE)
                    .iter()
                    .map(|x| x + bit / std)
                    .collect();
                let want = twin.generate_planes(&hidden, &[0], forced).unwrap();
                assert_eq!(
                    &got.next.stack[(FRAMES - 1) * PIX..],
                    &want[..],
                    "{frames} frames"
                );
                assert_eq!(
                    got.next.absence,
                    Some(gone(frames).absence.unwrap().then(&want))
                );
            }
        }
        // The bit shows: the two forced frames differ.
        let forced = |bit: f32| {
            let noise = draw_noise(&mut Pcg64::seed_from_u64(0), 1, SIDE);
            let planes = noise.iter().map(|x| x + bit / std).collect();
            twin.generate_planes(&hidden, &[0], planes).unwrap()
        };
        assert_ne!(forced(1.0), forced(-1.0));
        // From frames alone the wait is unknown: the flat hazard, drawn as Nets draws it.
        let plain = NetState::of_frames(hidden.clone());
        assert_eq!(plain.absence, None);
        let mut rng = Pcg64::seed_from_u64(9);
        let got = sim.expand(&[plain], &[0], &mut rng).unwrap().remove(0);
        let mut rng = Pcg64::seed_from_u64(9);
        let want = twin
            .generate(&hidden, &[0], draw_noise(&mut rng, 1, SIDE))
            .unwrap();
        assert_eq!(&got.next.stack[(FRAMES - 1) * PIX..], &want[..]);
    }

    /// A plan's tree level on the server runs as in process: one job, the encoder once
    /// per parent on its own noise plane ([`Nets::children_timed`]), each child's clock
    /// counted on from its parent's; a parent with no clock reads its child's frames.
    #[test]
    fn a_tree_level_is_one_job_with_the_encoder_once_per_parent() {
        let (nets, twin) = (
            Nets::seeded_small_latent(7, 0.3),
            Nets::seeded_small_latent(7, 0.3),
        );
        let sim = small_model_of(nets);
        let parents: Vec<NetState> = (0..3)
            .map(|i| {
                let mut s = NetState::of_frames(input(i).states);
                if i == 1 {
                    s.absence = Some(Absence {
                        frames: 4,
                        since_reset: false,
                    });
                }
                s
            })
            .collect();
        let actions = [0, 2, 3];
        let got = sim
            .expand_children(&parents, &actions, &mut Pcg64::seed_from_u64(3))
            .unwrap();
        assert_eq!(sim.batches(), 1, "one model call for the level");
        let flat = stacks(&parents);
        let absences: Vec<_> = parents.iter().map(|s| s.absence).collect();
        let noise = draw_noise(&mut Pcg64::seed_from_u64(3), parents.len(), SIDE);
        let (frames, preds) = twin
            .children_timed(&flat, &absences, &actions, noise)
            .unwrap();
        assert_eq!(got.len(), parents.len() * actions.len());
        for (i, t) in got.iter().enumerate() {
            let parent = &parents[i / actions.len()];
            let frame = &frames[i * PIX..(i + 1) * PIX];
            assert!(
                &t.next.stack[(FRAMES - 1) * PIX..] == frame,
                "child {i}'s frame"
            );
            assert!(
                t.next.stack[..(FRAMES - 1) * PIX] == parent.stack[PIX..],
                "child {i} keeps its parent's last frames"
            );
            assert_eq!(t.outcome, preds[i], "child {i}'s reward prediction");
            let want = match parent.absence {
                Some(a) => Some(a.then(frame)),
                None => Absence::of_stack(&t.next.stack),
            };
            assert_eq!(t.next.absence, want, "child {i}'s clock");
        }
    }

    /// Concurrent requests share model calls, and sharing changes no answer: each
    /// request's frame and reward prediction are those it gets alone.
    #[test]
    fn concurrent_dream_steps_are_batched_without_changing_results() {
        let handle = small_model();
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
        let v = handle.values(input(0).states, Leaf::QPrime).unwrap();
        assert_eq!((v.len(), v[0].len()), (1, 6));
    }

    /// A plan's leaves take Q by default and Q′ with `with_leaves(Leaf::QPrime)`, and
    /// `info` names which; the same nets planning with other leaves have another digest
    /// (clients balance plans only over servers that plan alike).
    #[test]
    fn the_leaves_take_the_chosen_net_and_info_names_it() {
        let states = [
            NetState::of_frames(input(0).states),
            NetState::of_frames(input(1).states),
        ];
        let stacks: Vec<u8> = states.iter().flat_map(|s| s.stack.clone()).collect();
        let default = small_model();
        let q_prime = default.values(stacks.clone(), Leaf::QPrime).unwrap();
        let q = default.values(stacks, Leaf::Q).unwrap();
        assert_ne!(q, q_prime, "the test needs Q and Q′ to differ");
        assert_eq!(default.leaf_values(&states).unwrap(), q);
        let info = default.describe();
        assert_eq!(info.leaves, "q");
        let paper = small_model().with_leaves(Leaf::QPrime);
        assert_eq!(paper.leaf_values(&states).unwrap(), q_prime);
        let paper_info = paper.describe();
        assert_eq!(paper_info.leaves, "q_prime");
        assert_ne!(info.digest, paper_info.digest);
        assert_eq!(
            paper_info.digest, paper.nets_digest,
            "Q′ leaves: the nets' own digest"
        );
        assert_eq!(small_model().describe().digest, info.digest);
    }

    /// Steps a batch request announced run as one model call even when they reach the
    /// worker far apart (a loaded machine's threads), where unannounced ones that far
    /// apart run alone; steps that never come are waited for once, not forever.
    #[test]
    fn announced_steps_run_together_however_they_straggle() {
        // Gaps of 20 ms, far past the linger (0.1 ms), well inside the announced wait.
        let handle = small_model().with_announced_wait(Duration::from_millis(500));
        let straggle = |announce: bool| {
            let before = handle.batches();
            if announce {
                handle.expect(6);
            }
            std::thread::scope(|s| {
                for i in 0..6 {
                    let h = &handle;
                    s.spawn(move || {
                        std::thread::sleep(Duration::from_millis(20 * i as u64));
                        h.dream(input(i)).unwrap()
                    });
                }
            });
            handle.batches() - before
        };
        assert!(
            straggle(false) > 1,
            "unannounced stragglers were batched anyway"
        );
        assert_eq!(
            straggle(true),
            1,
            "announced steps took several model calls"
        );
        // Announced, never sent: the next step waits once, then the count is dropped.
        handle.expect(4);
        let t = Instant::now();
        handle.dream(input(0)).unwrap();
        assert!(
            t.elapsed() < Duration::from_secs(5),
            "waited {:?}",
            t.elapsed()
        );
        assert_eq!(handle.announced.steps.load(Ordering::Relaxed), 0);
        assert!(t.elapsed() >= Duration::from_millis(500), "it did not wait");
    }

    /// Work queued past its deadline is dropped unrun with `Expired` (the planner and
    /// the sessions see `overloaded`), and the worker goes on serving.
    #[test]
    fn jobs_past_their_deadline_are_dropped_unrun() {
        let late = small_model().with_job_timeout(Duration::ZERO);
        std::thread::sleep(Duration::from_millis(2));
        match late.dream(input(0)) {
            Err(JobError::Expired(_)) => {}
            other => panic!("expected Expired, got {:?}", other.map(|o| o.preds)),
        }
        assert_eq!(late.batches(), 1);
        let err = BlockError::from(JobError::Expired(Duration::ZERO));
        assert!(matches!(err, BlockError::Overloaded(_)));
        let on_time = late.with_job_timeout(DEFAULT_JOB_TIMEOUT);
        assert!(on_time.dream(input(1)).is_ok());
    }
}
