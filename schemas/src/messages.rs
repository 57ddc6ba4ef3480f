//! Request and reply bodies. Field names are the wire names.

use serde::{Deserialize, Serialize};

/// Which environment a session runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EnvKind {
    /// The real ALE emulator.
    Real,
    /// The learned model ("imagined" game); needs a server started with a model.
    Dream,
    /// The real env and the dream stepped together.
    Paired,
}

impl EnvKind {
    /// The wire name.
    pub fn as_str(self) -> &'static str {
        match self {
            EnvKind::Real => "real",
            EnvKind::Dream => "dream",
            EnvKind::Paired => "paired",
        }
    }
}

/// A planner the server can run (`plan` requests, training configs).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlannerKind {
    /// The full tree of depth H (the paper's planner).
    #[default]
    #[serde(alias = "Tree")]
    Tree,
    /// UCT with a budget of expansions, depth-limited to H.
    #[serde(alias = "Uct")]
    Uct,
}

impl PlannerKind {
    /// Every kind, in wire-name order.
    pub const ALL: [PlannerKind; 2] = [PlannerKind::Tree, PlannerKind::Uct];

    /// The wire name.
    pub fn as_str(self) -> &'static str {
        match self {
            PlannerKind::Tree => "tree",
            PlannerKind::Uct => "uct",
        }
    }
}

impl std::fmt::Display for PlannerKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for PlannerKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        PlannerKind::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| format!("unknown planner {s:?}; use \"tree\" or \"uct\""))
    }
}

/// Which actions a plan expands.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionSet {
    /// One action per distinct effect (Pong: NOOP, RIGHT, LEFT; an action with FIRE gets
    /// the value of the same action without): a third of the states at depth 1, a ninth
    /// at depth 2.
    #[default]
    Distinct,
    /// Every action of the space.
    All,
}

/// The element type of an array on the wire (NumPy's name). Frames are bytes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Dtype {
    /// `numpy.uint8`.
    #[default]
    Uint8,
}

impl Dtype {
    /// The wire (and NumPy) name.
    pub fn as_str(self) -> &'static str {
        match self {
            Dtype::Uint8 => "uint8",
        }
    }
}

/// Error codes of the typed error body. See PROTOCOL.md for when each is sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// The payload is not MessagePack, or not the message the key expects
    /// (missing field, wrong type, unknown field).
    BadRequest,
    /// The message is well formed but a value is out of range (an option, a seed).
    InvalidArgument,
    /// The action is not in the session's action space.
    InvalidAction,
    /// No session with that env id (never created, closed, or expired).
    UnknownEnv,
    /// Step before the first reset, or after the episode ended.
    NeedsReset,
    /// The payload is larger than the server's limit.
    PayloadTooLarge,
    /// The server already holds its maximum number of sessions.
    TooManySessions,
    /// The server does not offer this (a kind it cannot serve, an unknown key).
    Unsupported,
    /// The server is running as many requests of this lane (model or real env) as it
    /// admits, or a queued request passed its deadline; retry later. Nothing was done.
    Overloaded,
    /// The plan names a model (`PlanRequest::model_digest`) this server does not hold.
    ModelMismatch,
    /// The server failed; the session may be unusable.
    Internal,
}

impl ErrorCode {
    /// The wire name.
    pub fn as_str(self) -> &'static str {
        match self {
            ErrorCode::BadRequest => "bad_request",
            ErrorCode::InvalidArgument => "invalid_argument",
            ErrorCode::InvalidAction => "invalid_action",
            ErrorCode::UnknownEnv => "unknown_env",
            ErrorCode::NeedsReset => "needs_reset",
            ErrorCode::PayloadTooLarge => "payload_too_large",
            ErrorCode::TooManySessions => "too_many_sessions",
            ErrorCode::Unsupported => "unsupported",
            ErrorCode::Overloaded => "overloaded",
            ErrorCode::ModelMismatch => "model_mismatch",
            ErrorCode::Internal => "internal",
        }
    }
}

/// The body of every error reply (sent with Zenoh's `reply_err`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, thiserror::Error)]
#[error("{code:?}: {message}")]
pub struct ErrorBody {
    /// Machine-readable code.
    pub code: ErrorCode,
    /// Human-readable explanation, naming the offending field or value.
    pub message: String,
}

impl ErrorBody {
    /// Builds an error body.
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        ErrorBody {
            code,
            message: message.into(),
        }
    }
}

