//! The router in process, table-driven: every route × session kind × phase (never
//! reset, running, ended, closed) answers what PROTOCOL.md says, over the emulator and
//! the copy simulators (no nets: quick); and what those two simulators promise: the
//! emulator's paired error is exactly zero and its plans are the oracle's, copying
//! predicts the synced frame.

use gats_schemas::*;
use gats_server::env::Rom;
use gats_server::plan::oracle::Emulator;
use gats_server::plan::{FullTree, Planner, World};
use gats_server::serve::{Limits, Service};
use gats_server::sim::{CopySim, EmulatorSim, LeafValues, Simulator};
use rand::SeedableRng;

fn rom() -> Rom {
    Rom::locate(None).expect("ROM: run scripts/setup")
}

fn emulator_service() -> Service<EmulatorSim> {
    let rom = rom();
    let emu = Emulator::new(&rom, EnvOptions::default()).unwrap();
    Service::new("t", rom, Limits::default())
        .with_model(EmulatorSim(emu), 3)
        .unwrap()
}

fn copy_service() -> Service<CopySim> {
    Service::new("t", rom(), Limits::default())
        .with_model(CopySim::new(6), 3)
        .unwrap()
}

fn call<S: Simulator, T: serde::Serialize>(
    svc: &Service<S>,
    key: &str,
    body: &T,
) -> Result<Vec<u8>, ErrorBody> {
    svc.handle(key, &encode(body).unwrap())
}

fn code<T>(r: &Result<T, ErrorBody>) -> Option<ErrorCode> {
    r.as_ref().err().map(|e| e.code)
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    NeverReset,
    Running,
    Ended,
    Closed,
}

/// A session of `kind` brought to `phase`; ended: a one-step episode (real and paired
/// by `max_episode_steps`, dream by `horizon`) stepped once.
fn session<S: Simulator>(svc: &Service<S>, kind: EnvKind, phase: Phase) -> u64 {
    let k = svc.keys().clone();
    let mut options = EnvOptions::default();
    if phase == Phase::Ended {
        match kind {
            EnvKind::Dream => options.horizon = Some(1),
            _ => options.max_episode_steps = Some(1),
        }
    }
    let created: CreateReply = decode(
        &call(
            svc,
            &k.create(),
            &CreateRequest {
                kind,
                options: Some(options),
                client: None,
            },
        )
        .unwrap(),
    )
    .unwrap();
    let id = created.env_id;
    if phase != Phase::NeverReset {
        call(svc, &k.reset(id), &ResetRequest { seed: Some(3) }).unwrap();
    }
    if phase == Phase::Ended {
        let s: StepReply =
            decode(&call(svc, &k.step(id), &StepRequest { action: 0 }).unwrap()).unwrap();
        assert!(s.truncated, "{kind:?} did not end after one step");
    }
    if phase == Phase::Closed {
        call(svc, &k.close(id), &CloseRequest {}).unwrap();
    }
    id
}

/// What each route answers: `None` is a reply, `Some(code)` that typed error.
struct Row {
    kind: EnvKind,
    phase: Phase,
    reset: Option<ErrorCode>,
    step: Option<ErrorCode>,
    render: Option<ErrorCode>,
    resync: Option<ErrorCode>,
    plan: Option<ErrorCode>,
}

#[rustfmt::skip]
fn table() -> Vec<Row> {
    use EnvKind::*;
    use ErrorCode::*;
    use Phase::*;
    let row = |kind, phase, reset, step, render, resync, plan| Row {
        kind, phase, reset, step, render, resync, plan,
    };
    let (ok, reset_first, not_paired, gone) =
        (None, Some(NeedsReset), Some(InvalidArgument), Some(UnknownEnv));
    vec![
        //  kind    phase       reset  step         render       resync       plan
        row(Real,   NeverReset, ok,    reset_first, ok,          not_paired,  reset_first),
        row(Real,   Running,    ok,    ok,          ok,          not_paired,  ok),
        row(Real,   Ended,      ok,    reset_first, ok,          not_paired,  ok),
        row(Real,   Closed,     gone,  gone,        gone,        gone,        gone),
        // A dream has nothing to show or plan from before its first reset (rendering it
        // used to panic: `internal`).
        row(Dream,  NeverReset, ok,    reset_first, reset_first, not_paired,  reset_first),
        row(Dream,  Running,    ok,    ok,          ok,          not_paired,  ok),
        row(Dream,  Ended,      ok,    reset_first, ok,          not_paired,  ok),
        row(Dream,  Closed,     gone,  gone,        gone,        gone,        gone),
        row(Paired, NeverReset, ok,    reset_first, ok,          reset_first, reset_first),
        row(Paired, Running,    ok,    ok,          ok,          ok,          ok),
        row(Paired, Ended,      ok,    reset_first, ok,          ok,          ok),
        row(Paired, Closed,     gone,  gone,        gone,        gone,        gone),
    ]
}

