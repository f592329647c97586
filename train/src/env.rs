//! Training environments: simulated robots in the training scenes, observed through the
//! runtime's own perception (the extractor the robot runs, `runtime::features` matching and
//! fusion weight), with the paper's self-supervised reward or Habitat's dense one.
//!
//! A [`Worker`] owns an extractor and several environments and runs on its own thread; the
//! trainer steps all workers in lock step (one action per environment per step).

use std::sync::Arc;

use runtime::features::{
    fusion_weight, match_features, self_supervised_reward, DescriptorCode, Features, MatchRule,
    MatchSet, RewardConfig, MATCH_FEATURE_DIM, MAX_KEYPOINTS,
};
use runtime::hal::Camera;
use runtime::msg::{Action, Frame};
use runtime::perception::Extractor;
use runtime::placeholder::{ScanMemoryPolicy, ScanServoPolicy, ScanSignal};
use runtime::policy::{Policy, PolicyInput, PolicyOutput};
use runtime::scan_memory::ScanMemory;
use runtime::template::{GoalTemplate, TemplateMatch};

use sim_backend::episode::sample_episode_within;
use sim_backend::rng::{mix_seed, Rng};
use sim_backend::{Scene, SimBackend, SimConfig};

/// Which reward the environment pays.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RewardKind {
    /// `w_match * delta n_match + 1[success] * r_success` (the paper; no distance used).
    SelfSupervised,
    /// Habitat's `-0.01 + (d_prev - d_now) + 2.5 * 1[success]` (geodesic distance).
    Dense,
}

/// Whose actions label the imitation loss ([`Obs::expert`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Teacher {
    /// The simulator's geodesic oracle: privileged (it knows the map and the goal pose).
    #[default]
    Oracle,
    /// `builtin:scan-template`, run on the observation the network gets, so its choices
    /// are a function of what the robot has seen. Its plan (scan, turn back, advance)
    /// carries on when the network overrules a step: restarting it instead labels almost
    /// every overruled state "begin a scan" (turn left), and a network trained on that
    /// spins on the spot (training success 0.50 -> 0.01 as the teacher's share fell).
    ScanTemplate,
    /// `builtin:scan-memory`: the same scan as a function of the view and the loop's scan
    /// memory ([`runtime::scan_memory`]) alone, so no plan goes stale when overruled, and a
    /// network given the memory row (`memory_input`) sees everything its choice depends on.
    ScanMemory,
}

impl Teacher {
    /// The hand-written policy this teacher runs, if it is one.
    /// `min_matches` is its servo gate (`control.servo_min_matches`).
    fn policy(self, min_matches: usize) -> Option<Box<dyn Policy + Send>> {
        match self {
            Teacher::Oracle => None,
            Teacher::ScanTemplate => Some(Box::new(ScanServoPolicy::with_min_matches(
                ScanSignal::Template,
                min_matches,
            ))),
            Teacher::ScanMemory => Some(Box::new(ScanMemoryPolicy::with_min_matches(min_matches))),
        }
    }
}

#[derive(Clone, Copy, Debug, serde::Serialize, serde::Deserialize)]
pub struct EnvConfig {
    pub reward: RewardKind,
    pub reward_cfg: RewardConfig,
    pub max_steps: u32,
    /// The matcher (the runtime's `control.match_rule`). Absent in older run configs,
    /// which all used the ratio test at 0.8.
    #[serde(default = "ratio_0_8")]
    pub match_rule: MatchRule,
    /// Keypoints per image, K: the match rows and n_max of the fusion weight (absent in
    /// older run configs: 48).
    #[serde(default = "paper_keypoints")]
    pub keypoints: usize,
    /// Learner sanity check, not deployable: the first match row is replaced by the true
    /// goal pose relative to the robot (see [`privileged_goal_row`]) and the other rows are
    /// masked out. Shows whether the trainer learns to navigate when the input carries
    /// the goal's position (a recipe's `privileged_goal`).
    #[serde(default)]
    pub privileged_goal: bool,
    /// Append the goal template search's row ([`runtime::template`]) to `Obs::globals`
    /// (for a network with [`runtime::policy_arch::PolicyArch::template_input`]).
    #[serde(default)]
    pub template_input: bool,
    /// Append the scan memory's row ([`runtime::scan_memory::ScanMemory::row`]) after the
    /// template row (for [`runtime::policy_arch::PolicyArch::memory_input`]).
    #[serde(default)]
    pub memory_input: bool,
    /// Who labels [`Obs::expert`].
    #[serde(default)]
    pub teacher: Teacher,
    /// A scan teacher's servo gate: it servos on the matches from this many on (the
    /// runtime's `control.servo_min_matches`). Absent in older run configs, which all used 3.
    #[serde(default = "ratio_servo_gate")]
    pub teacher_min_matches: usize,
    /// The scan memory's free-space rules ([`runtime::scan_memory::OpenGate`]; default off,
    /// as in older runs).
    #[serde(default)]
    pub scan_gate: runtime::scan_memory::OpenGate,
    /// Geodesic start distance of training episodes, metres (a curriculum stage may start
    /// nearer than the task's 1.5-5.0 m; absent in older run configs: the task's range).
    #[serde(default = "task_start_range")]
    pub start_range_m: [f64; 2],
}

