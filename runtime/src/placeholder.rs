//! PLACEHOLDER perception and policy, used until the ONNX extractor (XFeat) and the trained
//! KeypointRL policy are available. They are real, allocation-free code — a Shi-Tomasi
//! corner detector with patch descriptors, and a hand-written visual-servo rule — so the loop,
//! timing, matching and CLI run end to end, but they are not the method. Their names
//! (`placeholder-patch`, `placeholder-servo`) appear in every run summary.

use crate::features::{Features, Keypoint, MatchRule, MatchSet, PAPER_KEYPOINTS};
use crate::msg::{Action, Frame};
use crate::perception::{Extractor, PerceptionError};
use crate::policy::{Policy, PolicyError, PolicyInput, PolicyOutput};

/// Descriptor: 8x8 luma samples at stride 2 around the corner (a 16x16 window).
const PATCH_SAMPLES: usize = 8;
const PATCH_STRIDE: usize = 2;
const BORDER: usize = PATCH_SAMPLES * PATCH_STRIDE / 2 + 1;
const NMS_RADIUS: usize = 4;
const GLOBAL_GRID: usize = 8;

/// PLACEHOLDER extractor: Shi-Tomasi corners (5x5 structure tensor), NMS radius 4, top-48,
/// mean-free L2-normalised 64-d patch descriptors, and an 8x8 block-mean global descriptor.
pub struct PatchExtractor {
    width: usize,
    height: usize,
    luma: Vec<f32>,
    gxx: Vec<f32>,
    gyy: Vec<f32>,
    gxy: Vec<f32>,
    tmp: Vec<f32>,
    score: Vec<f32>,
}

impl PatchExtractor {
    pub const NAME: &'static str = "placeholder-patch";

    pub fn new(width: u32, height: u32) -> Self {
        let n = width as usize * height as usize;
        PatchExtractor {
            width: width as usize,
            height: height as usize,
            luma: vec![0.0; n],
            gxx: vec![0.0; n],
            gyy: vec![0.0; n],
            gxy: vec![0.0; n],
            tmp: vec![0.0; n],
            score: vec![0.0; n],
        }
    }

    /// 5-tap box filter, horizontal then vertical, in place through `tmp`.
    fn box5(buf: &mut [f32], tmp: &mut [f32], w: usize, h: usize) {
        for y in 0..h {
            let row = &buf[y * w..(y + 1) * w];
            let out = &mut tmp[y * w..(y + 1) * w];
            for x in 2..w.saturating_sub(2) {
                out[x] = row[x - 2] + row[x - 1] + row[x] + row[x + 1] + row[x + 2];
            }
        }
        for y in 2..h.saturating_sub(2) {
            for x in 0..w {
                buf[y * w + x] = tmp[(y - 2) * w + x]
                    + tmp[(y - 1) * w + x]
                    + tmp[y * w + x]
                    + tmp[(y + 1) * w + x]
                    + tmp[(y + 2) * w + x];
            }
        }
    }
}

impl Extractor for PatchExtractor {
    fn name(&self) -> &str {
        Self::NAME
    }
    fn input_size(&self) -> (u32, u32) {
        (self.width as u32, self.height as u32)
    }
    fn desc_dim(&self) -> usize {
        PATCH_SAMPLES * PATCH_SAMPLES
    }
    fn global_dim(&self) -> usize {
        GLOBAL_GRID * GLOBAL_GRID
    }

