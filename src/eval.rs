//! Evaluation on fixed held-out episodes through the same code `kprl-run --backend sim`
//! uses: the config's extractor and policy (built by [`crate::wiring`]) in the runtime's
//! [`ControlLoop`], driving the simulator. Only the clock differs: a simulated clock, so
//! results do not depend on how loaded the machine is.

use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::{Context as _, Result};
use runtime::clock::SimClock;
use runtime::config::Config;
use runtime::control::{ArrivalCheck, ControlLoop, LoopConfig, SelfArrival, StepRecord};
use runtime::features::RewardConfig;
use runtime::msg::Frame;
use sim_backend::{Episode, Scene, SimBackend, SimConfig};

use crate::pbvs_harness::{self, PbvsSpec};
use crate::wiring;

/// How an episode decides it is over.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Arrival {
    /// The simulator's success oracle (the paper's protocol).
    Oracle,
    /// The robot's own rule (`control.arrival`).
    SelfStop(SelfArrival),
    /// PBVS rows' own rule: stop when the pose estimate lies in the policy's stop region
    /// (`pbvs::PbvsConfig::stop_radius_m`, `stop_yaw_deg`; the defaults). `kprl-eval` uses
    /// it for the self-stop rows of `builtin:pbvs...` policies.
    PoseEstimate,
}

impl Arrival {
    /// `oracle` or `self-stop (<rule>)`, for tables and logs.
    pub fn describe(&self) -> String {
        match self {
            Arrival::Oracle => "oracle".to_string(),
            Arrival::SelfStop(rule) => format!("self-stop ({})", rule.describe()),
            Arrival::PoseEstimate => format!(
                "self-stop (PBVS estimate within {} m and {} deg, >= {} inliers)",
                pbvs::PbvsConfig::DEFAULT_STOP_RADIUS_M,
                pbvs::PbvsConfig::DEFAULT_STOP_YAW_DEG,
                pbvs::PbvsConfig::DEFAULT_STOP_MIN_INLIERS
            ),
        }
    }
}

/// One row of the table: an algorithm (extractor + policy) under one arrival rule.
#[derive(Clone, Debug, serde::Serialize)]
pub struct EvalSpec {
    pub algorithm: String,
    pub extractor: String,
    pub policy: String,
    pub arrival: Arrival,
}

#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct EpisodeEval {
    pub id: u64,
    pub scene: u64,
    pub success: bool,
    pub spl: f64,
    pub steps: u32,
    pub ret: f64,
    /// The smallest geodesic distance to the goal over the episode, m: with `success`
    /// false and this below 1, the robot got there but never faced the goal's way.
    pub closest_m: f64,
    /// Motions the simulated base reported as collided (turns included: a turn next to a
    /// wall can graze it).
    pub collisions: u32,
    /// The start lies in the half-plane the goal camera faces
    /// ([`Episode::starts_in_front_of_goal`]).
    pub start_in_front: bool,
    /// Share of the goal view visible, unoccluded, from the start pose
    /// ([`sim_backend::render::Pinhole::covisible`], rendered depth of both views).
    pub start_covisible: f64,
    /// The same share from the pose where the episode ended.
    pub end_covisible: f64,
    /// The episode ended by the arrival rule (not by the step limit).
    pub stopped: bool,
    /// How a PBVS policy tracked the goal (PBVS rows only).
    pub pbvs: Option<PbvsEpisode>,
}

/// How a PBVS row's policy tracked the goal over one episode.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct PbvsEpisode {
    pub measured_steps: u32,
    pub held_steps: u32,
    pub search_steps: u32,
    /// First step with a pose measurement (`None`: the goal was never located).
    pub first_lock_step: Option<u32>,
    /// Estimates dropped after `hold_steps` without a measurement.
    pub losses: u32,
    /// The last step had a measurement (else the estimate was dead-reckoned or absent).
    pub measured_at_end: bool,
}

/// Steps where the keypoint stop rule fired vs where the oracle said success.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct DetectorCounts {
    pub true_pos: u64,
    pub false_pos: u64,
    pub false_neg: u64,
    pub true_neg: u64,
}

