//! Admission control: requests run in two lanes, each admitting a bounded number at
//! once — model work (dream and paired steps, plans, batches that touch them) and
//! real-env work — so that a flood of plans never stalls real steps, and work past a
//! lane's bound is answered `overloaded` (nothing done) instead of queuing without end.

use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

/// A counting gate: at most `max` holders at once.
pub struct Gate {
    held: Mutex<usize>,
    freed: Condvar,
    max: usize,
}

/// A place in a [`Gate`], given back on drop.
pub struct Pass<'a>(&'a Gate);

impl Gate {
    /// A gate of `max` places (at least one).
    pub fn new(max: usize) -> Self {
        Gate {
            held: Mutex::new(0),
            freed: Condvar::new(),
            max: max.max(1),
        }
    }

    /// A place, waiting up to `wait` for one to free; `None` if none did.
    pub fn enter(&self, wait: Duration) -> Option<Pass<'_>> {
        let deadline = Instant::now() + wait;
        let mut held = self.held.lock().unwrap_or_else(|p| p.into_inner());
        while *held >= self.max {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return None;
            }
            held = self
                .freed
                .wait_timeout(held, left)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
        *held += 1;
        Some(Pass(self))
    }

    /// Places held now.
    pub fn held(&self) -> usize {
        *self.held.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Places in all.
    pub fn max(&self) -> usize {
        self.max
    }
}

impl Drop for Pass<'_> {
    fn drop(&mut self) {
        let mut held = self.0.held.lock().unwrap_or_else(|p| p.into_inner());
        *held -= 1;
        self.0.freed.notify_one();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_gate_refuses_after_its_wait_and_admits_once_a_place_frees() {
        let gate = Gate::new(2);
        let a = gate.enter(Duration::ZERO).unwrap();
        let _b = gate.enter(Duration::ZERO).unwrap();
        let t = Instant::now();
        assert!(gate.enter(Duration::from_millis(50)).is_none());
        assert!(t.elapsed() >= Duration::from_millis(50));
        std::thread::scope(|s| {
            s.spawn(|| {
                std::thread::sleep(Duration::from_millis(30));
                drop(a);
            });
            assert!(gate.enter(Duration::from_secs(5)).is_some());
        });
        assert_eq!(gate.held(), 1);
    }
}