    fn extract(&mut self, frame: &Frame, out: &mut Features) -> Result<(), PerceptionError> {
        let (w, h) = (self.width, self.height);
        if frame.width as usize != w || frame.height as usize != h {
            return Err(PerceptionError::InputSize {
                expected_w: w as u32,
                expected_h: h as u32,
                got_w: frame.width,
                got_h: frame.height,
            });
        }
        out.clear();
        out.width = w as u32;
        out.height = h as u32;
        out.desc_dim = self.desc_dim();
        for (i, px) in frame.rgb.chunks_exact(3).enumerate() {
            self.luma[i] =
                (0.299 * px[0] as f32 + 0.587 * px[1] as f32 + 0.114 * px[2] as f32) / 255.0;
        }
        // Structure tensor from central differences.
        let l = &self.luma;
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let i = y * w + x;
                let gx = l[i + 1] - l[i - 1];
                let gy = l[i + w] - l[i - w];
                self.gxx[i] = gx * gx;
                self.gyy[i] = gy * gy;
                self.gxy[i] = gx * gy;
            }
        }
        Self::box5(&mut self.gxx, &mut self.tmp, w, h);
        Self::box5(&mut self.gyy, &mut self.tmp, w, h);
        Self::box5(&mut self.gxy, &mut self.tmp, w, h);
        let mut max_score = 0.0f32;
        for i in 0..w * h {
            let (a, c, b) = (self.gxx[i], self.gyy[i], self.gxy[i]);
            let half = 0.5 * (a - c);
            let s = 0.5 * (a + c) - (half * half + b * b).sqrt();
            self.score[i] = s;
            max_score = max_score.max(s);
        }
        if max_score <= 0.0 {
            global_descriptor(&self.luma, w, h, out);
            return Ok(());
        }
        // NMS + top-48, kept sorted by descending score in fixed storage.
        let threshold = max_score * 0.01;
        let mut best: heapless::Vec<(f32, u16, u16), PAPER_KEYPOINTS> = heapless::Vec::new();
        let r = NMS_RADIUS;
        for y in BORDER..h - BORDER {
            for x in BORDER..w - BORDER {
                let s = self.score[y * w + x];
                if s < threshold || (best.is_full() && s <= best[best.len() - 1].0) {
                    continue;
                }
                let mut is_max = true;
                'nms: for yy in y - r..=y + r {
                    for xx in x - r..=x + r {
                        let t = self.score[yy * w + xx];
                        // Ties broken by position so exactly one pixel of a plateau survives.
                        if t > s || (t == s && (yy, xx) < (y, x)) {
                            is_max = false;
                            break 'nms;
                        }
                    }
                }
                if !is_max {
                    continue;
                }
                if best.is_full() {
                    best.pop();
                }
                let pos = best.iter().position(|b| b.0 < s).unwrap_or(best.len());
                let _ = best.insert(pos, (s, x as u16, y as u16));
            }
        }
        for &(s, x, y) in &best {
            let mut k = Keypoint {
                x: x as f32,
                y: y as f32,
                score: (s / max_score).clamp(0.0, 1.0),
                ..Default::default()
            };
            let (x0, y0) = (x as usize - PATCH_SAMPLES, y as usize - PATCH_SAMPLES);
            let mut mean = 0.0;
            for j in 0..PATCH_SAMPLES {
                for i in 0..PATCH_SAMPLES {
                    let v = self.luma[(y0 + j * PATCH_STRIDE) * w + x0 + i * PATCH_STRIDE];
                    k.desc[j * PATCH_SAMPLES + i] = v;
                    mean += v;
                }
            }
            let d = PATCH_SAMPLES * PATCH_SAMPLES;
            mean /= d as f32;
            let mut norm = 0.0;
            for v in &mut k.desc[..d] {
                *v -= mean;
                norm += *v * *v;
            }
            let norm = norm.sqrt().max(1e-6);
            for v in &mut k.desc[..d] {
                *v /= norm;
            }
            let _ = out.keypoints.push(k);
        }
        global_descriptor(&self.luma, w, h, out);
        Ok(())
    }
}

