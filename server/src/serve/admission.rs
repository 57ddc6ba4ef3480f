//! Admission control: requests run in two lanes, each admitting a bounded number at
//! once — model work (dream and paired steps, plans, batches that touch them) and
//! real-env work — so that a flood of plans never stalls real steps, and work past a
//! lane's bound is answered `overloaded` (nothing done) instead of queuing without end.

use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

/// A counting gate: at most `max` holders at once.
pub struct Gate {
    held: Mutex<usize>,
    waiting: std::sync::atomic::AtomicUsize,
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
            waiting: Default::default(),
            freed: Condvar::new(),
            max: max.max(1),
        }
    }

    /// A place, waiting up to `wait` for one to free; `None` if none did.
    pub fn enter(&self, wait: Duration) -> Option<Pass<'_>> {
        let deadline = Instant::now() + wait;
        use std::sync::atomic::Ordering::Relaxed;
        let mut held = self.held.lock().unwrap_or_else(|p| p.into_inner());
        if *held >= self.max {
            self.waiting.fetch_add(1, Relaxed);
            while *held >= self.max {
                let left = deadline.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    self.waiting.fetch_sub(1, Relaxed);
                    return None;
                }
                held = self
                    .freed
                    .wait_timeout(held, left)
                    .unwrap_or_else(|p| p.into_inner())
                    .0;
            }
            self.waiting.fetch_sub(1, Relaxed);
        }
        *held += 1;
        Some(Pass(self))
    }

    /// Places held now.
    pub fn held(&self) -> usize {
        *self.held.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Places held now and requests waiting for one.
    pub fn load(&self) -> usize {
        self.held() + self.waiting.load(std::sync::atomic::Ordering::Relaxed)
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
        assert_eq!(gate.load(), 2, "a refused request no longer waits");
        std::thread::scope(|s| {
            s.spawn(|| {
                // The waiter below counts in the load until it is let in.
                let t = Instant::now();
                while gate.load() < 3 && t.elapsed() < Duration::from_secs(5) {
                    std::thread::yield_now();
                }
                assert_eq!(gate.load(), 3);
                drop(a);
            });
            assert!(gate.enter(Duration::from_secs(5)).is_some());
        });
        assert_eq!(gate.held(), 1);
        assert_eq!(gate.load(), 1);
    }
}
