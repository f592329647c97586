//! The two clocks: real monotonic time, and simulated time that only moves when advanced.

use crate::hal::Clock;
use crate::msg::Instant;
use core::time::Duration;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// Monotonic wall-clock time since this clock was created.
#[derive(Clone, Debug)]
pub struct MonotonicClock {
    origin: std::time::Instant,
}

impl MonotonicClock {
    pub fn new() -> Self {
        MonotonicClock {
            origin: std::time::Instant::now(),
        }
    }
}

impl Default for MonotonicClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for MonotonicClock {
    fn now(&self) -> Instant {
        Instant(self.origin.elapsed().as_nanos() as u64)
    }

    /// Sleeps until `spin` before `t` (the OS wakes us late by tens of microseconds), then
    /// spins so the return lands on `t` within a few microseconds.
    fn sleep_until(&self, t: Instant, spin: Duration) {
        let now = self.now();
        if now >= t {
            return;
        }
        let remaining = t.saturating_since(now);
        if remaining > spin {
            std::thread::sleep(remaining - spin);
        }
        while self.now() < t {
            std::hint::spin_loop();
        }
    }
}

/// Simulated time shared by everything in a simulated backend (cheap to clone: the clones
/// share one counter). Time moves only through [`SimClock::advance`], [`SimClock::set`] or
/// `sleep_until`, so runs are deterministic and independent of machine speed.
#[derive(Clone, Debug, Default)]
pub struct SimClock {
    nanos: Arc<AtomicU64>,
}

impl SimClock {
    pub fn new() -> Self {
        Self::default()
    }
    pub fn advance(&self, d: Duration) {
        self.nanos.fetch_add(d.as_nanos() as u64, Ordering::SeqCst);
    }
    /// Moves time forward to `t` (never backwards).
    pub fn set(&self, t: Instant) {
        self.nanos.fetch_max(t.0, Ordering::SeqCst);
    }
}

impl Clock for SimClock {
    fn now(&self) -> Instant {
        Instant(self.nanos.load(Ordering::SeqCst))
    }
    fn sleep_until(&self, t: Instant, _spin: Duration) {
        self.set(t);
    }
}

/// Real time that skips its waits: `now()` is monotonic time plus all the time skipped by
/// `sleep_until`, which returns at once. Work (perception, policy) costs its real duration,
/// waits (the latency deadline, simulated motions) cost nothing. For simulated backends whose
/// motions take simulated time (`--via-can`): stage latencies stay real, runs stay fast.
#[derive(Clone, Debug)]
pub struct FastForwardClock {
    real: MonotonicClock,
    skipped: Arc<AtomicU64>,
}

impl FastForwardClock {
    pub fn new() -> Self {
        FastForwardClock {
            real: MonotonicClock::new(),
            skipped: Arc::new(AtomicU64::new(0)),
        }
    }
}

impl Default for FastForwardClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for FastForwardClock {
    fn now(&self) -> Instant {
        Instant(self.real.now().0 + self.skipped.load(Ordering::SeqCst))
    }
    fn sleep_until(&self, t: Instant, _spin: Duration) {
        let now = self.now();
        if t > now {
            self.skipped.fetch_add(t.0 - now.0, Ordering::SeqCst);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sim_clock_only_moves_forward_and_is_shared() {
        let a = SimClock::new();
        let b = a.clone();
        a.advance(Duration::from_millis(5));
        assert_eq!(b.now(), Instant(5_000_000));
        b.sleep_until(Instant(2_000_000), Duration::ZERO);
        assert_eq!(
            a.now(),
            Instant(5_000_000),
            "sleep_until must not go backwards"
        );
        b.sleep_until(Instant(9_000_000), Duration::ZERO);
        assert_eq!(a.now(), Instant(9_000_000));
    }

    #[test]
    fn fast_forward_sleep_jumps_without_waiting() {
        let c = FastForwardClock::new();
        let wall = std::time::Instant::now();
        let t = c.now() + Duration::from_secs(3600);
        c.sleep_until(t, Duration::ZERO);
        assert!(c.now() >= t);
        assert!(
            wall.elapsed() < Duration::from_secs(60),
            "must not really sleep an hour"
        );
    }

    #[test]
    fn monotonic_sleep_until_does_not_return_early() {
        let c = MonotonicClock::new();
        let t = c.now() + Duration::from_millis(3);
        c.sleep_until(t, Duration::from_micros(500));
        assert!(c.now() >= t);
    }
}