fn task_start_range() -> [f64; 2] {
    [
        sim_backend::episode::START_MIN_M,
        sim_backend::episode::START_MAX_M,
    ]
}

fn ratio_0_8() -> MatchRule {
    MatchRule::Ratio { ratio: 0.8 }
}

fn ratio_servo_gate() -> usize {
    runtime::placeholder::RATIO_SERVO_MIN_MATCHES
}

fn paper_keypoints() -> usize {
    runtime::features::PAPER_KEYPOINTS
}

/// The privileged row: goal position in the robot frame (x ahead, y left) / 5 m, sin and
/// cos of the goal heading minus the robot's, Euclidean and geodesic distance / 5 m.
pub fn privileged_goal_row(sim: &SimBackend) -> [f32; MATCH_FEATURE_DIM] {
    let p = sim.pose();
    let Some(ep) = sim.episode() else {
        return [0.0; MATCH_FEATURE_DIM];
    };
    let (dx, dy) = (ep.goal.x - p.x, ep.goal.y - p.y);
    let (c, s) = (p.yaw.cos(), p.yaw.sin());
    let (ahead, left) = (c * dx + s * dy, -s * dx + c * dy);
    let dyaw = ep.goal.yaw - p.yaw;
    let geo = sim.geodesic_to_goal();
    let geo = if geo.is_finite() { geo.min(20.0) } else { 20.0 };
    [
        (ahead / 5.0) as f32,
        (left / 5.0) as f32,
        dyaw.sin() as f32,
        dyaw.cos() as f32,
        (dx.hypot(dy) / 5.0) as f32,
        (geo / 5.0) as f32,
        0.0,
        0.0,
    ]
}

/// One environment's observation after a step (or after a reset).
#[derive(Clone)]
pub struct Obs {
    pub rows: [[f32; MATCH_FEATURE_DIM]; MAX_KEYPOINTS],
    pub mask: [f32; MAX_KEYPOINTS],
    /// `[g_obs, g_goal]`.
    pub globals: Vec<f32>,
    pub w_global: f32,
    pub n_match: usize,
    /// Reward of the action that led here (0 after a reset without an action).
    pub reward: f32,
    /// The action ended the episode; this observation is the first of a new one.
    pub done: bool,
    /// The teacher's action for this observation ([`EnvConfig::teacher`]; the imitation label).
    pub expert: Action,
    /// Set when `done`: the finished episode's statistics.
    pub finished: Option<Finished>,
}

#[derive(Clone, Copy, Debug)]
pub struct Finished {
    pub success: bool,
    pub spl: f64,
    pub steps: u32,
    pub ret: f32,
}

struct Slot {
    sim: SimBackend,
    goal: Box<Features>,
    template: GoalTemplate,
    /// The hand-written teacher ([`EnvConfig::teacher`]).
    teacher: Option<Box<dyn Policy + Send>>,
    /// The turns sent since the last forward step, as the runtime's loop keeps them.
    memory: ScanMemory,
    n_prev: usize,
    d_prev: f64,
    ret: f32,
}