impl DetectorCounts {
    pub fn precision(&self) -> f64 {
        let d = self.true_pos + self.false_pos;
        if d == 0 {
            0.0
        } else {
            self.true_pos as f64 / d as f64
        }
    }
    pub fn recall(&self) -> f64 {
        let d = self.true_pos + self.false_neg;
        if d == 0 {
            0.0
        } else {
            self.true_pos as f64 / d as f64
        }
    }
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct EvalResult {
    pub spec: EvalSpec,
    pub episodes: Vec<EpisodeEval>,
    pub success_rate: f64,
    pub spl: f64,
    pub average_return: f64,
    pub mean_steps: f64,
    /// Episodes that came within 1 m of the goal at some step (success needs that and the
    /// goal's heading within 20 degrees).
    pub reached_rate: f64,
    /// The self-arrival rule judged on every step of the oracle run.
    pub detector: Option<DetectorCounts>,
    /// That rule (`control.arrival`), described.
    pub detector_rule: String,
    pub extractor_name: String,
    pub policy_name: String,
    /// The matcher and keypoint count this row's loop ran with: `--config`'s, unless the
    /// policy file was trained with another observation, which it then runs with.
    pub matcher: String,
}

/// Oracle arrival that also scores the keypoint stop rule on every step.
struct Judge<'a> {
    sim: &'a SimBackend,
    pbvs: Option<&'a pbvs::PbvsHandle>,
    arrival: Arrival,
    detector: SelfArrival,
    counts: DetectorCounts,
    n_first: Option<usize>,
    n_last: usize,
    closest_m: f64,
}

impl ArrivalCheck for Judge<'_> {
    fn arrived(&mut self, r: &StepRecord) -> bool {
        self.n_first.get_or_insert(r.n_match);
        self.n_last = r.n_match;
        self.closest_m = self.closest_m.min(self.sim.geodesic_to_goal());
        let truth = self.sim.is_success();
        // A PBVS row's own stop rule is judged instead of `control.arrival`.
        let fired = match self.pbvs {
            Some(h) => h.status().in_stop_region,
            None => self.detector.fires(r),
        };
        match (fired, truth) {
            (true, true) => self.counts.true_pos += 1,
            (true, false) => self.counts.false_pos += 1,
            (false, true) => self.counts.false_neg += 1,
            (false, false) => self.counts.true_neg += 1,
        }
        match self.arrival {
            Arrival::Oracle => truth,
            Arrival::SelfStop(rule) => rule.fires(r),
            Arrival::PoseEstimate => self.pbvs.is_some_and(|h| h.status().in_stop_region),
        }
    }
}

pub(crate) fn scene_for(seed: u64) -> Scene {
    if seed == sim_backend::scene::DEFAULT_SCENE_SEED {
        Scene::default_scene()
    } else {
        Scene::generate(seed)
    }
}

/// One thread's episodes, detector counts, extractor and policy names.
/// A worker's episodes, detector counts, extractor and policy names, and the matcher its loop
/// ran with (after adopting the policy file's observation).
type Share = (Vec<EpisodeEval>, DetectorCounts, String, String, String);

