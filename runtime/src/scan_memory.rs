//! What the robot remembers since its last forward step: the turns it commanded and where
//! the goal template scored best while it turned.
//!
//! A scan (turn a full circle, go back to the best-looking heading, advance) needs state
//! across ~40 steps, and the recurrent networks trained so far did not learn to keep it. This memory keeps it outside the network, from facts the
//! runtime has anyway: the commands it sent (odometry by dead reckoning, not a sensor) and
//! the template search of every view. A policy reads it through
//! [`crate::policy::PolicyInput::memory`]; a network through its `template` input, whose
//! row is then [`crate::template::TemplateMatch::row`] followed by [`ScanMemory::row`].
//!
//! With an [`OpenGate`] the memory also reads each view's estimated free
//! distance ahead ([`crate::open_space`]): the heading it remembers as best is the best
//! open one, and an advance ends at a wall or goes on while the way looks right.
//!
//! Plain `Copy` data: no allocation, ever.

use crate::msg::Action;
use crate::template::TemplateMatch;

/// Width of [`ScanMemory::row`].
pub const MEMORY_ROW: usize = 6;

/// Where the scan may head and how far an advance goes, from the free distance the view
/// shows ahead ([`crate::open_space`]; `control.scan_open_min_m`, `scan_stop_min_m`,
/// `scan_extend_to`).
/// Zero turns a rule off; `OpenGate::default()` is all off (a policy file without
/// `kprl.scan_gate`; the config's defaults are on).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct OpenGate {
    /// Prefer the best-scoring view of the circle among those estimated at least this free
    /// ahead (metres); the best of all views only when none is.
    pub open_min_m: f32,
    /// End an advance early when the view ahead is estimated less free than this (metres).
    pub stop_min_m: f32,
    /// Let an advance go on past [`ScanMemory::ADVANCE`] steps, up to this many, while the
    /// view ahead is estimated at least `open_min_m` free and the template scores at least
    /// what the circle's chosen view scored, less [`OpenGate::KEEP_MARGIN`]: no new circle
    /// while the way ahead still looks like the way to the goal. 0 = off.
    pub extend_to: u32,
}

impl OpenGate {
    /// The runtime's rules (`control.scan_*`'s defaults): what the shipped policy was
    /// trained with.
    pub const RUNTIME: OpenGate = OpenGate {
        open_min_m: 1.0,
        stop_min_m: 0.3,
        extend_to: 8,
    };

    /// How far below the circle's chosen score the view may fall and still extend an
    /// advance.
    pub const KEEP_MARGIN: f32 = 0.05;

    /// Either rule is on: the loop must estimate the free distance of every view.
    pub fn is_on(&self) -> bool {
        self.open_min_m > 0.0 || self.stop_min_m > 0.0 || self.extend_to > 0
    }

    /// The metadata spelling, `"OPEN,STOP,EXTEND"` (metres, metres, steps; `"0,0,0"` =
    /// off).
    pub fn to_meta(&self) -> String {
        format!("{},{},{}", self.open_min_m, self.stop_min_m, self.extend_to)
    }

    /// Parses [`OpenGate::to_meta`] (a missing EXTEND is 0); `None` for anything else.
    pub fn from_meta(s: &str) -> Option<Self> {
        let mut parts = s.split(',').map(str::trim);
        let open_min_m: f32 = parts.next()?.parse().ok()?;
        let stop_min_m: f32 = parts.next()?.parse().ok()?;
        let extend_to: u32 = match parts.next() {
            Some(e) => e.parse().ok()?,
            None => 0,
        };
        let ok = |v: f32| v.is_finite() && v >= 0.0;
        (parts.next().is_none() && ok(open_min_m) && ok(stop_min_m)).then_some(OpenGate {
            open_min_m,
            stop_min_m,
            extend_to,
        })
    }
}

/// The best view of a circle: its score and the rotation (in turns, like
/// `ScanMemory::rotation`) that faces its best window's centre.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Best {
    seen: bool,
    score: f32,
    heading: i32,
}

impl Best {
    fn offer(&mut self, score: f32, heading: i32) {
        if !self.seen || score > self.score {
            *self = Best {
                seen: true,
                score,
                heading,
            };
        }
    }
}

