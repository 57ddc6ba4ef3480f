//! End to end across the process boundary: the `gats-serve` binary on 127.0.0.1 and the
//! Rust client, blocking and async.

mod support;

use gats_client::gats_schemas::{BatchOp, EnvKind, EnvOptions, ErrorCode};
use gats_client::{blocking, Client, ClientError, ConnectOptions, Env};
use std::process::Child;
use std::time::Duration;

struct Server {
    child: Child,
    endpoint: String,
}

impl Server {
    fn start(namespace: &str) -> Server {
        Server::start_with(namespace, &[])
    }

    fn start_with(namespace: &str, args: &[&str]) -> Server {
        let (child, endpoint) = support::spawn_listening(
            env!("CARGO_BIN_EXE_gats-serve"),
            &[&["--namespace", namespace][..], args].concat(),
        );
        Server { child, endpoint }
    }

    fn opts(&self, namespace: &str) -> ConnectOptions {
        ConnectOptions {
            endpoint: self.endpoint.clone(),
            namespace: namespace.into(),
            timeout: Duration::from_secs(10),
            zenoh_config: None,
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[test]
fn blocking_client_plays_a_full_episode() {
    let server = Server::start("rs1");
    let client = blocking::Client::connect(server.opts("rs1")).unwrap();
    assert_eq!(
        client.server_info().env_kinds,
        vec![EnvKind::Real, EnvKind::Dream, EnvKind::Paired],
        "the shipped model is served by default"
    );
    // One server: the fleet is it, and a create may name it.
    let servers = client.servers().unwrap();
    assert_eq!(servers.len(), 1);
    assert_eq!(servers[0].server_id, client.server_info().server_id);
    assert!(!servers[0].server_id.is_empty());
    let named = client
        .create_on(EnvKind::Real, None, Some(&servers[0].server_id))
        .unwrap();
    assert_eq!(named.server_id, servers[0].server_id);
    client.close(named.env_id).unwrap();
    let mut env = client.make_real(None).unwrap();
    assert_eq!(env.observation_shape(), [4, 84, 84]);
    assert_eq!(env.num_actions(), 6);
    let (obs, info) = env.reset(Some(1)).unwrap();
    assert_eq!(obs.data.len(), 4 * 84 * 84);
    assert_eq!(info.elapsed_steps, 0);
    let (mut points_for, mut points_against, mut steps) = (0, 0, 0u64);
    loop {
        let s = env.step((steps % 6) as i64).unwrap();
        steps += 1;
        points_for += (s.reward > 0.0) as u32;
        points_against += (s.reward < 0.0) as u32;
        if s.terminated || s.truncated {
            assert!(s.terminated);
            assert_eq!(s.info.elapsed_steps, steps);
            break;
        }
    }
    assert_eq!(points_for.max(points_against), 21);
    let frame = env.render().unwrap();
    assert_eq!(frame.shape, [210, 160, 3]);
    let err = env.step(0).unwrap_err();
    assert_eq!(err.code(), Some(ErrorCode::NeedsReset), "{err}");
    let id = env.env_id();
    drop(env);
    // Dropping the env closed the session.
    assert_eq!(
        client.reset(id, None).unwrap_err().code(),
        Some(ErrorCode::UnknownEnv)
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn async_client_batches_and_gets_typed_errors() {
    let server = Server::start("rs2");
    let client = Client::connect(server.opts("rs2")).await.unwrap();
    let opts = EnvOptions {
        repeat_action_probability: 0.0,
        noop_max: 0,
        ..EnvOptions::default()
    };
    let a = client
        .create(EnvKind::Real, Some(opts.clone()))
        .await
        .unwrap()
        .env_id;
    let b = client
        .create(EnvKind::Real, Some(opts))
        .await
        .unwrap()
        .env_id;
    let resets = client
        .batch(vec![
            BatchOp {
                env_id: a,
                action: None,
                reset: true,
                seed: Some(4),
            },
            BatchOp {
                env_id: b,
                action: None,
                reset: true,
                seed: Some(4),
            },
        ])
        .await
        .unwrap();
    let steps = client
        .batch(vec![
            BatchOp {
                env_id: a,
                action: Some(2),
                reset: false,
                seed: None,
            },
            BatchOp {
                env_id: b,
                action: Some(2),
                reset: false,
                seed: None,
            },
        ])
        .await
        .unwrap();
    // Same seed, same action, no stochasticity: identical observations, in op order.
    for r in [&resets, &steps] {
        let (x, y) = (
            r.results[0].ok.as_ref().unwrap(),
            r.results[1].ok.as_ref().unwrap(),
        );
        assert_eq!(x.obs, y.obs);
    }
    assert_eq!(steps.results[0].ok.as_ref().unwrap().info.elapsed_steps, 1);

    let err = client.step(a, 17).await.unwrap_err();
    assert_eq!(err.code(), Some(ErrorCode::InvalidAction), "{err}");
    let err = client.step(999, 0).await.unwrap_err();
    assert_eq!(err.code(), Some(ErrorCode::UnknownEnv), "{err}");
    let full = EnvOptions {
        full_action_space: true,
        ..EnvOptions::default()
    };
    // The model was trained on the minimal action set.
    let err = client.create(EnvKind::Dream, Some(full)).await.unwrap_err();
    assert_eq!(err.code(), Some(ErrorCode::InvalidArgument), "{err}");
    let bad = EnvOptions {
        frameskip: 0,
        ..EnvOptions::default()
    };
    let err = client.create(EnvKind::Real, Some(bad)).await.unwrap_err();
    assert_eq!(err.code(), Some(ErrorCode::InvalidArgument), "{err}");
    assert_eq!(client.info().await.unwrap().sessions, 2);
    client.close(a).await.unwrap();
    client.close(b).await.unwrap();
    assert_eq!(client.info().await.unwrap().sessions, 0);
}

#[tokio::test(flavor = "multi_thread")]
async fn unreachable_server_and_unknown_namespace_are_errors() {
    let opts = ConnectOptions {
        endpoint: "tcp/127.0.0.1:1".into(),
        ..ConnectOptions::default()
    };
    assert!(matches!(
        Client::connect(opts).await,
        Err(ClientError::Unreachable(_))
    ));
    let server = Server::start("rs3");
    let err = Client::connect(server.opts("nobody-here"))
        .await
        .err()
        .expect("connected to nobody");
    assert!(matches!(err, ClientError::Unreachable(_)), "{err}");

    // A Zenoh config file in place of the endpoint, as the Python client takes one.
    let dir = std::env::temp_dir().join(format!("gats-zcfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("client.json5");
    std::fs::write(
        &file,
        format!(
            "{{ mode: \"client\", connect: {{ endpoints: [\"{}\"] }}, scouting: {{ multicast: {{ enabled: false }} }} }}",
            server.endpoint
        ),
    )
    .unwrap();
    let by_file = ConnectOptions {
        endpoint: "tcp/127.0.0.1:1".into(), // not used: the file says where
        zenoh_config: Some(file.clone()),
        ..server.opts("rs3")
    };
    let client = Client::connect(by_file).await.unwrap();
    assert_eq!(client.info().await.unwrap().namespace, "rs3");
    std::fs::write(&file, "{ not json5").unwrap();
    let bad = ConnectOptions {
        zenoh_config: Some(file),
        ..server.opts("rs3")
    };
    assert!(matches!(
        Client::connect(bad).await,
        Err(ClientError::Zenoh(_))
    ));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The tests' ports never come from the kernel's ephemeral range, where an outgoing
/// connection could take one between its choice and the server's bind (CI saw it), and no
/// two calls give the same port.
#[test]
fn test_ports_are_below_the_ephemeral_range_and_distinct() {
    let range = std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range")
        .unwrap_or_else(|_| "32768 60999".into());
    let low: u16 = range.split_whitespace().next().unwrap().parse().unwrap();
    let ports: Vec<u16> = (0..50).map(|_| support::free_port()).collect();
    assert!(ports.iter().all(|&p| p < low), "{ports:?} vs {low}");
    let mut distinct = ports.clone();
    distinct.sort_unstable();
    distinct.dedup();
    assert_eq!(distinct.len(), ports.len(), "{ports:?}");
}

/// A Zenoh session listening on a free loopback port, as a made-up server's, and its
/// endpoint.
async fn made_up_server() -> (zenoh::Session, String) {
    let endpoint = format!("tcp/127.0.0.1:{}", support::free_port());
    let config = gats_server::serve::zenoh_config(&gats_server::serve::ZenohOptions {
        config_file: None,
        listen: Some(vec![endpoint.clone()]),
        connect: vec![],
        max_message_bytes: None,
    })
    .unwrap();
    (zenoh::open(config).await.unwrap(), endpoint)
}

/// A peer that answers gats keys with something other than a gats error body is named
/// as such at once (it used to be reported as a timeout, after the full timeout).
#[tokio::test(flavor = "multi_thread")]
async fn a_foreign_error_reply_is_not_a_timeout() {
    let (rogue, endpoint) = made_up_server().await;
    let queryable = rogue.declare_queryable("gats/rogue/**").await.unwrap();
    let answering = tokio::spawn(async move {
        while let Ok(q) = queryable.recv_async().await {
            let _ = q.reply_err("not a gats server").await;
        }
    });
    let opts = ConnectOptions {
        endpoint,
        namespace: "rogue".into(),
        timeout: Duration::from_secs(10),
        zenoh_config: None,
    };
    let start = std::time::Instant::now();
    let err = Client::connect(opts)
        .await
        .err()
        .expect("connected to a rogue");
    assert!(matches!(err, ClientError::NotGats { .. }), "{err}");
    assert!(err.to_string().contains("not a gats server"), "{err}");
    assert!(
        start.elapsed() < Duration::from_secs(5),
        "{:?}",
        start.elapsed()
    );
    answering.abort();
}

/// The shipped model through the Rust client: a dream episode that a seed fixes, a
/// paired step with both observations, plan answers, and typed errors for bad plans.
#[test]
fn rust_client_dreams_pairs_and_plans_on_the_shipped_model() {
    let server = Server::start("rsmodel");
    let client = blocking::Client::connect(server.opts("rsmodel")).unwrap();
    let model = client
        .server_info()
        .model
        .clone()
        .expect("the shipped model is served");
    assert!(model.train_steps > 0 && model.max_plan_depth >= 2);
    assert_eq!(
        model.leaves, "q",
        "leaves valued by Q unless --leaves q-prime"
    );

    let opts = EnvOptions {
        horizon: Some(12),
        ..EnvOptions::default()
    };
    let run = |seed| {
        let mut env = client.make(EnvKind::Dream, Some(opts.clone())).unwrap();
        let (first, _) = env.reset(Some(seed)).unwrap();
        let mut frames = vec![first.data];
        let mut last = None;
        for t in 0..12 {
            let s = env.step((t % 6) as i64).unwrap();
            assert_eq!(s.obs.shape, [4, 84, 84]);
            let probs = s
                .info
                .reward_probs
                .expect("dream steps carry reward probabilities");
            assert!((probs.iter().sum::<f32>() - 1.0).abs() < 1e-4);
            frames.push(s.obs.data.clone());
            let end = s.terminated || s.truncated;
            last = Some(s);
            if end {
                break;
            }
        }
        (frames, last.unwrap())
    };
    let (a, last) = run(4);
    let (b, _) = run(4);
    assert_eq!(a, b, "the same seed dreams the same episode");
    assert!(last.terminated || (last.truncated && last.info.elapsed_steps == 12));

    let mut paired = client.make(EnvKind::Paired, None).unwrap();
    paired.reset(Some(1)).unwrap();
    let s = paired.step(2).unwrap();
    let p = s.info.paired.expect("paired steps carry the dream");
    assert_eq!(p.dream_obs.data.len(), s.obs.data.len());
    assert_eq!(p.steps_since_sync, 1);
    // The figures describe the two frames they came with.
    let newest = |d: &[u8]| d[d.len() - 84 * 84..].to_vec();
    let (real, dream) = (newest(&s.obs.data), newest(&p.dream_obs.data));
    let l1 = real
        .iter()
        .zip(&dream)
        .map(|(&a, &b)| (a as f64 - b as f64).abs() / 255.0)
        .sum::<f64>()
        / real.len() as f64;
    assert!((p.l1 - l1).abs() < 1e-9, "l1 {} vs {l1}", p.l1);
    assert_eq!(p.psnr >= 99.0, real == dream);
    assert!(p.objects.is_some(), "paired steps carry the object figures");
    client.resync(paired.env_id()).unwrap();

    // A session knows how long the ball has been gone (the serve clock reads it); four
    // frames know it only where one shows the ball: play on until the ball is in play.
    let mut obs = s.obs.clone();
    for _ in 0..60 {
        if gats_server::env::Objects::shows_ball(&newest(&obs.data)) {
            break;
        }
        obs = paired.step(0).unwrap().obs;
    }
    assert!(
        gats_server::env::Objects::shows_ball(&newest(&obs.data)),
        "no serve within 60 steps"
    );
    client.resync(paired.env_id()).unwrap();
    let plan = client
        .plan(&gats_client::plan_request(Some(obs.clone()), None, 2))
        .unwrap();
    // One action per distinct effect by default (NOOP, RIGHT, LEFT): 3² leaves, values
    // for all six actions, FIRE variants valued as their plain action.
    assert_eq!((plan.values.len(), plan.leaves), (6, 9));
    assert_eq!(plan.expanded, vec![0, 2, 3]);
    assert_eq!(
        (plan.values[1], plan.values[4], plan.values[5]),
        (plan.values[0], plan.values[2], plan.values[3])
    );
    let by_env = client
        .plan(&gats_client::plan_request(None, Some(paired.env_id()), 2))
        .unwrap();
    assert_eq!(
        plan.values, by_env.values,
        "the session's observation is the same state"
    );
    let too_deep = client.plan(&gats_client::plan_request(Some(obs), None, 99));
    match too_deep {
        Err(ClientError::Server(e)) => assert_eq!(e.code, ErrorCode::InvalidArgument),
        other => panic!("expected invalid_argument, got {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn the_async_client_follows_a_sessions_events() {
    let server = Server::start("rs-events");
    let client = Client::connect(server.opts("rs-events")).await.unwrap();
    let id = client.create(EnvKind::Real, None).await.unwrap().env_id;
    let mut events = client.events(id).await.unwrap();
    let start = std::time::Instant::now();
    while !client.watched(id).await.unwrap() {
        assert!(start.elapsed() < Duration::from_secs(10), "never watched");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let reset = client.reset(id, Some(3)).await.unwrap();
    let steps = [
        client.step(id, 2).await.unwrap(),
        client.step(id, 3).await.unwrap(),
    ];
    client.close(id).await.unwrap();
    let t = Duration::from_secs(5);
    let first = events.next(t).await.unwrap();
    assert_eq!((first.seq, first.env_id), (1, id));
    assert_eq!(first.result.unwrap().obs, reset.obs);
    for (a, reply) in [2, 3].into_iter().zip(steps) {
        let e = events.next(t).await.unwrap();
        assert_eq!(e.action, Some(a));
        assert_eq!(e.result, Some(reply));
    }
    let last = events.next(t).await.unwrap();
    assert_eq!((last.seq, last.result), (4, None));
    let quiet = events.next(Duration::from_millis(200)).await;
    assert!(
        matches!(quiet, Err(ClientError::Timeout { .. })),
        "{quiet:?}"
    );
}

/// A server of protocol version 2 from before `BatchRequest::newest_frame`: its `info`
/// lists no features, and its batch requests are strict, an unknown field refused with
/// `bad_request` as every request of the protocol is. A client asking for newest frames
/// sends it a plain batch and is answered whole stacks.
async fn server_before_newest_frames(namespace: &str) -> (zenoh::Session, String) {
    use gats_client::gats_schemas::{
        decode, encode, BatchReply, BatchResult, Dtype, ErrorBody, Keys, Observation, StepInfo,
        StepReply,
    };
    #[derive(serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct OldBatchRequest {
        ops: Vec<BatchOp>,
    }
    let (old, endpoint) = made_up_server().await;
    let keys = Keys::new(namespace);
    let id = "old-1";
    let info = encode(&support::made_up_info(namespace, id)).unwrap();
    std::mem::forget(
        old.liveliness()
            .declare_token(keys.alive(id))
            .await
            .unwrap(),
    );
    let queryable = old
        .declare_queryable(format!("gats/{namespace}/**"))
        .await
        .unwrap();
    tokio::spawn(async move {
        while let Ok(q) = queryable.recv_async().await {
            let key = q.key_expr().as_str().to_string();
            let payload = q
                .payload()
                .map(|p| p.to_bytes().to_vec())
                .unwrap_or_default();
            let _ = if key.ends_with("/info") {
                q.reply(q.key_expr().clone(), info.clone()).await
            } else if key.ends_with("/env/batch") {
                match decode::<OldBatchRequest>(&payload) {
                    Ok(req) => {
                        let stack = |i: u64| StepReply {
                            obs: Observation {
                                shape: vec![4, 84, 84],
                                dtype: Dtype::Uint8,
                                data: vec![i as u8; 4 * 84 * 84],
                            },
                            reward: 0.0,
                            terminated: false,
                            truncated: false,
                            info: StepInfo::default(),
                        };
                        let results = req
                            .ops
                            .iter()
                            .map(|op| BatchResult {
                                ok: Some(stack(op.env_id)),
                                error: None,
                            })
                            .collect();
                        q.reply(
                            q.key_expr().clone(),
                            encode(&BatchReply { results }).unwrap(),
                        )
                        .await
                    }
                    Err(e) => {
                        let body = ErrorBody::new(ErrorCode::BadRequest, e.to_string());
                        q.reply_err(encode(&body).unwrap()).await
                    }
                }
            } else {
                q.reply_err(encode(&ErrorBody::new(ErrorCode::BadRequest, key)).unwrap())
                    .await
            };
        }
    });
    (old, endpoint)
}

#[tokio::test(flavor = "multi_thread")]
async fn newest_frames_are_asked_only_of_servers_that_list_them() {
    use gats_client::gats_schemas::{BatchRequest, NEWEST_FRAME};
    let (_old, endpoint) = server_before_newest_frames("old").await;
    let client = Client::connect(ConnectOptions {
        endpoint,
        namespace: "old".into(),
        timeout: Duration::from_secs(10),
        zenoh_config: None,
    })
    .await
    .unwrap();
    let reply = client
        .batch_request(BatchRequest {
            ops: vec![BatchOp::step(3, 0), BatchOp::step(5, 1)],
            newest_frame: true,
        })
        .await
        .expect("a server without the feature is sent a plain batch");
    let got: Vec<(Vec<u32>, u8)> = reply
        .results
        .iter()
        .map(|r| {
            let obs = &r.ok.as_ref().expect("stepped").obs;
            (obs.shape.clone(), obs.data[0])
        })
        .collect();
    assert_eq!(got, [(vec![4, 84, 84], 3), (vec![4, 84, 84], 5)]);

    // A current server lists it and answers newest frames.
    let server = Server::start("rsnewest");
    let client = Client::connect(server.opts("rsnewest")).await.unwrap();
    let info = client.info().await.unwrap();
    assert!(info.features.iter().any(|f| f == NEWEST_FRAME), "{info:?}");
    let env = client.create(EnvKind::Real, None).await.unwrap().env_id;
    client.reset(env, Some(1)).await.unwrap();
    let reply = client
        .batch_request(BatchRequest {
            ops: vec![BatchOp::step(env, 0)],
            newest_frame: true,
        })
        .await
        .unwrap();
    let obs = &reply.results[0].ok.as_ref().expect("stepped").obs;
    assert_eq!(obs.shape, [1, 84, 84]);
}

/// Sessions open on the one server `client` sees.
async fn open_sessions(client: &Client) -> u64 {
    client.servers().await.unwrap()[0].sessions
}

/// Waits (polling, at most `within`) until the server holds `n` sessions; the count seen last.
async fn sessions_become(client: &Client, n: u64, within: Duration) -> u64 {
    let start = std::time::Instant::now();
    loop {
        let now = open_sessions(client).await;
        if now == n || start.elapsed() > within {
            return now;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// A client that goes away (here the `Client` dropped, its token with it; a crashed or
/// killed process drops its link, and so its token, the same way) gives its sessions back
/// after the server's `--client-grace`, where they used to be held to the idle timeout
/// (300 s); another client's session stays and steps on. A token that comes back within
/// the grace (a link re-made) keeps its client's sessions.
#[tokio::test(flavor = "multi_thread")]
async fn a_gone_clients_sessions_close_after_the_grace_and_no_one_elses() {
    use gats_client::gats_schemas::{CreateReply, CreateRequest, Keys};
    let ns = "rs-gone";
    let server = Server::start_with(ns, &["--client-grace", "1"]);
    let stay = Client::connect(server.opts(ns)).await.unwrap();
    let kept = stay.create(EnvKind::Real, None).await.unwrap().env_id;
    let leaving = Client::connect(server.opts(ns)).await.unwrap();
    let mut theirs = Vec::new();
    for kind in [EnvKind::Real, EnvKind::Dream] {
        theirs.push(leaving.create(kind, None).await.unwrap().env_id);
    }
    assert_eq!(open_sessions(&stay).await, 3);
    drop(leaving);
    assert_eq!(
        sessions_become(&stay, 1, Duration::from_secs(10)).await,
        1,
        "the gone client's two sessions are closed"
    );
    for id in theirs {
        let e = stay.step(id, 0).await.unwrap_err();
        assert_eq!(e.code(), Some(ErrorCode::UnknownEnv));
    }
    stay.reset(kept, Some(1)).await.unwrap();
    stay.step(kept, 0).await.unwrap();

    // A client whose token goes and comes back within the grace keeps its session.
    let keys = Keys::new(ns);
    let raw = zenoh::open({
        let mut c = zenoh::Config::default();
        c.insert_json5("mode", "\"client\"").unwrap();
        c.insert_json5("connect/endpoints", &format!("[{:?}]", server.endpoint))
            .unwrap();
        c
    })
    .await
    .unwrap();
    let token = raw
        .liveliness()
        .declare_token(keys.client_alive("blip"))
        .await
        .unwrap();
    let create = CreateRequest {
        kind: EnvKind::Real,
        options: None,
        client: Some("blip".into()),
    };
    let blip: CreateReply = stay.call(&keys.create(), Some(&create)).await.unwrap();
    drop(token);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let token = raw
        .liveliness()
        .declare_token(keys.client_alive("blip"))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(1500)).await;
    assert_eq!(open_sessions(&stay).await, 2, "back within the grace: kept");
    drop(token);
    assert_eq!(sessions_become(&stay, 1, Duration::from_secs(10)).await, 1);
    let e = stay.step(blip.env_id, 0).await.unwrap_err();
    assert_eq!(e.code(), Some(ErrorCode::UnknownEnv));
    raw.close().await.unwrap();
}
