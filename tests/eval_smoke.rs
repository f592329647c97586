//! `kprl::eval` (what `kprl-eval` runs) on a few held-out episodes with the built-in
//! extractor and the scan-memory policy: per-episode results do not depend on the thread
//! count, and the per-episode figures agree with each other (a success came within 1 m,
//! nothing comes closer than 0 or ends farther than it ever was).

mod support;
use support::xfeat_or_skip;

use std::path::PathBuf;

use kprl::eval::{evaluate, markdown_table, matcher_description, Arrival, EvalSpec};
use runtime::config::Config;
use runtime::features::RewardConfig;
use sim_backend::EpisodeSet;

fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn evaluation_is_thread_independent_and_its_distances_are_consistent() {
    let set = EpisodeSet::load(&repo_root().join("models/eval/test_episodes.json")).unwrap();
    // Three episodes from each of the first two scenes.
    let first = set.episodes[0].scene_seed;
    let mut episodes: Vec<_> = set
        .episodes
        .iter()
        .filter(|e| e.scene_seed == first)
        .take(3)
        .cloned()
        .collect();
    episodes.extend(
        set.episodes
            .iter()
            .filter(|e| e.scene_seed != first)
            .take(3)
            .cloned(),
    );
    let spec = EvalSpec {
        algorithm: "scan-memory".into(),
        extractor: "builtin:patch".into(),
        policy: "builtin:scan-memory".into(),
        arrival: Arrival::Oracle,
    };
    let cfg = Config::default();
    let reward = RewardConfig {
        w_match: 0.1,
        r_success: 10.0,
    };
    let one = evaluate(&spec, &cfg, &episodes, 1, reward).unwrap();
    let two = evaluate(&spec, &cfg, &episodes, 2, reward).unwrap();
    assert_eq!(one.episodes.len(), episodes.len());
    // A built-in policy carries no observation of its own: the row runs the config's matcher.
    assert_eq!(one.matcher, matcher_description(&cfg));
    for (a, b) in one.episodes.iter().zip(&two.episodes) {
        assert_eq!(
            (a.id, a.success, a.steps, a.closest_m.to_bits()),
            (b.id, b.success, b.steps, b.closest_m.to_bits()),
            "episode {} differs between 1 and 2 threads",
            a.id
        );
    }
    let mut moved_closer = 0;
    for (r, ep) in one.episodes.iter().zip(&episodes) {
        assert_eq!(r.id, ep.id);
        assert!(
            r.closest_m >= 0.0 && r.closest_m <= ep.geodesic_m + 1e-9,
            "episode {}: closest {} m, start {} m",
            r.id,
            r.closest_m,
            ep.geodesic_m
        );
        assert!(r.collisions <= r.steps, "{r:?}");
        if r.success {
            assert!(r.closest_m < 1.0 && r.spl > 0.0, "{r:?}");
        } else {
            assert!(
                r.spl == 0.0 && r.steps == cfg.control.max_steps as u32,
                "{r:?}"
            );
        }
        moved_closer += usize::from(r.closest_m < ep.geodesic_m - 0.2);
    }
    assert!(
        moved_closer > 0,
        "no episode got 0.2 m closer than its start: {:?}",
        one.episodes
    );
    assert!(one.reached_rate >= one.success_rate);
    let front = episodes
        .iter()
        .filter(|e| e.starts_in_front_of_goal())
        .count();
    assert_eq!(
        one.episodes.iter().filter(|e| e.start_in_front).count(),
        front
    );
    let table = markdown_table(&[one]);
    assert!(table.contains("| reached < 1 m |"), "{table}");
    assert!(
        table.contains(&format!("| scan-memory | oracle | {front} | ")),
        "the start-side table counts the episodes in front: {table}"
    );
}

/// The shipped policy file (contract kprl-policy/1) was trained with Lowe's ratio test and
/// 48 keypoints: its row runs with that observation, not the config's default (cosine, 256),
/// and says so, so a table's header cannot claim the default matcher for it.
#[test]
fn a_policy_file_row_runs_and_reports_the_observation_it_was_trained_with() {
    if xfeat_or_skip().is_none() {
        return;
    }
    let set = EpisodeSet::load(&repo_root().join("models/eval/test_episodes.json")).unwrap();
    let spec = EvalSpec {
        algorithm: "KeypointRL".into(),
        extractor: "xfeat".into(),
        policy: "keypointrl".into(),
        arrival: Arrival::Oracle,
    };
    let mut cfg = Config::default();
    cfg.control.max_steps = 3;
    let reward = RewardConfig {
        w_match: 0.1,
        r_success: 10.0,
    };
    let r = evaluate(&spec, &cfg, &set.episodes[..1], 1, reward).unwrap();
    assert_eq!(r.episodes.len(), 1);
    assert_ne!(r.matcher, matcher_description(&cfg));
    assert!(
        r.matcher.contains("ratio 0.8") && r.matcher.contains("48 keypoints"),
        "{}",
        r.matcher
    );
}

/// The self-stop rule's unset thresholds follow the matcher each row runs with: the shipped
/// policy's row (ratio 0.8, 48 keypoints) stops by the detector fitted at 48, a builtin
/// policy's row under the default config (cosine, 256) by the one fitted at 256.
#[test]
fn a_rows_self_stop_rule_follows_its_observation() {
    use runtime::control::{LogisticArrival, SelfArrival};
    if xfeat_or_skip().is_none() {
        return;
    }
    let set = EpisodeSet::load(&repo_root().join("models/eval/test_episodes.json")).unwrap();
    let mut cfg = Config::default();
    cfg.control.max_steps = 3;
    let reward = RewardConfig {
        w_match: 0.1,
        r_success: 10.0,
    };
    // What kprl-eval builds from --config before it knows the row's policy.
    let from_config = Arrival::SelfStop(SelfArrival::from_config(&cfg));
    for (policy, want) in [
        ("keypointrl", LogisticArrival::RATIO_K48),
        ("builtin:scan-memory", LogisticArrival::COSINE_K256),
    ] {
        let spec = EvalSpec {
            algorithm: policy.into(),
            extractor: "xfeat".into(),
            policy: policy.into(),
            arrival: from_config,
        };
        let r = evaluate(&spec, &cfg, &set.episodes[..1], 1, reward).unwrap();
        assert_eq!(
            r.spec.arrival,
            Arrival::SelfStop(SelfArrival::Logistic(want)),
            "{policy}"
        );
        assert_eq!(r.detector_rule, SelfArrival::Logistic(want).describe());
    }
}