fn check_table<S: Simulator>(svc: &Service<S>) {
    let k = svc.keys().clone();
    for r in table() {
        // A fresh session per route, so that one route's effect is not another's phase;
        // each closed after its route (a closed one answers unknown_env, as it should).
        let fresh = || session(svc, r.kind, r.phase);
        let done = |id| drop(call(svc, &k.close(id), &CloseRequest {}));
        let what = |route: &str| format!("{:?} {:?} {route}", r.kind, r.phase);
        let id = fresh();
        let got = call(svc, &k.reset(id), &ResetRequest { seed: None });
        assert_eq!(code(&got), r.reset, "{}", what("reset"));
        done(id);
        let id = fresh();
        let got = call(svc, &k.step(id), &StepRequest { action: 2 });
        assert_eq!(code(&got), r.step, "{}", what("step"));
        done(id);
        let id = fresh();
        let got = call(svc, &k.render(id), &RenderRequest {});
        assert_eq!(code(&got), r.render, "{}", what("render"));
        done(id);
        let id = fresh();
        let got = call(svc, &k.resync(id), &ResyncRequest {});
        assert_eq!(code(&got), r.resync, "{}", what("resync"));
        done(id);
        let id = fresh();
        let mut plan = gats_client_plan(Some(id));
        plan.depth = 1;
        let got = call(svc, &k.plan(), &plan);
        assert_eq!(code(&got), r.plan, "{}", what("plan"));
        done(id);
        let id = fresh();
        let got = call(svc, &k.close(id), &CloseRequest {});
        let closed = (r.phase == Phase::Closed).then_some(ErrorCode::UnknownEnv);
        assert_eq!(code(&got), closed, "{}", what("close"));
        // Every other session still answers: one session's error costs nobody else.
        let other = session(svc, EnvKind::Real, Phase::Running);
        call(svc, &k.step(other), &StepRequest { action: 0 }).unwrap();
        call(svc, &k.close(other), &CloseRequest {}).unwrap();
    }
    assert_eq!(svc.sessions().len(), 0, "the table leaked sessions");
}

/// Creates a real env for `client`; the error code on refusal.
fn create_for<S: Simulator>(svc: &Service<S>, client: Option<&str>) -> Result<u64, ErrorBody> {
    let req = CreateRequest {
        kind: EnvKind::Real,
        options: None,
        client: client.map(str::to_string),
    };
    let reply = call(svc, &svc.keys().create(), &req)?;
    Ok(decode::<CreateReply>(&reply).unwrap().env_id)
}

#[test]
fn one_client_holds_at_most_its_quota_and_the_others_still_get_sessions() {
    let limits = Limits {
        max_sessions: 5,
        max_sessions_per_client: 2,
        ..Limits::default()
    };
    let svc: Service<CopySim> = Service::new("t", rom(), limits);
    let info: InfoReply = decode(&call(&svc, &svc.keys().info(), &()).unwrap()).unwrap();
    assert_eq!((info.max_sessions, info.max_sessions_per_client), (5, 2));
    let a1 = create_for(&svc, Some("a")).unwrap();
    create_for(&svc, Some("a")).unwrap();
    let refused = create_for(&svc, Some("a")).unwrap_err();
    assert_eq!(refused.code, ErrorCode::TooManySessions);
    assert!(
        refused
            .message
            .contains("this client holds its maximum of 2"),
        "{}",
        refused.message
    );
    // Another client is not held back by the first one's loop.
    create_for(&svc, Some("b")).unwrap();
    create_for(&svc, Some("b")).unwrap();
    // Closing frees a place in the client's own quota.
    call(&svc, &svc.keys().close(a1), &CloseRequest {}).unwrap();
    create_for(&svc, Some("a")).unwrap();
    // Creates that name no client share one quota; past the table's limit every
    // client is refused with the server's own message.
    create_for(&svc, None).unwrap();
    let full = create_for(&svc, Some("c")).unwrap_err();
    assert_eq!(full.code, ErrorCode::TooManySessions);
    assert!(
        full.message.contains("server holds its maximum of 5"),
        "{}",
        full.message
    );
    assert_eq!(svc.sessions().len(), 5);
}