/// Several environments sharing one extractor.
pub struct Worker<E: Extractor> {
    extractor: E,
    scenes: Vec<Arc<Scene>>,
    cfg: EnvConfig,
    sim_cfg: SimConfig,
    rng: Rng,
    next_id: u64,
    slots: Vec<Slot>,
    frame: Frame,
    obs_feats: Box<Features>,
    matches: MatchSet,
    code: DescriptorCode,
    /// Free distance ahead of each view, for `cfg.scan_gate`.
    open_space: runtime::open_space::OpenSpace,
}

impl<E: Extractor> Worker<E> {
    /// `n_envs` environments in `scenes`; episode choice and noise are seeded by `seed`.
    pub fn new(
        extractor: E,
        scenes: Vec<Arc<Scene>>,
        n_envs: usize,
        cfg: EnvConfig,
        seed: u64,
    ) -> Self {
        let (w, h) = extractor.input_size();
        let sim_cfg = SimConfig {
            width: w,
            height: h,
            noise: true,
            seed,
            ..SimConfig::default()
        };
        let d = extractor.desc_dim();
        let mut wk = Worker {
            scenes,
            cfg,
            rng: Rng::new(mix_seed(seed, 0x7a11)),
            next_id: seed.wrapping_mul(1_000_003),
            slots: Vec::with_capacity(n_envs),
            frame: Frame::new(w, h),
            obs_feats: Features::boxed(w, h, d),
            matches: MatchSet::default(),
            code: DescriptorCode::default_for(d),
            sim_cfg,
            extractor,
            open_space: runtime::open_space::OpenSpace::embedded(),
        };
        for _ in 0..n_envs {
            let scene = wk.scenes[0].clone();
            wk.slots.push(Slot {
                sim: SimBackend::from_shared_scene(scene, wk.sim_cfg.clone()),
                goal: Features::boxed(w, h, d),
                template: GoalTemplate::new(w, h),
                teacher: cfg.teacher.policy(cfg.teacher_min_matches),
                memory: ScanMemory::new(cfg.scan_gate),
                n_prev: 0,
                d_prev: 0.0,
                ret: 0.0,
            });
        }
        wk
    }

    pub fn n_envs(&self) -> usize {
        self.slots.len()
    }

    /// Starts a new episode in slot `i` (random training scene and episode).
    fn reset_slot(&mut self, i: usize) -> Result<(), String> {
        let scene = self.scenes[self.rng.index(self.scenes.len())].clone();
        let ep = loop {
            self.next_id += 1;
            let [lo, hi] = self.cfg.start_range_m;
            if let Some(ep) = sample_episode_within(&scene, &mut self.rng, self.next_id, lo, hi) {
                break ep;
            }
        };
        let slot = &mut self.slots[i];
        if slot.sim.scene().seed != scene.seed {
            slot.sim = SimBackend::from_shared_scene(scene, self.sim_cfg.clone());
        }
        slot.sim.set_episode(&ep).map_err(|e| e.to_string())?;
        slot.sim
            .render_goal(&mut self.frame)
            .map_err(|e| e.to_string())?;
        self.extractor
            .extract(&self.frame, &mut slot.goal)
            .map_err(|e| e.to_string())?;
        slot.template.set_goal(&self.frame);
        if let Some(t) = slot.teacher.as_mut() {
            t.reset();
        }
        slot.memory.reset();
        slot.ret = 0.0;
        slot.d_prev = slot.sim.geodesic_to_goal();
        Ok(())
    }

