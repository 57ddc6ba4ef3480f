//! Session event streams: after each reset, step and resync of a session (and once when
//! it closes) the router tells its event sinks, in the order the session ran them. An
//! event is built only when some sink [`wants`](EventSink::wants) that session, so a
//! session nobody watches pays one check per operation and nothing else.
//!
//! Two sinks: [`Watchers`], in-process subscribers with bounded queues (the live
//! viewer), and the Zenoh publisher of `gats/<ns>/env/<id>/events` (`serve::zenoh`).

use gats_schemas::EnvEvent;
use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use tokio::sync::mpsc;

/// Where a session's events go.
pub trait EventSink: Send + Sync {
    /// Whether anyone listens to session `env_id` now (cheap: called on every operation).
    fn wants(&self, env_id: u64) -> bool;
    /// Sends one event (only called after [`EventSink::wants`] said yes).
    fn publish(&self, event: &EnvEvent);
    /// This sink carries streamed operations' outcomes: it takes them even when
    /// [`EventSink::wants`] says no (the streaming client's subscription may not have
    /// reached the server yet).
    fn streams(&self) -> bool {
        false
    }
    /// A session was created.
    fn opened(&self, _env_id: u64) {}
    /// The session is gone: drop what was kept for it.
    fn closed(&self, _env_id: u64) {}
}

/// In-process subscribers of sessions' events, each with a bounded queue: a subscriber
/// that falls behind loses events (the `seq` it receives shows the gap), and never
/// slows the session down.
#[derive(Default)]
pub struct Watchers {
    by_env: Mutex<HashMap<u64, Vec<mpsc::Sender<Arc<EnvEvent>>>>>,
    /// Subscriptions open, for a lock-free "nobody" answer.
    open: AtomicUsize,
}

impl Watchers {
    /// Subscribes to session `env_id`'s events, at most `capacity` of them queued.
    pub fn watch(&self, env_id: u64, capacity: usize) -> mpsc::Receiver<Arc<EnvEvent>> {
        let (tx, rx) = mpsc::channel(capacity.max(1));
        self.map().entry(env_id).or_default().push(tx);
        self.open.fetch_add(1, Ordering::Relaxed);
        rx
    }

    fn map(&self) -> std::sync::MutexGuard<'_, HashMap<u64, Vec<mpsc::Sender<Arc<EnvEvent>>>>> {
        self.by_env.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Drops the queues of `env_id` whose receivers are gone; true if any is left.
    fn prune(&self, env_id: u64) -> bool {
        let mut map = self.map();
        let Some(list) = map.get_mut(&env_id) else {
            return false;
        };
        let before = list.len();
        list.retain(|tx| !tx.is_closed());
        self.open.fetch_sub(before - list.len(), Ordering::Relaxed);
        if list.is_empty() {
            map.remove(&env_id);
            return false;
        }
        true
    }
}

impl EventSink for Watchers {
    fn wants(&self, env_id: u64) -> bool {
        self.open.load(Ordering::Relaxed) > 0 && self.prune(env_id)
    }

    fn publish(&self, event: &EnvEvent) {
        let event = Arc::new(event.clone());
        if let Some(list) = self.map().get(&event.env_id) {
            for tx in list {
                // A full queue drops this event for that subscriber only.
                let _ = tx.try_send(event.clone());
            }
        }
    }

    fn closed(&self, env_id: u64) {
        if let Some(list) = self.map().remove(&env_id) {
            self.open.fetch_sub(list.len(), Ordering::Relaxed);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gats_schemas::{EnvKind, EventKind};

    fn event(env_id: u64, seq: u64) -> EnvEvent {
        EnvEvent {
            env_id,
            seq,
            kind: EventKind::Step,
            env_kind: EnvKind::Real,
            action: Some(0),
            result: None,
            error: None,
        }
    }

    #[test]
    fn a_watcher_gets_its_sessions_events_in_order_and_a_slow_one_loses_the_newest() {
        let w = Watchers::default();
        assert!(!w.wants(1), "nobody watches yet");
        let mut rx = w.watch(1, 3);
        assert!(w.wants(1) && !w.wants(2));
        for seq in 1..=5 {
            w.publish(&event(1, seq));
            w.publish(&event(2, seq));
        }
        let got: Vec<u64> = std::iter::from_fn(|| rx.try_recv().ok().map(|e| e.seq)).collect();
        assert_eq!(
            got,
            vec![1, 2, 3],
            "the queue holds 3; later events are dropped"
        );
        drop(rx);
        assert!(!w.wants(1), "a dropped receiver unsubscribes");
        assert_eq!(w.open.load(Ordering::Relaxed), 0);
        let _rx = w.watch(4, 1);
        w.closed(4);
        assert!(!w.wants(4));
        assert_eq!(w.open.load(Ordering::Relaxed), 0);
    }
}