#[test]
fn a_client_id_is_short_printable_ascii() {
    let svc: Service<CopySim> = Service::new("t", rom(), Limits::default());
    for bad in ["a b".to_string(), "é".to_string(), "x".repeat(65)] {
        let got = create_for(&svc, Some(&bad)).unwrap_err();
        assert_eq!(got.code, ErrorCode::InvalidArgument, "{bad:?}");
    }
    assert!(create_for(&svc, Some(&"x".repeat(64))).is_ok());
    assert_eq!(
        svc.sessions().len(),
        1,
        "a refused create leaves nothing behind"
    );
}

fn gats_client_plan(env_id: Option<u64>) -> PlanRequest {
    PlanRequest {
        obs: None,
        env_id,
        depth: 1,
        gamma: 0.99,
        planner: PlannerKind::Tree,
        simulations: 64,
        actions: ActionSet::All,
        seed: None,
        model_digest: None,
    }
}

#[test]
fn every_route_kind_and_phase_answers_as_documented_over_the_emulator() {
    let svc = emulator_service();
    check_table(&svc);
}

#[test]
fn every_route_kind_and_phase_answers_as_documented_over_copying() {
    let svc = copy_service();
    check_table(&svc);
}

fn paired_steps<S: Simulator>(svc: &Service<S>, steps: usize) -> Vec<StepReply> {
    let k = svc.keys().clone();
    let options = EnvOptions {
        repeat_action_probability: 0.0,
        ..EnvOptions::default()
    };
    let created: CreateReply = decode(
        &call(
            svc,
            &k.create(),
            &CreateRequest {
                kind: EnvKind::Paired,
                options: Some(options),
                client: None,
            },
        )
        .unwrap(),
    )
    .unwrap();
    let id = created.env_id;
    call(svc, &k.reset(id), &ResetRequest { seed: Some(11) }).unwrap();
    (0..steps)
        .map(|t| {
            let action = [0, 2, 3, 1, 2, 2, 3][t % 7];
            decode(&call(svc, &k.step(id), &StepRequest { action }).unwrap()).unwrap()
        })
        .collect()
}

#[test]
fn the_emulator_dream_is_the_real_game_exactly() {
    let svc = emulator_service();
    let mut compared = 0;
    for s in paired_steps(&svc, 120) {
        let p = s.info.paired.expect("paired info");
        assert_eq!(p.dream_obs.data, s.obs.data, "dream and real frames differ");
        assert_eq!((p.l1, p.psnr), (0.0, 99.0));
        assert!(p.reward_agree);
        let o = p.objects.expect("object figures");
        if let Some(px) = o.ball_px {
            assert_eq!(px, 0.0);
            compared += 1;
        }
        assert!(o.ball_agree);
        assert_eq!(o.player_px, Some(0.0));
    }
    assert!(
        compared > 30,
        "the ball was on screen in only {compared} steps"
    );
}

#[test]
fn copying_predicts_the_synced_frame() {
    let svc = copy_service();
    let steps = paired_steps(&svc, 40);
    let first = steps[0].info.paired.as_ref().unwrap();
    for s in &steps {
        let p = s.info.paired.as_ref().unwrap();
        assert_eq!(
            p.dream_obs.data, first.dream_obs.data,
            "copying never moves"
        );
        let o = p.objects.as_ref().unwrap();
        assert_eq!(o.ball_px, o.copy_ball_px);
        assert_eq!(o.player_px, o.copy_player_px);
        assert_eq!(p.dream_reward, 0.0);
    }
}

