//! The table of open env sessions: ids, the session limit, idle expiry.
//!
//! Ids are unguessable: 53 random bits from the OS-seeded CSPRNG (`rand::thread_rng`),
//! below 2^53 so that every client language (JavaScript included) holds them exactly. An
//! id is the capability to use its session: one client cannot reach another's without
//! being given the id, and a restarted server knows none of the old ids (`unknown_env`),
//! where a counter from 1 handed a stale client's `close` a new client's session.
//!
//! Each session is counted against the client id its create named (one shared quota for
//! creates that named none), so that one client that leaks sessions in a loop cannot take
//! the whole table from the others. The id is what the client says it is: the quota keeps
//! honest clients from starving each other; who may connect at all is the transport's
//! business (TLS and authentication, README "Security").

use super::session::Session;
use crate::sim::Simulator;
use gats_schemas::EnvKind;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// One open session. Its env is behind its own lock, so different sessions step in
/// parallel while requests to one session run one at a time, in arrival order.
pub struct Entry<S: Simulator> {
    env: Mutex<Box<dyn Session<S>>>,
    last_used: Mutex<Instant>,
    uses_model: bool,
    client: String,
    kind: EnvKind,
    /// Resets, steps and resyncs run (the `seq` of its events).
    ops: AtomicU64,
}

impl<S: Simulator> Entry<S> {
    /// The session's kind.
    pub fn kind(&self) -> EnvKind {
        self.kind
    }

    /// Operations run so far.
    pub fn ops(&self) -> u64 {
        self.ops.load(Ordering::Relaxed)
    }

    /// Counts one more operation and returns the count (call under the session's lock,
    /// so that counts follow the order the operations ran in).
    pub fn count_op(&self) -> u64 {
        self.ops.fetch_add(1, Ordering::Relaxed) + 1
    }

    /// Its steps run the model (known without taking the session's lock).
    pub fn uses_model(&self) -> bool {
        self.uses_model
    }

    /// Locks the session for one request and marks it as used.
    pub fn lock(&self) -> MutexGuard<'_, Box<dyn Session<S>>> {
        *self.last_used.lock().unwrap_or_else(|p| p.into_inner()) = Instant::now();
        // A panic while stepping would poison the lock; the env is still consistent
        // enough to reset, so keep serving it rather than failing every later call.
        self.env.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn idle_for(&self, now: Instant) -> Duration {
        now.saturating_duration_since(*self.last_used.lock().unwrap_or_else(|p| p.into_inner()))
    }
}

/// Sessions by env id.
pub struct Sessions<S: Simulator> {
    map: Mutex<Table<S>>,
    max: usize,
    max_per_client: usize,
}

struct Table<S: Simulator> {
    by_id: HashMap<u64, Arc<Entry<S>>>,
    /// Sessions held per client id (ids holding none are removed).
    per_client: HashMap<String, usize>,
}

impl<S: Simulator> Table<S> {
    fn room(&self, client: &str, max: usize, max_per_client: usize) -> Result<(), Full> {
        if self.by_id.len() >= max {
            return Err(Full::Table(max));
        }
        if self.per_client.get(client).copied().unwrap_or(0) >= max_per_client {
            return Err(Full::Client(max_per_client));
        }
        Ok(())
    }

    fn remove(&mut self, id: u64) -> Option<Arc<Entry<S>>> {
        let entry = self.by_id.remove(&id)?;
        if let Some(n) = self.per_client.get_mut(&entry.client) {
            *n -= 1;
            if *n == 0 {
                self.per_client.remove(&entry.client);
            }
        }
        Some(entry)
    }
}

/// One open session as [`Sessions::list`] shows it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Listed {
    /// Its id.
    pub env_id: u64,
    /// Its kind.
    pub kind: EnvKind,
    /// The client id its create named.
    pub client: String,
    /// Resets, steps and resyncs run.
    pub ops: u64,
    /// Seconds since its last request.
    pub idle_s: f64,
}

/// Ids are below this (2^53, JavaScript's exact-integer limit).
pub const ID_LIMIT: u64 = 1 << 53;

/// Why a session was not added.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Full {
    /// The table holds its maximum of this many sessions.
    Table(usize),
    /// The client holds its maximum of this many sessions.
    Client(usize),
}