/// Reply to `info`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InfoReply {
    /// Always `"gats-serve"`.
    pub server: String,
    /// This server's id in the namespace: its keys' scope `gats/<ns>/srv/<id>/` and its
    /// liveliness token `gats/<ns>/alive/<id>`.
    #[serde(default)]
    pub server_id: String,
    /// The server's crate version.
    pub server_version: String,
    /// [`crate::PROTOCOL_VERSION`] of the server.
    pub protocol_version: u32,
    /// The namespace the server serves.
    pub namespace: String,
    /// Kinds that `create` accepts on this server.
    pub env_kinds: Vec<EnvKind>,
    /// Sessions open now.
    pub sessions: u64,
    /// Most sessions the server holds at once.
    pub max_sessions: u64,
    /// Model requests (dream and paired steps, plans) running or waiting now: with
    /// `sessions`, the load a client places new sessions by.
    #[serde(default)]
    pub model_queue: u64,
    /// Plans answered since the server started.
    #[serde(default)]
    pub plans_served: u64,
    /// Most sessions one client id holds at once (`CreateRequest::client`).
    #[serde(default)]
    pub max_sessions_per_client: u64,
    /// Seconds of inactivity after which a session is closed.
    pub idle_timeout_s: f64,
    /// Largest request payload accepted, in bytes.
    pub max_payload_bytes: u64,
    /// Optional request fields added within this protocol version that the server
    /// accepts ([`crate::FEATURES`]). A server that predates one rejects it as an
    /// unknown field, so a client sends it only to servers that list it.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub features: Vec<String>,
    /// The learned model served (dream, paired and plan need one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<ModelInfo>,
}

/// What `info` says about the served model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    /// What steps the dream: `"nets"` (the learned GDM + RP, [`ModelInfo::leaves`] at the leaves),
    /// `"emulator"` (the real game: an exact dream) or `"copy"` (the last frame again).
    #[serde(default = "nets_kind")]
    pub kind: String,
    /// Where it was loaded from.
    pub path: String,
    /// What identifies how the model plans (hex: its nets' digest, and its `leaves` where
    /// they are Q): servers with the same digest plan alike, and clients balance plans
    /// over them only.
    #[serde(default)]
    pub digest: String,
    /// gats version that trained it.
    pub gats_version: String,
    /// Agent steps it was trained for.
    pub train_steps: u64,
    /// Model (GDM/RP) updates.
    pub model_updates: u64,
    /// Training wall time, seconds.
    pub wall_s: f64,
    /// Planning depth it was trained with.
    pub train_depth: u32,
    /// U-Net base width.
    pub ngf: u32,
    /// Deepest `plan` the server accepts.
    pub max_plan_depth: u32,
    /// The arithmetic of the nets' matrix products: `"f32"`, `"bf16"` (operands rounded
    /// to bf16, f32 accumulation, on AMX tiles) or `"int8"` (operands quantised to int8,
    /// i32 sums, on AVX-512 VNNI), as `gats-serve --precision` set it; `""` for kinds
    /// without nets. Servers before it were all f32.
    #[serde(default = "f32_name")]
    pub precision: String,
    /// What a plan's leaves are valued by: `"q_prime"` (Q′, trained on generated frames:
    /// the paper's, and every `"nets"` server's before this field) or `"q"` (Q, trained
    /// on real frames), as `gats-serve --leaves` set it; `""` for kinds without nets
    /// (their leaves are 0; a server before the field left it out for them too, and it
    /// reads as `"q_prime"` there).
    #[serde(default = "q_prime_name")]
    pub leaves: String,
    /// Fidelity figures of `gats-train eval` (PSNR per step, RP mistakes, Q gap), if run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fidelity: Option<std::collections::BTreeMap<String, f64>>,
}

fn nets_kind() -> String {
    "nets".into()
}

fn q_prime_name() -> String {
    "q_prime".into()
}

fn f32_name() -> String {
    "f32".into()
}

