//! The KeypointRL network in candle (training side). The architecture and weight names are
//! `runtime::policy_arch`; `models::policy` writes the same forward pass as ONNX, and
//! `train/tests/policy_parity.rs` checks the two agree.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var, D};
use runtime::features::MATCH_FEATURE_DIM;
use runtime::policy_arch::{names, GlobalInput, PolicyArch};

use sim_backend::rng::Rng;

pub type CResult<T> = candle_core::Result<T>;

/// A batch of `t_len` steps of `batch` sequences, step-major (row `t * batch + b`).
pub struct SeqInput {
    pub t_len: usize,
    pub batch: usize,
    /// `[T*B, 48, 8]`
    pub matches: Tensor,
    /// `[T*B, 48]`
    pub mask: Tensor,
    /// `[T*B, 2G (+3)]`, `[g_obs, g_goal]` unscaled (then the template row, if the
    /// architecture takes it).
    pub globals: Tensor,
    /// `[T*B, 1]`
    pub w_global: Tensor,
    /// `[T, B, 1]`: 0 where an episode starts at that step (state is zeroed), else 1.
    pub keep: Tensor,
}

impl SeqInput {
    /// Builds tensors from host rows (`matches` K*8 per row, `mask` K, `globals` 2G, `w` 1,
    /// `keep` 1).
    #[allow(clippy::too_many_arguments)]
    pub fn from_host(
        t_len: usize,
        batch: usize,
        k: usize,
        g2: usize,
        matches: &[f32],
        mask: &[f32],
        globals: &[f32],
        w: &[f32],
        keep: &[f32],
    ) -> CResult<Self> {
        let n = t_len * batch;
        let dev = &Device::Cpu;
        Ok(SeqInput {
            t_len,
            batch,
            matches: Tensor::from_slice(matches, (n, k, MATCH_FEATURE_DIM), dev)?,
            mask: Tensor::from_slice(mask, (n, k), dev)?,
            globals: Tensor::from_slice(globals, (n, g2), dev)?,
            w_global: Tensor::from_slice(w, (n, 1), dev)?,
            keep: Tensor::from_slice(keep, (t_len, batch, 1), dev)?,
        })
    }
}

/// Outputs over a sequence batch.
pub struct SeqOutput {
    /// `[T*B, 3]`
    pub logits: Tensor,
    /// `[T*B]`
    pub values: Tensor,
    /// `[B, 2H]` after the last step.
    pub state: Tensor,
}

pub struct Net {
    pub arch: PolicyArch,
    vars: HashMap<&'static str, Var>,
}

fn linear(x: &Tensor, w: &Tensor, b: &Tensor) -> CResult<Tensor> {
    x.broadcast_matmul(&w.t()?)?.broadcast_add(b)
}

/// PyTorch GRU cell from precomputed input projection `gi = x W_ih^T + b_ih` (`[B, 3H]`).
fn gru_cell(gi: &Tensor, h: &Tensor, w_hh: &Tensor, b_hh: &Tensor, hid: usize) -> CResult<Tensor> {
    let gh = linear(h, w_hh, b_hh)?;
    let r = candle_nn::ops::sigmoid(&(gi.narrow(1, 0, hid)? + gh.narrow(1, 0, hid)?)?)?;
    let z = candle_nn::ops::sigmoid(&(gi.narrow(1, hid, hid)? + gh.narrow(1, hid, hid)?)?)?;
    let n = (gi.narrow(1, 2 * hid, hid)? + (r * gh.narrow(1, 2 * hid, hid)?)?)?.tanh()?;
    // h' = n + z * (h - n)
    let d = (h - &n)?;
    n + (z * d)?
}