/// 8x8 block means of luma, mean-free and L2-normalised.
fn global_descriptor(luma: &[f32], w: usize, h: usize, out: &mut Features) {
    let (bw, bh) = (w / GLOBAL_GRID, h / GLOBAL_GRID);
    let mut g = [0.0f32; GLOBAL_GRID * GLOBAL_GRID];
    for (gi, v) in g.iter_mut().enumerate() {
        let (gx, gy) = (gi % GLOBAL_GRID, gi / GLOBAL_GRID);
        let mut s = 0.0;
        for y in gy * bh..(gy + 1) * bh {
            for x in gx * bw..(gx + 1) * bw {
                s += luma[y * w + x];
            }
        }
        *v = s / (bw * bh).max(1) as f32;
    }
    let mean = g.iter().sum::<f32>() / g.len() as f32;
    let norm = g
        .iter()
        .map(|v| (v - mean) * (v - mean))
        .sum::<f32>()
        .sqrt()
        .max(1e-6);
    out.global.clear();
    for v in g {
        let _ = out.global.push((v - mean) / norm);
    }
}

/// The fewest matches at which the hand-written policies servo on them, with the ratio test:
/// it keeps almost no wrong matches (0.1 raw matches at a val start, `kprl-eval match-range`).
pub const RATIO_SERVO_MIN_MATCHES: usize = 3;
/// The same with XFeat's cosine rule at K = 256. That rule keeps many wrong matches (23.8 raw
/// at a val start, 1.0 of them correct, against 66.2 at 1 m and 106.4 at 0.5 m), so 3 says
/// nothing. Chosen on the val episodes with `builtin:scan-memory` (`scripts/servo_gate.sh`,
/// `docs/matching.md`): success rises with the gate, within the noise, up to 130 and stays
/// there.
pub const COSINE_SERVO_MIN_MATCHES: usize = 130;

/// The default servo gate for `rule` (`control.servo_min_matches` when unset).
pub fn default_servo_min_matches(rule: MatchRule) -> usize {
    match rule {
        MatchRule::Ratio { .. } => RATIO_SERVO_MIN_MATCHES,
        MatchRule::Cosine { .. } => COSINE_SERVO_MIN_MATCHES,
    }
}

/// PLACEHOLDER policy: a hand-written visual-servo rule on the matches, not a learned policy.
/// With at least `min_matches` matches it turns toward the goal's keypoint displacement and
/// otherwise moves forward; with fewer it explores (forward a few steps, then a turn).
pub struct ServoPolicy {
    steps_without_matches: u32,
    min_matches: usize,
}

impl Default for ServoPolicy {
    fn default() -> Self {
        ServoPolicy::with_min_matches(RATIO_SERVO_MIN_MATCHES)
    }
}

impl ServoPolicy {
    pub const NAME: &'static str = "placeholder-servo";

    /// Servos with at least `min_matches` matches (`control.servo_min_matches`).
    pub fn with_min_matches(min_matches: usize) -> Self {
        ServoPolicy {
            steps_without_matches: 0,
            min_matches: min_matches.max(1),
        }
    }

    /// Whether there are enough matches to servo on (the gate).
    fn sees_goal(&self, matches: &MatchSet) -> bool {
        matches.n_match() >= self.min_matches
    }
}

impl Policy for ServoPolicy {
    fn name(&self) -> &str {
        Self::NAME
    }
    fn reset(&mut self) {
        self.steps_without_matches = 0;
    }
    fn step(&mut self, input: &PolicyInput<'_>, out: &mut PolicyOutput) -> Result<(), PolicyError> {
        let m = input.matches;
        let n = m.n_match();
        let mut logits = [0.0f32; Action::COUNT];
        if self.sees_goal(m) {
            self.steps_without_matches = 0;
            // du = goal_x - obs_x: positive means the scene must shift right in the image,
            // which a left (counter-clockwise) turn does.
            let du: f32 = m.rows[..n].iter().map(|r| r[2]).sum::<f32>() / n as f32;
            if du > 0.05 {
                logits[Action::TurnLeft.index()] = 1.0;
            } else if du < -0.05 {
                logits[Action::TurnRight.index()] = 1.0;
            } else {
                logits[Action::Forward.index()] = 1.0;
            }
        } else {
            self.steps_without_matches += 1;
            let phase = self.steps_without_matches % 8;
            let a = if phase < 4 {
                Action::Forward
            } else {
                Action::TurnLeft
            };
            logits[a.index()] = 1.0;
        }
        out.logits = logits;
        out.value = 0.0;
        Ok(())
    }
}

