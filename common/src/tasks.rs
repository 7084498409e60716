//! Task names, difficulty tiers and per-task presets: the paper's Table 2 and the
//! authors' per-task settings (their code, aidanscannell/iqrl `cfgs/` and `utils/`:
//! the exploration decay by tier, latent 1024 for humanoid and dog, 3-step returns for
//! acrobot, fish, reacher and dog, encoder tau 0.0005 for acrobot).
//!
//! A task is named `domain-task` with hyphens, as the paper writes it
//! (`finger-turn-easy`, `cup-catch`); dm_control's own spelling
//! (`finger-turn_easy`, `ball_in_cup-catch`) is accepted too. The tasks are those of
//! dm_control's suite ([`crate::task_table`], which also holds their sizes).

use serde::Serialize;

use crate::config::Config;
use crate::error::{CommonError, Result};
use crate::task_table::{TaskEntry, TASKS};

/// Difficulty tier; sets how many training episodes the exploration noise decays over.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Tier {
    /// Decay over 50 episodes.
    Easy,
    /// Decay over 150 episodes.
    Medium,
    /// Decay over 500 episodes.
    Hard,
}

impl Tier {
    /// Training episodes of the linear exploration decay (paper Table 2).
    pub fn decay_episodes(self) -> u32 {
        match self {
            Tier::Easy => 50,
            Tier::Medium => 150,
            Tier::Hard => 500,
        }
    }

    /// Lower-case name, as printed by `iqrl tasks`.
    pub fn as_str(self) -> &'static str {
        match self {
            Tier::Easy => "easy",
            Tier::Medium => "medium",
            Tier::Hard => "hard",
        }
    }
}

/// One dm_control task.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Task {
    /// The name users type, e.g. `cup-catch`.
    pub name: String,
    /// dm_control domain, e.g. `ball_in_cup`.
    pub domain: String,
    /// dm_control task within the domain, e.g. `catch`.
    pub task: String,
    /// Difficulty tier.
    pub tier: Tier,
    /// One of the 20 tasks of the paper's Table 3.
    pub in_paper: bool,
}

/// The 20 tasks of the paper's Table 3, by user-facing name.
pub const PAPER_TASKS: &[&str] = &[
    "acrobot-swingup",
    "cheetah-run",
    "cup-catch",
    "dog-run",
    "dog-trot",
    "dog-stand",
    "dog-walk",
    "fish-swim",
    "hopper-hop",
    "hopper-stand",
    "humanoid-run",
    "humanoid-stand",
    "humanoid-walk",
    "quadruped-run",
    "quadruped-walk",
    "reacher-easy",
    "reacher-hard",
    "walker-run",
    "walker-stand",
    "walker-walk",
];

/// Tiers of the authors' code; tasks not listed there are `medium`.
const EASY: &[&str] = &[
    "cartpole-balance",
    "cup-catch",
    "finger-spin",
    "hopper-stand",
    "pendulum-swingup",
    "walker-stand",
    "walker-walk",
];
const HARD_DOMAINS: &[&str] = &["dog", "humanoid", "humanoid_CMU"];
const HARD: &[&str] = &["cartpole-swingup-sparse"];
/// Tasks the authors train with 3-step returns.
const N_STEP_3_DOMAINS: &[&str] = &["acrobot", "fish", "reacher", "dog"];

fn user_name(domain: &str, task: &str) -> String {
    if (domain, task) == ("ball_in_cup", "catch") {
        return "cup-catch".into();
    }
    format!("{domain}-{}", task.replace('_', "-"))
}

fn make(domain: &str, task: &str) -> Task {
    let name = user_name(domain, task);
    let tier = if EASY.contains(&name.as_str()) {
        Tier::Easy
    } else if HARD.contains(&name.as_str()) || HARD_DOMAINS.contains(&domain) {
        Tier::Hard
    } else {
        Tier::Medium
    };
    let in_paper = PAPER_TASKS.contains(&name.as_str());
    Task { name, domain: domain.into(), task: task.into(), tier, in_paper }
}