/// Runs `episodes` (indices `start, start + stride, ...`) for `spec`.
fn run_share(
    spec: &EvalSpec,
    base_cfg: &Config,
    episodes: &[Episode],
    start: usize,
    stride: usize,
    reward: RewardConfig,
    detector: SelfArrival,
) -> Result<Share> {
    let mut cfg = base_cfg.clone();
    cfg.models.extractor = spec.extractor.clone();
    cfg.models.policy = spec.policy.clone();
    wiring::adopt_policy_observation(&mut cfg)?;
    let extractor = wiring::build_extractor(&cfg)?;
    let (w, h) = extractor.input_size();
    let pbvs_spec: Option<PbvsSpec> = pbvs_harness::parse_pbvs(&spec.policy)?;
    if spec.arrival == Arrival::PoseEstimate && pbvs_spec.is_none() {
        anyhow::bail!(
            "{}: the PBVS pose-estimate arrival needs a builtin:pbvs policy",
            spec.algorithm
        );
    }
    let sim_cfg = sim_config(w, h);
    let clock = SimClock::new();
    let mk = |seed: u64| {
        SimBackend::with_clock(scene_for(seed), sim_cfg.clone(), Arc::new(clock.clone()))
    };
    let mine: Vec<&Episode> = episodes.iter().skip(start).step_by(stride).collect();
    let Some(first) = mine.first() else {
        let name = extractor.name().to_string();
        return Ok((
            Vec::new(),
            DetectorCounts::default(),
            name,
            spec.policy.clone(),
            matcher_description(&cfg),
        ));
    };
    let mut sim = mk(first.scene_seed);
    let (policy, pbvs_handle, oracle): (Box<dyn runtime::policy::Policy>, _, _) = match &pbvs_spec {
        Some(ps) => {
            let (p, h, o) = pbvs_harness::build_pbvs(ps, &sim);
            (Box::new(p), Some(h), o)
        }
        None => (
            wiring::build_policy(&cfg, extractor.global_dim())?,
            None,
            None,
        ),
    };
    let names = (extractor.name().to_string(), policy.name().to_string());
    let mut lp = ControlLoop::new(
        sim.camera(),
        sim.base(),
        clock.clone(),
        extractor,
        policy,
        LoopConfig::from_config(&cfg),
        Arc::new(AtomicBool::new(false)),
    )
    .context("building the control loop")?;
    let mut goal = Frame::new(w, h);
    let mut scratch = Frame::new(w, h);
    let mut goal_depth = vec![0.0f32; w as usize * h as usize];
    let mut start_depth = goal_depth.clone();
    let mut noisy_depth = goal_depth.clone();
    let mut out = Vec::with_capacity(mine.len());
    let mut counts = DetectorCounts::default();
    for ep in mine {
        if ep.scene_seed != sim.scene().seed {
            sim = mk(ep.scene_seed);
            lp.camera = sim.camera();
            lp.base = sim.base();
        }
        sim.set_episode(ep)?;
        pbvs_harness::render_with_depth(&sim, ep.goal, &mut goal, &mut goal_depth)?;
        pbvs_harness::render_with_depth(&sim, ep.start, &mut scratch, &mut start_depth)?;
        let start_covisible = sim.renderer().pinhole().covisible(
            w as usize,
            h as usize,
            ep.goal,
            &goal_depth,
            ep.start,
            &start_depth,
        );
        if let (Some(handle), Some(ps)) = (&pbvs_handle, &pbvs_spec) {
            noisy_depth.copy_from_slice(&goal_depth);
            pbvs::perturb_depth(&mut noisy_depth, ps.depth_noise, ep.id);
            handle.set_goal_depth(&noisy_depth)?;
        }
        if let Some(o) = &oracle {
            o.set_episode(&sim, ep.goal, &goal_depth)?;
        }
        let mut judge = Judge {
            sim: &sim,
            pbvs: pbvs_handle.as_ref(),
            arrival: spec.arrival,
            detector,
            counts: DetectorCounts::default(),
            n_first: None,
            n_last: 0,
            closest_m: ep.geodesic_m,
        };
        // The episode's id, not this thread's count, picks its sampling stream (same actions
        // whatever --threads is).
        lp.set_next_episode_index(ep.id);
        let report = lp
            .run_episode(&goal, &mut judge)
            .with_context(|| format!("episode {} (scene {})", ep.id, ep.scene_seed))?;
        let outcome = sim.outcome()?;
        // The same share from where the episode ended: is the goal view still in sight?
        let end = sim.pose();
        pbvs_harness::render_with_depth(&sim, end, &mut scratch, &mut start_depth)?;
        let end_covisible = sim.renderer().pinhole().covisible(
            w as usize,
            h as usize,
            ep.goal,
            &goal_depth,
            end,
            &start_depth,
        );
        let c = judge.counts;
        let closest_m = judge.closest_m.min(outcome.final_geodesic);
        counts.true_pos += c.true_pos;
        counts.false_pos += c.false_pos;
        counts.false_neg += c.false_neg;
        counts.true_neg += c.true_neg;
        let dn = judge.n_last as f64 - judge.n_first.unwrap_or(0) as f64;
        out.push(EpisodeEval {
            id: ep.id,
            scene: ep.scene_seed,
            success: outcome.success,
            spl: outcome.spl(),
            steps: report.steps,
            ret: reward.w_match as f64 * dn
                + if outcome.success {
                    reward.r_success as f64
                } else {
                    0.0
                },
            closest_m,
            collisions: outcome.collisions,
            start_in_front: ep.starts_in_front_of_goal(),
            start_covisible,
            end_covisible,
            stopped: report.arrived,
            pbvs: pbvs_handle.as_ref().map(|h| {
                let t = h.status().track;
                PbvsEpisode {
                    measured_steps: t.measured_steps,
                    held_steps: t.held_steps,
                    search_steps: t.search_steps,
                    first_lock_step: t.first_lock_step,
                    losses: t.losses,
                    measured_at_end: t.last_mode == pbvs::Mode::Measured,
                }
            }),
        });
    }
    Ok((out, counts, names.0, names.1, matcher_description(&cfg)))
}