    /// Observes slot `i` now into `out` (features, matches, fusion weight, expert action).
    fn observe(&mut self, i: usize, out: &mut Obs) -> Result<(), String> {
        let slot = &mut self.slots[i];
        let mut cam = slot.sim.camera();
        cam.capture(&mut self.frame).map_err(|e| e.to_string())?;
        self.extractor
            .extract(&self.frame, &mut self.obs_feats)
            .map_err(|e| e.to_string())?;
        match_features(
            &self.obs_feats,
            &slot.goal,
            &self.code,
            self.cfg.match_rule,
            self.cfg.keypoints,
            &mut self.matches,
        );
        let n = self.matches.n_match();
        let (go, gg) = (&self.obs_feats.global[..], &slot.goal.global[..]);
        out.rows = self.matches.rows;
        out.mask = self.matches.mask;
        if self.cfg.privileged_goal {
            out.rows = [[0.0; MATCH_FEATURE_DIM]; MAX_KEYPOINTS];
            out.mask = [0.0; MAX_KEYPOINTS];
            out.rows[0] = privileged_goal_row(&slot.sim);
            out.mask[0] = 1.0;
        }
        out.globals.clear();
        out.globals.extend_from_slice(go);
        out.globals.extend_from_slice(gg);
        let template = if self.cfg.template_input || slot.teacher.is_some() {
            slot.template.search(&self.frame)
        } else {
            TemplateMatch::default()
        };
        let ahead_m =
            if self.cfg.scan_gate.is_on() && (self.cfg.template_input || slot.teacher.is_some()) {
                self.open_space.estimate(&self.frame)
            } else {
                f32::INFINITY
            };
        slot.memory.observe(&template, ahead_m);
        if self.cfg.template_input {
            out.globals.extend_from_slice(&template.row());
        }
        if self.cfg.memory_input {
            out.globals.extend_from_slice(&slot.memory.row());
        }
        out.w_global = fusion_weight(go, gg, n, self.cfg.keypoints);
        out.n_match = n;
        out.expert = match slot.teacher.as_mut() {
            None => slot.sim.oracle_action().unwrap_or(Action::Forward),
            Some(teacher) => {
                let input = PolicyInput {
                    matches: &self.matches,
                    g_obs: go,
                    g_goal: gg,
                    w_global: out.w_global,
                    memory: slot.memory,
                    template,
                };
                let mut po = PolicyOutput::default();
                teacher.step(&input, &mut po).map_err(|e| e.to_string())?;
                po.greedy_action()
            }
        };
        Ok(())
    }

    /// First observations of fresh episodes in every slot.
    pub fn reset_all(&mut self, out: &mut [Obs]) -> Result<(), String> {
        for (i, o) in out.iter_mut().enumerate().take(self.slots.len()) {
            self.reset_slot(i)?;
            self.observe(i, o)?;
            self.slots[i].n_prev = o.n_match;
            o.reward = 0.0;
            o.done = false;
            o.finished = None;
        }
        Ok(())
    }

    /// Applies one action per slot, pays the reward, resets finished episodes, observes.
    pub fn step(&mut self, actions: &[Action], out: &mut [Obs]) -> Result<(), String> {
        for (i, &a) in actions.iter().enumerate() {
            let slot = &mut self.slots[i];
            slot.sim.step(a);
            slot.memory.commit(a);
            let success = slot.sim.is_success();
            let timeout = slot.sim.steps() >= self.cfg.max_steps;
            if success || timeout {
                // The episode ended with this action: the reward needs no new observation
                // except for the match term, taken from the final view.
                self.observe(i, &mut out[i])?;
                let slot = &self.slots[i];
                let d_now = slot.sim.geodesic_to_goal();
                let r = self.reward(slot.n_prev, out[i].n_match, slot.d_prev, d_now, success);
                let slot = &mut self.slots[i];
                slot.ret += r;
                let outcome = slot.sim.outcome().map_err(|e| e.to_string())?;
                let fin = Finished {
                    success,
                    spl: outcome.spl(),
                    steps: slot.sim.steps(),
                    ret: slot.ret,
                };
                self.reset_slot(i)?;
                self.observe(i, &mut out[i])?;
                self.slots[i].n_prev = out[i].n_match;
                out[i].reward = r;
                out[i].done = true;
                out[i].finished = Some(fin);
            } else {
                self.observe(i, &mut out[i])?;
                let slot = &self.slots[i];
                let d_now = slot.sim.geodesic_to_goal();
                let r = self.reward(slot.n_prev, out[i].n_match, slot.d_prev, d_now, false);
                let slot = &mut self.slots[i];
                slot.ret += r;
                slot.n_prev = out[i].n_match;
                slot.d_prev = d_now;
                out[i].reward = r;
                out[i].done = false;
                out[i].finished = None;
            }
        }
        Ok(())
    }

    fn reward(&self, n_prev: usize, n_now: usize, d_prev: f64, d_now: f64, success: bool) -> f32 {
        match self.cfg.reward {
            RewardKind::SelfSupervised => {
                self_supervised_reward(&self.cfg.reward_cfg, n_prev, n_now, success)
            }
            RewardKind::Dense => {
                let progress = if d_prev.is_finite() && d_now.is_finite() {
                    (d_prev - d_now) as f32
                } else {
                    0.0
                };
                -0.01 + progress + if success { 2.5 } else { 0.0 }
            }
        }
    }
}