/// A plan from a session over the emulator is the oracle planner's on that state.
#[test]
fn emulator_plans_are_the_oracles() {
    let svc = emulator_service();
    let k = svc.keys().clone();
    let id = session(&svc, EnvKind::Real, Phase::Running);
    for _ in 0..30 {
        call(&svc, &k.step(id), &StepRequest { action: 2 }).unwrap();
    }
    let mut req = gats_client_plan(Some(id));
    req.depth = 2;
    let served: PlanReply = decode(&call(&svc, &k.plan(), &req).unwrap()).unwrap();
    assert_eq!((served.leaves, served.planner), (36, PlannerKind::Tree));

    // The same state, planned directly on the oracle.
    let rom = rom();
    let mut real = gats_server::env::AtariEnv::new(&rom, EnvOptions::default()).unwrap();
    real.reset(Some(3));
    // Sticky actions (v5) draw from the env's seeded RNG: the same seed, the same steps.
    for _ in 0..30 {
        real.step(2).unwrap();
    }
    let sim = EmulatorSim(Emulator::new(&rom, EnvOptions::default()).unwrap());
    let root = sim.state_of(&mut real);
    let values = LeafValues(&sim);
    let world = World {
        model: &sim,
        value: &values,
        gamma: 0.99,
    };
    let mut rng = rand_pcg::Pcg64::seed_from_u64(0);
    let direct = FullTree { depth: 2 }.plan(&root, &world, &mut rng).unwrap();
    assert_eq!(served.values, direct.values);
    assert_eq!(served.action as usize, direct.action);

    // Over one action per distinct effect: the oracle planned over NOOP, RIGHT, LEFT,
    // each value given to the action and its FIRE variant.
    let distinct = PlanRequest {
        actions: ActionSet::Distinct,
        ..req.clone()
    };
    let served: PlanReply = decode(&call(&svc, &k.plan(), &distinct).unwrap()).unwrap();
    assert_eq!((served.leaves, served.expanded.clone()), (9, vec![0, 2, 3]));
    let reps = [0, 2, 3];
    let restricted = gats_server::plan::Restricted {
        model: &sim,
        actions: &reps,
    };
    let world = World {
        model: &restricted,
        value: &values,
        gamma: 0.99,
    };
    let direct = FullTree { depth: 2 }.plan(&root, &world, &mut rng).unwrap();
    let widened: Vec<f32> = [0, 0, 1, 2, 1, 2]
        .iter()
        .map(|&c| direct.values[c])
        .collect();
    assert_eq!(served.values, widened);

    // The emulator cannot start from frames alone: a typed refusal, not a guess.
    let obs = Observation {
        shape: vec![4, 84, 84],
        dtype: Dtype::Uint8,
        data: vec![0; 4 * 84 * 84],
    };
    let from_obs = PlanRequest {
        obs: Some(obs),
        env_id: None,
        ..req
    };
    let got = call(&svc, &k.plan(), &from_obs);
    assert_eq!(code(&got), Some(ErrorCode::InvalidArgument));
}

/// One batch request naming far more ids than the server can hold is refused whole;
/// it used to spawn a thread per op and abort the server.
#[test]
fn an_oversized_batch_is_refused_and_the_server_keeps_serving() {
    let svc = Service::<CopySim>::new(
        "t",
        rom(),
        Limits {
            max_payload_bytes: 4 << 20,
            ..Limits::default()
        },
    )
    .with_model(CopySim::new(6), 3)
    .unwrap();
    let k = svc.keys().clone();
    let id = session(&svc, EnvKind::Dream, Phase::Running);
    let op = |env_id| BatchOp {
        env_id,
        action: Some(0),
        reset: false,
        seed: None,
    };
    let ops: Vec<BatchOp> = std::iter::once(id)
        .chain(1_000_000..1_040_000)
        .map(op)
        .collect();
    let got = call(
        &svc,
        &k.batch(),
        &BatchRequest {
            ops: ops.clone(),
            ..Default::default()
        },
    );
    assert_eq!(code(&got), Some(ErrorCode::InvalidArgument));
    // Within the limit, unknown ids are per-op errors and the known one steps.
    let small = BatchRequest {
        ops: ops[..40].to_vec(),
        ..Default::default()
    };
    let reply: BatchReply = decode(&call(&svc, &k.batch(), &small).unwrap()).unwrap();
    assert!(reply.results[0].ok.is_some());
    assert!(reply.results[1..]
        .iter()
        .all(|r| r.error.as_ref().map(|e| e.code) == Some(ErrorCode::UnknownEnv)));
}

