//! Representation diagnostics written at every evaluation (paper Fig. 3 and 6), on a
//! batch of as many latents as the latent has entries (1024 at d = 512 with levels
//! [8, 8]; 2048 for humanoid and dog), as the authors' code samples them:
//!
//! - **rank** at t = 1e-1, 1e-2, 1e-3, defined as the authors' code computes it,
//!   `torch.linalg.matrix_rank(Z, atol=t, rtol=t)`: the singular values above
//!   `max(t, t * s_max)`. The relative part makes it scale-free, so a latent whose
//!   spectrum decays is not counted at full rank merely because its values are large.
//!   As a count (`rank_1e-2`) and as % of full rank = min(N, latent size) (`rank_pct_1e-2`).
//! - **absolute rank** at the same t, singular values above t alone
//!   (`rank_abs_1e-2`, `rank_abs_pct_1e-2`), kept for comparison with earlier runs.
//! - the condition number `s_max / s_min`, and the active codebook: for each latent
//!   dimension, the number of distinct FSQ codes the batch uses over |C| (mean, min and
//!   max over dimensions, %).

use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

use iqrl_common::fsq::Fsq;

use crate::agent::Agent;
use crate::error::Result;
use crate::replay::ReplayBuffer;

/// Observations used for the latent diagnostics at each evaluation: as many as the
/// latent has entries, as the authors' code samples them (a square matrix, so full rank
/// is the latent size).
pub fn diagnostic_batch(agent: &Agent) -> usize {
    agent.encoder().latent_size() as usize
}

/// Samples `n` observations from `replay` and computes the latent diagnostics of their
/// online encoding; `None` while the replay cannot serve a batch. Both trainers call it
/// at each evaluation (the synchronous one after its evaluation episodes, the learner
/// service when an evaluator reports).
pub fn diagnose(
    agent: &Agent,
    replay: &ReplayBuffer,
    n: usize,
    rng: &mut ChaCha8Rng,
) -> Result<Option<LatentDiagnostics>> {
    if replay.sampleable() == 0 {
        return Ok(None);
    }
    let host = replay.sample(n, 1.min(replay.window()), agent.config().td3.gamma, rng)?;
    let od = replay.obs_dim();
    let l1 = host.window + 1;
    let first: Vec<f32> =
        (0..n).flat_map(|b| host.obs[b * l1 * od..(b * l1 + 1) * od].iter().copied()).collect();
    let z = agent.encode(&Tensor::from_slice(&first).view([n as i64, od as i64]));
    Ok(Some(latent_diagnostics(&z, agent.encoder().fsq.as_ref())))
}

/// Tolerances of the rank (singular values strictly above count).
pub const RANK_TOLERANCES: [(f64, &str); 3] = [(1e-1, "1e-1"), (1e-2, "1e-2"), (1e-3, "1e-3")];

/// Diagnostics of one batch of latents.
#[derive(Debug, Clone, PartialEq)]
pub struct LatentDiagnostics {
    /// Rank at each of [`RANK_TOLERANCES`]: singular values above `max(t, t * s_max)`.
    pub rank: [i64; 3],
    /// Singular values above `t` alone, at each of [`RANK_TOLERANCES`].
    pub rank_abs: [i64; 3],
    /// The largest possible rank, min(N, latent size).
    pub full_rank: i64,
    /// `s_max / s_min` over the min(N, latent size) singular values.
    pub condition_number: f64,
    /// Active codebook % per latent dimension: (mean, min, max); `None` without FSQ.
    pub active_codebook_pct: Option<(f64, f64, f64)>,
}

impl LatentDiagnostics {
    /// Rank at tolerance index `i` as % of full rank.
    pub fn rank_pct(&self, i: usize) -> f64 {
        100.0 * self.rank[i] as f64 / self.full_rank as f64
    }

    /// Absolute-tolerance rank at index `i` as % of full rank.
    pub fn rank_abs_pct(&self, i: usize) -> f64 {
        100.0 * self.rank_abs[i] as f64 / self.full_rank as f64
    }

    /// What a row holds before the replay can give a batch: zero ranks, NaN elsewhere.
    pub fn empty() -> Self {
        Self {
            rank: [0; 3],
            rank_abs: [0; 3],
            full_rank: 0,
            condition_number: f64::NAN,
            active_codebook_pct: None,
        }
    }