/// Options of a real Atari env. Names and defaults are those of ale-py's
/// `ALE/Pong-v5` plus Gymnasium's `AtariPreprocessing` and `FrameStackObservation`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvOptions {
    /// Probability that the emulator repeats the previous action on each frame
    /// (sticky actions, Machado et al. 2018). v5 default 0.25; 0.0 for v4 style.
    pub repeat_action_probability: f64,
    /// Emulator frames per agent step; observations max-pool the last two.
    pub frameskip: u32,
    /// Up to this many no-op frames after each reset (uniform in 1..=noop_max; 0 = none).
    pub noop_max: u32,
    /// Use all 18 Atari actions instead of the game's minimal set.
    pub full_action_space: bool,
    /// Truncate the episode after this many agent steps (Gymnasium's TimeLimit).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_episode_steps: Option<u64>,
    /// Truncate the episode after this many emulator frames (ALE's own limit; v5: 108000).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_num_frames_per_episode: Option<u64>,
    /// Side of the square grayscale observation.
    pub screen_size: u32,
    /// Number of stacked frames in an observation.
    pub stack_size: u32,
    /// Dream and paired sessions: truncate the dreamed episode after this many steps.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub horizon: Option<u64>,
}

impl Default for EnvOptions {
    fn default() -> Self {
        EnvOptions {
            repeat_action_probability: 0.25,
            frameskip: 4,
            noop_max: 30,
            full_action_space: false,
            max_episode_steps: None,
            max_num_frames_per_episode: Some(108_000),
            screen_size: 84,
            stack_size: 4,
            horizon: None,
        }
    }
}

/// `env/create` request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CreateRequest {
    /// Which environment.
    pub kind: EnvKind,
    /// Options; omitted fields take their defaults.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub options: Option<EnvOptions>,
    /// Who asks: an opaque id (at most 64 printable ASCII bytes) that the gats clients draw at
    /// random per connection. The server holds at most `max_sessions_per_client` sessions
    /// per id; creates without one share one quota.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub client: Option<String>,
}

/// A Gymnasium `Box` space.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoxSpace {
    /// Lowest value of every element.
    pub low: f64,
    /// Highest value of every element.
    pub high: f64,
    /// Shape, outermost first.
    pub shape: Vec<u32>,
    /// Element type.
    pub dtype: Dtype,
}

/// A Gymnasium `Discrete(n)` space.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DiscreteSpace {
    /// Number of actions.
    pub n: u32,
}

/// Reply to `env/create`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CreateReply {
    /// Id of the new session, used in its keys.
    pub env_id: u64,
    /// The server that holds it: its keys are under `gats/<ns>/srv/<server_id>/`.
    #[serde(default)]
    pub server_id: String,
    /// The observation space.
    pub observation_space: BoxSpace,
    /// The action space.
    pub action_space: DiscreteSpace,
    /// ALE names of the actions, indexed by action.
    pub action_meanings: Vec<String>,
    /// The options in force, defaults filled in.
    pub options: EnvOptions,
}

/// `env/<id>/reset` request.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResetRequest {
    /// Reseeds the session's RNG (noop starts, sticky actions). Absent: continue the stream.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
}

/// An observation: raw bytes in C order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// Shape, outermost first.
    pub shape: Vec<u32>,
    /// Element type.
    pub dtype: Dtype,
    /// The elements, `shape.iter().product()` of them.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// The `info` dict of reset and step, with ale-py's key names.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StepInfo {
    /// Lives left (ALE).
    pub lives: i64,
    /// Emulator frames since the episode's reset (ALE).
    pub episode_frame_number: u64,
    /// Emulator frames since the emulator was created (ALE).
    pub frame_number: u64,
    /// Agent steps since reset.
    pub elapsed_steps: u64,
    /// Sum of rewards since reset.
    pub episode_return: f64,
    /// Dream steps: the reward model's probabilities of the clipped rewards -1, 0, +1
    /// (the step's reward is drawn from them).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reward_probs: Option<[f32; 3]>,
    /// Dream steps: predicted probability that the episode ends here (terminated when > 0.5).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p_terminal: Option<f32>,
    /// Paired sessions: the dream's side of the step and how far it is from the real one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub paired: Option<PairedInfo>,
}

/// The dream half of a paired step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairedInfo {
    /// The dream's observation (same shape as the real one).
    pub dream_obs: Observation,
    /// The dream's reward (drawn from `reward_probs`).
    pub dream_reward: f64,
    /// The dream predicted the end of the episode.
    pub dream_terminated: bool,
    /// The reward model's probabilities of -1, 0, +1.
    pub reward_probs: [f32; 3],
    /// Mean absolute difference of the newest frames, in [0, 1].
    pub l1: f64,
    /// PSNR of the dream's newest frame against the real one, dB (99 when equal).
    pub psnr: f64,
    /// The dream's reward equals the sign of the real one.
    pub reward_agree: bool,
    /// Dream steps since the last reset or resync.
    pub steps_since_sync: u64,
    /// Pong's objects in the dream's newest frame against the real one, and the same
    /// for copying the frame of the last sync (the baseline a model must beat).
    #[serde(default)]
    pub objects: Option<ObjectFigures>,
}

