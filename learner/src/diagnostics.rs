//! Representation diagnostics written at every evaluation (paper Fig. 3 and 6):
//! the matrix rank of a batch of latents at absolute singular-value tolerances 1e-1,
//! 1e-2 and 1e-3 (as a count and as % of full rank = min(N, latent size)), the condition
//! number `s_max / s_min`, and the active codebook: for each latent dimension, the number
//! of distinct FSQ codes the batch uses over |C| (mean, min and max over dimensions, %).

use tch::{Device, Kind, Tensor};

use iqrl_common::fsq::Fsq;

/// Tolerances of the rank (singular values strictly above count).
pub const RANK_TOLERANCES: [(f64, &str); 3] = [(1e-1, "1e-1"), (1e-2, "1e-2"), (1e-3, "1e-3")];

/// Diagnostics of one batch of latents.
#[derive(Debug, Clone, PartialEq)]
pub struct LatentDiagnostics {
    /// Rank at each of [`RANK_TOLERANCES`].
    pub rank: [i64; 3],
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

    /// Named columns for eval.csv (the same columns with or without FSQ: NaN marks
    /// what does not apply).
    pub fn columns(&self) -> Vec<(String, f64)> {
        let mut v = Vec::new();
        for (i, (_, name)) in RANK_TOLERANCES.iter().enumerate() {
            v.push((format!("rank_{name}"), self.rank[i] as f64));
            v.push((format!("rank_pct_{name}"), self.rank_pct(i)));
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
    let rank =
        RANK_TOLERANCES.map(|(tol, _)| i64::try_from(s.gt(tol).sum(Kind::Int64)).unwrap_or(0));
    let smax = f64::try_from(s.max()).unwrap_or(f64::NAN);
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
        assert!(d.condition_number > 1e3);
        assert!(d.active_codebook_pct.is_none());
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
