//! Transport security through Zenoh, with the shipped `deploy/zenoh/` configs: a
//! `gats-serve` that listens on TLS only, admits peers by user name and password and lets
//! no peer but itself answer gats queries. A certificate authority and the server's
//! certificate are made at test time (`rcgen`). An authenticated TLS client plays; a
//! plain-TCP client, a TLS client that does not trust the server's CA, and TLS clients
//! with a wrong or no password are all refused with `Unreachable`, quickly; an
//! authenticated client's queryable on the server's keys never answers anyone.

use gats_client::gats_schemas::EnvKind;
use gats_client::{blocking, ClientError, ConnectOptions, Env};
mod support;

use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

/// A self-signed certificate authority named `name`, and its key.
fn authority(name: &str) -> (rcgen::Certificate, rcgen::KeyPair) {
    let key = rcgen::KeyPair::generate().unwrap();
    let mut params = rcgen::CertificateParams::new(Vec::<String>::new()).unwrap();
    params.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
    params
        .distinguished_name
        .push(rcgen::DnType::CommonName, name);
    (params.self_signed(&key).unwrap(), key)
}

/// The files of a locked-down deployment, in a temporary directory.
struct Kit {
    dir: PathBuf,
    port: u16,
}

impl Kit {
    fn new() -> Kit {
        let dir = std::env::temp_dir().join(format!("gats-tls-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let (ca_cert, ca_key) = authority("gats test CA");
        let key = rcgen::KeyPair::generate().unwrap();
        let mut server = rcgen::CertificateParams::new(vec!["localhost".to_string()]).unwrap();
        server
            .distinguished_name
            .push(rcgen::DnType::CommonName, "gats-serve");
        let cert = server.signed_by(&key, &ca_cert, &ca_key).unwrap();
        // A second authority the clients may wrongly trust instead.
        let (other_cert, _) = authority("another CA");
        for (name, text) in [
            ("ca.pem", ca_cert.pem()),
            ("other-ca.pem", other_cert.pem()),
            ("server.pem", cert.pem()),
            ("server-key.pem", key.serialize_pem()),
            ("users.txt", "alice:wonderland\n".to_string()),
        ] {
            std::fs::write(dir.join(name), text).unwrap();
        }
        let port = support::free_port();
        let kit = Kit { dir, port };
        let server = kit.configured("server-tls.json5", "0.0.0.0:7447", "127.0.0.1");
        std::fs::write(kit.dir.join("server.json5"), server).unwrap();
        kit
    }

    /// A config shipped in `deploy/zenoh/`, its `/etc/gats/` paths this kit's files and its
    /// endpoint (`address`) this host and port.
    fn configured(&self, name: &str, address: &str, host: &str) -> String {
        let template = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/zenoh/");
        std::fs::read_to_string(format!("{template}{name}"))
            .unwrap()
            .replace("/etc/gats/", &format!("{}/", self.dir.display()))
            .replace(address, &format!("{host}:{}", self.port))
    }

    fn path(&self, name: &str) -> String {
        self.dir.join(name).display().to_string()
    }

    /// A client config: `endpoint` (its port is the server's), trusting `ca` if given,
    /// presenting `credentials` if given.
    fn client(
        &self,
        name: &str,
        scheme: &str,
        ca: Option<&str>,
        user: Option<(&str, &str)>,
    ) -> PathBuf {
        let tls = ca.map_or(String::new(), |ca| {
            format!(
                r#"link: {{ tls: {{ root_ca_certificate: "{}" }} }},"#,
                self.path(ca)
            )
        });
        let auth = user.map_or(String::new(), |(u, p)| {
            format!(r#"auth: {{ usrpwd: {{ user: "{u}", password: "{p}" }} }},"#)
        });
        let host = if scheme == "tls" {
            "localhost"
        } else {
            "127.0.0.1"
        };
        let text = format!(
            r#"{{
  mode: "client",
  connect: {{ endpoints: ["{scheme}/{host}:{}"] }},
  scouting: {{ multicast: {{ enabled: false }} }},
  transport: {{ {tls} {auth} }},
}}"#,
            self.port
        );
        let p = self.dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }
}

impl Drop for Kit {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

struct Server(Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn start(config: &Path) -> Server {
    let config = config.to_str().unwrap();
    Server(support::spawn_ready(
        env!("CARGO_BIN_EXE_gats-serve"),
        &[
            "--zenoh-config",
            config,
            "--model",
            "copy",
            "--namespace",
            "tls",
        ],
    ))
}

fn options(config: PathBuf) -> ConnectOptions {
    ConnectOptions {
        endpoint: "tcp/127.0.0.1:1".into(), // unused: the file says where
        namespace: "tls".into(),
        timeout: Duration::from_secs(5),
        zenoh_config: Some(config),
    }
}

#[test]
fn a_tls_server_with_passwords_admits_only_authenticated_tls_clients() {
    let kit = Kit::new();
    let _server = start(&kit.dir.join("server.json5"));

    let good = kit.dir.join("good.json5");
    let text = kit.configured("client-tls.json5", "gats.example.org:7447", "localhost");
    std::fs::write(&good, text).unwrap();
    let client =
        blocking::Client::connect(options(good.clone())).expect("authenticated TLS client");
    let mut env = client.make(EnvKind::Dream, None).unwrap();
    let (obs, _) = env.reset(Some(1)).unwrap();
    assert_eq!(obs.data.len(), 4 * 84 * 84);
    env.step(0).unwrap();
    drop(env);

    for (what, config) in [
        (
            "plain TCP",
            kit.client("plain.json5", "tcp", None, Some(("alice", "wonderland"))),
        ),
        (
            "an untrusted CA",
            kit.client(
                "other.json5",
                "tls",
                Some("other-ca.pem"),
                Some(("alice", "wonderland")),
            ),
        ),
        (
            "a wrong password",
            kit.client(
                "wrong.json5",
                "tls",
                Some("ca.pem"),
                Some(("alice", "looking-glass")),
            ),
        ),
        (
            "no password",
            kit.client("anon.json5", "tls", Some("ca.pem"), None),
        ),
    ] {
        let t0 = Instant::now();
        let err = blocking::Client::connect(options(config))
            .err()
            .unwrap_or_else(|| panic!("a client with {what} was let in"));
        assert!(matches!(err, ClientError::Unreachable(_)), "{what}: {err}");
        assert!(
            t0.elapsed() < Duration::from_secs(15),
            "{what}: refused only after {:?}",
            t0.elapsed()
        );
    }

    // An authenticated client that declares a queryable on the server's keys (to answer
    // in its place) is never asked: every reply to a query comes from the server alone.
    rogue_answers_nobody(&good);
}

fn rogue_answers_nobody(config: &Path) {
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let open = || async {
            zenoh::open(zenoh::Config::from_file(config).unwrap())
                .await
                .unwrap()
        };
        let rogue = open().await;
        let key = "gats/tls/info";
        let queryable = rogue.declare_queryable(key).await.unwrap();
        let answering = tokio::spawn(async move {
            let mut answered = 0;
            while let Ok(q) = queryable.recv_async().await {
                if q.reply(key, "not the server").await.is_ok() {
                    answered += 1;
                }
            }
            answered
        });
        let victim = open().await;
        tokio::time::sleep(Duration::from_millis(500)).await;
        let replies = victim
            .get(key)
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(Duration::from_secs(3))
            .await
            .unwrap();
        let mut bodies = Vec::new();
        while let Ok(r) = replies.recv_async().await {
            let payload = match r.result() {
                Ok(sample) => sample.payload().to_bytes().into_owned(),
                Err(e) => e.payload().to_bytes().into_owned(),
            };
            bodies.push(payload);
        }
        assert_eq!(bodies.len(), 1, "one reply, the server's: {bodies:?}");
        assert_ne!(bodies[0], b"not the server", "the rogue answered");
        drop(victim);
        rogue.close().await.unwrap();
        let _ = answering.await;
    });
}