/// `newest_frame`: a batch's step results carry each session's newest frame alone,
/// which stacked onto the previous observation's last three is the whole stack a plain
/// batch answers; its reset results carry the whole stack.
#[test]
fn a_newest_frame_batch_answers_steps_with_the_frame_that_completes_the_stack() {
    let svc = copy_service();
    let k = svc.keys().clone();
    let [plain, newest] = [0, 1].map(|_| session(&svc, EnvKind::Real, Phase::NeverReset));
    let batch = |env_id: u64, newest_frame: bool, action: Option<i64>| -> StepReply {
        let op = action.map_or(BatchOp::reset(env_id, Some(7)), |a| {
            BatchOp::step(env_id, a)
        });
        let req = BatchRequest {
            ops: vec![op],
            newest_frame,
        };
        let mut reply: BatchReply = decode(&call(&svc, &k.batch(), &req).unwrap()).unwrap();
        reply.results.remove(0).ok.expect("the op ran")
    };
    let full = batch(plain, false, None);
    let reset = batch(newest, true, None);
    assert_eq!(reset.obs, full.obs, "a reset answers the whole stack");
    let pix = 84 * 84;
    let mut stack = reset.obs.data;
    for t in 0..40 {
        let action = Some([0, 2, 3, 1][t % 4]);
        let want = batch(plain, false, action);
        let got = batch(newest, true, action);
        assert_eq!(got.obs.shape, vec![1, 84, 84]);
        assert_eq!((got.reward, got.terminated), (want.reward, want.terminated));
        stack.drain(..pix);
        stack.extend_from_slice(&got.obs.data);
        assert_eq!(stack, want.obs.data, "step {t}: the stack");
    }
}

/// Ids are random and below 2^53, and a restarted server (a new service) knows none of
/// the old ones: a counter from 1 handed a stale client's close a new client's session.
#[test]
fn session_ids_are_unguessable_and_die_with_the_server() {
    let svc = copy_service();
    let ids: Vec<u64> = (0..8)
        .map(|_| session(&svc, EnvKind::Real, Phase::NeverReset))
        .collect();
    let distinct: std::collections::HashSet<_> = ids.iter().collect();
    assert_eq!(distinct.len(), ids.len());
    assert!(ids.iter().all(|&id| id > 0 && id < 1 << 53));
    assert!(
        ids.windows(2).any(|w| w[1].abs_diff(w[0]) > 1_000_000),
        "ids look sequential: {ids:?}"
    );
    let restarted = copy_service();
    let fresh = session(&restarted, EnvKind::Real, Phase::Running);
    let k = restarted.keys().clone();
    for &old in &ids {
        let got = call(&restarted, &k.close(old), &CloseRequest {});
        assert_eq!(code(&got), Some(ErrorCode::UnknownEnv));
    }
    call(&restarted, &k.step(fresh), &StepRequest { action: 0 }).unwrap();
}

/// Copying, with a hook on each model call: it can be made to fail (`fail`) or slow
/// (`delay`), and it keeps which threads called it and how many calls were in flight at
/// once (`calls`).
struct Hooked {
    inner: CopySim,
    fail: std::sync::atomic::AtomicBool,
    delay: std::time::Duration,
    calls: std::sync::Mutex<Calls>,
}

/// The model calls a [`Hooked`] saw since [`Hooked::take_calls`].
#[derive(Default)]
struct Calls {
    in_flight: usize,
    most_in_flight: usize,
    threads: Vec<(std::thread::ThreadId, Option<String>)>,
}

impl Hooked {
    fn new(delay: std::time::Duration) -> Self {
        Hooked {
            inner: CopySim::new(6),
            fail: false.into(),
            delay,
            calls: Default::default(),
        }
    }

    fn take_calls(&self) -> Calls {
        std::mem::take(&mut *self.calls.lock().unwrap())
    }
}

impl gats_server::plan::WorldModel for Hooked {
    type State = Vec<u8>;

    fn num_actions(&self) -> usize {
        self.inner.num_actions()
    }

    fn expand(
        &self,
        states: &[Vec<u8>],
        actions: &[usize],
        rng: &mut rand_pcg::Pcg64,
    ) -> gats_server::plan::BlockResult<Vec<gats_server::plan::Transition<Vec<u8>>>> {
        {
            let mut c = self.calls.lock().unwrap();
            c.in_flight += 1;
            c.most_in_flight = c.most_in_flight.max(c.in_flight);
            let me = std::thread::current();
            c.threads.push((me.id(), me.name().map(str::to_string)));
        }
        std::thread::sleep(self.delay);
        self.calls.lock().unwrap().in_flight -= 1;
        if self.fail.load(std::sync::atomic::Ordering::Relaxed) {
            return Err(gats_server::plan::BlockError::Worker("model down".into()));
        }
        self.inner.expand(states, actions, rng)
    }
}