/// PLACEHOLDER policy, a diagnostic: can the global descriptor alone lead the robot to the
/// goal from where no keypoint matches? With enough matches it is [`ServoPolicy`]. With
/// fewer it scans: a full turn on the spot (31 left turns of ~11.5 degrees under the
/// simulator's actuation model) noting `1 - cos_dist(g_obs, g_goal)` at each heading, turns
/// back to the most similar heading, drives [`ScanServoPolicy::ADVANCE`] steps forward, and
/// scans again. Slow by design (~50 steps per metre); under the oracle arrival check a scan
/// passes through every heading, so its success rate says how often it gets within 1 m.
///
/// With [`ScanSignal::Template`] (`builtin:scan-template`) the heading score is the goal
/// template search's ([`crate::template`]) instead, and while advancing it turns towards the
/// best window when that lies more than [`ScanServoPolicy::STEER_OFFSET`] half-widths off
/// centre.
#[derive(Default)]
pub struct ScanServoPolicy {
    signal: ScanSignal,
    servo: ServoPolicy,
    /// Steps into the current scan (0 = not scanning).
    scan_step: u32,
    best_step: u32,
    best_similarity: f32,
    /// Left turns still to make to face the best heading, then forward steps to make.
    turns_left: u32,
    forward_left: u32,
    /// Re-aiming turns still allowed in this advance (template signal only).
    steers_left: u32,
}

/// What a scan compares at each heading.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ScanSignal {
    /// `1 - cos_dist(g_obs, g_goal)`.
    #[default]
    Global,
    /// The goal template's best normalised cross-correlation.
    Template,
}

impl ScanServoPolicy {
    pub const NAME: &'static str = "placeholder-scan-servo";
    pub const TEMPLATE_NAME: &'static str = "placeholder-scan-template";
    /// Template offset (half-widths, ~11 degrees) beyond which an advance turns first.
    pub const STEER_OFFSET: f32 = 0.2;
    /// Re-aiming turns allowed per advance (a wrong window must not stall the advance).
    pub const MAX_STEERS: u32 = 3;

    pub fn new(signal: ScanSignal) -> Self {
        ScanServoPolicy {
            signal,
            ..ScanServoPolicy::default()
        }
    }

    /// Servos with at least `min_matches` matches (`control.servo_min_matches`).
    pub fn with_min_matches(signal: ScanSignal, min_matches: usize) -> Self {
        ScanServoPolicy {
            signal,
            servo: ServoPolicy::with_min_matches(min_matches),
            ..ScanServoPolicy::default()
        }
    }
    /// Left turns in one scan (~360 degrees).
    pub const SCAN_TURNS: u32 = 31;
    /// Forward steps (0.25 m each) between scans.
    pub const ADVANCE: u32 = 4;
}

