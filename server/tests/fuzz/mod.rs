//! A mutation fuzzer for the request path, shared by the test (`tests/fuzz_handler.rs`,
//! a short fixed-seed run plus every saved crash) and the benchmark (`bench/fuzz
//! SECONDS`). No cargo-fuzz: that needs a nightly toolchain this project does not
//! assume. Inputs are the golden vectors and the keys of every route, mutated (bit
//! flips, random bytes, truncation, splices, integer swaps); each goes through every
//! request decoder and through the router of an in-process server over copying.

#![allow(dead_code)]

use gats_schemas::*;
use gats_server::env::Rom;
use gats_server::serve::{Limits, Service};
use gats_server::sim::CopySim;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Where crashing inputs are kept (replayed by the test).
pub fn crash_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz/crashes")
}

/// The seed corpus: every golden vector.
pub fn corpus() -> Vec<Vec<u8>> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../schemas/vectors");
    let mut out: Vec<Vec<u8>> = std::fs::read_dir(dir)
        .expect("schemas/vectors")
        .filter_map(|e| std::fs::read(e.ok()?.path()).ok())
        .collect();
    out.sort();
    out.push(Vec::new());
    out
}

/// Counts of one run.
#[derive(Debug, Default, Clone, Copy)]
pub struct Counts {
    /// Inputs run through all the decoders.
    pub decoded: u64,
    /// Inputs run through the router.
    pub handled: u64,
    /// Of those, replies (not errors).
    pub ok_replies: u64,
    /// Panics caught.
    pub crashes: u64,
}

/// The fuzzer's state: a server, the ids it handed out, the RNG.
pub struct Fuzzer {
    svc: Service<CopySim>,
    keys: Keys,
    ids: Vec<u64>,
    corpus: Vec<Vec<u8>>,
    rng: Pcg64,
}

fn mutate(rng: &mut Pcg64, input: &[u8], other: &[u8]) -> Vec<u8> {
    let mut v = input.to_vec();
    for _ in 0..rng.gen_range(1..=4) {
        match rng.gen_range(0..7) {
            0 if !v.is_empty() => {
                let i = rng.gen_range(0..v.len());
                v[i] ^= 1 << rng.gen_range(0..8);
            }
            1 if !v.is_empty() => {
                let i = rng.gen_range(0..v.len());
                v[i] = rng.gen();
            }
            2 => {
                let i = rng.gen_range(0..=v.len());
                let n = rng.gen_range(1..=8);
                let bytes: Vec<u8> = (0..n).map(|_| rng.gen()).collect();
                v.splice(i..i, bytes);
            }
            3 if !v.is_empty() => {
                v.truncate(rng.gen_range(0..v.len()));
            }
            4 if !other.is_empty() => {
                let cut = rng.gen_range(0..=v.len());
                let from = rng.gen_range(0..other.len());
                v.truncate(cut);
                v.extend_from_slice(&other[from..]);
            }
            5 if !v.is_empty() => {
                // An interesting MessagePack integer or length byte.
                let i = rng.gen_range(0..v.len());
                v[i] = [
                    0x00, 0x7f, 0xcc, 0xcd, 0xce, 0xcf, 0xd0, 0xd3, 0xdc, 0xde, 0xff,
                ][rng.gen_range(0..11)];
            }
            _ => {
                let i = rng.gen_range(0..=v.len());
                v.insert(i, rng.gen());
            }
        }
    }
    v
}

fn decode_all(bytes: &[u8]) {
    let _ = decode::<CreateRequest>(bytes);
    let _ = decode::<ResetRequest>(bytes);
    let _ = decode::<StepRequest>(bytes);
    let _ = decode::<RenderRequest>(bytes);
    let _ = decode::<CloseRequest>(bytes);
    let _ = decode::<ResyncRequest>(bytes);
    let _ = decode::<BatchRequest>(bytes);
    let _ = decode::<PlanRequest>(bytes);
    let _ = decode::<ErrorBody>(bytes);
    let _ = decode::<StepReply>(bytes);
    let _ = decode::<InfoReply>(bytes);
    let _ = decode::<WatchedRequest>(bytes);
    let _ = decode::<StreamOp>(bytes);
    let _ = decode::<EnvEvent>(bytes);
}

