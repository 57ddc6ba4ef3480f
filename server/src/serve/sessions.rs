//! The table of open env sessions: ids, the session limit, idle expiry.
//!
//! Ids are unguessable: 53 random bits from the OS-seeded CSPRNG (`rand::thread_rng`),
//! below 2^53 so that every client language (JavaScript included) holds them exactly. An
//! id is the capability to use its session: one client cannot reach another's without
//! being given the id, and a restarted server knows none of the old ids (`unknown_env`),
//! where a counter from 1 handed a stale client's `close` a new client's session.

use super::session::Session;
use crate::sim::Simulator;
use std::collections::HashMap;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// One open session. Its env is behind its own lock, so different sessions step in
/// parallel while requests to one session run one at a time, in arrival order.
pub struct Entry<S: Simulator> {
    env: Mutex<Box<dyn Session<S>>>,
    last_used: Mutex<Instant>,
    uses_model: bool,
}

impl<S: Simulator> Entry<S> {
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
    map: Mutex<HashMap<u64, Arc<Entry<S>>>>,
    max: usize,
}

/// Ids are below this (2^53, JavaScript's exact-integer limit).
pub const ID_LIMIT: u64 = 1 << 53;

/// The table is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Full(pub usize);

impl<S: Simulator> Sessions<S> {
    /// An empty table holding at most `max` sessions.
    pub fn new(max: usize) -> Self {
        Sessions {
            map: Mutex::new(HashMap::new()),
            max,
        }
    }

    /// Most sessions held at once.
    pub fn max(&self) -> usize {
        self.max
    }

    /// Sessions open now.
    pub fn len(&self) -> usize {
        self.map().len()
    }

    /// No session is open.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn map(&self) -> MutexGuard<'_, HashMap<u64, Arc<Entry<S>>>> {
        self.map.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Adds a session under a fresh random id.
    pub fn insert(&self, env: Box<dyn Session<S>>) -> Result<u64, Full> {
        let mut map = self.map();
        if map.len() >= self.max {
            return Err(Full(self.max));
        }
        let mut rng = rand::thread_rng();
        let id = loop {
            let id = rand::Rng::gen_range(&mut rng, 1..ID_LIMIT);
            if !map.contains_key(&id) {
                break id;
            }
        };
        map.insert(
            id,
            Arc::new(Entry {
                uses_model: env.steps_model(),
                env: Mutex::new(env),
                last_used: Mutex::new(Instant::now()),
            }),
        );
        Ok(id)
    }

    /// The session with that id.
    pub fn get(&self, id: u64) -> Option<Arc<Entry<S>>> {
        self.map().get(&id).cloned()
    }

    /// Removes a session; false when there was none.
    pub fn remove(&self, id: u64) -> bool {
        self.map().remove(&id).is_some()
    }

    /// Closes every session idle for longer than `timeout`; returns their ids.
    pub fn expire_idle(&self, timeout: Duration) -> Vec<u64> {
        let now = Instant::now();
        let mut map = self.map();
        let stale: Vec<u64> = map
            .iter()
            .filter(|(_, s)| s.idle_for(now) > timeout)
            .map(|(&id, _)| id)
            .collect();
        for id in &stale {
            map.remove(id);
        }
        stale
    }
}
