//! Imitation probe: can the network predict the oracle expert's action from what the
//! robot sees?
//!
//! The imitation warm-up of the shipped run barely moved its cross-entropy (1.10 -> 0.82 in
//! 120k frames), which leaves two explanations: the observations do not carry the
//! information (the expert acts on the map, the student on views), or the online recipe
//! (8 Adam steps per fresh rollout, a shared value loss) is too weak. The probe separates
//! them: it records expert-driven rollouts once ([`Trainer::collect_expert`]), then trains a
//! fresh network on them by plain supervised learning for many epochs and reports the
//! cross-entropy and accuracy on held-out rollouts against the label prior.
//!
//! [`Trainer::collect_expert`]: super::ppo::Trainer::collect_expert

use candle_core::{Device, Tensor, D};
use runtime::msg::Action;
use runtime::policy_arch::PolicyArch;

use super::net::{CResult, Net};
use super::ppo::{Adam, Rows};
use sim_backend::rng::{mix_seed, Rng};

/// Supervised-training knobs of the probe.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct ProbeConfig {
    pub epochs: usize,
    pub lr: f64,
    /// Sequences (environments) per minibatch.
    pub batch_envs: usize,
    pub max_grad_norm: f64,
    pub seed: u64,
}

/// Held-out quality after one epoch.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ProbeEpoch {
    pub epoch: usize,
    /// Mean cross-entropy over the epoch's minibatches (training rows).
    pub train_ce: f64,
    pub val_ce: f64,
    pub val_acc: f64,
    /// Recall of each expert action on the held-out rows (forward, left, right).
    pub val_recall: [f64; 3],
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct ProbeReport {
    pub variant: String,
    pub train_rows: usize,
    pub val_rows: usize,
    /// Expert action frequencies in the training rows (forward, left, right).
    pub prior: [f64; 3],
    /// Cross-entropy on the held-out rows of always predicting `prior`.
    pub prior_val_ce: f64,
    /// Held-out accuracy of always predicting the most frequent training action.
    pub majority_val_acc: f64,
    pub epochs: Vec<ProbeEpoch>,
}

/// Trains a fresh `arch` network on `train` (expert labels, cross-entropy only) and
/// evaluates on `val` after every epoch. Every chunk holds `t_len` steps of `n_envs`
/// sequences; sequences start from a zero state.
pub fn imitation_probe(
    train: &[Rows],
    val: &[Rows],
    n_envs: usize,
    t_len: usize,
    arch: PolicyArch,
    cfg: &ProbeConfig,
) -> CResult<ProbeReport> {
    let count = |chunks: &[Rows]| {
        let mut c = [0usize; 3];
        for ch in chunks {
            for &a in &ch.expert {
                c[a as usize] += 1;
            }
        }
        c
    };
    let tc = count(train);
    let vc = count(val);
    let (tn, vn) = (tc.iter().sum::<usize>(), vc.iter().sum::<usize>());
    let prior = tc.map(|c| c as f64 / tn.max(1) as f64);
    let prior_val_ce = (0..3)
        .map(|k| vc[k] as f64 * -(prior[k].max(1e-9)).ln())
        .sum::<f64>()
        / vn.max(1) as f64;
    let major = (0..3).max_by_key(|&k| tc[k]).unwrap_or(0);
    let majority_val_acc = vc[major] as f64 / vn.max(1) as f64;

    let net = Net::new(arch, mix_seed(cfg.seed, 1))?;
    let vars = net.vars();
    let mut adam = Adam::zeros(&vars)?;
    let mut rng = Rng::new(mix_seed(cfg.seed, 0x9b0be));
    let bsz = cfg.batch_envs.clamp(1, n_envs);
    let mut epochs = Vec::with_capacity(cfg.epochs);
    let mut order: Vec<(usize, usize)> = Vec::new();
    for epoch in 1..=cfg.epochs {
        // Minibatches: (chunk, first env of a shuffled group), chunks visited in random order.
        order.clear();
        let mut envs: Vec<usize> = (0..n_envs).collect();
        for c in 0..train.len() {
            for k in (0..n_envs).step_by(bsz) {
                order.push((c, k));
            }
        }
        for i in (1..order.len()).rev() {
            order.swap(i, rng.index(i + 1));
        }
        let (mut ce_sum, mut steps) = (0.0f64, 0usize);
        for &(c, k) in &order {
            for i in (1..n_envs).rev() {
                envs.swap(i, rng.index(i + 1));
            }
            let group = &envs[k..(k + bsz).min(n_envs)];
            let x = train[c].seq_input_of(group, t_len, n_envs)?;
            let mut labels = Vec::with_capacity(t_len * group.len());
            for t in 0..t_len {
                for &e in group {
                    labels.push(train[c].expert[t * n_envs + e]);
                }
            }
            let h0 = net.zero_state(group.len())?;
            let out = net.forward(&x, &h0)?;
            let logp = candle_nn::ops::log_softmax(&out.logits, D::Minus1)?;
            let y = Tensor::from_slice(&labels, (labels.len(), 1), &Device::Cpu)?;
            let ce = logp.gather(&y, 1)?.squeeze(1)?.neg()?.mean_all()?;
            ce_sum += ce.to_scalar::<f32>()? as f64;
            steps += 1;
            adam.step(&vars, &ce, cfg.lr, cfg.max_grad_norm, 1e-5)?;
        }
        let (val_ce, val_acc, val_recall) = evaluate(&net, val, n_envs, t_len)?;
        epochs.push(ProbeEpoch {
            epoch,
            train_ce: ce_sum / steps.max(1) as f64,
            val_ce,
            val_acc,
            val_recall,
        });
    }
    Ok(ProbeReport {
        variant: arch.fusion.as_str().to_string(),
        train_rows: tn,
        val_rows: vn,
        prior,
        prior_val_ce,
        majority_val_acc,
        epochs,
    })
}

/// Cross-entropy, accuracy and per-action recall of `net` on `chunks`.
fn evaluate(
    net: &Net,
    chunks: &[Rows],
    n_envs: usize,
    t_len: usize,
) -> CResult<(f64, f64, [f64; 3])> {
    let (mut ce, mut hit, mut n) = (0.0f64, 0usize, 0usize);
    let (mut rec_hit, mut rec_n) = ([0usize; 3], [0usize; 3]);
    for ch in chunks {
        let x = ch.seq_input(0, t_len, n_envs)?;
        let out = net.forward(&x, &net.zero_state(n_envs)?)?;
        let logp: Vec<Vec<f32>> = candle_nn::ops::log_softmax(&out.logits, D::Minus1)?.to_vec2()?;
        for (r, lp) in logp.iter().enumerate() {
            let y = ch.expert[r] as usize;
            ce -= lp[y] as f64;
            let pred = (0..Action::COUNT)
                .max_by(|&a, &b| lp[a].total_cmp(&lp[b]))
                .unwrap_or(0);
            hit += usize::from(pred == y);
            rec_n[y] += 1;
            rec_hit[y] += usize::from(pred == y);
            n += 1;
        }
    }
    let recall = [0, 1, 2].map(|k| rec_hit[k] as f64 / rec_n[k].max(1) as f64);
    Ok((ce / n.max(1) as f64, hit as f64 / n.max(1) as f64, recall))
}
