//! Learner plus two train actors and an evaluator, all real processes on loopback: every
//! acknowledged transition is stored exactly once (one actor breaks its stream every few
//! chunks and resends everything unacknowledged, so the learner must drop duplicates),
//! the UTD is kept, weight versions advance and the actors act with them, and the
//! evaluations land in eval.csv tagged with env step and weights version.

mod distributed_support;

use std::time::Duration;

use distributed_support::*;

#[test]
fn every_acknowledged_transition_is_stored_once_and_weights_advance() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let budget = 8_000; // env steps = 4000 agent steps = 8 cartpole episodes
    let (mut learner, addr) = learner(
        dir.path(),
        "learner",
        "127.0.0.1:0",
        &[
            fresh_args(&run, budget, &[]),
            vec![
                "--wait-final-eval".into(),
                "120".into(),
                "--publish-every-updates".into(),
                "50".into(),
            ],
        ]
        .concat(),
    );
    let url = format!("http://{addr}");
    let actor = |name: &str, extra: &[&str]| {
        let mut a: Vec<String> = ["actor", "--learner", &url, "--chunk-steps", "25"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        a.extend(extra.iter().map(|s| s.to_string()));
        spawn(dir.path(), name, &a)
    };
    let mut plain = actor("plain", &[]);
    let mut chaotic = actor("chaotic", &["--chaos-reconnect-every", "3"]);
    let mut eval = actor("eval", &["--role", "eval", "--envs", "2"]);
    for p in [&mut plain, &mut chaotic, &mut eval] {
        let st = p.wait(Duration::from_secs(400));
        assert!(st.success(), "{} failed:\n{}", p.name, p.log_tail());
    }
    assert!(learner.wait(Duration::from_secs(60)).success(), "{}", learner.log_tail());

    let s = status(&run);
    let (a, b) = (plain.summary(), chaotic.summary());
    let acked = a["acked_transitions"].as_u64().unwrap() + b["acked_transitions"].as_u64().unwrap();
    // Exactly once: what the actors saw acknowledged is what the learner stored.
    assert_eq!(acked, st(&s, "agent_steps"), "status {s}");
    for x in [&a, &b] {
        let id = x["actor_id"].as_u64().unwrap();
        assert_eq!(x["acked_transitions"].as_u64().unwrap(), stored_of(&s, id), "actor {id}: {s}");
        assert!(x["acked_transitions"].as_u64().unwrap() > 0, "{x}");
    }
    assert!(st(&s, "env_steps") >= budget, "{s}");
    assert!(st(&s, "duplicate_chunks") > 0, "the chaotic actor's resends were not seen: {s}");
    assert!(b["reconnects"].as_u64().unwrap() > 0, "{b}");
    // UTD 1: one update per stored agent step once the budget is spent.
    assert_eq!(st(&s, "updates"), utd_target(&s), "{s}");
    // Weights advance and both actors acted with versions past the initial one.
    assert!(st(&s, "weights_version") > 5, "{s}");
    for x in [&a, &b] {
        assert!(x["last_version"].as_u64().unwrap() > 1, "{x}");
        assert!(x["versions_loaded"].as_u64().unwrap() > 1, "{x}");
        let id = x["actor_id"].as_u64().unwrap();
        assert!(s["state"]["actors"][id.to_string()]["acted_version"].as_u64().unwrap() > 1, "{s}");
    }
    // Evaluations: the columns of `iqrl train` (returns, updates, latent diagnostics,
    // the last update's statistics), then the weights version; the last one is of the
    // final weights, after every update.
    let csv = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(header[..5], ["env_step", "episode", "return_mean", "return_std", "return_min"]);
    assert_eq!(header.last(), Some(&"weights_version"), "{csv}");
    let at =
        |name: &str| header.iter().position(|h| *h == name).unwrap_or_else(|| panic!("{name}"));
    let rows: Vec<Vec<f64>> =
        lines.map(|l| l.split(',').map(|x| x.parse().unwrap()).collect()).collect();
    assert!(rows.len() >= 2, "{csv}");
    let last = rows.last().unwrap();
    assert_eq!(last[at("weights_version")] as u64, st(&s, "weights_version"), "{csv}");
    assert_eq!(last[0] as u64, st(&s, "env_steps"), "{csv}");
    assert_eq!(last[at("updates")] as u64, st(&s, "updates"), "{csv}");
    // The latent has 16 x 2 entries: a square batch of them, a rank between 1
    // and full, codes in use, and the losses of the last update.
    assert_eq!(last[at("rank_full")], 32.0, "{csv}");
    let rank = last[at("rank_1e-2")];
    assert!(rank >= 1.0 && rank <= last[at("rank_abs_1e-2")], "{csv}");
    assert!(last[at("active_codebook_pct_mean")] > 0.0, "{csv}");
    assert!(last[at("critic_loss")].is_finite(), "{csv}");
    assert!(rows.iter().all(|r| r[2].is_finite() && r[2] >= 0.0), "{csv}");
    // train.csv: the synchronous trainer's columns.
    let train = std::fs::read_to_string(run.join("train.csv")).unwrap();
    let header = train.lines().next().unwrap();
    assert!(header.starts_with("env_step,update,rep_loss"), "{header}");
    assert!(header.ends_with("explore_std,replay_size,wall_s"), "{header}");
    assert!(eval.summary()["episodes"].as_u64().unwrap() >= 2);
    // The final checkpoint exists.
    assert!(run.join("checkpoints/latest").is_file());
}