impl<S: Simulator> Sessions<S> {
    /// An empty table holding at most `max` sessions, at most `max_per_client` of them
    /// per client id.
    pub fn new(max: usize, max_per_client: usize) -> Self {
        Sessions {
            map: Mutex::new(Table {
                by_id: HashMap::new(),
                per_client: HashMap::new(),
            }),
            max,
            max_per_client,
        }
    }

    /// Most sessions held at once.
    pub fn max(&self) -> usize {
        self.max
    }

    /// Most sessions one client id holds at once.
    pub fn max_per_client(&self) -> usize {
        self.max_per_client
    }

    /// Sessions open now.
    pub fn len(&self) -> usize {
        self.map().by_id.len()
    }

    /// Whether a create by `client` would be refused now, and why (checked before paying
    /// for an emulator; [`Sessions::insert`] checks again).
    pub fn check_room(&self, client: &str) -> Result<(), Full> {
        self.map().room(client, self.max, self.max_per_client)
    }

    /// No session is open.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn map(&self) -> MutexGuard<'_, Table<S>> {
        self.map.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Adds a session of `kind` for `client` under a fresh random id.
    pub fn insert(
        &self,
        env: Box<dyn Session<S>>,
        kind: EnvKind,
        client: &str,
    ) -> Result<u64, Full> {
        let mut map = self.map();
        map.room(client, self.max, self.max_per_client)?;
        let mut rng = rand::thread_rng();
        let id = loop {
            let id = rand::Rng::gen_range(&mut rng, 1..ID_LIMIT);
            if !map.by_id.contains_key(&id) {
                break id;
            }
        };
        map.by_id.insert(
            id,
            Arc::new(Entry {
                uses_model: env.steps_model(),
                env: Mutex::new(env),
                last_used: Mutex::new(Instant::now()),
                client: client.to_string(),
                kind,
                ops: AtomicU64::new(0),
            }),
        );
        *map.per_client.entry(client.to_string()).or_insert(0) += 1;
        Ok(id)
    }

    /// The session with that id.
    pub fn get(&self, id: u64) -> Option<Arc<Entry<S>>> {
        self.map().by_id.get(&id).cloned()
    }

    /// Removes a session and returns it; `None` when there was none.
    pub fn remove(&self, id: u64) -> Option<Arc<Entry<S>>> {
        self.map().remove(id)
    }

    /// Every open session, for a person looking at the server (the live viewer): ids are
    /// capabilities, so this never goes over the network protocol.
    pub fn list(&self) -> Vec<Listed> {
        let now = Instant::now();
        let mut out: Vec<Listed> = self
            .map()
            .by_id
            .iter()
            .map(|(&env_id, e)| Listed {
                env_id,
                kind: e.kind,
                client: e.client.clone(),
                ops: e.ops(),
                idle_s: e.idle_for(now).as_secs_f64(),
            })
            .collect();
        out.sort_by_key(|l| l.env_id);
        out
    }

    /// Whether `client` holds a session.
    pub fn holds(&self, client: &str) -> bool {
        self.map().per_client.contains_key(client)
    }

    /// Removes every session `client` holds; returns them.
    pub fn remove_client(&self, client: &str) -> Vec<(u64, Arc<Entry<S>>)> {
        let mut map = self.map();
        if !map.per_client.contains_key(client) {
            return Vec::new();
        }
        let ids: Vec<u64> = map
            .by_id
            .iter()
            .filter(|(_, s)| s.client == client)
            .map(|(&id, _)| id)
            .collect();
        ids.into_iter()
            .filter_map(|id| Some((id, map.remove(id)?)))
            .collect()
    }

    /// Closes every session idle for longer than `timeout`; returns them.
    pub fn expire_idle(&self, timeout: Duration) -> Vec<(u64, Arc<Entry<S>>)> {
        let now = Instant::now();
        let mut map = self.map();
        let stale: Vec<u64> = map
            .by_id
            .iter()
            .filter(|(_, s)| s.idle_for(now) > timeout)
            .map(|(&id, _)| id)
            .collect();
        stale
            .into_iter()
            .filter_map(|id| Some((id, map.remove(id)?)))
            .collect()
    }
}
