//! What the robot remembers since its last forward step: the turns it commanded and where
//! the goal template scored best while it turned.
//!
//! A scan (turn a full circle, go back to the best-looking heading, advance) needs state
//! across ~40 steps, and the recurrent networks trained so far did not learn to keep it
//! (MODEL_CARD "Session 9"). This memory keeps it outside the network, from facts the
//! runtime has anyway: the commands it sent (odometry by dead reckoning, not a sensor) and
//! the template search of every view. A policy reads it through
//! [`crate::policy::PolicyInput::memory`]; a network through its `template` input, whose
//! row is then [`crate::template::TemplateMatch::row`] followed by [`ScanMemory::row`].
//!
//! With an [`OpenGate`] (session 13) the memory also reads each view's estimated free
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
/// Zero turns a rule off; `OpenGate::default()` is all off (every policy file before
/// session 13; the config's defaults are on).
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
    /// When the circle's chosen view scores below this (the goal was not seen), head for
    /// the open view (at least `open_min_m` free) nearest to straight ahead of where the
    /// circle began instead: keep exploring the way the last advance went rather than
    /// follow a template score that is noise. 0 = off. (Session 14.)
    pub explore_below: f32,
    /// When the circle's chosen view is a window at least this large (a fraction of the
    /// frame, [`crate::template::TemplateMatch::scale`]; 1 = the whole view), the robot is
    /// at the goal's distance from what the goal image shows, or nearer: ahead of the goal,
    /// since it is not there. Head the opposite way instead (half a circle round). 0 = off.
    /// Above 1 the goal template search also compares the view with crops of the goal
    /// image ([`crate::template::ZOOMS`], [`OpenGate::zooms`]), so only a view that is a
    /// crop of the goal (nearer than the goal) backs off. (Session 14.)
    pub back_off_scale: f32,
}

impl OpenGate {
    /// How far below the circle's chosen score the view may fall and still extend an
    /// advance.
    pub const KEEP_MARGIN: f32 = 0.05;

    /// Any rule is on: the loop must estimate the free distance of every view.
    pub fn is_on(&self) -> bool {
        self.open_min_m > 0.0 || self.stop_min_m > 0.0 || self.extend_to > 0
    }

    /// The back-off rule needs the goal template search's zoom matches (scale above 1).
    pub fn zooms(&self) -> bool {
        self.back_off_scale > 1.0
    }

    /// The metadata spelling, `"OPEN,STOP,EXTEND"` or, with the session-14 rules,
    /// `"OPEN,STOP,EXTEND,EXPLORE,BACKOFF"` (metres, metres, steps, score, scale; `"0,0,0"` =
    /// off). The short form keeps files from before those rules byte for byte.
    pub fn to_meta(&self) -> String {
        let base = format!("{},{},{}", self.open_min_m, self.stop_min_m, self.extend_to);
        if self.explore_below > 0.0 || self.back_off_scale > 0.0 {
            format!("{base},{},{}", self.explore_below, self.back_off_scale)
        } else {
            base
        }
    }