/// The simulator settings of an evaluation at `width x height`: actuation noise on, noise
/// seed 0 (each episode reseeds with its id). Research tools that claim to reproduce
/// `kprl-eval` (`research/examples/headroom`, `research/examples/episode_trace`) take theirs from here.
pub fn sim_config(width: u32, height: u32) -> SimConfig {
    SimConfig {
        width,
        height,
        noise: true,
        seed: 0,
        ..SimConfig::default()
    }
}

/// Evaluates `spec` on `episodes` with `threads` worker threads. A self-stop row runs
/// `cfg`'s rule as the row resolves it, after taking its policy file's observation.
pub fn evaluate(
    spec: &EvalSpec,
    cfg: &Config,
    episodes: &[Episode],
    threads: usize,
    reward: RewardConfig,
) -> Result<EvalResult> {
    let threads = threads.clamp(1, episodes.len().max(1));
    // The self-decided rule's unset thresholds follow the matcher the row runs with, which
    // may be its policy file's rather than `cfg`'s.
    let mut row_cfg = cfg.clone();
    row_cfg.models.extractor = spec.extractor.clone();
    row_cfg.models.policy = spec.policy.clone();
    wiring::adopt_policy_observation(&mut row_cfg)?;
    let detector = SelfArrival::from_config(&row_cfg);
    let spec = &EvalSpec {
        arrival: match spec.arrival {
            Arrival::SelfStop(_) => Arrival::SelfStop(detector),
            a => a,
        },
        ..spec.clone()
    };
    let shares: Vec<Result<Share>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|k| s.spawn(move || run_share(spec, cfg, episodes, k, threads, reward, detector)))
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("an evaluation thread panicked")))
            })
            .collect()
    });
    let mut eps = Vec::with_capacity(episodes.len());
    let mut counts = DetectorCounts::default();
    let mut names = (String::new(), String::new());
    let mut matcher = matcher_description(cfg);
    for s in shares {
        let (e, c, en, pn, m) = s?;
        matcher = m;
        eps.extend(e);
        counts.true_pos += c.true_pos;
        counts.false_pos += c.false_pos;
        counts.false_neg += c.false_neg;
        counts.true_neg += c.true_neg;
        names = (en, pn);
    }
    eps.sort_by_key(|e| e.id);
    let n = eps.len().max(1) as f64;
    Ok(EvalResult {
        success_rate: eps.iter().filter(|e| e.success).count() as f64 / n,
        spl: eps.iter().map(|e| e.spl).sum::<f64>() / n,
        average_return: eps.iter().map(|e| e.ret).sum::<f64>() / n,
        mean_steps: eps.iter().map(|e| e.steps as f64).sum::<f64>() / n,
        reached_rate: eps.iter().filter(|e| e.closest_m < 1.0).count() as f64 / n,
        detector: (spec.arrival == Arrival::Oracle).then_some(counts),
        detector_rule: if pbvs_harness::parse_pbvs(&spec.policy)?.is_some() {
            Arrival::PoseEstimate.describe()
        } else {
            detector.describe()
        },
        spec: spec.clone(),
        episodes: eps,
        extractor_name: names.0,
        policy_name: names.1,
        matcher,
    })
}

