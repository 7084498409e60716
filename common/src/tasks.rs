//! Task names, difficulty tiers and per-task presets: the paper's Table 2 and the
//! authors' per-task settings (their code, aidanscannell/iqrl `cfgs/` and `utils/`:
//! the exploration decay by tier, latent 1024 for humanoid and dog, 3-step returns for
//! acrobot, fish, reacher and dog, encoder tau 0.0005 for acrobot).
//!
//! Three kinds of task ([`Source`]):
//! - **dm_control**, named `domain-task` with hyphens, as the paper writes it
//!   (`finger-turn-easy`, `cup-catch`); dm_control's own spelling
//!   (`finger-turn_easy`, `ball_in_cup-catch`) is accepted too. The tasks are those of
//!   dm_control's suite ([`crate::task_table`], which also holds their sizes).
//! - **Gymnasium** MuJoCo tasks, named `gym:<Id>` (`gym:Hopper-v5`; the id's case does
//!   not matter), from [`crate::gym_table`] with its sizes and our presets.
//! - **Your own environment**: `py:MODULE:FUNCTION` (`py:my_pkg.envs:make_env`) or
//!   `py:PATH.py:FUNCTION`, a Python factory the actors call; only Python can read its
//!   sizes, so a run's config carries them (`[custom_env]`, see [`crate::config`]).

use serde::Serialize;

use crate::config::Config;
use crate::error::{CommonError, Result};
use crate::gym_table::{GymEntry, GYM_TASKS};
use crate::task_table::{TaskEntry, TASKS};

/// Where a task's environments come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Source {
    /// dm_control's suite (`domain-task`).
    DmControl,
    /// Gymnasium's MuJoCo tasks (`gym:<Id>`).
    Gym,
    /// A Python factory of the user's (`py:MODULE:FUNCTION`, `py:PATH.py:FUNCTION`).
    Python,
}

/// Prefix of Gymnasium task names.
pub const GYM_PREFIX: &str = "gym:";
/// Prefix of custom environment names.
pub const PY_PREFIX: &str = "py:";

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

/// One task.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Task {
    /// The name users type, e.g. `cup-catch`, `gym:Hopper-v5`, `py:my_pkg.envs:make_env`.
    pub name: String,
    /// Where its environments come from.
    pub source: Source,
    /// dm_control domain, e.g. `ball_in_cup`; `gym` and `py` for the other sources.
    pub domain: String,
    /// dm_control task within the domain, e.g. `catch`; the Gymnasium id (`Hopper-v5`);
    /// the factory (`my_pkg.envs:make_env`).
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
    Task {
        name,
        source: Source::DmControl,
        domain: domain.into(),
        task: task.into(),
        tier,
        in_paper,
    }
}

fn make_gym(e: &GymEntry) -> Task {
    Task {
        name: format!("{GYM_PREFIX}{}", e.id),
        source: Source::Gym,
        domain: "gym".into(),
        task: e.id.into(),
        tier: e.tier,
        in_paper: false,
    }
}

/// Every dm_control task, paper tasks first, then every Gymnasium task.
pub fn all() -> Vec<Task> {
    let mut v: Vec<Task> = TASKS.iter().map(|e| make(e.domain, e.task)).collect();
    v.sort_by_key(|t| (!t.in_paper, t.name.clone()));
    v.extend(GYM_TASKS.iter().map(make_gym));
    v
}

/// Looks a task up by its user-facing or dm_control name, or a `gym:` id; an unknown
/// name is an error that lists the closest names. A `py:` name is checked for its form
/// only (whether the factory exists, only Python can tell).
pub fn find(name: &str) -> Result<Task> {
    let trimmed = name.trim();
    if let Some(rest) = strip_prefix_ignore_case(trimmed, PY_PREFIX) {
        return custom(name, rest);
    }
    if let Some(id) = strip_prefix_ignore_case(trimmed, GYM_PREFIX) {
        if let Some(e) = crate::gym_table::find(id.trim()) {
            return Ok(make_gym(e));
        }
        let wanted = id.trim().to_ascii_lowercase();
        return Err(unknown(name, GYM_TASKS.iter().map(make_gym).collect(), |t| {
            edit_distance(&wanted, &t.task.to_ascii_lowercase())
        }));
    }
    let wanted = trimmed.to_ascii_lowercase().replace('_', "-");
    let tasks = all();
    let hit = tasks.iter().filter(|t| t.source == Source::DmControl).find(|t| {
        t.name.to_ascii_lowercase() == wanted
            || format!("{}-{}", t.domain, t.task).to_ascii_lowercase().replace('_', "-") == wanted
    });
    if let Some(t) = hit {
        return Ok(t.clone());
    }
    Err(unknown(name, tasks, |t| edit_distance(&wanted, &t.name.to_ascii_lowercase())))
}

/// The unknown-task error with the three names closest by `distance`.
fn unknown(name: &str, tasks: Vec<Task>, distance: impl Fn(&Task) -> usize) -> CommonError {
    let mut scored: Vec<(usize, &str)> =
        tasks.iter().map(|t| (distance(t), t.name.as_str())).collect();
    scored.sort();
    let close: Vec<&str> = scored.iter().take(3).map(|(_, n)| *n).collect();
    CommonError::UnknownTask { name: name.to_string(), close: close.join(", ") }
}