impl Simulator for Hooked {
    fn describe(&self) -> ModelInfo {
        self.inner.describe()
    }
    fn state_of(&self, env: &mut gats_server::env::AtariEnv) -> Vec<u8> {
        self.inner.state_of(env)
    }
    fn state_from_frames(&self, frames: &[u8]) -> Result<Vec<u8>, String> {
        self.inner.state_from_frames(frames)
    }
    fn frames(&self, state: &Vec<u8>) -> Vec<u8> {
        self.inner.frames(state)
    }
    fn leaf_values(&self, states: &[Vec<u8>]) -> gats_server::plan::BlockResult<Vec<Vec<f32>>> {
        self.inner.leaf_values(states)
    }
}

/// A 32-env vector step reaches the model as 32 steps in flight at once (so that the
/// model worker runs them as one call), on the server's kept batch threads: spawning a
/// thread per op per request cost ~0.1 ms each on 2 cores, and a 32-env dream step
/// waited ~4 ms longer for its model call.
#[test]
fn a_batchs_model_steps_run_at_once_on_kept_threads() {
    let limits = Limits {
        max_sessions: 64,
        max_sessions_per_client: 64,
        ..Limits::default()
    };
    let svc = Service::new("t", rom(), limits)
        .with_model(Hooked::new(std::time::Duration::from_millis(40)), 3)
        .unwrap();
    let k = svc.keys().clone();
    let ids: Vec<u64> = (0..32)
        .map(|_| session(&svc, EnvKind::Dream, Phase::Running))
        .collect();
    let hooked = svc.simulator().unwrap();
    hooked.take_calls();
    let req = BatchRequest {
        ops: ids
            .iter()
            .map(|&env_id| BatchOp {
                env_id,
                action: Some(2),
                reset: false,
                seed: None,
            })
            .collect(),
        ..Default::default()
    };
    let mut threads = std::collections::HashSet::new();
    for _ in 0..3 {
        let reply: BatchReply = decode(&call(&svc, &k.batch(), &req).unwrap()).unwrap();
        assert!(reply.results.iter().all(|r| r.ok.is_some()));
        let calls = hooked.take_calls();
        assert_eq!(calls.threads.len(), 32);
        assert_eq!(calls.most_in_flight, 32, "the steps did not run at once");
        for (id, name) in calls.threads {
            assert!(
                name.as_deref()
                    .is_some_and(|n| n.starts_with("gats-batch-")),
                "a step ran on {name:?}"
            );
            threads.insert(id);
        }
    }
    assert!(
        threads.len() <= gats_server::serve::MAX_BATCH_THREADS,
        "3 batches of 32 ran on {} threads: new ones per request",
        threads.len()
    );
}

/// A paired step whose model call fails changes nothing: the real env did not move (it
/// used to step before the model was asked).
#[test]
fn a_failed_paired_step_leaves_both_halves_as_they_were() {
    let run = |fail_at: Option<usize>| -> Vec<StepReply> {
        let sim = Hooked::new(std::time::Duration::ZERO);
        let svc = Service::new("t", rom(), Limits::default())
            .with_model(sim, 1)
            .unwrap();
        let k = svc.keys().clone();
        let id = session(&svc, EnvKind::Paired, Phase::Running);
        let mut out = Vec::new();
        for t in 0..12 {
            let action = [2, 3, 0][t % 3];
            if Some(t) == fail_at {
                let s = svc.simulator().unwrap();
                s.fail.store(true, std::sync::atomic::Ordering::Relaxed);
                let got = call(&svc, &k.step(id), &StepRequest { action: 1 });
                assert_eq!(code(&got), Some(ErrorCode::Internal));
                s.fail.store(false, std::sync::atomic::Ordering::Relaxed);
            }
            let r = call(&svc, &k.step(id), &StepRequest { action }).unwrap();
            out.push(decode(&r).unwrap());
        }
        out
    };
    // Sticky actions (v5) draw from the env's RNG every frame: a real step taken and then
    // reported as failed would shift every later observation.
    assert_eq!(run(None), run(Some(5)));
}

