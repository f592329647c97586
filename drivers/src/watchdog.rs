//! Host command watchdog: "no fresh command within `timeout` → stop".
//!
//! One layer of several (the drive-side watchdog in the ODrive is another). The drive base
//! feeds it whenever the control loop hands it a command (`execute`) or services a motion
//! (`poll_motion`); if the loop stalls in perception or the policy and comes back late, the
//! first thing the base does is stop instead of resuming a stale motion. Pure and driven by
//! explicit `now` values, so it is tested without sleeping.

use core::time::Duration;
use runtime::msg::Instant;

/// What [`CommandWatchdog::check`] found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WatchdogState {
    /// Not armed (no motion in progress): nothing to watch.
    Disarmed,
    /// Fed within the timeout.
    Fresh,
    /// Not fed for longer than the timeout; `overdue` is how long past the deadline.
    /// Reported once per expiry: the watchdog disarms itself so the stop is issued once.
    Expired { overdue: Duration },
}

#[derive(Debug, Clone, Copy)]
pub struct CommandWatchdog {
    timeout: Duration,
    last_feed: Option<Instant>,
    expirations: u64,
}

impl CommandWatchdog {
    pub fn new(timeout: Duration) -> Self {
        CommandWatchdog {
            timeout,
            last_feed: None,
            expirations: 0,
        }
    }
    pub fn timeout(&self) -> Duration {
        self.timeout
    }
    /// A fresh command arrived at `now` (arms the watchdog).
    pub fn feed(&mut self, now: Instant) {
        self.last_feed = Some(now);
    }
    /// Nothing to watch any more (motion finished or stopped).
    pub fn disarm(&mut self) {
        self.last_feed = None;
    }
    pub fn is_armed(&self) -> bool {
        self.last_feed.is_some()
    }
    /// How many times it has expired.
    pub fn expirations(&self) -> u64 {
        self.expirations
    }
    /// Checks at `now`. A time before the last feed counts as fresh (clocks never go back,
    /// but a caller passing a stale `now` must not trip a stop).
    pub fn check(&mut self, now: Instant) -> WatchdogState {
        let Some(fed) = self.last_feed else {
            return WatchdogState::Disarmed;
        };
        let age = now.saturating_since(fed);
        if age > self.timeout {
            self.last_feed = None;
            self.expirations += 1;
            WatchdogState::Expired {
                overdue: age - self.timeout,
            }
        } else {
            WatchdogState::Fresh
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn expires_once_after_timeout_and_not_before() {
        let mut w = CommandWatchdog::new(Duration::from_millis(500));
        assert_eq!(w.check(Instant(0)), WatchdogState::Disarmed);
        w.feed(Instant(100 * MS));
        assert_eq!(
            w.check(Instant(600 * MS)),
            WatchdogState::Fresh,
            "exactly at the timeout"
        );
        assert_eq!(
            w.check(Instant(601 * MS)),
            WatchdogState::Expired {
                overdue: Duration::from_millis(1)
            }
        );
        assert_eq!(
            w.check(Instant(700 * MS)),
            WatchdogState::Disarmed,
            "reported once"
        );
        assert_eq!(w.expirations(), 1);
    }

    #[test]
    fn feeding_keeps_it_fresh_and_disarm_stops_watching() {
        let mut w = CommandWatchdog::new(Duration::from_millis(100));
        for t in 0..20 {
            w.feed(Instant(t * 90 * MS));
            assert_eq!(
                w.check(Instant(t * 90 * MS + 95 * MS)),
                WatchdogState::Fresh
            );
        }
        w.disarm();
        assert_eq!(w.check(Instant(u64::MAX / 2)), WatchdogState::Disarmed);
        w.feed(Instant(1000 * MS));
        assert_eq!(
            w.check(Instant(10 * MS)),
            WatchdogState::Fresh,
            "stale now never trips"
        );
    }
}