/// Every task dm_control offers, paper tasks first.
pub fn all() -> Vec<Task> {
    let mut v: Vec<Task> = TASKS.iter().map(|e| make(e.domain, e.task)).collect();
    v.sort_by_key(|t| (!t.in_paper, t.name.clone()));
    v
}

/// Looks a task up by its user-facing or dm_control name; an unknown name is an error
/// that lists the closest names.
pub fn find(name: &str) -> Result<Task> {
    let wanted = name.trim().to_ascii_lowercase().replace('_', "-");
    let tasks = all();
    let hit = tasks.iter().find(|t| {
        t.name.to_ascii_lowercase() == wanted
            || format!("{}-{}", t.domain, t.task).to_ascii_lowercase().replace('_', "-") == wanted
    });
    if let Some(t) = hit {
        return Ok(t.clone());
    }
    let mut scored: Vec<(usize, &str)> = tasks
        .iter()
        .map(|t| (edit_distance(&wanted, &t.name.to_ascii_lowercase()), t.name.as_str()))
        .collect();
    scored.sort();
    let close: Vec<&str> = scored.iter().take(3).map(|(_, n)| *n).collect();
    Err(CommonError::UnknownTask { name: name.to_string(), close: close.join(", ") })
}

/// The table entry of a task that [`find`] or [`all`] returned.
pub(crate) fn entry(t: &Task) -> &'static TaskEntry {
    TASKS
        .iter()
        .find(|e| e.domain == t.domain && e.task == t.task)
        .expect("every task comes from the table")
}

/// Applies the authors' per-task settings (module doc) to `cfg`.
pub fn apply_preset(cfg: &mut Config, task_name: &str) -> Result<()> {
    let task = find(task_name)?;
    cfg.train.task = task.name.clone();
    cfg.explore.decay_episodes = task.tier.decay_episodes();
    if task.domain == "humanoid" || task.domain == "dog" {
        cfg.encoder.latent_dim = 1024;
    }
    if N_STEP_3_DOMAINS.contains(&task.domain.as_str()) {
        cfg.td3.n_step = 3;
    }
    if task.domain == "acrobot" {
        cfg.encoder.tau = 0.0005;
    }
    if task.domain == "fish" {
        cfg.encoder.projection_head = true;
    }
    Ok(())
}

/// Levenshtein distance, for "did you mean" suggestions.
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut cur = vec![i + 1; b.len() + 1];
        for (j, cb) in b.iter().enumerate() {
            cur[j + 1] = (prev[j] + usize::from(ca != *cb)).min(prev[j + 1] + 1).min(cur[j] + 1);
        }
        prev = cur;
    }
    prev[b.len()]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_tasks_all_resolve_and_tiers_match_reference() {
        for name in PAPER_TASKS {
            assert!(find(name).unwrap().in_paper, "{name}");
        }
        assert_eq!(PAPER_TASKS.len(), 20);
        assert_eq!(find("walker-walk").unwrap().tier, Tier::Easy);
        assert_eq!(find("cheetah-run").unwrap().tier, Tier::Medium);
        assert_eq!(find("finger-turn-hard").unwrap().tier, Tier::Medium);
        assert_eq!(find("dog-run").unwrap().tier, Tier::Hard);
        assert_eq!(find("cartpole-swingup-sparse").unwrap().tier, Tier::Hard);
    }

    #[test]
    fn aliases_and_dm_control_spellings() {
        let c = find("cup-catch").unwrap();
        assert_eq!((c.domain.as_str(), c.task.as_str()), ("ball_in_cup", "catch"));
        assert_eq!(find("ball_in_cup-catch").unwrap().name, "cup-catch");
        assert_eq!(find("finger-turn_easy").unwrap().name, "finger-turn-easy");
        assert_eq!(find("humanoid_CMU-run").unwrap().domain, "humanoid_CMU");
    }

    #[test]
    fn unknown_task_suggests_close_names() {
        let e = find("cheetah-rnu").unwrap_err().to_string();
        assert!(e.contains("cheetah-run") && e.contains("iqrl tasks"), "{e}");
    }
}
