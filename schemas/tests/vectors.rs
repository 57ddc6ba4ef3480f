//! Golden vectors: one MessagePack file per message under `schemas/vectors/`.
//! Rust must encode each sample to exactly the file's bytes and decode the file back
//! to the sample; the Python client's tests check the same files. Regenerate after a
//! deliberate protocol change with `GATS_WRITE_VECTORS=1 cargo test -p gats-schemas`.

use gats_schemas::*;
use serde::{de::DeserializeOwned, Serialize};
use std::{fmt::Debug, path::PathBuf};

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("vectors")
}

fn check<T: Serialize + DeserializeOwned + PartialEq + Debug>(
    name: &str,
    value: T,
) -> Option<String> {
    let path = dir().join(format!("{name}.msgpack"));
    let bytes = encode(&value).expect("encode");
    if std::env::var_os("GATS_WRITE_VECTORS").is_some() {
        std::fs::write(&path, &bytes).expect("write vector");
    }
    let golden = match std::fs::read(&path) {
        Ok(g) => g,
        Err(e) => return Some(format!("{name}: cannot read {}: {e}", path.display())),
    };
    if golden != bytes {
        return Some(format!("{name}: encoding differs from the golden file"));
    }
    let back: T = decode(&golden).expect("decode golden");
    if back != value {
        return Some(format!("{name}: decoded {back:?}, expected {value:?}"));
    }
    None
}

fn obs(shape: &[u32]) -> Observation {
    let n: u32 = shape.iter().product();
    Observation {
        shape: shape.to_vec(),
        dtype: Dtype::Uint8,
        data: (0..n).map(|i| (i * 37 % 256) as u8).collect(),
    }
}

fn info() -> StepInfo {
    StepInfo {
        lives: 0,
        episode_frame_number: 1234,
        frame_number: 99_999,
        elapsed_steps: 300,
        episode_return: -3.0,
        ..Default::default()
    }
}