impl Policy for ScanServoPolicy {
    fn name(&self) -> &str {
        match self.signal {
            ScanSignal::Global => Self::NAME,
            ScanSignal::Template => Self::TEMPLATE_NAME,
        }
    }
    fn reset(&mut self) {
        *self = ScanServoPolicy::with_min_matches(self.signal, self.servo.min_matches);
    }
    fn uses_template(&self) -> bool {
        self.signal == ScanSignal::Template
    }
    fn step(&mut self, input: &PolicyInput<'_>, out: &mut PolicyOutput) -> Result<(), PolicyError> {
        if self.servo.sees_goal(input.matches) {
            (self.scan_step, self.turns_left, self.forward_left) = (0, 0, 0);
            return self.servo.step(input, out);
        }
        if self.turns_left == 0 && self.forward_left == 0 {
            // Scanning: note this heading's similarity, then turn on or end the scan.
            let similarity = match self.signal {
                ScanSignal::Global => {
                    1.0 - crate::features::cosine_distance(input.g_obs, input.g_goal)
                }
                ScanSignal::Template => input.template.score,
            };
            if self.scan_step == 0 || similarity > self.best_similarity {
                (self.best_step, self.best_similarity) = (self.scan_step, similarity);
            }
            if self.scan_step < Self::SCAN_TURNS {
                self.scan_step += 1;
                one_hot(Action::TurnLeft, out);
                return Ok(());
            }
            // Back where the scan began: turn to the best heading, then advance.
            self.scan_step = 0;
            self.turns_left = self.best_step;
            self.forward_left = Self::ADVANCE;
            self.steers_left = Self::MAX_STEERS;
        }
        let steer = input.template.offset;
        let action = if self.turns_left > 0 {
            self.turns_left -= 1;
            Action::TurnLeft
        } else if self.signal == ScanSignal::Template
            && self.steers_left > 0
            && steer.abs() > Self::STEER_OFFSET
        {
            // Re-aim at the goal's window; the forward steps stay owed.
            self.steers_left -= 1;
            if steer > 0.0 {
                Action::TurnRight
            } else {
                Action::TurnLeft
            }
        } else {
            self.forward_left -= 1;
            Action::Forward
        };
        one_hot(action, out);
        Ok(())
    }
}

/// `builtin:scan-memory`: the template scan of [`ScanServoPolicy`] as a function of the
/// current view and the loop's [`crate::scan_memory::ScanMemory`] alone, with no state of
/// its own. So a network that gets the same memory row can imitate it exactly, and its
/// label stays right when the network's own choice overrules it (no plan goes stale).
///
/// With matches it servos on them. Otherwise: finish an advance of
/// [`ScanMemory::ADVANCE`](crate::scan_memory::ScanMemory::ADVANCE) steps; else turn left
/// until a circle is done; else turn (the shorter way) to face the best window seen in it,
/// its bearing included, and step forward.
#[derive(Default)]
pub struct ScanMemoryPolicy {
    servo: ServoPolicy,
}

impl ScanMemoryPolicy {
    pub const NAME: &'static str = "placeholder-scan-memory";

    /// Servos with at least `min_matches` matches (`control.servo_min_matches`).
    pub fn with_min_matches(min_matches: usize) -> Self {
        ScanMemoryPolicy {
            servo: ServoPolicy::with_min_matches(min_matches),
        }
    }
}

impl Policy for ScanMemoryPolicy {
    fn name(&self) -> &str {
        Self::NAME
    }
    fn reset(&mut self) {
        self.servo.reset();
    }
    fn uses_template(&self) -> bool {
        true
    }
    fn step(&mut self, input: &PolicyInput<'_>, out: &mut PolicyOutput) -> Result<(), PolicyError> {
        if self.servo.sees_goal(input.matches) {
            return self.servo.step(input, out);
        }
        let m = &input.memory;
        let action = if m.advancing() {
            Action::Forward
        } else if !m.circle_done() {
            Action::TurnLeft
        } else {
            match m.turns_to_best() {
                d if d > 0 => Action::TurnLeft,
                d if d < 0 => Action::TurnRight,
                _ => Action::Forward,
            }
        };
        one_hot(action, out);
        Ok(())
    }
}