fn strip_prefix_ignore_case<'a>(s: &'a str, prefix: &str) -> Option<&'a str> {
    let head = s.get(..prefix.len())?;
    head.eq_ignore_ascii_case(prefix).then(|| &s[prefix.len()..])
}

/// A `py:` task: `MODULE:FUNCTION` or `PATH.py:FUNCTION` after the prefix (the last
/// colon separates the function, so a path may hold colons).
fn custom(name: &str, rest: &str) -> Result<Task> {
    let bad = |why: &str| {
        Err(CommonError::Config(format!(
            "task `{name}`: {why}; a custom environment is named py:MODULE:FUNCTION \
             (py:my_pkg.envs:make_env) or py:PATH.py:FUNCTION (py:/home/me/env.py:make_env), \
             FUNCTION returning a Gymnasium- or dm_env-style environment"
        )))
    };
    let Some((module, function)) = rest.rsplit_once(':') else {
        return bad("no `:FUNCTION` after the module");
    };
    let ident = |s: &str| {
        let mut c = s.chars();
        c.next().is_some_and(|f| f.is_alphabetic() || f == '_')
            && c.all(|x| x.is_alphanumeric() || x == '_')
    };
    if !ident(function) {
        return bad(&format!("`{function}` is not a Python function name"));
    }
    let is_file = module.ends_with(".py") || module.contains('/');
    if module.is_empty() || (!is_file && !module.split('.').all(ident)) {
        return bad(&format!("`{module}` is neither a Python module path nor a .py file"));
    }
    Ok(Task {
        name: format!("{PY_PREFIX}{rest}"),
        source: Source::Python,
        domain: "py".into(),
        task: rest.to_string(),
        tier: Tier::Medium,
        in_paper: false,
    })
}

/// The table entry of a dm_control task that [`find`] or [`all`] returned.
pub(crate) fn entry(t: &Task) -> &'static TaskEntry {
    TASKS
        .iter()
        .find(|e| e.domain == t.domain && e.task == t.task)
        .expect("every dm_control task comes from the table")
}

/// Applies the per-task settings to `cfg`: the authors' for dm_control (module doc),
/// ours for Gymnasium ([`crate::gym_table`]); a custom environment gets the medium
/// tier's decay (150 episodes) and otherwise the defaults.
pub fn apply_preset(cfg: &mut Config, task_name: &str) -> Result<()> {
    let task = find(task_name)?;
    cfg.train.task = task.name.clone();
    cfg.explore.decay_episodes = task.tier.decay_episodes();
    match task.source {
        Source::DmControl => {}
        Source::Gym => {
            let e = crate::gym_table::find(&task.task).expect("found above");
            cfg.train.action_repeat = 1;
            cfg.train.random_episodes = e.random_episodes;
            cfg.train.eval_every_episodes = e.eval_every_episodes;
            if e.id.starts_with("Humanoid") {
                cfg.encoder.latent_dim = 1024;
            }
            return Ok(());
        }
        Source::Python => return Ok(()),
    }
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
        let e = find("gym:Hoper-v5").unwrap_err().to_string();
        assert!(e.contains("gym:Hopper-v5") && e.contains("iqrl tasks"), "{e}");
    }

    #[test]
    fn gym_tasks_resolve_case_insensitively_with_our_presets() {
        let h = find(" gym:hopper-V5").unwrap();
        assert_eq!(
            (h.name.as_str(), h.source, h.task.as_str()),
            ("gym:Hopper-v5", Source::Gym, "Hopper-v5")
        );
        assert!(!h.in_paper);
        assert_eq!(all().iter().filter(|t| t.source == Source::Gym).count(), GYM_TASKS.len());
        let mut c = Config::default();
        apply_preset(&mut c, "gym:Hopper-v5").unwrap();
        assert_eq!((c.train.action_repeat, c.train.random_episodes, c.td3.n_step), (1, 200, 1));
        assert_eq!(c.explore.decay_episodes, 150);
        apply_preset(&mut c, "gym:Humanoid-v5").unwrap();
        assert_eq!((c.encoder.latent_dim, c.explore.decay_episodes), (1024, 500));
        // A dm_control name with the gym prefix is not a gym task.
        assert!(find("gym:walker-walk").is_err());
    }

    #[test]
    fn custom_tasks_are_checked_for_their_form() {
        let t = find("py:my_pkg.envs:make_env").unwrap();
        assert_eq!((t.source, t.task.as_str()), (Source::Python, "my_pkg.envs:make_env"));
        let f = find("py:/tmp/a:b/env.py:make").unwrap();
        assert_eq!(f.task, "/tmp/a:b/env.py:make", "the last colon separates the function");
        for bad in ["py:my_pkg.envs", "py:my_pkg.envs:", "py::make", "py:my-pkg:make", "py:m:1x"] {
            let e = find(bad).unwrap_err().to_string();
            assert!(e.contains("py:MODULE:FUNCTION") && e.contains(bad), "{bad}: {e}");
        }
        let mut c = Config::default();
        apply_preset(&mut c, "py:m:make").unwrap();
        assert_eq!((c.train.action_repeat, c.train.task.as_str()), (2, "py:m:make"));
    }
}
