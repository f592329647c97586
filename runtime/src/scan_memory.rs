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
//! Plain `Copy` data: no allocation, ever.

use crate::msg::Action;
use crate::template::TemplateMatch;

/// Width of [`ScanMemory::row`].
pub const MEMORY_ROW: usize = 6;

/// See the module docs. Updated by the loop: [`ScanMemory::observe`] on every view before
/// the policy runs, [`ScanMemory::commit`] on every command actually sent.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ScanMemory {
    /// Turn commands since the last forward step.
    turns: u32,
    /// Net rotation since the last forward step, in turns (left positive).
    rotation: i32,
    /// Forward steps since the last turn.
    forwards: u32,
    /// A view of the first circle since the last forward step has been scored.
    seen: bool,
    /// The best template score over that circle.
    best_score: f32,
    /// The rotation (in turns, like `rotation`) that faces the best window's centre.
    best_heading: i32,
}

impl ScanMemory {
    /// Turns that make a full circle with the simulator's (and robot's) mean 10-degree
    /// turn plus drift: the scan's calibration, as in `builtin:scan-template`.
    pub const CIRCLE_TURNS: u32 = 31;
    /// Degrees per turn implied by [`Self::CIRCLE_TURNS`].
    pub const DEG_PER_TURN: f32 = 360.0 / Self::CIRCLE_TURNS as f32;
    /// Forward steps of an advance between scans ([`ScanMemory::advancing`]).
    pub const ADVANCE: u32 = 4;

    /// Forget everything (start of an episode).
    pub fn reset(&mut self) {
        *self = ScanMemory::default();
    }

    /// Notes this view's template search. Only views of the first circle since the last
    /// forward step count, so turning back to the best heading cannot move it.
    pub fn observe(&mut self, template: &TemplateMatch) {
        if self.turns > Self::CIRCLE_TURNS || (self.seen && template.score <= self.best_score) {
            return;
        }
        // The window's bearing, atan(offset) for a 90 degree field of view, is to the
        // right for a positive offset; turning right lowers the rotation.
        let bearing_turns =
            (template.offset.clamp(-1.0, 1.0).atan().to_degrees() / Self::DEG_PER_TURN).round();
        self.seen = true;
        self.best_score = template.score;
        self.best_heading = self.rotation - bearing_turns as i32;
    }

    /// Notes a command that was sent to the base.
    pub fn commit(&mut self, action: Action) {
        match action {
            Action::Forward => {
                *self = ScanMemory {
                    forwards: self.forwards.saturating_add(1),
                    ..ScanMemory::default()
                }
            }
            Action::TurnLeft | Action::TurnRight => {
                self.turns = self.turns.saturating_add(1);
                self.rotation += if action == Action::TurnLeft { 1 } else { -1 };
                self.forwards = 0;
            }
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

    /// An advance is under way: 1 to `ADVANCE - 1` forward steps since the last turn.
    pub fn advancing(&self) -> bool {
        self.forwards > 0 && self.forwards < Self::ADVANCE
    }

    /// Turns (left positive) to face the best window seen, the shorter way round; 0 before
    /// any view was scored.
    pub fn turns_to_best(&self) -> i32 {
        if !self.seen {
            return 0;
        }
        let circle = Self::CIRCLE_TURNS as i32;
        let d = (self.best_heading - self.rotation).rem_euclid(circle);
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
    /// the best heading" from "one turn off" (MODEL_CARD "Session 10").
    pub fn row(&self) -> [f32; MEMORY_ROW] {
        let circle = Self::CIRCLE_TURNS as f32;
        let to_best = self.turns_to_best();
        [
            self.circle_done() as u8 as f32,
            (self.turns as f32 / circle).min(1.0),
            to_best.signum() as f32,
            to_best as f32 / (circle / 2.0).floor(),
            if self.seen { self.best_score } else { 0.0 },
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
            m.observe(&seen(score, 0.5));
            m.commit(Action::TurnLeft);
        }
        assert!(m.circle_done());
        // atan(0.5) = 26.6 degrees = 2.3 turns of 11.6: the goal faces rotation 9 - 2 = 7,
        // which after 31 turns (a circle) is 7 more turns left.
        assert_eq!(m.turns_to_best(), 7);
        m.observe(&seen(0.1, 0.0));
        m.commit(Action::TurnLeft);
        m.observe(&seen(0.99, 0.0));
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
        m.observe(&seen(0.5, 0.0));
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
}