/// See the module docs. Updated by the loop: [`ScanMemory::observe`] on every view before
/// the policy runs, [`ScanMemory::commit`] on every command actually sent.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ScanMemory {
    gate: OpenGate,
    /// Turn commands since the last forward step.
    turns: u32,
    /// Net rotation since the last forward step, in turns (left positive).
    rotation: i32,
    /// Forward steps since the last turn.
    forwards: u32,
    /// The best view of the first circle since the last forward step.
    best: Best,
    /// The same among views estimated at least `gate.open_min_m` free ahead.
    best_open: Best,
    /// The free distance estimated for the latest view (metres; infinite when not
    /// estimated).
    ahead_m: f32,
    /// The latest view's template score.
    score_now: f32,
    /// The score of the view the current advance set out for (the circle's chosen one).
    advance_score: f32,
}

impl ScanMemory {
    /// Turns that make a full circle with the simulator's (and robot's) mean 10-degree
    /// turn plus drift: the scan's calibration, as in `builtin:scan-template`.
    pub const CIRCLE_TURNS: u32 = 31;
    /// Degrees per turn implied by [`Self::CIRCLE_TURNS`].
    pub const DEG_PER_TURN: f32 = 360.0 / Self::CIRCLE_TURNS as f32;
    /// Forward steps of an advance between scans ([`ScanMemory::advancing`]).
    pub const ADVANCE: u32 = 4;

    /// A memory with the rules of `gate` (the default has none).
    pub fn new(gate: OpenGate) -> Self {
        ScanMemory {
            gate,
            ahead_m: f32::INFINITY,
            ..ScanMemory::default()
        }
    }

    /// The rules this memory applies.
    pub fn gate(&self) -> OpenGate {
        self.gate
    }

    /// Forget everything but the rules (start of an episode).
    pub fn reset(&mut self) {
        *self = ScanMemory::new(self.gate);
    }

    /// Notes this view's template search and its estimated free distance ahead (metres;
    /// `f32::INFINITY` when the gate is off and nothing was estimated). Only views of the
    /// first circle since the last forward step count, so turning back to the best heading
    /// cannot move it.
    pub fn observe(&mut self, template: &TemplateMatch, ahead_m: f32) {
        self.ahead_m = ahead_m;
        self.score_now = template.score;
        if self.turns > Self::CIRCLE_TURNS {
            return;
        }
        // The window's bearing, atan(offset) for a 90 degree field of view, is to the
        // right for a positive offset; turning right lowers the rotation.
        let bearing_turns =
            (template.offset.clamp(-1.0, 1.0).atan().to_degrees() / Self::DEG_PER_TURN).round();
        let heading = self.rotation - bearing_turns as i32;
        self.best.offer(template.score, heading);
        if self.gate.open_min_m > 0.0 && ahead_m >= self.gate.open_min_m {
            self.best_open.offer(template.score, heading);
        }
    }

    /// Notes a command that was sent to the base.
    pub fn commit(&mut self, action: Action) {
        match action {
            Action::Forward => {
                // The first step of an advance notes what it set out for.
                let advance_score = if self.forwards == 0 {
                    let best = self.chosen();
                    if best.seen {
                        best.score
                    } else {
                        self.score_now
                    }
                } else {
                    self.advance_score
                };
                *self = ScanMemory {
                    forwards: self.forwards.saturating_add(1),
                    ahead_m: self.ahead_m,
                    score_now: self.score_now,
                    advance_score,
                    ..ScanMemory::new(self.gate)
                }
            }
            Action::TurnLeft | Action::TurnRight => {
                self.turns = self.turns.saturating_add(1);
                self.rotation += if action == Action::TurnLeft { 1 } else { -1 };
                self.forwards = 0;
            }
        }
    }

    /// The circle's view the scan heads for: the best open one if the gate found any.
    fn chosen(&self) -> Best {
        if self.best_open.seen {
            self.best_open
        } else {
            self.best
        }
    }

    /// Turn commands since the last forward step.
    pub fn turns(&self) -> u32 {
        self.turns
    }

    /// Forward steps since the last turn.
    pub fn forwards(&self) -> u32 {
        self.forwards
    }

    /// A full circle has been turned since the last forward step.
    pub fn circle_done(&self) -> bool {
        self.turns >= Self::CIRCLE_TURNS
    }