impl Fuzzer {
    /// A fuzzer seeded by `seed`, over a server that holds at most 8 sessions.
    pub fn new(seed: u64) -> Self {
        let rom = Rom::locate(None).expect("ROM: run scripts/setup");
        let limits = Limits {
            max_sessions: 8,
            idle_timeout: Duration::from_secs(60),
            admission_wait: Duration::ZERO,
            ..Limits::default()
        };
        let svc = Service::new("fuzz", rom, limits)
            .with_model(CopySim::new(6), 2)
            .expect("the copy model");
        Fuzzer {
            svc,
            keys: Keys::new("fuzz"),
            ids: Vec::new(),
            corpus: corpus(),
            rng: Pcg64::seed_from_u64(seed),
        }
    }

    fn key(&mut self) -> String {
        let id = match self.rng.gen_range(0..4) {
            0 => self.rng.gen(),
            _ if !self.ids.is_empty() => self.ids[self.rng.gen_range(0..self.ids.len())],
            _ => self.rng.gen_range(0..4),
        };
        let k = &self.keys;
        match self.rng.gen_range(0..14) {
            12 => k.watched(id),
            13 => k.act(id),
            0 => k.info(),
            1 | 2 => k.create(),
            3 => k.reset(id),
            4 | 5 => k.step(id),
            6 => k.render(id),
            7 => k.close(id),
            8 => k.resync(id),
            9 => k.batch(),
            10 => k.plan(),
            _ => {
                let mut s = k.step(id).into_bytes();
                let n = s.len();
                s[self.rng.gen_range(0..n)] = self.rng.gen_range(32..127);
                String::from_utf8_lossy(&s).into_owned()
            }
        }
    }

    /// One input through the decoders and the router; `Err(input)` when it panicked.
    pub fn one(&mut self, counts: &mut Counts) -> Result<(), (String, Vec<u8>)> {
        let a = self.rng.gen_range(0..self.corpus.len());
        let b = self.rng.gen_range(0..self.corpus.len());
        let payload = if self.rng.gen_bool(0.1) {
            self.corpus[a].clone()
        } else {
            mutate(&mut self.rng, &self.corpus[a], &self.corpus[b])
        };
        let key = self.key();
        self.run(&key, &payload, counts)
    }

    /// `payload` at `key` through the decoders and the router.
    pub fn run(
        &mut self,
        key: &str,
        payload: &[u8],
        counts: &mut Counts,
    ) -> Result<(), (String, Vec<u8>)> {
        let svc = &self.svc;
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            decode_all(payload);
            // A streamed op (published, not queried) goes where the server's stream
            // workers send it.
            if let Some(id) = self.keys.act_env(key) {
                svc.stream_op(id, payload);
                return Err(ErrorBody::new(ErrorCode::Unsupported, "published"));
            }
            svc.handle(key, payload)
        }));
        counts.decoded += 1;
        counts.handled += 1;
        match outcome {
            Ok(Ok(reply)) => {
                counts.ok_replies += 1;
                if let Ok(c) = decode::<CreateReply>(&reply) {
                    self.ids.push(c.env_id);
                    if self.ids.len() > 8 {
                        let old = self.ids.remove(0);
                        let _ =
                            svc.handle(&self.keys.close(old), &encode(&CloseRequest {}).unwrap());
                    }
                }
                Ok(())
            }
            Ok(Err(_)) => Ok(()),
            Err(_) => {
                counts.crashes += 1;
                Err((key.to_string(), payload.to_vec()))
            }
        }
    }

    /// Decoders alone on a mutated input (cheap: most of the executions).
    pub fn decode_one(&mut self, counts: &mut Counts) -> Result<(), Vec<u8>> {
        let a = self.rng.gen_range(0..self.corpus.len());
        let b = self.rng.gen_range(0..self.corpus.len());
        let payload = mutate(&mut self.rng, &self.corpus[a], &self.corpus[b]);
        counts.decoded += 1;
        match std::panic::catch_unwind(|| decode_all(&payload)) {
            Ok(()) => Ok(()),
            Err(_) => {
                counts.crashes += 1;
                Err(payload)
            }
        }
    }

    /// Keeps a crashing input for the regression test.
    pub fn save_crash(key: &str, payload: &[u8]) -> std::io::Result<PathBuf> {
        let dir = crash_dir();
        std::fs::create_dir_all(&dir)?;
        let name = format!("{:016x}.bin", md5_like(key.as_bytes(), payload));
        let p = dir.join(name);
        let mut bytes = key.as_bytes().to_vec();
        bytes.push(b'\n');
        bytes.extend_from_slice(payload);
        std::fs::write(&p, bytes)?;
        Ok(p)
    }
}

/// A stable name for a crash file (FNV-1a of key and payload).
fn md5_like(a: &[u8], b: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &x in a.iter().chain(b) {
        h ^= u64::from(x);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}