    /// Named columns for eval.csv (the same columns with or without FSQ: NaN marks
    /// what does not apply).
    pub fn columns(&self) -> Vec<(String, f64)> {
        let mut v = Vec::new();
        for (i, (_, name)) in RANK_TOLERANCES.iter().enumerate() {
            v.push((format!("rank_{name}"), self.rank[i] as f64));
            v.push((format!("rank_pct_{name}"), self.rank_pct(i)));
        }
        for (i, (_, name)) in RANK_TOLERANCES.iter().enumerate() {
            v.push((format!("rank_abs_{name}"), self.rank_abs[i] as f64));
            v.push((format!("rank_abs_pct_{name}"), self.rank_abs_pct(i)));
        }
        v.push(("rank_full".into(), self.full_rank as f64));
        v.push(("condition_number".into(), self.condition_number));
        let (m, lo, hi) = self.active_codebook_pct.unwrap_or((f64::NAN, f64::NAN, f64::NAN));
        v.push(("active_codebook_pct_mean".into(), m));
        v.push(("active_codebook_pct_min".into(), lo));
        v.push(("active_codebook_pct_max".into(), hi));
        v
    }
}

/// Diagnostics of latents `z: [N, D]`; `fsq` gives the code indices when the latent is
/// quantised. Computed on the host in f64 (an SVD of at most a few thousand rows).
pub fn latent_diagnostics(z: &Tensor, fsq: Option<&Fsq>) -> LatentDiagnostics {
    let z = z.detach().to_device(Device::Cpu);
    // Singular values only (torch.svd with compute_uv = false).
    let (_, s, _) = z.to_kind(Kind::Double).svd(true, false);
    let n = s.size()[0];
    let smax = f64::try_from(s.max()).unwrap_or(f64::NAN);
    let above = |threshold: f64| i64::try_from(s.gt(threshold).sum(Kind::Int64)).unwrap_or(0);
    let rank = RANK_TOLERANCES.map(|(t, _)| above(t.max(t * smax)));
    let rank_abs = RANK_TOLERANCES.map(|(t, _)| above(t));
    let smin = f64::try_from(s.min()).unwrap_or(f64::NAN);
    let active = fsq.map(|f| {
        let size = f.codebook_size() as f64;
        let cpu = Fsq::new(f.levels(), Device::Cpu);
        let idx = cpu.indices(&z.to_kind(Kind::Float)); // [N, d]
        let d = idx.size()[1];
        let per: Vec<f64> = (0..d)
            .map(|j| {
                let col = idx.select(1, j);
                let (u, _, _) = col.unique_dim(0, false, false, false);
                100.0 * u.size()[0] as f64 / size
            })
            .collect();
        let mean = per.iter().sum::<f64>() / per.len() as f64;
        let lo = per.iter().cloned().fold(f64::INFINITY, f64::min);
        let hi = per.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        (mean, lo, hi)
    });
    LatentDiagnostics {
        rank,
        rank_abs,
        full_rank: n,
        condition_number: smax / smin,
        active_codebook_pct: active,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rank_of_a_rank_two_matrix() {
        let a = Tensor::randn([50, 2], (Kind::Float, Device::Cpu));
        let b = Tensor::randn([2, 8], (Kind::Float, Device::Cpu));
        let d = latent_diagnostics(&a.matmul(&b), None);
        assert_eq!(d.full_rank, 8);
        assert_eq!(d.rank, [2, 2, 2]);
        assert_eq!(d.rank_abs, [2, 2, 2]);
        assert!(d.condition_number > 1e3);
        assert!(d.active_codebook_pct.is_none());
    }

    /// Singular values 100, 5, 0.5, 0.05: above t alone at t = 1e-1 are three; above
    /// max(t, t * 100) = 10 only one. At t = 1e-2 (threshold 1) two, at 1e-3 (0.1) three.
    #[test]
    fn rank_is_relative_to_the_largest_singular_value_as_the_authors_compute_it() {
        let s = [100.0f64, 5.0, 0.5, 0.05];
        let q = Tensor::linalg_qr(&Tensor::randn([6, 4], (Kind::Double, Device::Cpu)), "reduced").0;
        let z = q.matmul(&Tensor::from_slice(&s).diag(0)); // [6, 4], singular values s
        let d = latent_diagnostics(&z.to_kind(Kind::Float), None);
        assert_eq!(d.rank, [1, 2, 3]);
        assert_eq!(d.rank_abs, [3, 4, 4]);
        assert_eq!(d.full_rank, 4);
    }

    #[test]
    fn active_codebook_counts_distinct_codes_per_dimension() {
        // Two latent dims, levels [5, 3] (|C| = 15). Dim 0 uses codes (0,0) and (1,0);
        // dim 1 uses only (0,0): 2/15 and 1/15 of the codebook.
        let f = Fsq::new(&[5, 3], Device::Cpu);
        let z = Tensor::from_slice(&[0.0f32, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0]).view([2, 4]);
        let d = latent_diagnostics(&z, Some(&f));
        let (m, lo, hi) = d.active_codebook_pct.unwrap();
        assert!((lo - 100.0 / 15.0).abs() < 1e-9 && (hi - 200.0 / 15.0).abs() < 1e-9);
        assert!((m - 150.0 / 15.0).abs() < 1e-9);
    }
}