#[test]
fn golden_vectors_match() {
    let step = StepReply {
        obs: obs(&[4, 2, 3]),
        reward: 1.0,
        terminated: false,
        truncated: true,
        info: info(),
    };
    let failures: Vec<String> = [
        check(
            "info_reply",
            InfoReply {
                server: "gats-serve".into(),
                server_id: "5c1e0a9f3b7d2e64".into(),
                server_version: "0.1.0".into(),
                protocol_version: PROTOCOL_VERSION,
                namespace: "default".into(),
                env_kinds: vec![EnvKind::Real],
                sessions: 2,
                max_sessions: 64,
                model_queue: 3,
                plans_served: 41,
                max_sessions_per_client: 32,
                idle_timeout_s: 300.0,
                max_payload_bytes: 1 << 20,
                features: vec![],
                model: None,
            },
        ),
        check(
            "create_request_default",
            CreateRequest {
                kind: EnvKind::Real,
                options: None,
                client: None,
            },
        ),
        check(
            "create_request_client",
            CreateRequest {
                kind: EnvKind::Dream,
                options: None,
                client: Some("3f2a9c4e1b7d6a05".into()),
            },
        ),
        check(
            "create_request_options",
            CreateRequest {
                kind: EnvKind::Real,
                options: Some(EnvOptions {
                    repeat_action_probability: 0.0,
                    noop_max: 0,
                    max_episode_steps: Some(1000),
                    ..EnvOptions::default()
                }),
                client: None,
            },
        ),
        check(
            "create_reply",
            CreateReply {
                env_id: 17,
                server_id: "5c1e0a9f3b7d2e64".into(),
                observation_space: BoxSpace {
                    low: 0.0,
                    high: 255.0,
                    shape: vec![4, 84, 84],
                    dtype: Dtype::Uint8,
                },
                action_space: DiscreteSpace { n: 6 },
                action_meanings: ["NOOP", "FIRE", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE"]
                    .map(String::from)
                    .to_vec(),
                options: EnvOptions::default(),
            },
        ),
        check("reset_request_seed", ResetRequest { seed: Some(42) }),
        check("reset_request_empty", ResetRequest { seed: None }),
        check(
            "reset_reply",
            ResetReply {
                obs: obs(&[4, 2, 3]),
                info: info(),
            },
        ),
        check("step_request", StepRequest { action: 3 }),
        check("step_reply", step.clone()),
        check(
            "render_reply",
            RenderReply {
                frame: obs(&[2, 2, 3]),
            },
        ),
        check("close_request", CloseRequest {}),
        check("close_reply", CloseReply { env_id: 17 }),
        check(
            "batch_request",
            BatchRequest {
                ops: vec![
                    BatchOp {
                        env_id: 1,
                        action: Some(2),
                        reset: false,
                        seed: None,
                    },
                    BatchOp {
                        env_id: 2,
                        action: None,
                        reset: true,
                        seed: Some(7),
                    },
                ],
                newest_frame: false,
            },
        ),
        check(
            "batch_request_newest",
            BatchRequest {
                ops: vec![BatchOp::step(1, 2)],
                newest_frame: true,
            },
        ),
        check(
            "batch_reply",
            BatchReply {
                results: vec![
                    BatchResult {
                        ok: Some(step),
                        error: None,
                    },
                    BatchResult {
                        ok: None,
                        error: Some(ErrorBody::new(ErrorCode::UnknownEnv, "no env 2")),
                    },
                ],
            },
        ),
        check(
            "plan_request",
            PlanRequest {
                obs: Some(obs(&[4, 2, 2])),
                env_id: None,
                depth: 2,
                gamma: 0.99,
                planner: PlannerKind::Uct,
                simulations: 20,
                actions: ActionSet::Distinct,
                seed: Some(4),
                model_digest: Some("9e107d9d372bb6826bd81d3542a419d6".into()),
            },
        ),
        check(
            "plan_reply",
            PlanReply {
                action: 2,
                values: vec![0.5, -0.25, 1.0, 0.0, 0.125, -1.0],
                leaves: 36,
                model_calls: 2,
                time_ms: 12.5,
                depth: 2,
                planner: PlannerKind::Tree,
                expanded: vec![0, 2, 3],
            },
        ),
        check(
            "paired_step_reply",
            StepReply {
                obs: obs(&[4, 2, 3]),
                reward: 0.0,
                terminated: false,
                truncated: false,
                info: StepInfo {
                    reward_probs: Some([0.25, 0.5, 0.25]),
                    p_terminal: Some(0.125),
                    paired: Some(PairedInfo {
                        dream_obs: obs(&[4, 2, 3]),
                        dream_reward: -1.0,
                        dream_terminated: false,
                        reward_probs: [0.25, 0.5, 0.25],
                        l1: 0.5,
                        psnr: 30.0,
                        reward_agree: false,
                        steps_since_sync: 3,
                        objects: Some(ObjectFigures {
                            ball_px: Some(1.5),
                            ball_agree: true,
                            player_px: Some(0.0),
                            opponent_px: None,
                            changed_l1: Some(12.0),
                            copy_ball_px: Some(6.0),
                            copy_ball_agree: false,
                            copy_player_px: Some(2.0),
                            copy_opponent_px: Some(1.0),
                            copy_changed_l1: None,
                        }),
                    }),
                    ..info()
                },
            },
        ),
        check(
            "env_event",
            EnvEvent {
                env_id: 9,
                seq: 12,
                kind: EventKind::Step,
                env_kind: EnvKind::Paired,
                action: Some(2),
                result: Some(StepReply {
                    obs: obs(&[4, 2, 3]),
                    reward: 1.0,
                    terminated: false,
                    truncated: false,
                    info: info(),
                }),
                error: None,
            },
        ),
        check(
            "env_event_close",
            EnvEvent {
                env_id: 9,
                seq: 13,
                kind: EventKind::Close,
                env_kind: EnvKind::Real,
                action: None,
                result: None,
                error: None,
            },
        ),
        check(
            "env_event_error",
            EnvEvent {
                env_id: 9,
                seq: 13,
                kind: EventKind::Step,
                env_kind: EnvKind::Real,
                action: Some(7),
                result: None,
                error: Some(ErrorBody::new(
                    ErrorCode::InvalidAction,
                    "action 7 is not in 0..6",
                )),
            },
        ),
        check("watched_reply", WatchedReply { watched: true }),
        check(
            "stream_op_step",
            StreamOp {
                action: Some(3),
                reset: false,
                seed: None,
            },
        ),
        check(
            "stream_op_reset",
            StreamOp {
                action: None,
                reset: true,
                seed: Some(42),
            },
        ),
        check(
            "info_reply_model",
            InfoReply {
                server: "gats-serve".into(),
                server_id: "5c1e0a9f3b7d2e64".into(),
                server_version: "0.1.0".into(),
                protocol_version: PROTOCOL_VERSION,
                namespace: "default".into(),
                env_kinds: vec![EnvKind::Real, EnvKind::Dream, EnvKind::Paired],
                sessions: 0,
                max_sessions: 64,
                model_queue: 0,
                plans_served: 0,
                max_sessions_per_client: 32,
                idle_timeout_s: 300.0,
                max_payload_bytes: 1 << 20,
                features: features(),
                model: Some(ModelInfo {
                    kind: "emulator".into(),
                    path: "emulator".into(),
                    digest: "emulator".into(),
                    gats_version: "0.1.0".into(),
                    train_steps: 0,
                    model_updates: 0,
                    wall_s: 0.0,
                    train_depth: 0,
                    ngf: 0,
                    max_plan_depth: 3,
                    precision: String::new(),
                    leaves: String::new(),
                    fidelity: None,
                }),
            },
        ),
        check(
            "error_body",
            ErrorBody::new(ErrorCode::InvalidAction, "action 9 is not in Discrete(6)"),
        ),
    ]
    .into_iter()
    .flatten()
    .collect();
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn unknown_request_fields_are_refused() {
    let with_typo = rmp_serde::to_vec_named(&serde_json_like::Typo {
        kind: "real",
        optionz: 1,
    })
    .unwrap();
    let err = decode::<CreateRequest>(&with_typo).unwrap_err().to_string();
    assert!(err.contains("optionz"), "{err}");
    let bad_option = rmp_serde::to_vec_named(&serde_json_like::BadOption {
        frameskip: 4,
        repeat_action_probabilty: 0.1,
    })
    .unwrap();
    let err = decode::<EnvOptions>(&bad_option).unwrap_err().to_string();
    assert!(err.contains("repeat_action_probabilty"), "{err}");
}

#[test]
fn wrong_types_are_refused_with_the_type_named() {
    let wrong = rmp_serde::to_vec_named(&serde_json_like::StringAction { action: "left" }).unwrap();
    let err = decode::<StepRequest>(&wrong).unwrap_err().to_string();
    assert!(err.contains("StepRequest"), "{err}");
    assert!(decode::<StepRequest>(b"\xc1garbage").is_err());
}

/// An old server's `ModelInfo` (before `digest`, `precision` and `leaves`) reads as such a
/// server served: Q′ at the leaves, f32 arithmetic; and a newer one's extra field is
/// ignored by this one's reader.
#[test]
fn an_old_servers_model_info_reads_with_its_defaults() {
    let old = rmp_serde::to_vec_named(&serde_json_like::OldModelInfo {
        kind: "nets",
        path: "pong",
        gats_version: "0.0.9",
        train_steps: 10,
        model_updates: 2,
        wall_s: 1.5,
        train_depth: 0,
        ngf: 24,
        max_plan_depth: 3,
        from_the_future: 7,
    })
    .unwrap();
    let m: ModelInfo = decode(&old).unwrap();
    assert_eq!(
        (m.leaves.as_str(), m.precision.as_str(), m.digest.as_str()),
        ("q_prime", "f32", "")
    );
    assert_eq!((m.ngf, m.max_plan_depth), (24, 3));
}

mod serde_json_like {
    #[derive(serde::Serialize)]
    pub struct OldModelInfo {
        pub kind: &'static str,
        pub path: &'static str,
        pub gats_version: &'static str,
        pub train_steps: u64,
        pub model_updates: u64,
        pub wall_s: f64,
        pub train_depth: u32,
        pub ngf: u32,
        pub max_plan_depth: u32,
        pub from_the_future: u8,
    }
    #[derive(serde::Serialize)]
    pub struct Typo {
        pub kind: &'static str,
        pub optionz: u8,
    }
    #[derive(serde::Serialize)]
    pub struct BadOption {
        pub frameskip: u32,
        pub repeat_action_probabilty: f64,
    }
    #[derive(serde::Serialize)]
    pub struct StringAction {
        pub action: &'static str,
    }
}