/// `out` = certainty of `action` (the hand-written policies' output).
fn one_hot(action: Action, out: &mut PolicyOutput) {
    out.logits = [0.0; Action::COUNT];
    out.logits[action.index()] = 1.0;
    out.value = 0.0;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::{match_features, DescriptorCode, MatchPair};

    /// Below the gate the hand-written policies search; from it on they servo. With the
    /// matches shifted left (du < 0) the servo turns right, while a fresh search turns
    /// left, so the action tells which branch ran. The gate follows the matcher.
    #[test]
    fn the_servo_gate_decides_between_servoing_and_searching() {
        use crate::policy::{Policy, PolicyInput, PolicyOutput};
        let gate = default_servo_min_matches(MatchRule::default());
        assert_eq!(gate, COSINE_SERVO_MIN_MATCHES);
        assert_eq!(
            default_servo_min_matches(MatchRule::Ratio { ratio: 0.8 }),
            RATIO_SERVO_MIN_MATCHES
        );
        let matches = |n: usize| {
            let mut m = MatchSet::default();
            for i in 0..n {
                let _ = m.pairs.push(MatchPair {
                    obs: i as u16,
                    goal: i as u16,
                });
                m.rows[i][2] = -0.2;
                m.mask[i] = 1.0;
            }
            m
        };
        let act = |p: &mut dyn Policy, m: &MatchSet| {
            let input = PolicyInput {
                matches: m,
                g_obs: &[1.0, 0.0],
                g_goal: &[1.0, 0.0],
                w_global: 0.5,
                memory: Default::default(),
                template: Default::default(),
            };
            let mut out = PolicyOutput::default();
            p.reset();
            p.step(&input, &mut out).unwrap();
            out.greedy_action()
        };
        let mut policies: [Box<dyn Policy>; 3] = [
            Box::new(ScanMemoryPolicy::with_min_matches(gate)),
            Box::new(ScanServoPolicy::with_min_matches(ScanSignal::Global, gate)),
            Box::new(ServoPolicy::with_min_matches(gate)),
        ];
        for p in policies.iter_mut() {
            let name = p.name().to_string();
            assert_eq!(
                act(p.as_mut(), &matches(gate)),
                Action::TurnRight,
                "{name} at the gate"
            );
            let below = act(p.as_mut(), &matches(gate - 1));
            assert_ne!(below, Action::TurnRight, "{name} below the gate");
        }
    }

    /// The template signal: the scan picks the best template score (not the global
    /// similarity), and an advance re-aims at an off-centre window at most
    /// `MAX_STEERS` times before driving on.
    #[test]
    fn scan_template_follows_the_template_and_steers_a_bounded_number_of_times() {
        use crate::policy::{Policy, PolicyInput, PolicyOutput};
        use crate::template::TemplateMatch;
        let mut p = ScanServoPolicy::new(ScanSignal::Template);
        assert_eq!(p.name(), ScanServoPolicy::TEMPLATE_NAME);
        assert!(p.uses_template());
        assert!(!ScanServoPolicy::new(ScanSignal::Global).uses_template());
        let m = MatchSet::default();
        let mut out = PolicyOutput::default();
        let mut act = |p: &mut ScanServoPolicy, g_obs: [f32; 2], score: f32, offset: f32| {
            let input = PolicyInput {
                matches: &m,
                g_obs: &g_obs,
                g_goal: &[1.0, 0.0],
                w_global: 1.0,
                memory: Default::default(),
                template: TemplateMatch {
                    score,
                    scale: 0.5,
                    offset,
                },
            };
            p.step(&input, &mut out).unwrap();
            out.greedy_action()
        };
        let turns = ScanServoPolicy::SCAN_TURNS;
        for step in 0..=turns {
            // Global similarity peaks at step 3, the template at step 9: the template wins.
            let g = if step == 3 { [1.0, 0.0] } else { [0.0, 1.0] };
            let score = if step == 9 { 0.8 } else { 0.1 };
            let a = act(&mut p, g, score, 0.0);
            assert_eq!(a, Action::TurnLeft, "step {step}");
        }
        // The scan's last step already turned once; 8 more reach heading 9.
        for _ in 0..8 {
            assert_eq!(act(&mut p, [0.0, 1.0], 0.5, 0.0), Action::TurnLeft);
        }
        // Advancing: the window is far right, so turn right, but only MAX_STEERS times.
        for _ in 0..ScanServoPolicy::MAX_STEERS {
            assert_eq!(act(&mut p, [0.0, 1.0], 0.5, 0.6), Action::TurnRight);
        }
        for _ in 0..ScanServoPolicy::ADVANCE {
            assert_eq!(act(&mut p, [0.0, 1.0], 0.5, 0.6), Action::Forward);
        }
    }

    /// `builtin:scan-memory` is a function of the memory: a circle of left turns, the
    /// shorter way back to the best window (its bearing included), an advance of
    /// `ADVANCE` steps, then the next circle.
    #[test]
    fn scan_memory_scans_a_circle_faces_the_best_window_and_advances() {
        use crate::policy::{Policy, PolicyInput, PolicyOutput};
        use crate::scan_memory::ScanMemory;
        use crate::template::TemplateMatch;
        let mut p = ScanMemoryPolicy::default();
        assert!(p.uses_template());
        let m = MatchSet::default();
        let mut memory = ScanMemory::default();
        let mut out = PolicyOutput::default();
        let mut act = |p: &mut ScanMemoryPolicy, memory: &mut ScanMemory, score: f32| {
            let template = TemplateMatch {
                score,
                scale: 0.5,
                offset: 0.0,
            };
            memory.observe(&template, f32::INFINITY);
            let input = PolicyInput {
                matches: &m,
                g_obs: &[0.0, 1.0],
                g_goal: &[1.0, 0.0],
                w_global: 1.0,
                template,
                memory: *memory,
            };
            p.step(&input, &mut out).unwrap();
            let a = out.greedy_action();
            memory.commit(a);
            a
        };
        let circle = ScanMemory::CIRCLE_TURNS;
        for turn in 0..circle {
            // The best view is 4 turns before the circle closes: 4 right turns back.
            let score = if turn == circle - 4 { 0.9 } else { 0.2 };
            assert_eq!(
                act(&mut p, &mut memory, score),
                Action::TurnLeft,
                "turn {turn}"
            );
        }
        for _ in 0..4 {
            assert_eq!(act(&mut p, &mut memory, 0.2), Action::TurnRight);
        }
        for _ in 0..ScanMemory::ADVANCE {
            assert_eq!(act(&mut p, &mut memory, 0.2), Action::Forward);
        }
        assert_eq!(
            act(&mut p, &mut memory, 0.2),
            Action::TurnLeft,
            "the next circle"
        );
        // Stateless: a fresh policy given the same memory decides the same.
        let mut fresh = ScanMemoryPolicy::default();
        assert_eq!(act(&mut fresh, &mut memory, 0.2), Action::TurnLeft);
    }

    /// Without matches: 31 left turns noting the similarity, back to the most similar
    /// heading, 4 steps forward, then the next scan.
    #[test]
    fn scan_servo_turns_to_the_most_similar_heading_and_advances() {
        use crate::policy::{Policy, PolicyInput, PolicyOutput};
        let mut p = ScanServoPolicy::default();
        let m = MatchSet::default();
        let goal = [1.0f32, 0.0];
        let mut out = PolicyOutput::default();
        let mut actions = Vec::new();
        for step in 0..(ScanServoPolicy::SCAN_TURNS + 7 + ScanServoPolicy::ADVANCE) {
            // Most similar 7 turns into the scan.
            let obs = if step == 7 { [1.0f32, 0.1] } else { [0.0, 1.0] };
            let input = PolicyInput {
                matches: &m,
                g_obs: &obs,
                g_goal: &goal,
                w_global: 1.0,
                memory: Default::default(),
                template: Default::default(),
            };
            p.step(&input, &mut out).unwrap();
            actions.push(out.greedy_action());
        }
        let turns = ScanServoPolicy::SCAN_TURNS as usize;
        assert!(actions[..turns].iter().all(|&a| a == Action::TurnLeft));
        // Step `turns` ends the scan: 7 turns back to the best heading, then forward.
        assert!(actions[turns..turns + 7]
            .iter()
            .all(|&a| a == Action::TurnLeft));
        assert!(actions[turns + 7..].iter().all(|&a| a == Action::Forward));
        assert_eq!(actions.len(), turns + 7 + 4);
        // Then a new scan begins.
        let input = PolicyInput {
            matches: &m,
            g_obs: &[0.0, 1.0],
            g_goal: &goal,
            w_global: 1.0,
            memory: Default::default(),
            template: Default::default(),
        };
        p.step(&input, &mut out).unwrap();
        assert_eq!(out.greedy_action(), Action::TurnLeft);
    }

    /// A deterministic textured image: overlapping rectangles of pseudo-random grey levels.
    pub(crate) fn textured(w: u32, h: u32, shift_x: i32) -> Frame {
        let mut f = Frame::new(w, h);
        let mut seed = 12345u32;
        let mut rnd = || {
            seed = seed.wrapping_mul(1664525).wrapping_add(1013904223);
            seed >> 8
        };
        let mut rects = Vec::new();
        for _ in 0..60 {
            let (x, y) = ((rnd() % (w + 40)) as i32 - 20, (rnd() % h) as i32);
            let (rw, rh) = ((rnd() % 30 + 5) as i32, (rnd() % 30 + 5) as i32);
            rects.push((x, y, rw, rh, (rnd() % 256) as u8));
        }
        for y in 0..h as i32 {
            for x in 0..w as i32 {
                let sx = x - shift_x;
                let mut v = 128u8;
                for &(rx, ry, rw, rh, c) in &rects {
                    if sx >= rx && sx < rx + rw && y >= ry && y < ry + rh {
                        v = c;
                    }
                }
                let i = ((y as u32 * w + x as u32) * 3) as usize;
                f.rgb[i..i + 3].copy_from_slice(&[v, v, v]);
            }
        }
        f
    }

    #[test]
    fn patch_extractor_matches_a_shifted_image_at_the_true_shift() {
        let (w, h) = (160, 120);
        let mut ex = PatchExtractor::new(w, h);
        let a = textured(w, h, 0);
        let b = textured(w, h, 6);
        let mut fa = Features::boxed(w, h, 64);
        let mut fb = Features::boxed(w, h, 64);
        ex.extract(&a, &mut fa).unwrap();
        ex.extract(&b, &mut fb).unwrap();
        assert!(
            fa.keypoints.len() >= 40,
            "only {} keypoints",
            fa.keypoints.len()
        );
        let mut m = MatchSet::default();
        match_features(
            &fa,
            &fb,
            &DescriptorCode::default_for(64),
            crate::features::MatchRule::Ratio { ratio: 0.8 },
            crate::features::MAX_KEYPOINTS,
            &mut m,
        );
        assert!(m.n_match() >= 15, "only {} matches", m.n_match());
        let good = m
            .pairs
            .iter()
            .filter(|p| {
                let (ka, kb) = (
                    &fa.keypoints[p.obs as usize],
                    &fb.keypoints[p.goal as usize],
                );
                (kb.x - ka.x - 6.0).abs() <= 1.0 && (kb.y - ka.y).abs() <= 1.0
            })
            .count();
        assert!(
            good * 10 >= m.n_match() * 8,
            "{good} of {} at the true shift",
            m.n_match()
        );
        // Global descriptor of an image and a small shift of it are close; of a different
        // image far.
        let d_same = crate::features::cosine_distance(&fa.global, &fb.global);
        let mut flat = Frame::new(w, h);
        for (i, v) in flat.rgb.iter_mut().enumerate() {
            *v = ((i / 3) % w as usize * 255 / w as usize) as u8;
        }
        let mut ff = Features::boxed(w, h, 64);
        ex.extract(&flat, &mut ff).unwrap();
        let d_other = crate::features::cosine_distance(&fa.global, &ff.global);
        assert!(d_same < d_other, "same {d_same} other {d_other}");
    }

    #[test]
    fn wrong_frame_size_is_an_error_not_a_panic() {
        let mut ex = PatchExtractor::new(160, 120);
        let mut f = Features::boxed(160, 120, 64);
        let e = ex.extract(&Frame::new(64, 64), &mut f).unwrap_err();
        assert!(matches!(e, PerceptionError::InputSize { got_w: 64, .. }));
    }
}