    /// Parses [`OpenGate::to_meta`] (a missing EXTEND, EXPLORE or BACKOFF is 0); `None` for
    /// anything else.
    pub fn from_meta(s: &str) -> Option<Self> {
        let mut parts = s.split(',').map(str::trim);
        let open_min_m: f32 = parts.next()?.parse().ok()?;
        let stop_min_m: f32 = parts.next()?.parse().ok()?;
        let extend_to: u32 = match parts.next() {
            Some(e) => e.parse().ok()?,
            None => 0,
        };
        let mut optional = || -> Option<f32> {
            match parts.next() {
                Some(e) => e.parse().ok(),
                None => Some(0.0),
            }
        };
        let explore_below = optional()?;
        let back_off_scale = optional()?;
        let ok = |v: f32| v.is_finite() && v >= 0.0;
        let all_ok = [open_min_m, stop_min_m, explore_below, back_off_scale]
            .into_iter()
            .all(ok);
        (parts.next().is_none() && all_ok).then_some(OpenGate {
            open_min_m,
            stop_min_m,
            extend_to,
            explore_below,
            back_off_scale,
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
    /// The best window's scale.
    scale: f32,
}

impl Best {
    fn offer(&mut self, template: &TemplateMatch, heading: i32) {
        if !self.seen || template.score > self.score {
            *self = Best {
                seen: true,
                score: template.score,
                heading,
                scale: template.scale,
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
    /// Of those open views, the one nearest to straight ahead (`gate.explore_below`).
    nearest_open: Best,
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
        self.best.offer(template, heading);
        if self.gate.open_min_m > 0.0 && ahead_m >= self.gate.open_min_m {
            self.best_open.offer(template, heading);
            // The view itself (no bearing): where a step forward would go. The first seen
            // wins a tie, so straight ahead, then left, then right.
            let off = |h: i32| Self::shorter_way(h).abs();
            if !self.nearest_open.seen || off(self.rotation) < off(self.nearest_open.heading) {
                self.nearest_open = Best {
                    seen: true,
                    score: template.score,
                    heading: self.rotation,
                    scale: template.scale,
                };
            }
        }
    }

    /// A rotation (in turns) as the shorter way round, within half a circle.
    fn shorter_way(turns: i32) -> i32 {
        let circle = Self::CIRCLE_TURNS as i32;
        let d = turns.rem_euclid(circle);
        if d > circle / 2 {
            d - circle
        } else {
            d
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

    /// The circle's view the scan heads for: the best open one if the gate found any; with
    /// the explore rule, when that scores below `gate.explore_below`, the open one nearest
    /// to straight ahead; with the back-off rule, when the goal fills the chosen view,
    /// the opposite way.
    fn chosen(&self) -> Best {
        let g = &self.gate;
        let best = if self.best_open.seen {
            self.best_open
        } else {
            self.best
        };
        if g.explore_below > 0.0 && self.nearest_open.seen && best.score < g.explore_below {
            return self.nearest_open;
        }
        if g.back_off_scale > 0.0 && best.seen && best.scale >= g.back_off_scale {
            return Best {
                heading: best.heading + Self::CIRCLE_TURNS as i32 / 2,
                ..best
            };
        }
        best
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
        Self::shorter_way(best.heading - self.rotation)
    }

    /// What a policy network sees, each within -1..=1: `[circle done (0 or 1), turns /
    /// circle (at most 1), sign of the turns to the best heading (-1, 0 or 1), those turns
    /// / half a circle, best score, advancing (0 or 1)]`. The decisions a scan makes are
    /// thresholds on these, so they come as flags and signs, one unit apart: a network
    /// given only the fine-grained count (steps of 1/15) did not learn to tell "facing
    /// the best heading" from "one turn off" (MODEL_CARD "Session 10").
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
            explore_below: 0.0,
            back_off_scale: 0.0,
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
        assert_eq!(OpenGate::from_meta("0,0,0,0,1,1"), None);
        assert_eq!(OpenGate::from_meta("0,0,0,-1"), None);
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
            explore_below: 0.0,
            back_off_scale: 0.0,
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

    /// With `explore_below`, a circle whose best open view scores below it heads for the
    /// open view nearest to straight ahead; one that saw the goal (a score above it) heads
    /// for the goal as before. The metadata keeps the short form when the rule is off.
    #[test]
    fn a_circle_that_did_not_see_the_goal_keeps_exploring_ahead() {
        let gate = OpenGate {
            open_min_m: 1.0,
            stop_min_m: 0.3,
            extend_to: 8,
            explore_below: 0.4,
            back_off_scale: 0.0,
        };
        let circle = |best_score: f32| {
            let mut m = ScanMemory::new(gate);
            for turn in 0..ScanMemory::CIRCLE_TURNS {
                let (score, ahead) = match turn {
                    0..=2 => (0.1, 0.5), // a wall ahead
                    29 => (0.2, 1.5),    // open, 2 turns right of ahead
                    12 => (best_score, 3.0),
                    _ => (0.1, 0.5),
                };
                m.observe(&seen(score, 0.0), ahead);
                m.commit(Action::TurnLeft);
            }
            m
        };
        // 31 turns left is back at the start: the view 2 right is 2 turns right; 12 is
        // 12 left.
        assert_eq!(
            circle(0.3).turns_to_best(),
            -2,
            "goal not seen: explore ahead"
        );
        assert!((circle(0.3).row()[4] - 0.2).abs() < 1e-6);
        assert_eq!(circle(0.6).turns_to_best(), 12, "goal seen: head for it");
        assert_eq!(OpenGate::from_meta(&gate.to_meta()), Some(gate));
        assert_eq!(gate.to_meta(), "1,0.3,8,0.4,0");
        let off = OpenGate {
            explore_below: 0.0,
            ..gate
        };
        assert_eq!(
            off.to_meta(),
            "1,0.3,8",
            "files before the rule keep their metadata"
        );
        assert_eq!(circle(0.3).turns_to_best(), -2);
    }

    /// With `back_off_scale`, a circle whose chosen view is a zoom match (nearer than the
    /// goal) heads half a circle the other way; a farther view is headed for as before.
    #[test]
    fn a_view_nearer_than_the_goal_backs_off() {
        let gate = OpenGate {
            back_off_scale: 1.25,
            ..OpenGate::default()
        };
        assert!(gate.zooms());
        let circle = |scale: f32| {
            let mut m = ScanMemory::new(gate);
            for turn in 0..ScanMemory::CIRCLE_TURNS {
                let score = if turn == 3 { 0.9 } else { 0.1 };
                m.observe(
                    &TemplateMatch {
                        score,
                        scale,
                        offset: 0.0,
                    },
                    f32::INFINITY,
                );
                m.commit(Action::TurnLeft);
            }
            m
        };
        assert_eq!(circle(0.8).turns_to_best(), 3);
        // 3 + 15 = 18 turns left of the start, 13 right the shorter way.
        assert_eq!(circle(1.54).turns_to_best(), -13);
        assert_eq!(OpenGate::from_meta(&gate.to_meta()), Some(gate));
        assert_eq!(gate.to_meta(), "0,0,0,0,1.25");
    }
}