/// A plan is bounded by the states it would expand, not by its depth alone.
#[test]
fn plans_past_the_state_budget_are_refused_before_any_work() {
    let svc = copy_service();
    let k = svc.keys().clone();
    let id = session(&svc, EnvKind::Real, Phase::Running);
    let mut req = gats_client_plan(Some(id));
    req.planner = PlannerKind::Uct;
    req.depth = 3;
    req.simulations = 4000; // 24,000 states, within UCT's own cap of 4096 simulations
    let got = call(&svc, &k.plan(), &req);
    assert_eq!(code(&got), Some(ErrorCode::InvalidArgument));
    assert!(got.unwrap_err().message.contains("budget"));
    req.simulations = 64;
    let ok: PlanReply = decode(&call(&svc, &k.plan(), &req).unwrap()).unwrap();
    assert_eq!(ok.values.len(), 6);
}

/// A saturated model lane answers `overloaded` at once and does nothing, while real-env
/// steps, in their own lane, go on unhindered.
#[test]
fn model_load_is_shed_with_overloaded_and_never_stalls_real_steps() {
    use std::time::{Duration, Instant};
    let sim = Hooked::new(Duration::from_millis(400));
    let limits = Limits {
        max_model_requests: 2,
        admission_wait: Duration::from_millis(50),
        ..Limits::default()
    };
    let svc = Service::new("t", rom(), limits).with_model(sim, 1).unwrap();
    let k = svc.keys().clone();
    let real = session(&svc, EnvKind::Real, Phase::Running);
    let dream = session(&svc, EnvKind::Dream, Phase::Running);
    let mut plan = gats_client_plan(Some(real));
    plan.depth = 1;
    std::thread::scope(|s| {
        let busy: Vec<_> = (0..2)
            .map(|_| s.spawn(|| call(&svc, &k.plan(), &plan)))
            .collect();
        std::thread::sleep(Duration::from_millis(100));
        // Both places are taken: a third model request is refused after the short wait.
        let t = Instant::now();
        let got = call(&svc, &k.step(dream), &StepRequest { action: 0 });
        assert_eq!(code(&got), Some(ErrorCode::Overloaded));
        assert!(t.elapsed() < Duration::from_millis(300));
        // Real steps meanwhile: quick.
        let t = Instant::now();
        for _ in 0..10 {
            call(&svc, &k.step(real), &StepRequest { action: 2 }).unwrap();
        }
        assert!(
            t.elapsed() < Duration::from_millis(300),
            "{:?}",
            t.elapsed()
        );
        for b in busy {
            b.join().unwrap().unwrap();
        }
    });
    // The refused step did nothing: the dream steps on from where it was.
    let s: StepReply =
        decode(&call(&svc, &k.step(dream), &StepRequest { action: 0 }).unwrap()).unwrap();
    assert_eq!(s.info.elapsed_steps, 1);
}