/// Object-level errors of the dream's newest frame against the real one (`ball_px`, …)
/// and of copying the frame of the last sync (`copy_*`). `None` where a figure is not
/// defined: a ball error needs a ball in both frames, a paddle error both paddles, the
/// changed-pixel L1 a pixel that changed since the sync.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ObjectFigures {
    /// Distance between the ball centres, px of the 84×84 frame.
    pub ball_px: Option<f64>,
    /// Both frames have a ball, or neither has.
    pub ball_agree: bool,
    /// Vertical error of the player's paddle, px.
    pub player_px: Option<f64>,
    /// Vertical error of the opponent's paddle, px.
    pub opponent_px: Option<f64>,
    /// Mean absolute error (0..255) over the pixels the real frame changed since the sync.
    pub changed_l1: Option<f64>,
    /// Copying's ball error.
    pub copy_ball_px: Option<f64>,
    /// Copying's ball presence agreement.
    pub copy_ball_agree: bool,
    /// Copying's player paddle error.
    pub copy_player_px: Option<f64>,
    /// Copying's opponent paddle error.
    pub copy_opponent_px: Option<f64>,
    /// Copying's changed-pixel L1.
    pub copy_changed_l1: Option<f64>,
}

/// Reply to `env/<id>/reset`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResetReply {
    /// First observation of the episode.
    pub obs: Observation,
    /// Info dict.
    pub info: StepInfo,
}

/// `env/<id>/step` request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepRequest {
    /// Index into the action space.
    pub action: i64,
}

/// Reply to `env/<id>/step`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepReply {
    /// Observation after the step.
    pub obs: Observation,
    /// Sum of the emulator rewards over the skipped frames.
    pub reward: f64,
    /// The episode ended in a terminal state of the game.
    pub terminated: bool,
    /// The episode was cut short by a limit (see `EnvOptions`).
    pub truncated: bool,
    /// Info dict.
    pub info: StepInfo,
}

/// `env/<id>/render` request (no fields).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RenderRequest {}

/// Reply to `env/<id>/render`: the full-size RGB screen of the last emulator frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RenderReply {
    /// `[210, 160, 3]` uint8 for Atari.
    pub frame: Observation,
}

/// `env/<id>/close` request (no fields).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CloseRequest {}

/// Reply to `env/<id>/close`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CloseReply {
    /// The id that was closed.
    pub env_id: u64,
}

/// One operation of a batch: a step, or a reset when `reset` is true.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchOp {
    /// The session.
    pub env_id: u64,
    /// The action of a step; ignored for a reset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action: Option<i64>,
    /// Reset instead of step.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub reset: bool,
    /// Seed of a reset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
}

impl BatchOp {
    /// A step of session `env_id` by `action`.
    pub fn step(env_id: u64, action: i64) -> BatchOp {
        BatchOp {
            env_id,
            action: Some(action),
            reset: false,
            seed: None,
        }
    }

    /// A reset of session `env_id`, seeded with `seed` (else its stream goes on).
    pub fn reset(env_id: u64, seed: Option<u64>) -> BatchOp {
        BatchOp {
            env_id,
            action: None,
            reset: true,
            seed,
        }
    }
}

/// `env/batch` request: many sessions stepped or reset in one query, run in parallel.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchRequest {
    /// The operations; each env id at most once.
    pub ops: Vec<BatchOp>,
    /// Step results carry each session's newest frame only (`obs` of shape `[1, 84, 84]`,
    /// a quarter of the bytes): the frames before it are the previous observation's
    /// last three, which the client holds. Reset results carry the whole stack as ever.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub newest_frame: bool,
}

/// Result of one batch operation: exactly one of `ok` and `error` is present.
/// A reset's `ok` has reward 0 and both flags false.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BatchResult {
    /// The step (or reset) result.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ok: Option<StepReply>,
    /// Why this operation failed; the others are unaffected.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<ErrorBody>,
}