/// The paper's Table I columns as Markdown.
pub fn markdown_table(results: &[EvalResult]) -> String {
    let mut s = String::from(
        "| algorithm | extractor | policy | arrival | episodes | average return | success rate | SPL | mean steps | reached < 1 m |\n\
         |---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in results {
        let arrival = r.spec.arrival.describe();
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {:.4} | {:.4} | {:.4} | {:.1} | {:.4} |\n",
            r.spec.algorithm,
            r.extractor_name,
            r.policy_name,
            arrival,
            r.episodes.len(),
            r.average_return,
            r.success_rate,
            r.spl,
            r.mean_steps,
            r.reached_rate
        ));
    }
    s.push_str(
        "\nSuccess by where the episode starts: in front of the goal camera (between the goal \
         and what its image shows) or behind it:\n\n\
         | algorithm | arrival | in front: episodes | in front: success rate | behind: episodes | behind: success rate |\n\
         |---|---|---|---|---|---|\n",
    );
    for r in results {
        let side = |front: bool| {
            let e: Vec<&EpisodeEval> = r
                .episodes
                .iter()
                .filter(|e| e.start_in_front == front)
                .collect();
            let sr = e.iter().filter(|e| e.success).count() as f64 / e.len().max(1) as f64;
            (e.len(), sr)
        };
        let ((nf, sf), (nb, sb)) = (side(true), side(false));
        s.push_str(&format!(
            "| {} | {} | {nf} | {sf:.4} | {nb} | {sb:.4} |\n",
            r.spec.algorithm,
            r.spec.arrival.describe()
        ));
    }
    s.push_str(&overlap_table(results));
    s.push_str(&pbvs_table(results));
    let det: Vec<&EvalResult> = results.iter().filter(|r| r.detector.is_some()).collect();
    if !det.is_empty() {
        s.push_str(
            "\nArrival detector (control.arrival; PBVS rows: their pose-estimate rule) judged on \
             every step of the oracle runs:\n\n\
             | algorithm | policy | rule | precision | recall | steps judged |\n|---|---|---|---|---|---|\n",
        );
        for r in det {
            let c = r.detector.unwrap_or_default();
            s.push_str(&format!(
                "| {} | {} | {} | {:.3} | {:.3} | {} |\n",
                r.spec.algorithm,
                r.policy_name,
                r.detector_rule,
                c.precision(),
                c.recall(),
                c.true_pos + c.false_pos + c.false_neg + c.true_neg
            ));
        }
    }
    s
}

/// Bins of the start view's covisible share of the goal view.
pub const COVISIBLE_BINS: [(f64, f64, &str); 4] = [
    (-1.0, 0.0, "none (0)"),
    (0.0, 0.1, "(0, 0.1]"),
    (0.1, 0.3, "(0.1, 0.3]"),
    (0.3, 1.0, "(0.3, 1]"),
];

/// Success by how much of the goal view the start view shows.
fn overlap_table(results: &[EvalResult]) -> String {
    let mut s = String::from(
        "\nSuccess by the share of the goal view visible from the start (rendered depth of \
         both views, 4-pixel grid, 5 % depth slack), episodes / success rate:\n\n\
         | algorithm | arrival |",
    );
    for (_, _, name) in COVISIBLE_BINS {
        s.push_str(&format!(" covisible {name} |"));
    }
    s.push_str("\n|---|---|");
    s.push_str(&"---|".repeat(COVISIBLE_BINS.len()));
    s.push('\n');
    for r in results {
        s.push_str(&format!(
            "| {} | {} |",
            r.spec.algorithm,
            r.spec.arrival.describe()
        ));
        for (lo, hi, _) in COVISIBLE_BINS {
            let e: Vec<&EpisodeEval> = r
                .episodes
                .iter()
                .filter(|e| e.start_covisible > lo && e.start_covisible <= hi)
                .collect();
            let sr = e.iter().filter(|e| e.success).count() as f64 / e.len().max(1) as f64;
            s.push_str(&format!(" {} / {sr:.3} |", e.len()));
        }
        s.push('\n');
    }
    s
}