impl Obs {
    pub fn new(global_dim: usize) -> Self {
        Obs {
            rows: [[0.0; MATCH_FEATURE_DIM]; MAX_KEYPOINTS],
            mask: [0.0; MAX_KEYPOINTS],
            globals: Vec::with_capacity(
                2 * global_dim + runtime::template::TEMPLATE_ROW + runtime::scan_memory::MEMORY_ROW,
            ),
            w_global: 1.0,
            n_match: 0,
            reward: 0.0,
            done: false,
            expert: Action::Forward,
            finished: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sim_backend::motion::Pose;

    /// At the goal pose the row says "here, aligned"; with the robot facing the goal from
    /// 2 m behind it, "0.4 ahead (2 m / 5), nothing to the side, same heading".
    #[test]
    fn privileged_row_is_the_goal_in_the_robot_frame() {
        let scene = Arc::new(Scene::generate(sim_backend::TRAIN_SCENE_SEEDS[0]));
        let sim = SimBackend::from_shared_scene(scene.clone(), SimConfig::default());
        let mut rng = Rng::new(5);
        // The first episode whose goal has free floor 2 m behind it.
        let (ep, behind) = (1..200)
            .find_map(|id| {
                let ep = sim_backend::episode::sample_episode(&scene, &mut rng, id)?;
                let g = ep.goal;
                let behind = Pose::new(g.x - 2.0 * g.yaw.cos(), g.y - 2.0 * g.yaw.sin(), g.yaw);
                sim.set_episode(&ep).ok()?;
                sim.set_pose(behind).ok()?;
                Some((ep, behind))
            })
            .expect("no goal with free floor behind it in 200 episodes");
        sim.set_pose(behind).unwrap();
        let r = privileged_goal_row(&sim);
        assert!((r[0] - 0.4).abs() < 1e-5 && r[1].abs() < 1e-5, "{r:?}");
        assert!(
            (r[3] - 1.0).abs() < 1e-5 && (r[4] - 0.4).abs() < 1e-5,
            "{r:?}"
        );
        sim.set_pose(ep.goal).unwrap();
        let r = privileged_goal_row(&sim);
        for (got, want) in r.iter().zip([0.0, 0.0, 0.0, 1.0, 0.0, 0.0]) {
            assert!((got - want).abs() < 1e-5, "{r:?}");
        }
    }

    use runtime::placeholder::default_servo_min_matches;

    /// A training env with the template row, labelled by `teacher`.
    fn teacher_env(max_steps: u32, teacher: Teacher, memory_input: bool) -> EnvConfig {
        EnvConfig {
            reward: RewardKind::SelfSupervised,
            reward_cfg: RewardConfig {
                w_match: 0.1,
                r_success: 10.0,
            },
            max_steps,
            match_rule: MatchRule::default(),
            keypoints: runtime::features::DEFAULT_KEYPOINTS,
            privileged_goal: false,
            template_input: true,
            memory_input,
            teacher,
            teacher_min_matches: default_servo_min_matches(MatchRule::default()),
            scan_gate: Default::default(),
            start_range_m: task_start_range(),
        }
    }

    /// With `teacher = scan-template` the labels are `builtin:scan-template`'s choices on the
    /// network's own observation: a mirror stepped on the same inputs, reset when an episode
    /// ends, agrees with every label, also after the executed action overruled it. The
    /// labels are not the oracle's.
    #[test]
    fn scan_template_teacher_labels_what_the_scan_would_do() {
        use runtime::placeholder::PatchExtractor;
        let scene = Arc::new(Scene::generate(sim_backend::TRAIN_SCENE_SEEDS[0]));
        let ex = PatchExtractor::new(160, 120);
        let gdim = ex.global_dim();
        // The placeholder extractor matches only a handful of keypoints: with the cosine
        // rule's gate the teacher would never servo, so this uses the ratio-scale gate.
        let gate = runtime::placeholder::RATIO_SERVO_MIN_MATCHES;
        let cfg = EnvConfig {
            teacher_min_matches: gate,
            ..teacher_env(40, Teacher::ScanTemplate, false)
        };
        let mut wk = Worker::new(ex, vec![scene], 1, cfg, 9);
        let mut obs = vec![Obs::new(gdim)];
        wk.reset_all(&mut obs).unwrap();
        let mut mirror = ScanServoPolicy::with_min_matches(ScanSignal::Template, gate);
        let (mut overruled, mut differs_from_oracle, mut kinds) = (0, 0, [0; 3]);
        for step in 0..120 {
            let o = &obs[0];
            let g = &o.globals;
            let t = &g[2 * gdim..];
            let input = PolicyInput {
                matches: &wk.matches,
                g_obs: &g[..gdim],
                g_goal: &g[gdim..2 * gdim],
                w_global: o.w_global,
                memory: Default::default(),
                template: TemplateMatch {
                    score: t[0],
                    scale: t[1],
                    offset: t[2],
                },
            };
            let mut po = PolicyOutput::default();
            mirror.step(&input, &mut po).unwrap();
            assert_eq!(po.greedy_action(), o.expert, "step {step}");
            kinds[o.expert.index()] += 1;
            let oracle = wk.slots[0].sim.oracle_action().unwrap_or(Action::Forward);
            differs_from_oracle += (oracle != o.expert) as u32;
            // Mostly follow the teacher; overrule it every 9th step.
            let a = if step % 9 == 8 {
                overruled += 1;
                Action::ALL[(o.expert.index() + 1) % 3]
            } else {
                o.expert
            };
            wk.step(&[a], &mut obs).unwrap();
            if obs[0].done {
                mirror.reset();
            }
        }
        assert!(overruled > 10);
        assert!(differs_from_oracle > 10, "{differs_from_oracle}");
        assert!(kinds.iter().all(|k| *k > 0), "{kinds:?}");
    }

    /// With `memory_input` the template row is followed by the scan memory, which is the
    /// loop's own (views observed, executed actions committed, reset at episode start),
    /// and `teacher = scan-memory` labels are `builtin:scan-memory` on exactly that input.
    #[test]
    fn scan_memory_row_is_the_loops_memory_and_labels_follow_it() {
        use runtime::placeholder::PatchExtractor;
        use runtime::scan_memory::MEMORY_ROW;
        use runtime::template::TEMPLATE_ROW;
        let scene = Arc::new(Scene::generate(sim_backend::TRAIN_SCENE_SEEDS[0]));
        let ex = PatchExtractor::new(160, 120);
        let gdim = ex.global_dim();
        let cfg = teacher_env(90, Teacher::ScanMemory, true);
        let mut wk = Worker::new(ex, vec![scene], 1, cfg, 5);
        let mut obs = vec![Obs::new(gdim)];
        wk.reset_all(&mut obs).unwrap();
        let mut memory = ScanMemory::default();
        let gate = default_servo_min_matches(MatchRule::default());
        let mut mirror = ScanMemoryPolicy::with_min_matches(gate);
        let (mut kinds, mut circles) = ([0; 3], 0);
        for step in 0..200 {
            let o = &obs[0];
            let g = &o.globals;
            assert_eq!(g.len(), 2 * gdim + TEMPLATE_ROW + MEMORY_ROW);
            let t = &g[2 * gdim..];
            let template = TemplateMatch {
                score: t[0],
                scale: t[1],
                offset: t[2],
            };
            memory.observe(&template, f32::INFINITY);
            assert_eq!(&t[TEMPLATE_ROW..], &memory.row()[..], "step {step}");
            circles += memory.circle_done() as u32;
            let input = PolicyInput {
                matches: &wk.matches,
                g_obs: &g[..gdim],
                g_goal: &g[gdim..2 * gdim],
                w_global: o.w_global,
                template,
                memory,
            };
            let mut po = PolicyOutput::default();
            mirror.step(&input, &mut po).unwrap();
            assert_eq!(po.greedy_action(), o.expert, "step {step}");
            kinds[o.expert.index()] += 1;
            // Overrule the teacher every 7th step; the memory records what was done.
            let a = if step % 7 == 6 {
                Action::ALL[(o.expert.index() + 1) % 3]
            } else {
                o.expert
            };
            wk.step(&[a], &mut obs).unwrap();
            memory.commit(a);
            if obs[0].done {
                memory.reset();
            }
        }
        assert!(circles > 0, "no scan was completed");
        assert!(kinds[0] > 0 && kinds[1] > 0, "{kinds:?}");
    }
}