#[test]
fn a_burst_of_creates_past_the_create_lane_is_overloaded_and_leaves_nothing_behind() {
    // Creates load a ROM each under ALE's global lock: past a few at once they are
    // answered `overloaded` at their admission time rather than queued until their
    // clients give up (which left orphaned sessions).
    let limits = Limits {
        admission_wait: std::time::Duration::ZERO,
        ..Limits::default()
    };
    let svc: Service<CopySim> = Service::new("t", rom(), limits);
    let burst = 4 * gats_server::serve::CREATE_LANE;
    let results: Vec<Result<u64, ErrorBody>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..burst)
            .map(|i| {
                let svc = &svc;
                s.spawn(move || create_for(svc, Some(&format!("c{i}"))))
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let created = results.iter().filter(|r| r.is_ok()).count();
    let overloaded = results
        .iter()
        .filter(|r| code(r) == Some(ErrorCode::Overloaded))
        .count();
    assert_eq!(created + overloaded, burst, "{results:?}");
    assert!(created >= 1 && overloaded >= 1, "{results:?}");
    assert_eq!(
        svc.sessions().len(),
        created,
        "a refused create holds no session"
    );
}

/// A sink that records what it is asked and given; it watches only `watched`.
#[derive(Default)]
struct Recorder {
    watched: std::sync::Mutex<std::collections::HashSet<u64>>,
    events: std::sync::Mutex<Vec<EnvEvent>>,
    asked: std::sync::atomic::AtomicUsize,
    opened: std::sync::Mutex<Vec<u64>>,
    closed: std::sync::Mutex<Vec<u64>>,
}

impl gats_server::serve::events::EventSink for Recorder {
    fn wants(&self, env_id: u64) -> bool {
        self.asked
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        self.watched.lock().unwrap().contains(&env_id)
    }
    fn publish(&self, event: &EnvEvent) {
        self.events.lock().unwrap().push(event.clone());
    }
    fn opened(&self, env_id: u64) {
        self.opened.lock().unwrap().push(env_id);
    }
    fn closed(&self, env_id: u64) {
        self.closed.lock().unwrap().push(env_id);
    }
}

#[test]
fn a_watched_session_tells_every_operation_in_order_and_an_unwatched_one_nothing() {
    let rec = std::sync::Arc::new(Recorder::default());
    let svc = emulator_service().with_events(rec.clone());
    let k = svc.keys().clone();
    let watched = create_for(&svc, None).unwrap();
    let other = create_for(&svc, None).unwrap();
    assert_eq!(*rec.opened.lock().unwrap(), vec![watched, other]);
    rec.watched.lock().unwrap().insert(watched);
    // Paired: the event carries the dream's side of each step.
    let paired: CreateReply = decode(
        &call(
            &svc,
            &k.create(),
            &CreateRequest {
                kind: EnvKind::Paired,
                options: None,
                client: None,
            },
        )
        .unwrap(),
    )
    .unwrap();
    let paired = paired.env_id;
    rec.watched.lock().unwrap().insert(paired);
    for id in [watched, other, paired] {
        call(&svc, &k.reset(id), &ResetRequest { seed: Some(1) }).unwrap();
    }
    let mut replies = Vec::new();
    for a in [2, 3, 0] {
        let r: StepReply =
            decode(&call(&svc, &k.step(watched), &StepRequest { action: a }).unwrap()).unwrap();
        replies.push(r);
        call(&svc, &k.step(other), &StepRequest { action: a }).unwrap();
    }
    // A batch step counts as one operation of each of its sessions.
    call(
        &svc,
        &k.batch(),
        &BatchRequest {
            ops: vec![
                BatchOp {
                    env_id: watched,
                    action: Some(1),
                    reset: false,
                    seed: None,
                },
                BatchOp {
                    env_id: paired,
                    action: Some(2),
                    reset: false,
                    seed: None,
                },
            ],
            ..Default::default()
        },
    )
    .unwrap();
    call(&svc, &k.resync(paired), &ResyncRequest {}).unwrap();
    // A failed step is no operation and tells nothing.
    assert!(call(&svc, &k.step(watched), &StepRequest { action: 99 }).is_err());
    call(&svc, &k.close(watched), &CloseRequest {}).unwrap();
    let events = rec.events.lock().unwrap().clone();
    assert!(
        events.iter().all(|e| e.env_id != other),
        "the unwatched session told"
    );
    let mine: Vec<&EnvEvent> = events.iter().filter(|e| e.env_id == watched).collect();
    let kinds: Vec<EventKind> = mine.iter().map(|e| e.kind).collect();
    use EventKind::*;
    assert_eq!(kinds, vec![Reset, Step, Step, Step, Step, Close]);
    assert_eq!(
        mine.iter().map(|e| e.seq).collect::<Vec<_>>(),
        vec![1, 2, 3, 4, 5, 6]
    );
    assert_eq!(
        mine.iter().map(|e| e.action).collect::<Vec<_>>(),
        vec![None, Some(2), Some(3), Some(0), Some(1), None]
    );
    for (e, r) in mine[1..4].iter().zip(&replies) {
        assert_eq!(
            e.result.as_ref(),
            Some(r),
            "an event carries the client's reply"
        );
    }
    assert!(mine[5].result.is_none());
    assert!(mine.iter().all(|e| e.env_kind == EnvKind::Real));
    let pe: Vec<&EnvEvent> = events.iter().filter(|e| e.env_id == paired).collect();
    assert_eq!(
        pe.iter().map(|e| e.kind).collect::<Vec<_>>(),
        vec![Reset, Step, Resync]
    );
    let step = pe[1].result.as_ref().unwrap();
    let dream = &step.info.paired.as_ref().expect("paired info").dream_obs;
    assert_eq!(dream.shape, step.obs.shape);
    assert_eq!(*rec.closed.lock().unwrap(), vec![watched]);
    // Idle expiry closes with an event too.
    let expired = svc.expire_idle(std::time::Duration::ZERO);
    assert_eq!(expired.len(), 2);
    let last = rec.events.lock().unwrap().last().cloned().unwrap();
    assert_eq!((last.env_id, last.kind), (paired, Close));
}