/// Reply to `env/batch`, results in the order of the ops.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BatchReply {
    /// One result per op.
    pub results: Vec<BatchResult>,
}

/// `env/<id>/resync` request (no fields): a paired session's dream restarts from the
/// real env's current frames.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResyncRequest {}

/// `plan` request: the planner's choice for one state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanRequest {
    /// A frame stack, shape `[4, 84, 84]`, dtype `uint8`. Exactly one of `obs` and `env_id`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obs: Option<Observation>,
    /// Plan from this session's current observation (real obs for real and paired
    /// sessions, the dream's for dream sessions).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub env_id: Option<u64>,
    /// Planning depth H (0 = the Q values alone); at most the server's `max_plan_depth`.
    #[serde(default = "default_depth")]
    pub depth: u32,
    /// Discount.
    #[serde(default = "default_gamma")]
    pub gamma: f64,
    /// `"tree"` (full tree, the paper's) or `"uct"`.
    #[serde(default)]
    pub planner: PlannerKind,
    /// UCT simulations (ignored by the full tree).
    #[serde(default = "default_simulations")]
    pub simulations: u32,
    /// The actions expanded: `"distinct"` (one per effect) or `"all"`. `values` always
    /// has one entry per action of the space.
    #[serde(default)]
    pub actions: ActionSet,
    /// Seeds the GAN noise of the rollouts; absent: 0 (plans are deterministic).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// Plan only with this model (`ModelInfo::digest`); a server holding another answers
    /// `model_mismatch`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_digest: Option<String>,
}

fn default_depth() -> u32 {
    1
}
fn default_gamma() -> f64 {
    0.99
}
fn default_simulations() -> u32 {
    64
}

/// Reply to `plan`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanReply {
    /// The chosen action.
    pub action: u32,
    /// Planned value of each first action.
    pub values: Vec<f32>,
    /// Leaves valued by Q.
    pub leaves: u64,
    /// Batched model calls made.
    pub model_calls: u64,
    /// Server-side planning time, milliseconds.
    pub time_ms: f64,
    /// Depth planned.
    pub depth: u32,
    /// Planner used.
    pub planner: PlannerKind,
    /// The actions the plan expanded (the others took the value of their effect's).
    #[serde(default)]
    pub expanded: Vec<u32>,
}

/// What happened to a session, as its event stream tells it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    /// `reset` (and the first observation of the episode).
    Reset,
    /// `step`, alone or in a batch.
    Step,
    /// `resync` of a paired session: the dream restarted from the real frames.
    Resync,
    /// The session was closed (by its client or for idling); the last event.
    Close,
}

/// One event of `gats/<ns>/srv/<server id>/env/<id>/events`: published by the server
/// after each reset, step and resync of the session, and once when it closes, while
/// anyone subscribes (nothing is built or sent otherwise).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvEvent {
    /// The session.
    pub env_id: u64,
    /// The session's operations so far, this one included (its first reset is 1): two
    /// events a subscriber receives back to back differ by 1 unless it missed some.
    pub seq: u64,
    /// What happened.
    pub kind: EventKind,
    /// The session's kind.
    pub env_kind: EnvKind,
    /// The action of a step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action: Option<i64>,
    /// What the client was answered: a step's reply, or a reset's or resync's as a step
    /// with reward 0 and both flags false (as batch results); absent for `close`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub result: Option<StepReply>,
    /// Why a streamed operation ([`StreamOp`]) failed; `result` is then absent and the
    /// session is as it was (`seq` is the count of operations that did run).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<ErrorBody>,
}

/// A streamed operation, published on `gats/<ns>/env/<id>/act`: a step (`action`) or a
/// reset (`reset`, with `seed`). Its outcome is the session's next event (or an event
/// with `error`), published whether or not the server has yet seen the subscription
/// (a streaming client subscribes first).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamOp {
    /// The action of a step; ignored for a reset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action: Option<i64>,
    /// Reset instead of step.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub reset: bool,
    /// Seed of a reset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
}

/// `env/<id>/watched` request (no fields).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WatchedRequest {}

/// Reply to `env/<id>/watched`: whether the server sees a Zenoh subscriber on the
/// session's events key (a streaming client waits for this before its first op).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WatchedReply {
    /// Someone subscribes to `gats/<ns>/env/<id>/events`, as the server's routing sees it.
    pub watched: bool,
}