impl Net {
    /// Fresh weights: PyTorch's default uniform(+-1/sqrt(fan_in)) for every layer, a small
    /// actor head (near-uniform initial policy). Deterministic in `seed`.
    pub fn new(arch: PolicyArch, seed: u64) -> CResult<Self> {
        arch.check().map_err(candle_core::Error::Msg)?;
        let mut rng = Rng::new(seed);
        let mut vars = HashMap::new();
        for (name, shape) in arch.tensors() {
            let fan_in = if shape.len() == 2 {
                shape[1]
            } else if name.contains("gru") {
                arch.hidden
            } else {
                // Bias: the fan-in of its weight.
                arch.tensors()
                    .iter()
                    .find(|(n, s)| {
                        s.len() == 2
                            && n.trim_end_matches("weight") == name.trim_end_matches("bias")
                    })
                    .map(|(_, s)| s[1])
                    .unwrap_or(arch.hidden)
            };
            let mut bound = 1.0 / (fan_in as f64).sqrt();
            if name.starts_with("actor") {
                bound = 0.01;
            }
            let n: usize = shape.iter().product();
            let mut data: Vec<f32> = (0..n)
                .map(|_| rng.range_f64(-bound, bound) as f32)
                .collect();
            let t = arch.template_len();
            if name == names::GLOBAL_FC_W && t > 0 {
                // The few template (and memory) columns get their own fan-in: with the
                // descriptors' 4096-wide one they would start ~30x weaker than the
                // descriptor block they are summed with.
                let (width, tb) = (shape[1], 1.0 / (t as f64).sqrt());
                for row in data.chunks_exact_mut(width) {
                    for v in &mut row[width - t..] {
                        *v = rng.range_f64(-tb, tb) as f32;
                    }
                }
            }
            let t = Tensor::from_vec(data, shape.as_slice(), &Device::Cpu)?;
            vars.insert(name, Var::from_tensor(&t)?);
        }
        Ok(Net { arch, vars })
    }

    pub fn vars(&self) -> Vec<(&'static str, Var)> {
        let mut v: Vec<_> = self.vars.iter().map(|(k, v)| (*k, v.clone())).collect();
        v.sort_by_key(|(k, _)| *k);
        v
    }

    fn w(&self, name: &str) -> &Tensor {
        self.vars[name].as_tensor()
    }

    pub fn param_count(&self) -> usize {
        self.vars.values().map(|v| v.elem_count()).sum()
    }

    /// Saves the weights as safetensors (the format `models::policy` exports from).
    pub fn save(&self, path: &Path) -> CResult<()> {
        let map: HashMap<String, Tensor> = self
            .vars
            .iter()
            .map(|(k, v)| (k.to_string(), v.as_tensor().clone()))
            .collect();
        candle_core::safetensors::save(&map, path)
    }

    /// Loads weights saved by [`Net::save`] (every tensor must be present with its shape).
    pub fn load(&mut self, path: &Path) -> CResult<()> {
        let map = candle_core::safetensors::load(path, &Device::Cpu)?;
        for (name, shape) in self.arch.tensors() {
            let t = map.get(name).ok_or_else(|| {
                candle_core::Error::Msg(format!("{}: no tensor {name}", path.display()))
            })?;
            if t.dims() != shape.as_slice() {
                return Err(candle_core::Error::Msg(format!(
                    "{}: {name} has shape {:?}, expected {shape:?}",
                    path.display(),
                    t.dims()
                )));
            }
            self.vars[name].set(t)?;
        }
        Ok(())
    }

    /// Zero recurrent state for `batch` sequences.
    pub fn zero_state(&self, batch: usize) -> CResult<Tensor> {
        Tensor::zeros((batch, self.arch.state_dim()), DType::F32, &Device::Cpu)
    }

    /// The global FC's input from `[g_obs, g_goal]` rows (`[n, 2G]`, then the template row
    /// when [`PolicyArch::template_input`]), per [`PolicyArch::global_input`].
    fn global_input(&self, globals: &Tensor) -> CResult<Tensor> {
        let g = self.arch.global_dim;
        let descriptors = globals.narrow(1, 0, 2 * g)?;
        let gs = self.descriptor_input(&descriptors)?;
        match self.arch.template_len() {
            0 => Ok(gs),
            t => Tensor::cat(&[&gs, &globals.narrow(1, 2 * g, t)?], 1),
        }
    }

