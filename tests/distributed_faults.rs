//! Faults with real processes: an actor SIGKILLed mid-run (the learner keeps training
//! with the other, a new one joins), then the learner SIGKILLed and resumed from its
//! checkpoint on the same address (the actors reconnect by themselves and training
//! goes on from the saved counters, to the end of the budget).

mod distributed_support;

use std::time::Duration;

use distributed_support::*;

#[test]
fn actor_and_learner_deaths_are_survived() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let run = d.join("run");
    let budget = 16_000; // 8000 agent steps, 16 episodes
    let mut args = fresh_args(&run, budget, &[]);
    args.extend(["--publish-every-updates".to_string(), "50".into()]);
    let (learner1, addr) = learner(d, "learner1", "127.0.0.1:0", &args);
    // The flag is recorded in the run's config.
    let stored = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(stored.contains("[distributed]\npublish_every_updates = 50\n"), "{stored}");
    let url = format!("http://{addr}");
    let actor = |name: &str| {
        let a: Vec<String> =
            ["actor", "--learner", &url, "--chunk-steps", "25", "--give-up-after", "120"]
                .iter()
                .map(|s| s.to_string())
                .collect();
        spawn(d, name, &a)
    };
    let mut a = actor("a");
    let mut b = actor("b");
    // Mid-episode for both, after learning has started.
    let s = wait_status(&run, &learner1, Duration::from_secs(180), "learning", |s| {
        st(s, "updates") > 300 && stored_of(s, 1) > 0 && stored_of(s, 2) > 0
    });
    a.signal(libc::SIGKILL);
    a.wait(Duration::from_secs(10));
    let killed_id = a_id(&s, &a);
    // Chunks the learner had already received are still stored; give it a moment.
    std::thread::sleep(Duration::from_secs(3));
    let at_kill = status(&run);
    let (killed_stored, updates_at_kill) =
        (stored_of(&at_kill, killed_id), st(&at_kill, "updates"));
    // The learner keeps training with the other actor.
    let other = 3 - killed_id;
    let s =
        wait_status(&run, &learner1, Duration::from_secs(180), "training with one actor", |s| {
            stored_of(s, other) > stored_of(&at_kill, other) + 600
                && st(s, "updates") > updates_at_kill + 600
        });
    assert_eq!(stored_of(&s, killed_id), killed_stored, "nothing more from the dead actor: {s}");
    // A new actor joins.
    let mut c = actor("c");
    let s = wait_status(&run, &learner1, Duration::from_secs(180), "the new actor", |s| {
        stored_of(s, 3) >= 50 && st(s, "episodes") >= 3
    });
    assert!(b.running() && c.running());
    // Wait for a checkpoint past the new actor's arrival, then kill the learner hard.
    let ckpt = wait_status(&run, &learner1, Duration::from_secs(180), "a checkpoint", |_| {
        saved_episodes(&run) > st(&s, "episodes")
    });
    let _ = ckpt;
    let mut learner1 = learner1;
    learner1.signal(libc::SIGKILL);
    learner1.wait(Duration::from_secs(10));
    let saved = saved_state(&run);
    std::thread::sleep(Duration::from_secs(2)); // the actors lose the learner and back off

    // Resume on the same address (the actors find it again on their own); `--resume`
    // restores the stored `[distributed]` values, and a flag given now overrides its key
    // (and says so).
    let run_arg = run.display().to_string();
    let resume = ["--resume", &run_arg, "--tolerance-steps", "300"].map(String::from);
    let (mut learner2, addr2) = learner(d, "learner2", &addr, &resume);
    assert_eq!(addr2, addr);
    let s = wait_status(&run, &learner2, Duration::from_secs(60), "the resumed learner", |s| {
        st(s, "updates") >= saved["updates"].as_u64().unwrap()
            && s["state"]["weights_version"].as_u64().unwrap_or(0)
                > saved["weights_version"].as_u64().unwrap()
    });
    // Counters carry on from the checkpoint, not from zero.
    assert!(st(&s, "env_steps") >= saved["env_steps"].as_u64().unwrap(), "{s} vs {saved}");
    assert!(st(&s, "episodes") >= saved["episodes"].as_u64().unwrap(), "{s} vs {saved}");
    let (b_id, c_id) = (other, 3);
    let (b0, c0) = (
        saved["actors"][b_id.to_string()]["stored"].as_u64().unwrap(),
        saved["actors"][c_id.to_string()]["stored"].as_u64().unwrap(),
    );
    for p in [&mut b, &mut c] {
        assert!(p.wait(Duration::from_secs(400)).success(), "{}: {}", p.name, p.log_tail());
    }
    assert!(learner2.wait(Duration::from_secs(60)).success(), "{}", learner2.log_tail());
    let s = status(&run);
    assert!(st(&s, "env_steps") >= budget, "{s}");
    assert!(
        stored_of(&s, b_id) > b0 && stored_of(&s, c_id) > c0,
        "both reconnected and sent more: {s}"
    );
    assert_eq!(st(&s, "updates"), utd_target(&s), "UTD kept across the restart: {s}");
    for p in [&b, &c] {
        assert!(p.summary()["reconnects"].as_u64().unwrap() >= 1, "{}", p.stdout());
    }
    let log = without_colours(&learner2.stderr());
    assert!(log.contains("resumed"), "{}", learner2.log_tail());
    assert!(log.contains("publish_every_updates=50 tolerance_steps=300"), "{log}");
    assert!(log.contains("overrides the run's config.toml"), "{log}");
}

fn a_id(s: &serde_json::Value, _a: &Proc) -> u64 {
    // Actors 1 and 2 registered in the order started; `a` was started first but may
    // register second, so tell them apart by their log.
    let _ = s;
    let log = _a.stderr();
    if log.contains("actor\u{1b}[0m\u{1b}[2m=\u{1b}[0m1 ") || log.contains("actor=1 ") {
        1
    } else {
        2
    }
}

/// The service counters in the newest checkpoint.
fn saved_state(run: &std::path::Path) -> serde_json::Value {
    let ck = run.join("checkpoints");
    let Ok(name) = std::fs::read_to_string(ck.join("latest")) else {
        return serde_json::Value::Null;
    };
    let text = std::fs::read_to_string(ck.join(name.trim()).join("state.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["extra"].clone()
}

fn saved_episodes(run: &std::path::Path) -> u64 {
    saved_state(run)["episodes"].as_u64().unwrap_or(0)
}

/// `text` without the terminal colour codes of the log lines.
fn without_colours(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut chars = text.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            chars.by_ref().take_while(|&c| c != 'm').for_each(drop);
        } else {
            out.push(c);
        }
    }
    out
}
