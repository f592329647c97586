//! Per-stage latency histograms, deadline jitter and overrun counts for a run.
//!
//! Histograms are `hdrhistogram`s with fixed bounds (1 ns .. 100 s, 3 significant digits)
//! created once; recording into them never allocates, so they are safe in the hot loop.

use hdrhistogram::Histogram;
use std::fmt::Write as _;

/// The timed stages of one control step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// Camera::capture (newest frame into the loop's buffer).
    Capture = 0,
    /// Extractor on the observation.
    Extract,
    /// Matching, per-match vectors and fusion weight.
    Match,
    /// Policy step.
    Policy,
    /// DriveBase::execute (issuing the command).
    Command,
    /// Capture start t0 to end of policy: the work the latency budget must cover.
    Work,
}

impl Stage {
    pub const ALL: [Stage; 6] = [
        Stage::Capture,
        Stage::Extract,
        Stage::Match,
        Stage::Policy,
        Stage::Command,
        Stage::Work,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Stage::Capture => "capture",
            Stage::Extract => "extract",
            Stage::Match => "match",
            Stage::Policy => "policy",
            Stage::Command => "command",
            Stage::Work => "work (t0..policy)",
        }
    }
}

const MAX_NS: u64 = 100_000_000_000;

/// A command issued this long after its deadline counts as a late issue. Spinning lands
/// within a few microseconds; 100 us means the OS preempted the loop near the deadline.
pub const LATE_ISSUE_NS: i64 = 100_000;

fn new_hist() -> Histogram<u64> {
    // Fixed bounds, so `record` never resizes (never allocates).
    let mut h = Histogram::new_with_bounds(1, MAX_NS, 3).expect("static histogram bounds");
    h.auto(false);
    h
}

/// p50 / p99 / max of one histogram, in nanoseconds.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Percentiles {
    pub count: u64,
    pub p50_ns: u64,
    pub p99_ns: u64,
    pub p999_ns: u64,
    pub max_ns: u64,
}

/// Everything the loop measures across a run (all episodes).
pub struct LoopStats {
    stages: [Histogram<u64>; 6],
    /// |command issue time - deadline|.
    jitter: Histogram<u64>,
    /// Commands issued more than [`LATE_ISSUE_NS`] after the deadline (the work fit the
    /// budget but the OS woke the loop late).
    pub late_issues: u64,
    pub steps: u64,
    pub commands: u64,
    pub overruns: u64,
    pub skipped: u64,
    /// Worst overrun (work finished this long after the deadline).
    pub worst_overrun_ns: u64,
}

impl Default for LoopStats {
    fn default() -> Self {
        Self::new()
    }
}

impl LoopStats {
    pub fn new() -> Self {
        LoopStats {
            stages: core::array::from_fn(|_| new_hist()),
            jitter: new_hist(),
            late_issues: 0,
            steps: 0,
            commands: 0,
            overruns: 0,
            skipped: 0,
            worst_overrun_ns: 0,
        }
    }

    #[inline]
    pub fn record(&mut self, stage: Stage, ns: u64) {
        self.stages[stage as usize].saturating_record(ns.clamp(1, MAX_NS));
    }

    /// Records command-issue jitter: issue time minus deadline (negative = early, which a
    /// correct loop never does).
    #[inline]
    pub fn record_jitter(&mut self, signed_ns: i64) {
        if signed_ns > LATE_ISSUE_NS {
            self.late_issues += 1;
        }
        self.jitter
            .saturating_record(signed_ns.unsigned_abs().clamp(1, MAX_NS));
    }

    pub fn stage(&self, stage: Stage) -> Percentiles {
        percentiles(&self.stages[stage as usize])
    }

    pub fn jitter(&self) -> Percentiles {
        percentiles(&self.jitter)
    }

    /// A human-readable table of every stage and the jitter.
    pub fn table(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{:<20} {:>8} {:>10} {:>10} {:>10} {:>10}",
            "stage", "count", "p50", "p99", "p99.9", "max"
        );
        let mut row = |name: &str, p: Percentiles| {
            let _ = writeln!(
                s,
                "{:<20} {:>8} {:>10} {:>10} {:>10} {:>10}",
                name,
                p.count,
                fmt_ns(p.p50_ns),
                fmt_ns(p.p99_ns),
                fmt_ns(p.p999_ns),
                fmt_ns(p.max_ns)
            );
        };
        for st in Stage::ALL {
            row(st.name(), self.stage(st));
        }
        row("deadline jitter", self.jitter());
        s
    }
}

fn percentiles(h: &Histogram<u64>) -> Percentiles {
    if h.is_empty() {
        return Percentiles {
            count: 0,
            p50_ns: 0,
            p99_ns: 0,
            p999_ns: 0,
            max_ns: 0,
        };
    }
    Percentiles {
        count: h.len(),
        p50_ns: h.value_at_quantile(0.5),
        p99_ns: h.value_at_quantile(0.99),
        p999_ns: h.value_at_quantile(0.999),
        max_ns: h.max(),
    }
}

/// Formats nanoseconds with a unit that keeps 3–4 significant digits.
pub fn fmt_ns(ns: u64) -> String {
    if ns < 10_000 {
        format!("{ns} ns")
    } else if ns < 10_000_000 {
        format!("{:.1} us", ns as f64 / 1e3)
    } else {
        format!("{:.2} ms", ns as f64 / 1e6)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_and_jitter() {
        let mut s = LoopStats::new();
        for i in 1..=1000u64 {
            s.record(Stage::Extract, i * 1000);
        }
        let p = s.stage(Stage::Extract);
        assert_eq!(p.count, 1000);
        assert!((p.p50_ns as f64 - 500_000.0).abs() < 1000.0, "{p:?}");
        assert!((p.p99_ns as f64 - 990_000.0).abs() < 1000.0, "{p:?}");
        assert!(p.max_ns >= 1_000_000 - 1000);
        s.record_jitter(-3_000);
        s.record_jitter(7_000);
        s.record_jitter(LATE_ISSUE_NS + 1);
        assert_eq!(s.late_issues, 1);
        assert!(s.jitter().max_ns >= 100_000);
        assert!(s.table().contains("deadline jitter"));
    }
}
