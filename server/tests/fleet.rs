//! Scale-out: a Zenoh router (Zenoh's own, run in this test's process from the zenoh
//! crate) with two `gats-serve` processes joined to it and clients connected to the
//! router only. Sessions spread over both servers and each server holds exactly the
//! sessions placed on it; a burst of plans lands on both; a server cut off (stopped, its
//! links open) has its sessions fail with the typed `ServerGone` once its lease runs out,
//! while the other's keep stepping and new creates land on the server still there (the
//! Python test, `tests/test_fleet.py`, kills one instead).

mod support;

use gats_client::gats_schemas::{BatchOp, EnvKind, InfoReply, Observation};
use gats_client::{plan_request, Client, ClientError, ConnectOptions};
use std::collections::HashMap;
use std::process::Child;
use std::time::{Duration, Instant};

/// Zenoh's router, in process, on a free loopback port.
async fn router() -> (zenoh::Session, String) {
    let mut last = String::new();
    for _ in 0..3 {
        let endpoint = format!("tcp/127.0.0.1:{}", support::free_port());
        let mut config = zenoh::Config::default();
        config.insert_json5("mode", "\"router\"").unwrap();
        config
            .insert_json5("listen/endpoints", &format!("[{endpoint:?}]"))
            .unwrap();
        config
            .insert_json5("scouting/multicast/enabled", "false")
            .unwrap();
        match zenoh::open(config).await {
            Ok(s) => return (s, endpoint),
            Err(e) => last = e.to_string(),
        }
    }
    panic!("no router: {last}")
}

struct Fleet(Vec<Child>);

