//! The exploration noise schedule (paper Table 2): Gaussian noise of std
//! `schedule x action scale`, the schedule linear from `explore.std_start` (1.0) at the
//! first training episode to `explore.std_end` (0.1) after `explore.decay_episodes`
//! training episodes (easy 50, medium 150, hard 500), constant afterwards. The
//! `train.random_episodes` uniform-random episodes before learning do not count.

use iqrl_common::config::ExploreConfig;

/// Schedule value for the `training_episode`-th (0-based) episode after the random ones.
pub fn exploration_std(x: &ExploreConfig, training_episode: u64) -> f64 {
    if x.decay_episodes == 0 {
        return x.std_end;
    }
    let frac = (training_episode as f64 / x.decay_episodes as f64).min(1.0);
    x.std_start + (x.std_end - x.std_start) * frac
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_from_one_to_a_tenth_over_fifty_episodes() {
        let x = ExploreConfig { std_start: 1.0, std_end: 0.1, decay_episodes: 50 };
        assert_eq!(exploration_std(&x, 0), 1.0);
        assert!((exploration_std(&x, 25) - 0.55).abs() < 1e-12);
        assert!((exploration_std(&x, 50) - 0.1).abs() < 1e-12);
        assert!((exploration_std(&x, 500) - 0.1).abs() < 1e-12);
    }
}