    fn descriptor_input(&self, globals: &Tensor) -> CResult<Tensor> {
        let (g, s) = (self.arch.global_dim, self.arch.global_scale() as f64);
        match self.arch.global_input {
            GlobalInput::Concat => globals * s,
            GlobalInput::Similarity => {
                let n = globals.dim(0)?;
                let k = self.arch.global_clusters;
                let obs = globals.narrow(1, 0, g)?;
                let goal = globals.narrow(1, g, g)?;
                let per_cluster = |a: &Tensor, b: &Tensor| -> CResult<Tensor> {
                    (a * b)?.reshape((n, k, g / k))?.sum(2)? * k as f64
                };
                let sim = per_cluster(&obs, &goal)?;
                let no = per_cluster(&obs, &obs)?;
                let ng = per_cluster(&goal, &goal)?;
                Tensor::cat(&[&(obs * s)?, &sim, &no, &ng], 1)
            }
        }
    }

    /// Runs the network over a sequence batch from state `h0` (`[B, 2H]`).
    pub fn forward(&self, x: &SeqInput, h0: &Tensor) -> CResult<SeqOutput> {
        let (t_len, b) = (x.t_len, x.batch);
        let hid = self.arch.hidden;
        let n = t_len * b;
        // Non-recurrent parts for all steps at once.
        let m = linear(
            &x.matches,
            self.w(names::MATCH_FC1_W),
            self.w(names::MATCH_FC1_B),
        )?
        .relu()?;
        let m = linear(&m, self.w(names::MATCH_FC2_W), self.w(names::MATCH_FC2_B))?.relu()?;
        let mask = x.mask.unsqueeze(2)?;
        let sum = m.broadcast_mul(&mask)?.sum(1)?; // [n, M]
        let cnt = x.mask.sum_keepdim(1)?.maximum(1.0)?; // [n, 1]
        let mean = sum.broadcast_div(&cnt)?;
        let xl = linear(&mean, self.w(names::LOCAL_FC_W), self.w(names::LOCAL_FC_B))?.relu()?;
        let gi_local = linear(
            &xl,
            self.w(names::LOCAL_GRU_W_IH),
            self.w(names::LOCAL_GRU_B_IH),
        )?;
        let gs = self.global_input(&x.globals)?;
        let xg = linear(&gs, self.w(names::GLOBAL_FC_W), self.w(names::GLOBAL_FC_B))?.relu()?;
        let (fa, fb) = self.arch.fusion.coefficients();
        let wv = ((&x.w_global * fa as f64)? + fb as f64)?; // [n, 1]

        let gi_local = gi_local.reshape((t_len, b, 3 * hid))?;
        let xg = xg.reshape((t_len, b, hid))?;
        let wv = wv.reshape((t_len, b, 1))?;
        let mut h = h0.clone();
        let mut outs = Vec::with_capacity(t_len);
        for t in 0..t_len {
            let keep = x.keep.get(t)?; // [B, 1]
            h = h.broadcast_mul(&keep)?;
            let hl = h.narrow(1, 0, hid)?;
            let hc = h.narrow(1, hid, hid)?;
            let hl2 = gru_cell(
                &gi_local.get(t)?,
                &hl,
                self.w(names::LOCAL_GRU_W_HH),
                self.w(names::LOCAL_GRU_B_HH),
                hid,
            )?;
            let g = xg.get(t)?;
            let fused = (&hl2 + wv.get(t)?.broadcast_mul(&(g - &hl2)?)?)?;
            let gi_core = linear(
                &fused,
                self.w(names::CORE_GRU_W_IH),
                self.w(names::CORE_GRU_B_IH),
            )?;
            let hc2 = gru_cell(
                &gi_core,
                &hc,
                self.w(names::CORE_GRU_W_HH),
                self.w(names::CORE_GRU_B_HH),
                hid,
            )?;
            outs.push(hc2.clone());
            h = Tensor::cat(&[&hl2, &hc2], 1)?;
        }
        let core = Tensor::stack(&outs, 0)?.reshape((n, hid))?;
        let logits = linear(&core, self.w(names::ACTOR_W), self.w(names::ACTOR_B))?;
        let values =
            linear(&core, self.w(names::CRITIC_W), self.w(names::CRITIC_B))?.squeeze(D::Minus1)?;
        Ok(SeqOutput {
            logits,
            values,
            state: h,
        })
    }
}