/// Below this share of the goal view in sight from where a PBVS episode ended, a failure
/// after the goal had been located counts as lost to the field of view.
pub const FOV_LOST_BELOW: f64 = 0.05;

/// Where the PBVS rows' failures come from. Every failed episode is in exactly one class:
/// the goal was never located (no pose measured at any step); located, but the last step had
/// no measurement, with the goal view out of sight from the final pose (covisible share below
/// [`FOV_LOST_BELOW`]: field-of-view loss) or still in sight (no usable matches of it);
/// located and measured at the last step (pose error or control, e.g. stuck on a wall).
fn pbvs_table(results: &[EvalResult]) -> String {
    let rows: Vec<&EvalResult> = results
        .iter()
        .filter(|r| r.episodes.iter().any(|e| e.pbvs.is_some()))
        .collect();
    if rows.is_empty() {
        return String::new();
    }
    let mut s = format!(
        "\nPBVS tracking and failures, shares of all episodes. Failed episodes split into: never \
         located; located then lost with the goal view out of sight at the end (covisible < \
         {FOV_LOST_BELOW}: field-of-view loss); located then lost with the goal view in sight \
         (not matched); measured at the end (pose error or control). \"stopped outside\": the \
         stop rule ended a failed episode.\n\n\
         | algorithm | arrival | episodes | success | located at some step | mean first lock step | \
         failed: never located | failed: FoV loss | failed: lost, goal in sight | \
         failed: measured at the end | stopped outside the success region | \
         steps measured / held / searching |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let n = r.episodes.len().max(1) as f64;
        let share = |f: &dyn Fn(&EpisodeEval, &PbvsEpisode) -> bool| {
            r.episodes
                .iter()
                .filter(|e| e.pbvs.as_ref().is_some_and(|p| f(e, p)))
                .count() as f64
                / n
        };
        let lost = |e: &EpisodeEval, p: &PbvsEpisode| {
            !e.success && p.first_lock_step.is_some() && !p.measured_at_end
        };
        let located = share(&|_, p| p.first_lock_step.is_some());
        let never = share(&|e, p| !e.success && p.first_lock_step.is_none());
        let fov = share(&|e, p| lost(e, p) && e.end_covisible < FOV_LOST_BELOW);
        let in_sight = share(&|e, p| lost(e, p) && e.end_covisible >= FOV_LOST_BELOW);
        let meas = share(&|e, p| !e.success && p.first_lock_step.is_some() && p.measured_at_end);
        let false_stop = share(&|e, _| !e.success && e.stopped);
        let locks: Vec<f64> = r
            .episodes
            .iter()
            .filter_map(|e| e.pbvs.and_then(|p| p.first_lock_step))
            .map(|v| v as f64)
            .collect();
        let mean_lock = if locks.is_empty() {
            "n/a".to_string()
        } else {
            format!("{:.1}", locks.iter().sum::<f64>() / locks.len() as f64)
        };
        let (mut m, mut hd, mut sr) = (0u64, 0u64, 0u64);
        for p in r.episodes.iter().filter_map(|e| e.pbvs) {
            m += p.measured_steps as u64;
            hd += p.held_steps as u64;
            sr += p.search_steps as u64;
        }
        let tot = (m + hd + sr).max(1) as f64;
        s.push_str(&format!(
            "| {} | {} | {} | {:.3} | {located:.3} | {mean_lock} | {never:.3} | {fov:.3} | \
             {in_sight:.3} | {meas:.3} | {false_stop:.3} | {:.2} / {:.2} / {:.2} |\n",
            r.spec.algorithm,
            r.spec.arrival.describe(),
            r.episodes.len(),
            r.success_rate,
            m as f64 / tot,
            hd as f64 / tot,
            sr as f64 / tot
        ));
    }
    s
}

/// The matcher a config sets, for the tables' headers and each row's `matcher`. The one
/// place the evaluation reads the matcher's settings.
pub fn matcher_description(cfg: &Config) -> String {
    format!(
        "matcher {}, {} keypoints, models.input_width x input_height = {}x{}",
        cfg.match_rule(),
        cfg.keypoints(),
        cfg.models.input_width,
        cfg.models.input_height
    )
}