impl Drop for Fleet {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn server(router: &str) -> Child {
    support::spawn_ready(
        env!("CARGO_BIN_EXE_gats-serve"),
        &[
            "--connect",
            router,
            "--namespace",
            "fleet",
            "--model",
            "copy",
        ],
    )
}

async fn client(router: &str) -> Client {
    Client::connect(ConnectOptions {
        endpoint: router.into(),
        namespace: "fleet".into(),
        timeout: Duration::from_secs(10),
        zenoh_config: None,
    })
    .await
    .unwrap()
}

/// The servers' infos by id, once `n` of them answer (they join the router in turn).
async fn servers(c: &Client, n: usize) -> HashMap<String, InfoReply> {
    let t = Instant::now();
    loop {
        let infos = c.servers().await.unwrap();
        if infos.len() >= n || t.elapsed() > Duration::from_secs(10) {
            return infos
                .into_iter()
                .map(|i| (i.server_id.clone(), i))
                .collect();
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn stack(seed: u8) -> Observation {
    Observation {
        shape: vec![4, 84, 84],
        dtype: gats_client::gats_schemas::Dtype::Uint8,
        data: (0..4 * 84 * 84)
            .map(|i| (i as u8).wrapping_mul(seed))
            .collect(),
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn a_fleet_behind_a_router_places_balances_and_survives_a_lost_server() {
    let (_router, endpoint) = router().await;
    let fleet = Fleet(vec![server(&endpoint), server(&endpoint)]);
    let c = client(&endpoint).await;
    let before = servers(&c, 2).await;
    assert_eq!(before.len(), 2, "both servers answer info: {before:?}");
    let digests: Vec<String> = before
        .values()
        .map(|i| i.model.as_ref().unwrap().digest.clone())
        .collect();
    assert_eq!(digests[0], digests[1], "one model: one digest");

    // Eight dream sessions spread four and four; each server holds exactly its own.
    let mut owner_of = HashMap::new();
    for _ in 0..8 {
        let created = c.create(EnvKind::Dream, None).await.unwrap();
        assert!(before.contains_key(&created.server_id), "{created:?}");
        c.reset(created.env_id, Some(1)).await.unwrap();
        owner_of.insert(created.env_id, created.server_id);
    }
    let after = servers(&c, 2).await;
    for (id, info) in &after {
        let placed = owner_of.values().filter(|s| *s == id).count() as u64;
        assert_eq!(placed, 4, "server {id}: {owner_of:?}");
        assert_eq!(
            info.sessions, placed,
            "server {id} holds what was placed on it"
        );
    }
    // A step reaches its owner only: at another server's keys the session is unknown.
    let (&some_env, some_owner) = owner_of.iter().next().unwrap();
    let other = after.keys().find(|k| *k != some_owner).unwrap().clone();
    c.adopt(some_env, &other);
    let wrong = c.step(some_env, 0).await.unwrap_err();
    assert_eq!(
        wrong.code(),
        Some(gats_client::gats_schemas::ErrorCode::UnknownEnv),
        "{wrong}"
    );
    c.adopt(some_env, some_owner);
    // One batch over sessions of both servers, results in the order asked.
    let ops: Vec<BatchOp> = owner_of
        .keys()
        .map(|&env_id| BatchOp {
            env_id,
            action: Some(2),
            reset: false,
            seed: None,
        })
        .collect();
    let reply = c.batch(ops.clone()).await.unwrap();
    assert_eq!(reply.results.len(), 8);
    assert!(reply.results.iter().all(|r| r.ok.is_some()), "{reply:?}");

    // A burst of plans on frame stacks lands on both.
    for i in 0..10 {
        c.plan(&plan_request(Some(stack(i + 1)), None, 1))
            .await
            .unwrap();
    }
    let planned = servers(&c, 2).await;
    for (id, info) in &planned {
        assert_eq!(info.plans_served, 5, "server {id} answered half the plans");
    }
    // A plan for another model is refused by name.
    let mut req = plan_request(Some(stack(3)), None, 1);
    req.model_digest = Some("not-this-model".into());
    assert!(matches!(
        c.plan(&req).await,
        Err(ClientError::Unreachable(_))
    ));

    // One server is cut off (SIGSTOP: its links stay open, nothing more comes from it):
    // after its lease its sessions fail fast with the typed error, the other's keep
    // stepping, and new sessions go to the one still there.
    let pid = fleet.0[0].id().to_string();
    // The shell's own `kill`: no procps needed.
    let stopped = std::process::Command::new("sh")
        .args(["-c", &format!("kill -STOP {pid}")])
        .status()
        .unwrap();
    assert!(stopped.success());
    let t = Instant::now();
    let mut gone_id = None;
    while gone_id.is_none() && t.elapsed() < Duration::from_secs(10) {
        for (&env_id, owner) in &owner_of {
            if let Err(ClientError::ServerGone { server }) = c.step(env_id, 0).await {
                assert_eq!(&server, owner);
                gone_id = Some(server);
                break;
            }
        }
    }
    let gone_id = gone_id.expect("a cut-off server's sessions fail with ServerGone");
    let noticed = t.elapsed();
    eprintln!("a cut-off server noticed after {noticed:?}");
    assert!(
        noticed < Duration::from_millis(gats_server::serve::SERVER_LEASE_MS + 2000),
        "noticed after {noticed:?}"
    );
    let survivor = planned.keys().find(|i| **i != gone_id).unwrap().clone();
    for (&env_id, owner) in &owner_of {
        let t = Instant::now();
        match c.step(env_id, 3).await {
            Ok(_) => assert_eq!(owner, &survivor),
            Err(ClientError::ServerGone { server }) => {
                assert_eq!(server, gone_id);
                assert!(
                    t.elapsed() < Duration::from_millis(100),
                    "{:?}",
                    t.elapsed()
                );
            }
            Err(e) => panic!("env {env_id} on {owner}: {e}"),
        }
    }
    for _ in 0..3 {
        let created = c.create(EnvKind::Real, None).await.unwrap();
        assert_eq!(created.server_id, survivor);
    }
    // Plans go on, on the survivor.
    c.plan(&plan_request(Some(stack(9)), None, 1))
        .await
        .unwrap();
}

/// A made-up server on the router: its liveliness token and its answer to the fleet's
/// `info` are there at once, its own (scoped) `info` queryable only `late` later, as the
/// declarations of a server that has just started may reach a client.
async fn late_server(router: &str, id: &str, late: Duration) -> zenoh::Session {
    use gats_client::gats_schemas::{encode, Keys};
    let mut config = zenoh::Config::default();
    config.insert_json5("mode", "\"client\"").unwrap();
    config
        .insert_json5("connect/endpoints", &format!("[{router:?}]"))
        .unwrap();
    let fake = zenoh::open(config).await.unwrap();
    let keys = Keys::new("late");
    let info = support::made_up_info("late", id);
    let bytes = encode(&info).unwrap();
    let answer = |key: String, bytes: Vec<u8>, after: Duration, fake: zenoh::Session| async move {
        tokio::time::sleep(after).await;
        let q = fake.declare_queryable(key).await.unwrap();
        tokio::spawn(async move {
            while let Ok(query) = q.recv_async().await {
                let _ = query.reply(query.key_expr().clone(), bytes.clone()).await;
            }
        });
    };
    let token = fake
        .liveliness()
        .declare_token(keys.alive(id))
        .await
        .unwrap();
    std::mem::forget(token); // lives as long as the session
    answer(
        keys.fleet_info(),
        bytes.clone(),
        Duration::ZERO,
        fake.clone(),
    )
    .await;
    tokio::spawn(answer(keys.server(id).info(), bytes, late, fake.clone()));
    fake
}

/// A client's first request to a server whose scoped keys have not reached it yet waits
/// for them (the server's token is live) instead of failing with `ServerGone`; one whose
/// token is gone fails at once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_whose_own_keys_come_late_is_not_taken_for_gone() {
    let (_router, endpoint) = router().await;
    let late = Duration::from_millis(600);
    let fake = late_server(&endpoint, "late-1", late).await;
    let t0 = Instant::now();
    let c = Client::connect(ConnectOptions {
        endpoint: endpoint.clone(),
        namespace: "late".into(),
        timeout: Duration::from_secs(10),
        zenoh_config: None,
    })
    .await
    .unwrap();
    assert!(
        t0.elapsed() < late,
        "connecting took {:?}: the scoped keys came first",
        t0.elapsed()
    );
    let info = c.info().await.expect("the late server's own info");
    assert_eq!(info.server_id, "late-1");
    assert!(t0.elapsed() >= late, "answered before its key existed");
    // Gone for good: its token dropped with its session, the same call fails typed.
    fake.close().await.unwrap();
    let t1 = Instant::now();
    loop {
        match c.info().await {
            Err(ClientError::ServerGone { server }) => {
                assert_eq!(server, "late-1");
                break;
            }
            r => assert!(
                t1.elapsed() < Duration::from_secs(10),
                "a closed server still answers: {r:?}"
            ),
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}