    /// An advance is under way: 1 to `ADVANCE - 1` forward steps since the last turn (up to
    /// `gate.extend_to - 1` while the extension's conditions hold), and, with
    /// `gate.stop_min_m`, the view ahead is estimated free enough to go on.
    pub fn advancing(&self) -> bool {
        let g = &self.gate;
        if self.forwards == 0 || (g.stop_min_m > 0.0 && self.ahead_m < g.stop_min_m) {
            return false;
        }
        self.forwards < Self::ADVANCE
            || (self.forwards < g.extend_to
                && self.ahead_m >= g.open_min_m
                && self.score_now >= self.advance_score - OpenGate::KEEP_MARGIN)
    }

    /// Turns (left positive) to face the chosen window (the best, or the best open one),
    /// the shorter way round; 0 before any view was scored.
    pub fn turns_to_best(&self) -> i32 {
        let best = self.chosen();
        if !best.seen {
            return 0;
        }
        let circle = Self::CIRCLE_TURNS as i32;
        let d = (best.heading - self.rotation).rem_euclid(circle);
        if d > circle / 2 {
            d - circle
        } else {
            d
        }
    }

    /// What a policy network sees, each within -1..=1: `[circle done (0 or 1), turns /
    /// circle (at most 1), sign of the turns to the best heading (-1, 0 or 1), those turns
    /// / half a circle, best score, advancing (0 or 1)]`. The decisions a scan makes are
    /// thresholds on these, so they come as flags and signs, one unit apart: a network
    /// given only the fine-grained count (steps of 1/15) did not learn to tell "facing
    /// the best heading" from "one turn off".
    pub fn row(&self) -> [f32; MEMORY_ROW] {
        let circle = Self::CIRCLE_TURNS as f32;
        let to_best = self.turns_to_best();
        [
            self.circle_done() as u8 as f32,
            (self.turns as f32 / circle).min(1.0),
            to_best.signum() as f32,
            to_best as f32 / (circle / 2.0).floor(),
            {
                let best = self.chosen();
                if best.seen {
                    best.score
                } else {
                    0.0
                }
            },
            self.advancing() as u8 as f32,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seen(score: f32, offset: f32) -> TemplateMatch {
        TemplateMatch {
            score,
            scale: 0.5,
            offset,
        }
    }

    /// A circle of left turns with the best view at turn 9, the window a little right of
    /// centre: the best heading is 9 turns minus the window's bearing, and views after the
    /// circle do not move it.
    #[test]
    fn the_best_heading_is_where_the_best_window_was_seen() {
        let mut m = ScanMemory::default();
        assert_eq!(m.row(), [0.0; MEMORY_ROW]);
        for turn in 0..ScanMemory::CIRCLE_TURNS {
            let score = if turn == 9 { 0.8 } else { 0.1 };
            m.observe(&seen(score, 0.5), f32::INFINITY);
            m.commit(Action::TurnLeft);
        }
        assert!(m.circle_done());
        // atan(0.5) = 26.6 degrees = 2.3 turns of 11.6: the goal faces rotation 9 - 2 = 7,
        // which after 31 turns (a circle) is 7 more turns left.
        assert_eq!(m.turns_to_best(), 7);
        m.observe(&seen(0.1, 0.0), f32::INFINITY);
        m.commit(Action::TurnLeft);
        m.observe(&seen(0.99, 0.0), f32::INFINITY);
        assert_eq!(
            m.turns_to_best(),
            6,
            "a view after the circle must not count"
        );
        let row = m.row();
        assert_eq!(row[0], 1.0);
        assert_eq!(row[1], 1.0);
        assert_eq!(row[2], 1.0);
        assert!((row[3] - 6.0 / 15.0).abs() < 1e-6);
        assert!((row[4] - 0.8).abs() < 1e-6);
        assert_eq!(row[5], 0.0);
    }

    /// Turning right and left nets out, the shorter way wraps, and a forward step forgets
    /// the turns but counts itself.
    #[test]
    fn turns_net_out_and_a_forward_step_starts_afresh() {
        let mut m = ScanMemory::default();
        m.observe(&seen(0.5, 0.0), f32::INFINITY);
        for _ in 0..3 {
            m.commit(Action::TurnRight);
        }
        assert_eq!(m.turns_to_best(), 3);
        for _ in 0..20 {
            m.commit(Action::TurnLeft);
        }
        // Net 17 left of the best: 17 > 15, so 14 more left is shorter.
        assert_eq!(m.turns_to_best(), 14);
        assert_eq!(m.turns(), 23);
        m.commit(Action::Forward);
        m.commit(Action::Forward);
        assert_eq!((m.turns(), m.forwards(), m.turns_to_best()), (0, 2, 0));
        assert_eq!(m.row()[5], 1.0, "2 of 4 forward steps: advancing");
        m.commit(Action::Forward);
        m.commit(Action::Forward);
        assert_eq!(m.row()[5], 0.0, "the advance is over");
        m.commit(Action::TurnLeft);
        assert_eq!(m.forwards(), 0);
        assert!(m.row().iter().all(|v| v.is_finite() && v.abs() <= 1.0));
    }

    /// With the gate on, the circle's best view among those estimated open wins over a
    /// better-scoring one facing a wall; with none open, the best of all; and an advance
    /// ends when the view ahead closes in.
    #[test]
    fn the_gate_prefers_open_views_and_stops_advances_at_walls() {
        let gate = OpenGate {
            open_min_m: 1.0,
            stop_min_m: 0.3,
            extend_to: 0,
        };
        let mut m = ScanMemory::new(gate);
        for turn in 0..ScanMemory::CIRCLE_TURNS {
            let (score, ahead) = match turn {
                5 => (0.9, 0.2),  // best score, at a wall
                12 => (0.6, 2.0), // best open view
                _ => (0.1, 0.5),
            };
            m.observe(&seen(score, 0.0), ahead);
            m.commit(Action::TurnLeft);
        }
        assert_eq!(m.turns_to_best(), 12);
        assert!((m.row()[4] - 0.6).abs() < 1e-6, "the chosen view's score");
        let mut off = ScanMemory::default();
        let mut closed = ScanMemory::new(gate);
        for turn in 0..ScanMemory::CIRCLE_TURNS {
            let score = if turn == 5 { 0.9 } else { 0.1 };
            off.observe(&seen(score, 0.0), if turn == 12 { 2.0 } else { 0.2 });
            closed.observe(&seen(score, 0.0), 0.5);
            off.commit(Action::TurnLeft);
            closed.commit(Action::TurnLeft);
        }
        assert_eq!(off.turns_to_best(), 5, "gate off: the best score");
        assert_eq!(closed.turns_to_best(), 5, "nothing open: the best score");
        // The advance: on while the way ahead is free, over once it is not.
        m.commit(Action::Forward);
        m.observe(&seen(0.1, 0.0), 1.5);
        assert!(m.advancing());
        m.commit(Action::Forward);
        m.observe(&seen(0.1, 0.0), 0.2);
        assert!(!m.advancing() && m.forwards() == 2);
        m.reset();
        assert_eq!(m.gate(), gate, "reset keeps the rules");
        assert_eq!(OpenGate::from_meta(&gate.to_meta()), Some(gate));
        assert_eq!(OpenGate::from_meta("0,0"), Some(OpenGate::default()));
        assert_eq!(OpenGate::from_meta("0,0,0"), Some(OpenGate::default()));
        assert_eq!(OpenGate::from_meta("0,0,0,1"), None);
        assert_eq!(OpenGate::from_meta("1.0"), None);
        assert_eq!(OpenGate::from_meta("-1,0"), None);
    }

    /// With `extend_to`, an advance goes on past `ADVANCE` steps while the view is open and
    /// scores as well as the view it set out for, and ends at `extend_to` or once the
    /// score drops.
    #[test]
    fn an_advance_extends_while_the_way_ahead_looks_right() {
        let gate = OpenGate {
            open_min_m: 1.0,
            stop_min_m: 0.3,
            extend_to: 6,
        };
        let mut m = ScanMemory::new(gate);
        for turn in 0..ScanMemory::CIRCLE_TURNS {
            m.observe(&seen(if turn == 0 { 0.7 } else { 0.1 }, 0.0), 2.0);
            m.commit(Action::TurnLeft);
        }
        m.observe(&seen(0.7, 0.0), 2.0);
        assert_eq!(m.turns_to_best(), 0);
        let mut steps = 0;
        loop {
            m.commit(Action::Forward);
            steps += 1;
            m.observe(&seen(0.68, 0.0), 2.0);
            if !m.advancing() {
                break;
            }
        }
        assert_eq!(steps, 6, "extended to extend_to");
        let mut m2 = ScanMemory::new(gate);
        m2.observe(&seen(0.7, 0.0), 2.0);
        for k in 0..6 {
            m2.commit(Action::Forward);
            m2.observe(&seen(if k < 3 { 0.7 } else { 0.5 }, 0.0), 2.0);
            if k >= 3 {
                assert!(!m2.advancing(), "score dropped after the usual advance");
            }
        }
    }
}
